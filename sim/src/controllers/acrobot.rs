//! The acrobot's hand-coded baseline: energy pumping.

use crate::classic::AcrobotState;

/// Torque against the first link's swing: −1 N·m while it swings forward (θ̇1 > 0), else +1.
/// The second link then lags the first and pumps energy into the swing, which reaches the goal
/// height in about 86 steps on average from Acrobot-v1's starts (`docs/tasks.md`).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EnergyPump;

impl EnergyPump {
    /// The torque on the middle joint for this state, N·m (±1).
    pub fn torque(&self, s: &AcrobotState) -> f64 {
        if s.dtheta1 > 0.0 { -1.0 } else { 1.0 }
    }
}
