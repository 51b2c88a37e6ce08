//! The learning tasks: observation (with the symmetry trick on the robot), cost, start
//! distribution, action mapping and the task's hand-coded baseline.
//!
//! Layout:
//! - [`rotate`]: rotate to a point (paper section 4.1).
//! - [`dribble`]: dribble the ball into a new direction (section 4.2).
//! - [`pass`]: receive a pass (section 4.3).
//! - [`cartpole`], [`acrobot`]: the classic control benchmarks, as Gymnasium's CartPole-v1 and
//!   Acrobot-v1.
//! - [`cost`]: the smooth cost of Eq. 9; [`runner`]: whole episodes and their summaries.
//! - [`quantised`]: a task's hand-coded controller through the task's own action set.

pub mod acrobot;
pub mod cartpole;
pub mod cost;
pub mod dribble;
pub mod pass;
pub mod quantised;
pub mod rotate;
pub mod runner;

use qbatch_core::TaskSpec;
use qbatch_core::presets::{self, TaskName};
use serde::Serialize;

/// A velocity set-point in the robot frame: `vx` sideways (m/s), `vy` forward (m/s), `omega`
/// counter-clockwise (rad/s). The classic tasks have one actuator each and carry its command
/// in one field: the cart-pole's force (N) in `vx`, the acrobot's torque (N·m) in `omega`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Control {
    /// Sideways velocity set-point, m/s (+x to the robot's right).
    pub vx: f32,
    /// Forward velocity set-point, m/s.
    pub vy: f32,
    /// Angular velocity set-point, rad/s (counter-clockwise positive).
    pub omega: f32,
}

impl From<Control> for crate::physics::Velocity {
    fn from(c: Control) -> Self {
        Self::new(c.vx, c.vy, c.omega)
    }
}

/// What a task's model predicts for a plan of set-points ([`Task::predict_plan`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlanOutcome {
    /// Whether the plan runs into the task's failure.
    pub fails: bool,
    /// How far from its goal the task is at the end of the plan (dribble: the heading
    /// error, rad).
    pub error: f32,
}

/// What one control cycle cost and whether it ended the episode.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepResult {
    /// The cost paid for this transition.
    pub cost: f32,
    /// Whether the new state is terminal (goal reached or failure).
    pub terminal: bool,
}

/// The task's own measures of one episode, for evaluation reports.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct EpisodeMeasures {
    /// Whether the episode counts as a success (defined per task in `docs/tasks.md`).
    pub success: bool,
    /// Named measures, e.g. `("settle_cycles", 23.0)`; averaged by the evaluator.
    pub values: Vec<(&'static str, f64)>,
}

/// One point of a trajectory, for figures and the dashboard: world-frame poses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct TracePoint {
    /// Robot position x, m.
    pub robot_x: f32,
    /// Robot position y, m.
    pub robot_y: f32,
    /// Robot heading, rad.
    pub robot_theta: f32,
    /// Ball position x, m (NaN-free: 0 when the task has no ball).
    pub ball_x: f32,
    /// Ball position y, m.
    pub ball_y: f32,
    /// Whether the ball is engaged by the grabber.
    pub engaged: bool,
    /// The task's error measure at this point (rotate and dribble: |θe| in rad; pass: the
    /// robot's distance |py| from the ball's path in m).
    pub error: f32,
}

/// A learning task, one control cycle per [`Task::step`] (33 ms on the simulated robot; the
/// classic tasks' own step, 0.02 s for the cart-pole and 0.2 s for the acrobot).
pub trait Task: Send {
    /// The task spec the learner uses (a core preset).
    fn spec(&self) -> &TaskSpec;

    /// Starts a new episode drawn from the task's start distribution; the whole episode
    /// (start and every noise draw) is determined by `seed`.
    fn reset(&mut self, seed: u64);

    /// The learner's observation of the current state (mirrored by the symmetry trick,
    /// predicted over the actuation delay), of the spec's state size.
    fn observation(&self) -> Vec<f32>;

    /// The set-point for action `index` of the spec's action set, mirrored back to the
    /// actual side of the error.
    fn action_control(&self, index: usize) -> Control;

    /// The hand-coded baseline's set-point for the current situation.
    fn hand_coded_control(&mut self) -> Control;

