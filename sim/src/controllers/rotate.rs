//! The saturated PD controller on the heading error.

use std::f32::consts::PI;

/// `ω = clamp(kp·θe − kd·ω, ±max_omega)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RotationPd {
    /// Proportional gain, (rad/s) per rad.
    pub kp: f32,
    /// Derivative gain on the measured angular velocity, (rad/s) per (rad/s).
    pub kd: f32,
    /// Saturation, rad/s (the rotation task's largest action, π rad/s).
    pub max_omega: f32,
}

impl Default for RotationPd {
    /// The gains tuned on the rotation task (see `docs/simulator.md`, "Calibration").
    fn default() -> Self {
        Self {
            kp: 6.0,
            kd: 0.2,
            max_omega: PI,
        }
    }
}

impl RotationPd {
    /// The angular velocity set-point for heading error `theta_e` (rad, target minus heading)
    /// and angular velocity `omega` (rad/s).
    pub fn omega(&self, theta_e: f32, omega: f32) -> f32 {
        (self.kp * theta_e - self.kd * omega).clamp(-self.max_omega, self.max_omega)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_output_saturates_at_the_largest_action() {
        let pd = RotationPd::default();
        assert_eq!(pd.omega(3.0, 0.0), PI);
        assert_eq!(pd.omega(-3.0, 0.0), -PI);
        assert!(pd.omega(0.01, 0.0) > 0.0);
    }
}
