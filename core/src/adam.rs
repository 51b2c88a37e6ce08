//! Adam on minibatches (Kingma and Ba, 2015), the optimiser of NFQ2.0's wider networks.
//!
//! Each epoch reshuffles the patterns and steps once per minibatch of `batch_size` (the last
//! one may be shorter) on the gradient of the minibatch's mean squared error. The moments start
//! at zero for every fit; β₁, β₂ and ε are the paper's defaults, as PyTorch and JAX use them.

use serde::{Deserialize, Serialize};

/// First-moment decay β₁.
pub const BETA1: f32 = 0.9;
/// Second-moment decay β₂.
pub const BETA2: f32 = 0.999;
/// Added to the second moment's root so that no step divides by zero.
pub const EPSILON: f32 = 1e-8;

/// Largest minibatch.
pub const MAX_BATCH_SIZE: u32 = 65_536;

/// Adam's parameters.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdamConfig {
    /// The step size α; range (0, 1].
    pub learning_rate: f32,
    /// Patterns per minibatch; range [1, 65536].
    pub batch_size: u32,
}

impl Default for AdamConfig {
    /// NFQ2.0's settings: α = 10⁻³ on minibatches of 2,048.
    fn default() -> Self {
        Self {
            learning_rate: 1e-3,
            batch_size: 2048,
        }
    }
}

impl AdamConfig {
    /// Checks the ranges; the message names the parameter, its range and the value given.
    pub fn validate(&self) -> Result<(), String> {
        let rate = self.learning_rate;
        if !(rate.is_finite() && rate > 0.0 && rate <= 1.0) {
            return Err(format!("learning_rate must be in (0, 1], got {rate}"));
        }
        if !(1..=MAX_BATCH_SIZE).contains(&self.batch_size) {
            return Err(format!(
                "batch_size must be in [1, {MAX_BATCH_SIZE}], got {}",
                self.batch_size
            ));
        }
        Ok(())
    }
}

/// The optimiser state for one parameter vector.
#[derive(Clone, Debug)]
pub struct Adam {
    learning_rate: f32,
    first: Vec<f32>,
    second: Vec<f32>,
    steps: i32,
}

impl Adam {
    /// An optimiser for `n` parameters with both moments at zero.
    pub fn new(n: usize, config: AdamConfig) -> Self {
        Self {
            learning_rate: config.learning_rate,
            first: vec![0.0; n],
            second: vec![0.0; n],
            steps: 0,
        }
    }

    /// One bias-corrected Adam update of `params` from the gradient `grads`.
    pub fn step(&mut self, params: &mut [f32], grads: &[f32]) {
        assert_eq!(params.len(), self.first.len(), "parameter count");
        assert_eq!(grads.len(), self.first.len(), "gradient count");
        self.steps = self.steps.saturating_add(1);
        let first_correction = 1.0 - BETA1.powi(self.steps);
        let second_correction = 1.0 - BETA2.powi(self.steps);
        let rate = self.learning_rate;
        for (((p, &g), m), v) in params
            .iter_mut()
            .zip(grads)
            .zip(&mut self.first)
            .zip(&mut self.second)
        {
            *m = BETA1 * *m + (1.0 - BETA1) * g;
            *v = BETA2 * *v + (1.0 - BETA2) * g * g;
            let m_hat = *m / first_correction;
            let v_hat = *v / second_correction;
            *p -= rate * m_hat / (v_hat.sqrt() + EPSILON);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_step_moves_each_parameter_by_the_learning_rate_against_its_gradient() {
        // Bias correction makes m̂ = g and v̂ = g² on the first step: a move of α·sign(g).
        let mut adam = Adam::new(3, AdamConfig::default());
        let mut p = [0.0f32, 1.0, 2.0];
        adam.step(&mut p, &[4.0, -0.5, 0.0]);
        assert!((p[0] + 1e-3).abs() < 1e-7, "{p:?}");
        assert!((p[1] - 1.001).abs() < 1e-7, "{p:?}");
        assert_eq!(p[2], 2.0);
    }

    #[test]
    fn a_steady_gradient_keeps_the_step_near_the_learning_rate() {
        let mut adam = Adam::new(1, AdamConfig::default());
        let mut p = [0.0f32];
        for _ in 0..100 {
            adam.step(&mut p, &[0.3]);
        }
        assert!((p[0] + 0.1).abs() < 1e-4, "{p:?}");
    }

    #[test]
    fn invalid_parameters_are_named_with_the_value() {
        for (config, field) in [
            (
                AdamConfig {
                    learning_rate: 0.0,
                    ..AdamConfig::default()
                },
                "learning_rate",
            ),
            (
                AdamConfig {
                    learning_rate: f32::NAN,
                    ..AdamConfig::default()
                },
                "learning_rate",
            ),
            (
                AdamConfig {
                    batch_size: 0,
                    ..AdamConfig::default()
                },
                "batch_size",
            ),
        ] {
            let message = config.validate().unwrap_err();
            assert!(message.contains(field), "{message}");
        }
        AdamConfig::default().validate().unwrap();
    }
}
