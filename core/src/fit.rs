//! One supervised fit for a fixed number of epochs: full-batch iRprop⁻ ([`fit`], the paper's)
//! or Adam on reshuffled minibatches ([`fit_minibatches`], NFQ2.0's).

use rand::Rng;
use rand::seq::SliceRandom;

use crate::adam::{Adam, AdamConfig};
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

/// Fits `mlp` to `patterns` for `epochs` passes of Adam over minibatches, the patterns
/// reshuffled from `rng` before each pass; each step follows the gradient of its minibatch's
/// mean squared error. The report's `mse` is the last pass's mean over its minibatches (each
/// measured before its step). Stops as [`fit`] does on a non-finite loss or gradient.
pub fn fit_minibatches(
    mlp: &mut Mlp,
    kernel: &mut TrainKernel,
    patterns: &PackedPatterns,
    epochs: u32,
    config: AdamConfig,
    rng: &mut impl Rng,
) -> FitReport {
    let n = mlp.params().len();
    let mut adam = Adam::new(n, config);
    let mut grad = vec![0.0; n];
    let batch_size = config.batch_size as usize;
    let mut order: Vec<u32> = (0..patterns.len() as u32).collect();
    let mut batch = PackedPatterns::with_capacity(patterns.dim(), batch_size.min(order.len()));
    let mut mse = f32::NAN;
    for epoch in 0..epochs {
        order.shuffle(rng);
        let mut sse = 0.0;
        for rows in order.chunks(batch_size) {
            patterns.gather(rows, &mut batch);
            let batch_sse = kernel.loss_and_gradient(mlp.params(), &batch, &mut grad);
            if !batch_sse.is_finite() || grad.iter().any(|g| !g.is_finite()) {
                return FitReport {
                    mse: (batch_sse / rows.len() as f64) as f32,
                    epochs: epoch,
                    diverged: true,
                };
            }
            sse += batch_sse;
            // The kernel's gradient is of ½·Σ(y − t)²; the mean squared error's is 2/B of it.
            let scale = 2.0 / rows.len() as f32;
            grad.iter_mut().for_each(|g| *g *= scale);
            adam.step(mlp.params_mut(), &grad);
        }
        mse = (sse / patterns.len().max(1) as f64) as f32;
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

    /// `y = 0.5 + 0.4·sin(2x)·cos(y)` at `n` random points of [-1, 1]²: inputs and targets.
    fn smooth_patterns(n: usize, rng: &mut impl Rng) -> (Vec<f32>, Vec<f32>) {
        let mut inputs = Vec::with_capacity(2 * n);
        let mut targets = Vec::with_capacity(n);
        for _ in 0..n {
            let (x, y): (f32, f32) = (rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            inputs.extend([x, y]);
            targets.push(0.5 + 0.4 * (2.0 * x).sin() * y.cos());
        }
        (inputs, targets)
    }

    fn variance(values: &[f32]) -> f32 {
        let mean = values.iter().sum::<f32>() / values.len() as f32;
        values.iter().map(|t| (t - mean).powi(2)).sum::<f32>() / values.len() as f32
    }

    #[test]
    fn rprop_fits_a_smooth_function_to_a_small_error() {
        // Through a sigmoid output.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (inputs, targets) = smooth_patterns(2000, &mut rng);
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
        let variance = variance(&targets);
        assert!(
            report.mse < 0.01 * variance,
            "mse {} against target variance {variance}",
            report.mse
        );
    }

    #[test]
    fn adam_on_minibatches_fits_a_relu_network_to_a_small_error() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (inputs, targets) = smooth_patterns(2000, &mut rng);
        let sizes = vec![2, 64, 64, 1];
        let acts = vec![Activation::Relu, Activation::Tanh, Activation::Sigmoid];
        let mut mlp = Mlp::random(sizes.clone(), acts.clone(), 1.0, &mut rng);
        let patterns = PackedPatterns::new(2, &inputs, &targets);
        let mut kernel = TrainKernel::new(&sizes, &acts, 2);
        let config = AdamConfig {
            learning_rate: 3e-3,
            batch_size: 100,
        };
        let report = fit_minibatches(&mut mlp, &mut kernel, &patterns, 60, config, &mut rng);
        assert!(!report.diverged);
        let variance = variance(&targets);
        assert!(
            report.mse < 0.02 * variance,
            "mse {} against target variance {variance}",
            report.mse
        );
    }

    #[test]
    fn each_minibatch_step_is_adam_on_that_batch_mean_squared_error_gradient() {
        // The same two epochs by hand: shuffle, then per batch the f64 reference's gradient of
        // ½·Σ(y − t)², times 2/B, through Adam.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let (inputs, targets) = smooth_patterns(150, &mut rng);
        let sizes = vec![2, 8, 1];
        let acts = vec![Activation::Relu, Activation::Linear];
        let start = Mlp::random(sizes.clone(), acts.clone(), 1.0, &mut rng);
        let config = AdamConfig {
            learning_rate: 1e-2,
            batch_size: 64,
        };
        let patterns = PackedPatterns::new(2, &inputs, &targets);
        let mut kernel = TrainKernel::new(&sizes, &acts, 1);
        let mut fitted = start.clone();
        let mut shuffles = rand_chacha::ChaCha8Rng::seed_from_u64(21);
        fit_minibatches(
            &mut fitted,
            &mut kernel,
            &patterns,
            2,
            config,
            &mut shuffles,
        );

        let mut by_hand = start;
        let mut adam = Adam::new(by_hand.params().len(), config);
        let mut shuffles = rand_chacha::ChaCha8Rng::seed_from_u64(21);
        let mut order: Vec<u32> = (0..150).collect();
        for _ in 0..2 {
            order.shuffle(&mut shuffles);
            for rows in order.chunks(64) {
                let x: Vec<f32> = rows
                    .iter()
                    .flat_map(|&r| inputs[2 * r as usize..2 * r as usize + 2].to_vec())
                    .collect();
                let t: Vec<f32> = rows.iter().map(|&r| targets[r as usize]).collect();
                let (_, grad) = crate::linalg::loss_and_gradient(&by_hand, &x, &t);
                let grad: Vec<f32> = grad
                    .iter()
                    .map(|g| (g * 2.0 / rows.len() as f64) as f32)
                    .collect();
                adam.step(by_hand.params_mut(), &grad);
            }
        }
        for (k, (a, b)) in fitted.params().iter().zip(by_hand.params()).enumerate() {
            assert!((a - b).abs() < 1e-4, "parameter {k}: {a} against {b}");
        }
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
        let config = AdamConfig::default();
        let report = fit_minibatches(&mut mlp, &mut kernel, &patterns, 3, config, &mut rng);
        assert!(report.diverged);
        assert_eq!(report.epochs, 0);
    }
}
