//! Full-batch RProp, the iRprop⁻ variant (Igel and Hüsken, 2000).
//!
//! Per weight: when the gradient keeps its sign the step grows by η⁺ (up to Δmax); when it
//! flips the step shrinks by η⁻ (down to Δmin) and the stored gradient is zeroed, so the
//! next epoch neither grows nor shrinks that step; the weight moves by `-sign(g)·Δ`. There
//! is no weight backtracking (that would be iRprop⁺), which keeps one pass per epoch.

use serde::{Deserialize, Serialize};

/// RProp parameters; the defaults are Riedmiller's, which the paper follows.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RpropConfig {
    /// Step growth factor η⁺ when the gradient keeps its sign; range (1, 10], default 1.2.
    pub eta_plus: f32,
    /// Step shrink factor η⁻ when the gradient flips; range (0, 1), default 0.5.
    pub eta_minus: f32,
    /// Initial step Δ0; range [Δmin, Δmax], default 0.1.
    pub delta_initial: f32,
    /// Largest step Δmax; default 50.
    pub delta_max: f32,
    /// Smallest step Δmin; default 1e-6.
    pub delta_min: f32,
}

impl Default for RpropConfig {
    fn default() -> Self {
        Self {
            eta_plus: 1.2,
            eta_minus: 0.5,
            delta_initial: 0.1,
            delta_max: 50.0,
            delta_min: 1e-6,
        }
    }
}

impl RpropConfig {
    /// Checks the ranges; the message names the parameter, its range and the value given.
    pub fn validate(&self) -> Result<(), String> {
        let all = [
            self.eta_plus,
            self.eta_minus,
            self.delta_initial,
            self.delta_max,
            self.delta_min,
        ];
        if all.iter().any(|x| !x.is_finite()) {
            return Err("every parameter must be finite".into());
        }
        if !(self.eta_plus > 1.0 && self.eta_plus <= 10.0) {
            return Err(format!(
                "eta_plus must be in (1, 10], got {}",
                self.eta_plus
            ));
        }
        if !(self.eta_minus > 0.0 && self.eta_minus < 1.0) {
            return Err(format!(
                "eta_minus must be in (0, 1), got {}",
                self.eta_minus
            ));
        }
        if !(self.delta_min > 0.0 && self.delta_min <= self.delta_max) {
            return Err(format!(
                "delta_min must be in (0, delta_max], got {}",
                self.delta_min
            ));
        }
        if !(self.delta_initial >= self.delta_min && self.delta_initial <= self.delta_max) {
            return Err(format!(
                "delta_initial must be in [delta_min, delta_max] = [{}, {}], got {}",
                self.delta_min, self.delta_max, self.delta_initial
            ));
        }
        Ok(())
    }
}

/// The optimizer state for one parameter vector.
#[derive(Clone, Debug)]
pub struct Rprop {
    config: RpropConfig,
    steps: Vec<f32>,
    previous: Vec<f32>,
}

impl Rprop {
    /// An optimizer for `n` parameters with every step at Δ0.
    pub fn new(n: usize, config: RpropConfig) -> Self {
        Self {
            config,
            steps: vec![config.delta_initial; n],
            previous: vec![0.0; n],
        }
    }

    /// One iRprop⁻ update of `params` from the full-batch gradient `grads`.
    pub fn step(&mut self, params: &mut [f32], grads: &[f32]) {
        assert_eq!(params.len(), self.steps.len(), "parameter count");
        assert_eq!(grads.len(), self.steps.len(), "gradient count");
        let c = self.config;
        for (((p, &g), step), prev) in params
            .iter_mut()
            .zip(grads)
            .zip(&mut self.steps)
            .zip(&mut self.previous)
        {
            let direction = g * *prev;
            let g = if direction > 0.0 {
                *step = (*step * c.eta_plus).min(c.delta_max);
                g
            } else if direction < 0.0 {
                *step = (*step * c.eta_minus).max(c.delta_min);
                0.0
            } else {
                g
            };
            if g > 0.0 {
                *p -= *step;
            } else if g < 0.0 {
                *p += *step;
            }
            *prev = g;
        }
    }

    /// The current per-parameter step sizes.
    pub fn steps(&self) -> &[f32] {
        &self.steps
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steps_grow_while_the_sign_holds_and_never_exceed_delta_max() {
        let mut opt = Rprop::new(1, RpropConfig::default());
        let mut p = [0.0f32];
        for _ in 0..100 {
            opt.step(&mut p, &[1.0]);
        }
        assert_eq!(opt.steps()[0], 50.0);
        assert!(p[0] < -1000.0);
    }

    #[test]
    fn a_sign_flip_halves_the_step_and_skips_the_move() {
        let mut opt = Rprop::new(1, RpropConfig::default());
        let mut p = [0.0f32];
        opt.step(&mut p, &[1.0]); // moves by -0.1
        opt.step(&mut p, &[1.0]); // step 0.12, moves by -0.12
        assert!((p[0] + 0.22).abs() < 1e-6);
        opt.step(&mut p, &[-1.0]); // flip: step 0.06, no move
        assert!((p[0] + 0.22).abs() < 1e-6);
        assert!((opt.steps()[0] - 0.06).abs() < 1e-6);
        opt.step(&mut p, &[-1.0]); // previous was zeroed: step stays 0.06, moves +0.06
        assert!((p[0] + 0.16).abs() < 1e-6);
        assert!((opt.steps()[0] - 0.06).abs() < 1e-6);
    }

    #[test]
    fn steps_never_fall_below_delta_min() {
        let mut opt = Rprop::new(1, RpropConfig::default());
        let mut p = [0.0f32];
        for i in 0..200 {
            let g = if i % 2 == 0 { 1.0 } else { -1.0 };
            opt.step(&mut p, &[g]);
            opt.step(&mut p, &[g]);
        }
        assert!(opt.steps()[0] >= 1e-6);
    }

    #[test]
    fn invalid_parameters_are_named() {
        let c = RpropConfig {
            eta_minus: 1.5,
            ..RpropConfig::default()
        };
        assert!(c.validate().unwrap_err().contains("eta_minus"));
    }
}
