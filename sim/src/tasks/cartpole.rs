//! Balance a pole on a cart: Gymnasium's CartPole-v1 ([`crate::classic::cartpole`]) as a
//! learning task with costs.
//!
//! Start: every state variable uniform in [−0.05, 0.05]. Observation ⟨x, ẋ, θ, θ̇⟩ (no delay,
//! no noise). Actions: a push of −10 or +10 N, carried as [`Control::vx`]. Cost: 1 and
//! terminal when the pole passes 12° or the cart 2.4 m; else Eq. 9 on the pole angle
//! (δ = 0.05 rad) and on the cart position (δ = 0.5 m), each with C = 0.005, so the target
//! region (upright and centred) costs nothing; 500 steps. Success: the pole stays up for all
//! of them.

use qbatch_core::{TaskSpec, presets};

use super::cost::smooth_cost;
use super::{Control, EpisodeMeasures, StepResult, Task, TracePoint};
use crate::classic::{CartPoleState, uniform_start};
use crate::controllers::PoleFeedback;

/// Cost of a fallen pole or a cart off the track (terminal).
pub const FAILURE_COST: f32 = 1.0;
/// Base C of each of the two smooth step costs (together at most 0.01 a step).
pub const STEP_COST_BASE: f32 = 0.005;
/// Width δ of the pole angle's target region, rad.
pub const ANGLE_DELTA: f32 = 0.05;
/// Width δ of the cart position's target region, m.
pub const POSITION_DELTA: f32 = 0.5;
/// Every state variable starts uniform in ±this (Gymnasium's).
pub const START_RANGE: f64 = 0.05;

/// The cart-pole task.
#[derive(Clone, Debug)]
pub struct CartPole {
    spec: TaskSpec,
    state: CartPoleState,
    steps: usize,
    failed: bool,
    controller: PoleFeedback,
}

impl Default for CartPole {
    fn default() -> Self {
        Self::new()
    }
}

impl CartPole {
    /// The task with Gymnasium's constants and the default baseline.
    pub fn new() -> Self {
        let mut task = Self {
            spec: presets::cartpole(),
            state: CartPoleState::default(),
            steps: 0,
            failed: false,
            controller: PoleFeedback::default(),
        };
        task.reset(0);
        task
    }

    /// The state now.
    pub fn state(&self) -> CartPoleState {
        self.state
    }

    /// Starts an episode from this state instead of a drawn one.
    pub fn start_from(&mut self, state: CartPoleState) {
        self.state = state;
        self.steps = 0;
        self.failed = false;
    }
}

impl Task for CartPole {
    fn spec(&self) -> &TaskSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) {
        self.start_from(CartPoleState::from_array(uniform_start(seed, START_RANGE)));
    }

    fn observation(&self) -> Vec<f32> {
        self.state.to_array().iter().map(|&v| v as f32).collect()
    }

    fn action_control(&self, index: usize) -> Control {
        let force = self.spec.actions.get(index).map_or(0.0, |a| a[0]);
        Control {
            vx: force,
            ..Control::default()
        }
    }

    fn hand_coded_control(&mut self) -> Control {
        Control {
            vx: self.controller.force(&self.state) as f32,
            ..Control::default()
        }
    }

    fn step(&mut self, control: Control) -> StepResult {
        self.state = self.state.step(f64::from(control.vx));
        self.steps += 1;
        self.failed = self.state.failed();
        if self.failed {
            return StepResult {
                cost: FAILURE_COST,
                terminal: true,
            };
        }
        let CartPoleState { x, theta, .. } = self.state;
        StepResult {
            cost: smooth_cost(theta as f32, STEP_COST_BASE, ANGLE_DELTA)
                + smooth_cost(x as f32, STEP_COST_BASE, POSITION_DELTA),
            terminal: false,
        }
    }

    fn measures(&self) -> EpisodeMeasures {
        EpisodeMeasures {
            success: !self.failed && self.steps >= self.spec.max_steps as usize,
            values: vec![
                ("balanced_steps", self.steps as f64),
                ("failed", f64::from(u8::from(self.failed))),
            ],
        }
    }

    /// The cart's position as the robot's, the pole's angle as its heading and |θ| as the error.
    fn trace_point(&self) -> TracePoint {
        TracePoint {
            robot_x: self.state.x as f32,
            robot_theta: self.state.theta as f32,
            error: self.state.theta.abs() as f32,
            ..TracePoint::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tasks::runner::{evaluate, with_rule};

    #[test]
    fn a_fall_costs_1_and_ends_the_episode_and_the_upright_centre_costs_nothing() {
        let mut task = CartPole::new();
        task.start_from(CartPoleState::default());
        let still = task.step(Control::default());
        assert_eq!(
            still,
            StepResult {
                cost: 0.0,
                terminal: false
            }
        );
        // Always pushing right: the pole falls to the left within 500 steps.
        let run = with_rule(&mut task, 3, |t| t.action_control(1));
        assert!(run.terminal && run.steps() < 500, "{} steps", run.steps());
        assert_eq!(run.costs.last(), Some(&FAILURE_COST));
        assert!(
            run.costs[..run.steps() - 1]
                .iter()
                .all(|&c| c < 0.01 + 1e-6)
        );
        assert!(!run.measures.success);
        assert_eq!(
            run.measures.values[0],
            ("balanced_steps", run.steps() as f64)
        );
    }

    #[test]
    fn the_baseline_balances_all_500_steps() {
        let mut task = CartPole::new();
        let s = evaluate(&mut task, 0..20);
        assert_eq!(s.success_rate, 1.0, "{s:?}");
        assert_eq!(s.value("balanced_steps"), Some(500.0));
        assert!(s.mean_cost_per_cycle < 0.002, "{s:?}");
    }

    #[test]
    fn starts_are_uniform_within_5_hundredths_and_replay_by_seed() {
        let mut task = CartPole::new();
        task.reset(4);
        let first = task.state();
        assert!(first.to_array().iter().all(|v| v.abs() < START_RANGE));
        task.step(task.action_control(0));
        task.reset(4);
        assert_eq!(task.state(), first);
    }
}
