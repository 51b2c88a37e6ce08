//! The [`Robot`] trait: what the networked agent needs from a robot, simulated or real.
//!
//! The agent's control loop only ever calls [`Robot::reset`] once per episode, then
//! [`Robot::observe`] and [`Robot::act`] once per 33 ms control cycle. A real robot's software
//! implements the trait over its own sensors and motor commands (see `docs/real-robot.md`);
//! [`SimulatedRobot`] implements it over the simulated tasks of [`crate::tasks`].

use qbatch_core::TaskSpec;

use crate::tasks::{self, Task};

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
}

/// A simulated robot: one of the built-in tasks on the simulator.
pub struct SimulatedRobot {
    task: Box<dyn Task>,
}

impl SimulatedRobot {
    /// The simulated robot for the task `name` (`rotate`, `dribble`, `pass`).
    pub fn by_name(name: &str) -> anyhow::Result<Self> {
        let task = tasks::by_name(name).ok_or_else(|| {
            anyhow::anyhow!(
                "unknown task {name:?}; this agent simulates {:?}",
                tasks::TASK_NAMES
            )
        })?;
        Ok(Self { task })
    }
}

impl Robot for SimulatedRobot {
    fn spec(&self) -> &TaskSpec {
        self.task.spec()
    }

    fn reset(&mut self, seed: u64) {
        self.task.reset(seed);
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
    fn an_unknown_task_is_refused_with_the_known_names() {
        let err = SimulatedRobot::by_name("juggle").err().unwrap().to_string();
        assert!(err.contains("juggle") && err.contains("rotate"), "{err}");
    }
}
