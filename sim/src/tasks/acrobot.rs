//! Swing the acrobot's tip up: Gymnasium's Acrobot-v1 ([`crate::classic::acrobot`]) as a
//! learning task with costs.
//!
//! Start: both angles and both velocities uniform in [−0.1, 0.1] (hanging down, nearly at
//! rest). Observation ⟨cos θ1, sin θ1, cos θ2, sin θ2, θ̇1, θ̇2⟩, Gymnasium's. Actions: a
//! torque of −1, 0 or +1 N·m on the middle joint, carried as [`Control::omega`]. Cost: 0.01 a
//! step, and 0 and terminal once the tip is more than one link above the fixed joint (the goal
//! region); at most 500 steps. Success: the goal is reached.

use qbatch_core::{TaskSpec, presets};

use super::{Control, EpisodeMeasures, StepResult, Task, TracePoint};
use crate::classic::acrobot::LINK_LENGTH;
use crate::classic::{AcrobotState, uniform_start};
use crate::controllers::EnergyPump;

/// Cost of a step that does not reach the goal (Gymnasium's reward −1, scaled).
pub const STEP_COST: f32 = 0.01;
/// Every state variable starts uniform in ±this (Gymnasium's).
pub const START_RANGE: f64 = 0.1;

/// The acrobot task.
#[derive(Clone, Debug)]
pub struct Acrobot {
    spec: TaskSpec,
    state: AcrobotState,
    steps: usize,
    reached: bool,
}

impl Default for Acrobot {
    fn default() -> Self {
        Self::new()
    }
}

impl Acrobot {
    /// The task with Gymnasium's constants.
    pub fn new() -> Self {
        let mut task = Self {
            spec: presets::acrobot(),
            state: AcrobotState::default(),
            steps: 0,
            reached: false,
        };
        task.reset(0);
        task
    }

    /// The state now.
    pub fn state(&self) -> AcrobotState {
        self.state
    }

    /// Starts an episode from this state instead of a drawn one.
    pub fn start_from(&mut self, state: AcrobotState) {
        self.state = state;
        self.steps = 0;
        self.reached = false;
    }
}

impl Task for Acrobot {
    fn spec(&self) -> &TaskSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) {
        self.start_from(AcrobotState::from_array(uniform_start(seed, START_RANGE)));
    }

    fn observation(&self) -> Vec<f32> {
        self.state.observation().iter().map(|&v| v as f32).collect()
    }

    fn action_control(&self, index: usize) -> Control {
        let torque = self.spec.actions.get(index).map_or(0.0, |a| a[0]);
        Control {
            omega: torque,
            ..Control::default()
        }
    }

    fn hand_coded_control(&mut self) -> Control {
        Control {
            omega: EnergyPump.torque(&self.state) as f32,
            ..Control::default()
        }
    }

    fn step(&mut self, control: Control) -> StepResult {
        self.state = self.state.step(f64::from(control.omega));
        self.steps += 1;
        self.reached = self.state.at_goal();
        StepResult {
            cost: if self.reached { 0.0 } else { STEP_COST },
            terminal: self.reached,
        }
    }

    fn measures(&self) -> EpisodeMeasures {
        EpisodeMeasures {
            success: self.reached,
            values: vec![
                ("steps", self.steps as f64),
                ("reached", f64::from(u8::from(self.reached))),
                ("final_height", self.state.height()),
            ],
        }
    }

    /// The middle joint as the robot, the first link's angle as its heading, the tip as the
    /// ball and the tip's distance below the goal height as the error.
    fn trace_point(&self) -> TracePoint {
        let AcrobotState { theta1, theta2, .. } = self.state;
        let joint = (LINK_LENGTH * theta1.sin(), -LINK_LENGTH * theta1.cos());
        let outer = theta1 + theta2;
        let tip = (
            joint.0 + LINK_LENGTH * outer.sin(),
            joint.1 - LINK_LENGTH * outer.cos(),
        );
        TracePoint {
            robot_x: joint.0 as f32,
            robot_y: joint.1 as f32,
            robot_theta: theta1 as f32,
            ball_x: tip.0 as f32,
            ball_y: tip.1 as f32,
            engaged: false,
            error: (1.0 - self.state.height()).max(0.0) as f32,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tasks::runner::{evaluate, with_rule};

    #[test]
    fn every_step_costs_a_hundredth_until_the_goal_which_ends_the_episode() {
        let mut task = Acrobot::new();
        let idle = with_rule(&mut task, 2, |t| t.action_control(1));
        assert!(
            !idle.terminal && idle.steps() == 500,
            "no torque never swings up"
        );
        assert!(idle.costs.iter().all(|&c| c == STEP_COST));
        assert!(!idle.measures.success);
        let pumped = with_rule(&mut task, 2, |t| t.hand_coded_control());
        assert!(pumped.terminal && pumped.measures.success);
        assert_eq!(pumped.costs.last(), Some(&0.0));
        assert!(task.state().at_goal());
        assert_eq!(pumped.measures.values[0], ("steps", pumped.steps() as f64));
    }

    #[test]
    fn the_baseline_reaches_the_goal_from_every_start_in_about_90_steps() {
        let mut task = Acrobot::new();
        let s = evaluate(&mut task, 0..50);
        assert_eq!(s.success_rate, 1.0, "{s:?}");
        let steps = s.value("steps").unwrap();
        assert!((60.0..120.0).contains(&steps), "{s:?}");
    }

    #[test]
    fn the_trace_puts_the_tip_two_links_below_the_joint_when_hanging() {
        let mut task = Acrobot::new();
        task.start_from(AcrobotState::default());
        let p = task.trace_point();
        assert_eq!(
            (p.robot_x, p.robot_y, p.ball_x, p.ball_y),
            (0.0, -1.0, 0.0, -2.0)
        );
        assert_eq!(p.error, 3.0);
    }
}
