//! One supervised fit: full-batch iRprop⁻ on the pattern set for a fixed number of epochs.

use crate::kernel::{PackedPatterns, TrainKernel};
use crate::mlp::Mlp;
use crate::rprop::{Rprop, RpropConfig};

/// What a fit did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FitReport {
    /// Mean squared error at the last epoch's evaluation.
    pub mse: f32,
    /// Epochs run.
    pub epochs: u32,
    /// Whether the loss or the gradient became non-finite (the fit stopped there).
    pub diverged: bool,
}

/// Fits `mlp` to `patterns` for `epochs` full-batch RProp epochs.
///
/// A non-finite loss or gradient stops the fit with `diverged` set; the network then holds the
/// parameters reached before the bad epoch, which may themselves be unusable, so callers must
/// check [`Mlp::is_finite`] or discard a diverged fit.
pub fn fit(
    mlp: &mut Mlp,
    kernel: &mut TrainKernel,
    patterns: &PackedPatterns,
    epochs: u32,
    config: RpropConfig,
) -> FitReport {
    let n = mlp.params().len();
    let mut rprop = Rprop::new(n, config);
    let mut grad = vec![0.0; n];
    let mut mse = f32::NAN;
    for epoch in 0..epochs {
        let sse = kernel.loss_and_gradient(mlp.params(), patterns, &mut grad);
        mse = (sse / patterns.len().max(1) as f64) as f32;
        if !sse.is_finite() || grad.iter().any(|g| !g.is_finite()) {
            return FitReport {
                mse,
                epochs: epoch,
                diverged: true,
            };
        }
        rprop.step(mlp.params_mut(), &grad);
    }
    FitReport {
        mse,
        epochs,
        diverged: !mlp.is_finite(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::activation::Activation;
    use rand::{Rng, SeedableRng};

    #[test]
    fn rprop_fits_a_smooth_function_to_a_small_error() {
        // y = 0.5 + 0.4·sin(2x)·cos(y) on [-1, 1]², through a sigmoid output.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let n = 2000;
        let mut inputs = Vec::with_capacity(2 * n);
        let mut targets = Vec::with_capacity(n);
        for _ in 0..n {
            let (x, y): (f32, f32) = (rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            inputs.extend([x, y]);
            targets.push(0.5 + 0.4 * (2.0 * x).sin() * y.cos());
        }
        let sizes = vec![2, 20, 20, 1];
        let acts = vec![Activation::Tanh, Activation::Tanh, Activation::Sigmoid];
        let mut mlp = Mlp::random(sizes.clone(), acts.clone(), 1.0, &mut rng);
        let patterns = PackedPatterns::new(2, &inputs, &targets);
        let mut kernel = TrainKernel::new(&sizes, &acts, 2);
        let report = fit(
            &mut mlp,
            &mut kernel,
            &patterns,
            300,
            RpropConfig::default(),
        );
        assert!(!report.diverged);
        let variance: f32 = {
            let mean = targets.iter().sum::<f32>() / n as f32;
            targets.iter().map(|t| (t - mean).powi(2)).sum::<f32>() / n as f32
        };
        assert!(
            report.mse < 0.01 * variance,
            "mse {} against target variance {variance}",
            report.mse
        );
    }

    #[test]
    fn a_non_finite_target_is_reported_as_divergence() {
        let sizes = vec![1, 3, 1];
        let acts = vec![Activation::Tanh, Activation::Linear];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut mlp = Mlp::random(sizes.clone(), acts.clone(), 1.0, &mut rng);
        let patterns = PackedPatterns::new(1, &[0.5, -0.5], &[f32::NAN, 1.0]);
        let mut kernel = TrainKernel::new(&sizes, &acts, 1);
        let report = fit(&mut mlp, &mut kernel, &patterns, 10, RpropConfig::default());
        assert!(report.diverged);
        assert_eq!(report.epochs, 0);
    }
}
