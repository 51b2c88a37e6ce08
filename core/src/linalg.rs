//! The f64 reference implementation of the batched passes, written with faer matrix products.
//!
//! This is the straightforward version (one matrix product per layer over the whole batch):
//! the fast kernel in [`crate::kernel`] is checked against it, and fits can be repeated in
//! f64 to check the final training error. faer stays behind this module.

use faer::Mat;

use crate::activation::Activation;
use crate::mlp::{Mlp, layer_shapes};
use crate::rprop::RpropConfig;

/// A network's parameters in f64, with its shape: what the reference passes work on.
#[derive(Clone, Debug, PartialEq)]
pub struct Network64 {
    sizes: Vec<usize>,
    activations: Vec<Activation>,
    params: Vec<f64>,
}

impl Network64 {
    /// The f64 copy of an f32 network.
    pub fn from_mlp(mlp: &Mlp) -> Self {
        Self {
            sizes: mlp.sizes().to_vec(),
            activations: mlp.activations().to_vec(),
            params: mlp.params().iter().map(|&p| p as f64).collect(),
        }
    }

    /// The flat parameters, in the layout of [`Mlp::params`].
    pub fn params(&self) -> &[f64] {
        &self.params
    }

    fn weights(&self) -> Vec<(Mat<f64>, Vec<f64>)> {
        let p = &self.params;
        layer_shapes(&self.sizes)
            .into_iter()
            .map(|s| {
                let w = Mat::from_fn(s.outputs, s.inputs, |j, i| p[s.weights + j * s.inputs + i]);
                let b = p[s.biases..s.biases + s.outputs].to_vec();
                (w, b)
            })
            .collect()
    }

    fn forward_layers(&self, inputs: &Mat<f64>) -> Vec<Mat<f64>> {
        let mut outs = vec![inputs.clone()];
        for ((w, b), act) in self.weights().iter().zip(&self.activations) {
            let z = outs.last().unwrap() * w.transpose();
            let a = Mat::from_fn(z.nrows(), z.ncols(), |r, c| act.apply_f64(z[(r, c)] + b[c]));
            outs.push(a);
        }
        outs
    }

    /// Σ(y − t)² and the gradient of ½·Σ(y − t)², for inputs already in a matrix.
    fn loss_and_gradient(&self, x: &Mat<f64>, targets: &[f32]) -> (f64, Vec<f64>) {
        let outs = self.forward_layers(x);
        let layers = self.weights();
        let shapes = layer_shapes(&self.sizes);
        let acts = &self.activations;
        let y = outs.last().unwrap();
        let n = y.nrows();
        let mut sse = 0.0;
        let mut delta = Mat::from_fn(n, 1, |r, _| {
            let e = y[(r, 0)] - targets[r] as f64;
            sse += e * e;
            e * acts[acts.len() - 1].derivative_from_output_f64(y[(r, 0)])
        });
        let mut grad = vec![0.0; self.params.len()];
        for l in (0..layers.len()).rev() {
            let input = &outs[l];
            let gw = delta.transpose() * input;
            let s = shapes[l];
            for j in 0..s.outputs {
                for i in 0..s.inputs {
                    grad[s.weights + j * s.inputs + i] = gw[(j, i)];
                }
                grad[s.biases + j] = (0..n).map(|r| delta[(r, j)]).sum();
            }
            if l > 0 {
                let back = &delta * &layers[l].0;
                let act = acts[l - 1];
                delta = Mat::from_fn(n, s.inputs, |r, c| {
                    back[(r, c)] * act.derivative_from_output_f64(input[(r, c)])
                });
            }
        }
        (sse, grad)
    }
}

fn input_matrix(dim: usize, inputs: &[f32]) -> Mat<f64> {
    Mat::from_fn(inputs.len() / dim, dim, |r, c| inputs[r * dim + c] as f64)
}

/// The network's outputs for `inputs` (row-major, one pattern per row), in f64.
pub fn forward(mlp: &Mlp, inputs: &[f32]) -> Vec<f64> {
    let net = Network64::from_mlp(mlp);
    let outs = net.forward_layers(&input_matrix(mlp.input_dim(), inputs));
    let y = outs.last().unwrap();
    (0..y.nrows()).map(|r| y[(r, 0)]).collect()
}

/// Σ(y − t)² and the gradient of ½·Σ(y − t)² with respect to the flat parameters, in f64.
pub fn loss_and_gradient(mlp: &Mlp, inputs: &[f32], targets: &[f32]) -> (f64, Vec<f64>) {
    let x = input_matrix(mlp.input_dim(), inputs);
    Network64::from_mlp(mlp).loss_and_gradient(&x, targets)
}

/// What a reference fit did.
#[derive(Clone, Debug, PartialEq)]
pub struct ReferenceFit {
    /// The fitted network, in f64.
    pub network: Network64,
    /// Mean squared error at the last epoch's evaluation (as [`crate::fit::FitReport::mse`]).
    pub mse: f64,
}

