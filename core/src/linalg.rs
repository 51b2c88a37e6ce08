//! The f64 reference implementation of the batched passes, written with faer matrix products.
//!
//! This is the straightforward version (one matrix product per layer over the whole batch):
//! the fast kernel in [`crate::kernel`] is checked against it, and fits can be repeated in
//! f64 to check the final training error. faer stays behind this module.

use faer::Mat;

use crate::activation::Activation;
use crate::mlp::{Mlp, layer_shapes};

fn weights(mlp: &Mlp) -> Vec<(Mat<f64>, Vec<f64>)> {
    let p = mlp.params();
    layer_shapes(mlp.sizes())
        .into_iter()
        .map(|s| {
            let w = Mat::from_fn(s.outputs, s.inputs, |j, i| {
                p[s.weights + j * s.inputs + i] as f64
            });
            let b = (0..s.outputs).map(|j| p[s.biases + j] as f64).collect();
            (w, b)
        })
        .collect()
}

fn forward_layers(mlp: &Mlp, inputs: &Mat<f64>) -> Vec<Mat<f64>> {
    let mut outs = vec![inputs.clone()];
    for ((w, b), act) in weights(mlp).iter().zip(mlp.activations()) {
        let z = outs.last().unwrap() * w.transpose();
        let a = Mat::from_fn(z.nrows(), z.ncols(), |r, c| act.apply_f64(z[(r, c)] + b[c]));
        outs.push(a);
    }
    outs
}

fn input_matrix(dim: usize, inputs: &[f32]) -> Mat<f64> {
    Mat::from_fn(inputs.len() / dim, dim, |r, c| inputs[r * dim + c] as f64)
}

/// The network's outputs for `inputs` (row-major, one pattern per row), in f64.
pub fn forward(mlp: &Mlp, inputs: &[f32]) -> Vec<f64> {
    let outs = forward_layers(mlp, &input_matrix(mlp.input_dim(), inputs));
    let y = outs.last().unwrap();
    (0..y.nrows()).map(|r| y[(r, 0)]).collect()
}

/// Σ(y − t)² and the gradient of ½·Σ(y − t)² with respect to the flat parameters, in f64.
pub fn loss_and_gradient(mlp: &Mlp, inputs: &[f32], targets: &[f32]) -> (f64, Vec<f64>) {
    let x = input_matrix(mlp.input_dim(), inputs);
    let outs = forward_layers(mlp, &x);
    let layers = weights(mlp);
    let shapes = layer_shapes(mlp.sizes());
    let acts: &[Activation] = mlp.activations();
    let y = outs.last().unwrap();
    let n = y.nrows();
    let mut sse = 0.0;
    let mut delta = Mat::from_fn(n, 1, |r, _| {
        let e = y[(r, 0)] - targets[r] as f64;
        sse += e * e;
        e * acts[acts.len() - 1].derivative_from_output_f64(y[(r, 0)])
    });
    let mut grad = vec![0.0; mlp.params().len()];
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
        for k in 0..mlp.params().len() {
            let h = 1e-3f32;
            let mut plus = mlp.clone();
            plus.params_mut()[k] += h;
            let mut minus = mlp.clone();
            minus.params_mut()[k] -= h;
            let numeric = (half_sse(&plus) - half_sse(&minus)) / (2.0 * h as f64);
            assert!(
                (numeric - grad[k]).abs() < 1e-4 * (1.0 + grad[k].abs()),
                "parameter {k}: analytic {} vs numeric {numeric}",
                grad[k]
            );
        }
    }
}
