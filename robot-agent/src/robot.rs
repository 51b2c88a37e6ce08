//! The [`Robot`] trait: what the networked agent needs from a robot, simulated or real.
//!
//! The agent's control loop only ever calls [`Robot::reset`] once per episode, then
//! [`Robot::observe`] and [`Robot::act`] once per 33 ms control cycle. A real robot's software
//! implements the trait over its own sensors and motor commands (see `docs/real-robot.md`);
//! [`SimulatedRobot`] implements it over the simulated tasks of [`qbatch_sim::tasks`].
//!
//! A robot may offer its own controller as the run's baseline ([`Robot::baseline_action`]):
//! the agent runs it for the episodes the server assigns to the baseline.

use qbatch_core::TaskSpec;
use qbatch_core::presets::TaskName;

use qbatch_sim::tasks::quantised::QuantisedHandCoded;
use qbatch_sim::tasks::{self, Task};

/// What one control cycle cost and whether it ended the episode.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transition {
    /// The cost paid for the cycle just executed, `c_{j+1}`.
    pub cost: f32,
    /// Whether the robot is now in a terminal state (goal reached or failure).
    pub terminal: bool,
}

/// A robot that runs one learning task, one control cycle at a time.
pub trait Robot: Send {
    /// The task's spec: state size (the length of every observation) and action set.
    fn spec(&self) -> &TaskSpec;

    /// Brings the robot into a start situation for a new episode. `seed` identifies the start
    /// (a simulator draws it from the seed; a real robot may ignore it).
    fn reset(&mut self, seed: u64);

    /// The observed state now, of the spec's state size, in the task's (mirrored) frame.
    fn observe(&mut self) -> Vec<f32>;

    /// Executes action `index` of the spec's action set for one control cycle.
    fn act(&mut self, index: usize) -> Transition;

    /// Whether the episode so far counts as a success, if the robot can tell.
    fn success(&self) -> Option<bool>;

    /// One display row for the dashboard (world-frame poses), if the robot has one.
    fn trace_row(&self) -> Option<Vec<f32>>;

    /// Whether the robot has a controller of its own to run as the baseline
    /// ([`Robot::baseline_action`]). Default: no.
    fn has_baseline(&self) -> bool {
        false
    }

    /// The robot's own controller's choice, among the spec's action set, for the decision that
    /// starts now (the agent holds it for the run's `decision_cycles`, like any decision).
    /// Called only when [`Robot::has_baseline`]; `None` (the default) means no baseline.
    fn baseline_action(&mut self) -> Option<usize> {
        None
    }
}

/// A simulated robot: one of the built-in tasks on the simulator.
pub struct SimulatedRobot {
    task: Box<dyn Task>,
    baseline: QuantisedHandCoded,
}

impl SimulatedRobot {
    /// The simulated robot for a built-in task.
    pub fn of(task: TaskName) -> Self {
        Self {
            task: tasks::of(task),
            baseline: QuantisedHandCoded::default(),
        }
    }

    /// The simulated robot for the task `name` (a run's task, which may be one no simulator
    /// has).
    pub fn by_name(name: &str) -> anyhow::Result<Self> {
        let task = TaskName::from_name(name).ok_or_else(|| {
            anyhow::anyhow!(
                "unknown task {name:?}; this agent simulates {:?}",
                tasks::TASK_NAMES
            )
        })?;
        Ok(Self::of(task))
    }
}

impl Robot for SimulatedRobot {
    fn spec(&self) -> &TaskSpec {
        self.task.spec()
    }

    fn reset(&mut self, seed: u64) {
        self.task.reset(seed);
        self.baseline.reset();
    }

    fn observe(&mut self) -> Vec<f32> {
        self.task.observation()
    }

    fn act(&mut self, index: usize) -> Transition {
        let control = self.task.action_control(index);
        let step = self.task.step(control);
        Transition {
            cost: step.cost,
            terminal: step.terminal,
        }
    }

    fn success(&self) -> Option<bool> {
        Some(self.task.measures().success)
    }

    fn trace_row(&self) -> Option<Vec<f32>> {
        let p = self.task.trace_point();
        Some(vec![
            p.robot_x,
            p.robot_y,
            p.robot_theta,
            p.ball_x,
            p.ball_y,
            if p.engaged { 1.0 } else { 0.0 },
            p.error,
        ])
    }

    fn has_baseline(&self) -> bool {
        true
    }

    /// The task's hand-coded controller through the action set ([`QuantisedHandCoded`]): the
    /// quantised baseline.
    fn baseline_action(&mut self) -> Option<usize> {
        Some(self.baseline.choose(self.task.as_mut()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_simulated_robot_observes_states_of_the_spec_size() {
        for name in tasks::TASK_NAMES {
            let mut robot = SimulatedRobot::by_name(name).unwrap();
            robot.reset(3);
            let dim = robot.spec().state_dim();
            assert_eq!(robot.observe().len(), dim, "{name}");
            let t = robot.act(0);
            assert!(t.cost.is_finite(), "{name}");
            assert_eq!(robot.observe().len(), dim, "{name}");
        }
    }

    #[test]
    fn the_baseline_picks_actions_of_the_set_and_uses_more_than_one() {
        for name in tasks::TASK_NAMES {
            let mut robot = SimulatedRobot::by_name(name).unwrap();
            assert!(robot.has_baseline());
            let n = robot.spec().actions.len();
            let mut used = vec![false; n];
            for seed in 0..5 {
                robot.reset(seed);
                for _ in 0..robot.spec().max_steps {
                    let a = robot
                        .baseline_action()
                        .expect("a simulated robot has a baseline");
                    assert!(a < n, "{name}: action {a} of {n}");
                    used[a] = true;
                    if robot.act(a).terminal {
                        break;
                    }
                }
            }
            assert!(used.iter().filter(|u| **u).count() >= 2, "{name}: {used:?}");
        }
    }

    #[test]
    fn a_robot_without_its_own_controller_has_no_baseline() {
        struct Plain(SimulatedRobot);
        impl Robot for Plain {
            fn spec(&self) -> &TaskSpec {
                self.0.spec()
            }
            fn reset(&mut self, seed: u64) {
                self.0.reset(seed);
            }
            fn observe(&mut self) -> Vec<f32> {
                self.0.observe()
            }
            fn act(&mut self, index: usize) -> Transition {
                self.0.act(index)
            }
            fn success(&self) -> Option<bool> {
                self.0.success()
            }
            fn trace_row(&self) -> Option<Vec<f32>> {
                None
            }
        }
        let mut plain = Plain(SimulatedRobot::by_name("rotate").unwrap());
        assert!(!plain.has_baseline());
        assert_eq!(plain.baseline_action(), None);
    }

    #[test]
    fn an_unknown_task_is_refused_with_the_known_names() {
        let err = SimulatedRobot::by_name("juggle").err().unwrap().to_string();
        assert!(err.contains("juggle") && err.contains("rotate"), "{err}");
    }
}
