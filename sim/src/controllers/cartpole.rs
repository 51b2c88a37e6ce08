//! The cart-pole's hand-coded baseline: bang-bang linear state feedback.

use crate::classic::CartPoleState;
use crate::classic::cartpole::FORCE;

/// Pushes right with [`FORCE`] when `kx·x + kv·ẋ + kθ·θ + kω·θ̇ > 0`, else left: the pole is
/// caught where it leans, and the position terms bring the cart back to the centre.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoleFeedback {
    /// Gain on the cart position, per m.
    pub kx: f64,
    /// Gain on the cart velocity, per m/s.
    pub kv: f64,
    /// Gain on the pole angle, per rad.
    pub ktheta: f64,
    /// Gain on the pole's angular velocity, per rad/s.
    pub komega: f64,
}

impl Default for PoleFeedback {
    /// Gains that balance every one of 100 starts for all 500 steps, the cart within 0.1 m of
    /// the centre (`docs/tasks.md`).
    fn default() -> Self {
        Self {
            kx: 0.5,
            kv: 1.0,
            ktheta: 10.0,
            komega: 1.5,
        }
    }
}

impl PoleFeedback {
    /// The force on the cart for this state, N (±[`FORCE`]).
    pub fn force(&self, s: &CartPoleState) -> f64 {
        let u =
            self.kx * s.x + self.kv * s.x_dot + self.ktheta * s.theta + self.komega * s.theta_dot;
        if u > 0.0 { FORCE } else { -FORCE }
    }
}