    /// What the task's model predicts for the set-points of `plan`, one per cycle from now
    /// (the quantised baseline's lookahead, [`quantised`]); `None` (the default) when the task
    /// offers no model.
    fn predict_plan(&self, _plan: &[Control]) -> Option<PlanOutcome> {
        None
    }

    /// Advances one control cycle with this set-point.
    fn step(&mut self, control: Control) -> StepResult;

    /// The measures of the episode so far (call at its end).
    fn measures(&self) -> EpisodeMeasures;

    /// Where the robot (and ball) are now.
    fn trace_point(&self) -> TracePoint;
}

/// The names of the tasks this agent can simulate: every built-in task.
pub const TASK_NAMES: [&str; presets::NAMES.len()] = presets::NAMES;

/// The simulated task.
pub fn of(task: TaskName) -> Box<dyn Task> {
    match task {
        TaskName::Rotate => Box::new(rotate::Rotate::new()),
        TaskName::Dribble => Box::new(dribble::Dribble::new()),
        TaskName::Pass => Box::new(pass::Pass::new()),
        TaskName::CartPole => Box::new(cartpole::CartPole::new()),
        TaskName::Acrobot => Box::new(acrobot::Acrobot::new()),
    }
}

/// The simulated task with this name.
pub fn by_name(name: &str) -> Option<Box<dyn Task>> {
    TaskName::from_name(name).map(of)
}

/// The task as an evaluation runs it: its own starts, or with `turn_180` (dribble only) the
/// 180° comparison turn in every episode.
pub fn for_evaluation(task: TaskName, turn_180: bool) -> anyhow::Result<Box<dyn Task>> {
    match (task, turn_180) {
        (TaskName::Dribble, true) => {
            Ok(Box::new(dribble::Dribble::fixed_turn(std::f32::consts::PI)))
        }
        (_, true) => anyhow::bail!("the 180° turn applies only to dribble, not {task}"),
        (_, false) => Ok(of(task)),
    }
}

/// A task's spec with a `--spec-patch` applied ([`TaskSpec::patched`]), not yet validated.
///
/// The task's dynamics fix its state size and action set, so a patch may change only the
/// learner's side (network, γ, loops, epochs, hints, exploration, fit start, target range,
/// RProp, decision cycles); a patch that changes the state size or the actions is refused.
pub fn patched_spec(spec: &TaskSpec, patch: &serde_json::Value) -> anyhow::Result<TaskSpec> {
    let fields = patch
        .as_object()
        .ok_or_else(|| anyhow::anyhow!("a spec patch must be a JSON object, got {patch}"))?;
    let patched = spec.patched(fields)?;
    anyhow::ensure!(
        patched.state_bounds.len() == spec.state_bounds.len() && patched.actions == spec.actions,
        "a spec patch may not change the {} task's state size or action set",
        spec.name
    );
    Ok(patched)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_evaluation_turn_is_180_degrees_and_only_for_dribble() {
        let mut turn = for_evaluation(TaskName::Dribble, true).unwrap();
        for seed in 0..5 {
            turn.reset(seed);
            let heading_error = turn.trace_point().error;
            assert!(
                (heading_error - std::f32::consts::PI).abs() < 0.05,
                "{heading_error}"
            );
        }
        let mut own = for_evaluation(TaskName::Dribble, false).unwrap();
        let errors: Vec<f32> = (0..5)
            .map(|seed| {
                own.reset(seed);
                own.trace_point().error
            })
            .collect();
        assert!(
            errors
                .iter()
                .any(|e| (e - std::f32::consts::PI).abs() > 0.1),
            "{errors:?}"
        );
        assert!(for_evaluation(TaskName::Pass, true).is_err());
    }

    #[test]
    fn a_spec_patch_may_not_change_the_task() {
        use serde_json::json;
        let preset = qbatch_core::presets::pass();
        let actions = patched_spec(&preset, &json!({"actions": [[0.0, 0.0]]})).unwrap_err();
        assert!(actions.to_string().contains("action set"), "{actions}");
        let shape = patched_spec(&preset, &json!({"loops": "ten"})).unwrap_err();
        assert!(shape.to_string().starts_with("loops: "), "{shape}");
        assert!(patched_spec(&preset, &json!([1, 2])).is_err());
        let warm = patched_spec(&preset, &json!({"fit_start": "warm"})).unwrap();
        assert_eq!(warm.fit_start, qbatch_core::spec::FitStart::Warm);
    }
}
