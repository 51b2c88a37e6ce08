//! The multilayer perceptron that represents Q̂(s, a).
//!
//! All weights and biases live in one flat vector (so RProp sees one parameter vector):
//! for each layer, the `outputs × inputs` weight matrix row by row, then its `outputs`
//! biases. Single-input evaluation for control decisions is here; batched training passes
//! are in [`crate::kernel`] (fast, f32) and [`crate::linalg`] (reference, f64, faer).

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::activation::Activation;

/// A fully connected feed-forward network.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Mlp {
    sizes: Vec<usize>,
    activations: Vec<Activation>,
    params: Vec<f32>,
}

/// Where one layer's parameters are in the flat vector.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LayerShape {
    /// Inputs to the layer.
    pub inputs: usize,
    /// Units of the layer.
    pub outputs: usize,
    /// Offset of the weight matrix (row-major, `outputs × inputs`).
    pub weights: usize,
    /// Offset of the biases (`outputs` values).
    pub biases: usize,
}

/// The number of parameters of a network with these layer sizes.
pub fn param_count(sizes: &[usize]) -> usize {
    sizes.windows(2).map(|w| w[0] * w[1] + w[1]).sum()
}

/// The parameter layout of a network with these layer sizes.
pub fn layer_shapes(sizes: &[usize]) -> Vec<LayerShape> {
    let mut offset = 0;
    sizes
        .windows(2)
        .map(|w| {
            let shape = LayerShape {
                inputs: w[0],
                outputs: w[1],
                weights: offset,
                biases: offset + w[0] * w[1],
            };
            offset += w[0] * w[1] + w[1];
            shape
        })
        .collect()
}

impl Mlp {
    /// A network with these layer sizes (input first), one activation per non-input layer, and all parameters zero.
    pub fn zeros(sizes: Vec<usize>, activations: Vec<Activation>) -> Self {
        assert!(
            sizes.len() >= 2,
            "a network needs an input and an output layer"
        );
        assert_eq!(
            activations.len(),
            sizes.len() - 1,
            "one activation per layer"
        );
        let params = vec![0.0; param_count(&sizes)];
        Self {
            sizes,
            activations,
            params,
        }
    }

    /// A network from its parts; `None` when the parameter count does not fit the sizes.
    pub fn from_parts(
        sizes: Vec<usize>,
        activations: Vec<Activation>,
        params: Vec<f32>,
    ) -> Option<Self> {
        (sizes.len() >= 2
            && activations.len() == sizes.len() - 1
            && params.len() == param_count(&sizes))
        .then_some(Self {
            sizes,
            activations,
            params,
        })
    }

    /// A network with weights and biases drawn uniformly from `±scale / sqrt(fan_in)`.
    pub fn random(
        sizes: Vec<usize>,
        activations: Vec<Activation>,
        scale: f32,
        rng: &mut impl Rng,
    ) -> Self {
        let mut mlp = Self::zeros(sizes, activations);
        for shape in layer_shapes(&mlp.sizes) {
            let bound = scale / (shape.inputs as f32).sqrt();
            let end = shape.biases + shape.outputs;
            for p in &mut mlp.params[shape.weights..end] {
                *p = rng.random_range(-bound..=bound);
            }
        }
        mlp
    }

    /// Layer sizes from input to output.
    pub fn sizes(&self) -> &[usize] {
        &self.sizes
    }

    /// One activation per non-input layer.
    pub fn activations(&self) -> &[Activation] {
        &self.activations
    }

    /// The flat parameter vector.
    pub fn params(&self) -> &[f32] {
        &self.params
    }

    /// The flat parameter vector, for the optimizer.
    pub fn params_mut(&mut self) -> &mut [f32] {
        &mut self.params
    }

    /// The number of inputs.
    pub fn input_dim(&self) -> usize {
        self.sizes[0]
    }

    /// Whether every parameter is finite.
    pub fn is_finite(&self) -> bool {
        self.params.iter().all(|p| p.is_finite())
    }

    /// The widest layer, the scratch size [`Mlp::forward_one`] needs per buffer.
    pub fn widest(&self) -> usize {
        self.sizes.iter().copied().max().unwrap_or(0)
    }

    /// The output for one input, using two caller-provided scratch buffers of at least
    /// [`Mlp::widest`] values each, so a control decision allocates nothing.
    pub fn forward_one(&self, input: &[f32], a: &mut [f32], b: &mut [f32]) -> f32 {
        debug_assert_eq!(input.len(), self.sizes[0]);
        a[..input.len()].copy_from_slice(input);
        let (mut cur, mut next) = (a, b);
        for (shape, act) in layer_shapes(&self.sizes).into_iter().zip(&self.activations) {
            let w = &self.params[shape.weights..shape.biases];
            let bias = &self.params[shape.biases..shape.biases + shape.outputs];
            for j in 0..shape.outputs {
                let row = &w[j * shape.inputs..(j + 1) * shape.inputs];
                let z = bias[j]
                    + row
                        .iter()
                        .zip(&cur[..shape.inputs])
                        .map(|(w, x)| w * x)
                        .sum::<f32>();
                next[j] = act.apply(z);
            }
            std::mem::swap(&mut cur, &mut next);
        }
        cur[0]
    }

    /// The output for one input (allocates; for tests and tools).
    pub fn output(&self, input: &[f32]) -> f32 {
        let mut a = vec![0.0; self.widest()];
        let mut b = vec![0.0; self.widest()];
        self.forward_one(input, &mut a, &mut b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn layout_puts_weights_then_biases_per_layer() {
        let shapes = layer_shapes(&[3, 2, 1]);
        assert_eq!(shapes[0].weights, 0);
        assert_eq!(shapes[0].biases, 6);
        assert_eq!(shapes[1].weights, 8);
        assert_eq!(shapes[1].biases, 10);
        assert_eq!(param_count(&[3, 2, 1]), 11);
        assert_eq!(
            param_count(&[8, 20, 20, 1]),
            8 * 20 + 20 + 20 * 20 + 20 + 20 + 1
        );
    }

    #[test]
    fn forward_one_matches_a_hand_computed_network() {
        // h = tanh(0.5·x0 − x1 + 0.1), y = 2·h − 0.3 (linear output)
        let mlp = Mlp::from_parts(
            vec![2, 1, 1],
            vec![Activation::Tanh, Activation::Linear],
            vec![0.5, -1.0, 0.1, 2.0, -0.3],
        )
        .unwrap();
        let y = mlp.output(&[1.0, 2.0]);
        let expected = 2.0 * (0.5f32 - 2.0 + 0.1).tanh() - 0.3;
        assert!((y - expected).abs() < 1e-6);
    }

    #[test]
    fn random_weights_respect_the_fan_in_bound() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mlp = Mlp::random(
            vec![4, 16, 1],
            vec![Activation::Tanh, Activation::Sigmoid],
            1.0,
            &mut rng,
        );
        let first = layer_shapes(mlp.sizes())[0];
        assert!(
            mlp.params()[..first.biases + first.outputs]
                .iter()
                .all(|p| p.abs() <= 0.5)
        );
    }
}
