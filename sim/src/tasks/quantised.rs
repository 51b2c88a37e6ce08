//! The hand-coded controller through a task's own action set: the baseline a simulated robot
//! offers the networked agent, and the lab's `eval --controller baseline`.

use super::{Control, Task};

/// The hand-coded controller through a task's action set: at each decision, the action whose
/// set-point is nearest to the controller's. Linear velocities are scaled by the set's largest
/// linear speed and the angular velocity by its largest turn rate, so both kinds of axis weigh
/// alike (an axis no action moves on is left out). The turn rate the chosen action missed is
/// carried to the next decision (error diffusion), so a gentle turn, which no action of the
/// set makes, is made by turning every few decisions instead of never (`docs/deviations.md`).
#[derive(Clone, Copy, Debug, Default)]
pub struct QuantisedHandCoded {
    carried_omega: f32,
}

impl QuantisedHandCoded {
    /// Forgets the carried turn rate (at each episode start).
    pub fn reset(&mut self) {
        self.carried_omega = 0.0;
    }

    /// The action for the decision that starts now.
    pub fn choose(&mut self, task: &mut dyn Task) -> usize {
        let wanted = task.hand_coded_control();
        let target = Control {
            omega: wanted.omega + self.carried_omega,
            ..wanted
        };
        let controls: Vec<Control> = (0..task.spec().actions.len())
            .map(|i| task.action_control(i))
            .collect();
        let linear = controls
            .iter()
            .map(|c| c.vx.hypot(c.vy))
            .fold(0.0f32, f32::max);
        let angular = controls
            .iter()
            .map(|c| c.omega.abs())
            .fold(0.0f32, f32::max);
        let scaled = |d: f32, scale: f32| if scale > 1e-6 { d / scale } else { 0.0 };
        let distance = |c: &Control| {
            let lin = scaled((c.vx - target.vx).hypot(c.vy - target.vy), linear);
            let ang = scaled(c.omega - target.omega, angular);
            lin * lin + ang * ang
        };
        let (index, chosen) = controls
            .iter()
            .enumerate()
            .min_by(|a, b| distance(a.1).total_cmp(&distance(b.1)))
            .map_or((0, Control::default()), |(i, c)| (i, *c));
        self.carried_omega = (target.omega - chosen.omega).clamp(-angular, angular);
        index
    }
}