/// The straightforward f64 version of [`crate::fit::fit`]: the same iRprop⁻ epochs from the same
/// starting network, every pass a faer matrix product per layer over the whole batch. It is the
/// yardstick the fast f32 fit's final training error is checked against, not a production path.
pub fn fit_reference(
    start: &Mlp,
    inputs: &[f32],
    targets: &[f32],
    epochs: u32,
    config: RpropConfig,
) -> ReferenceFit {
    let x = input_matrix(start.input_dim(), inputs);
    let mut net = Network64::from_mlp(start);
    let n = net.params.len();
    let mut steps = vec![config.delta_initial as f64; n];
    let mut previous = vec![0.0f64; n];
    let mut mse = f64::NAN;
    for _ in 0..epochs {
        let (sse, grad) = net.loss_and_gradient(&x, targets);
        mse = sse / targets.len().max(1) as f64;
        if !sse.is_finite() || grad.iter().any(|g| !g.is_finite()) {
            break;
        }
        for (((p, &g), step), prev) in net
            .params
            .iter_mut()
            .zip(&grad)
            .zip(&mut steps)
            .zip(&mut previous)
        {
            // iRprop⁻, as in `crate::rprop::Rprop::step`.
            let direction = g * *prev;
            let g = if direction > 0.0 {
                *step = (*step * config.eta_plus as f64).min(config.delta_max as f64);
                g
            } else if direction < 0.0 {
                *step = (*step * config.eta_minus as f64).max(config.delta_min as f64);
                0.0
            } else {
                g
            };
            *p -= g.signum() * if g == 0.0 { 0.0 } else { *step };
            *prev = g;
        }
    }
    ReferenceFit { network: net, mse }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn reference_gradient_matches_finite_differences() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mlp = Mlp::random(
            vec![3, 5, 4, 1],
            vec![Activation::Tanh, Activation::Tanh, Activation::Sigmoid],
            1.0,
            &mut rng,
        );
        let inputs: Vec<f32> = (0..3 * 9)
            .map(|i| ((i * 37 % 11) as f32 - 5.0) / 5.0)
            .collect();
        let targets: Vec<f32> = (0..9).map(|i| i as f32 / 9.0).collect();
        let (_, grad) = loss_and_gradient(&mlp, &inputs, &targets);
        let half_sse = |m: &Mlp| {
            forward(m, &inputs)
                .iter()
                .zip(&targets)
                .map(|(y, &t)| 0.5 * (y - t as f64).powi(2))
                .sum::<f64>()
        };
        for (k, &analytic) in grad.iter().enumerate() {
            let h = 1e-3f32;
            let mut plus = mlp.clone();
            plus.params_mut()[k] += h;
            let mut minus = mlp.clone();
            minus.params_mut()[k] -= h;
            let numeric = (half_sse(&plus) - half_sse(&minus)) / (2.0 * h as f64);
            assert!(
                (numeric - analytic).abs() < 1e-4 * (1.0 + analytic.abs()),
                "parameter {k}: analytic {analytic} vs numeric {numeric}"
            );
        }
    }

    /// The fast f32 fit and this f64 reference run the same iRprop⁻ epochs from the same start
    /// on the same data. RProp follows gradient signs, so rounding differences change a step
    /// here and there and the two trajectories drift apart; the final training errors must still
    /// agree to within 10 % (relative) on this small set (on the 20,000-pattern benchmark set
    /// they agree far closer, see BENCHMARKS.md).
    #[test]
    fn the_fast_fit_reaches_the_training_error_of_the_f64_reference() {
        use crate::fit::fit;
        use crate::kernel::{Isa, PackedPatterns, TrainKernel};
        use rand::Rng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let n = 600;
        let inputs: Vec<f32> = (0..n * 8).map(|_| rng.random_range(-1.0..1.0)).collect();
        // A smooth target the network can learn, plus noise it cannot.
        let targets: Vec<f32> = inputs
            .chunks(8)
            .map(|x| 0.5 + 0.3 * (x[0] * x[1] + x[2]).sin() + rng.random_range(-0.05..0.05))
            .collect();
        for output in [Activation::Linear, Activation::Sigmoid] {
            let sizes = vec![8, 20, 20, 1];
            let acts = vec![Activation::Tanh, Activation::Tanh, output];
            let start = Mlp::random(sizes.clone(), acts.clone(), 1.0, &mut rng);
            let reference = fit_reference(&start, &inputs, &targets, 300, RpropConfig::default());
            let packed = PackedPatterns::new(8, &inputs, &targets);
            for isa in Isa::supported() {
                let mut kernel = TrainKernel::new(&sizes, &acts, 2).with_isa(isa).unwrap();
                let mut mlp = start.clone();
                let report = fit(&mut mlp, &mut kernel, &packed, 300, RpropConfig::default());
                let relative = (report.mse as f64 - reference.mse).abs() / reference.mse;
                assert!(
                    relative < 0.10,
                    "{output:?} on {isa:?}: fast mse {} vs reference {} ({relative:.4})",
                    report.mse,
                    reference.mse
                );
            }
        }
    }
}
