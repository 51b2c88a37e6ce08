//! The [`Robot`] trait: what the networked agent needs from a robot, simulated or real.
//!
//! The agent's control loop only ever calls [`Robot::reset`] once per episode, then
//! [`Robot::observe`] and [`Robot::act`] once per 33 ms control cycle. A real robot's software
//! implements the trait over its own sensors and motor commands (see `docs/real-robot.md`);
//! [`SimulatedRobot`] implements it over the simulated tasks of [`crate::tasks`].
//!
//! A robot may offer its own controller as the run's baseline ([`Robot::baseline_action`]):
//! the agent runs it for the episodes the server assigns to the baseline.

use qbatch_core::TaskSpec;

use crate::tasks::{self, Control, Task};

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

/// A simulated robot: one of the built-in tasks on the simulator.
pub struct SimulatedRobot {
    task: Box<dyn Task>,
    baseline: QuantisedHandCoded,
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
        Ok(Self {
            task,
            baseline: QuantisedHandCoded::default(),
        })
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

    /// The task's hand-coded controller through the action set ([`QuantisedHandCoded`]).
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

    /// The figures of `docs/deviations.md` (200 starts of seed 7; `robot-agent eval
    /// --controller baseline`), with some slack: the quantised baseline stays near the
    /// continuous controller on rotate and pass and is far weaker on dribble.
    #[test]
    fn the_quantised_baseline_against_the_continuous_controller() {
        use crate::evaluation::{evaluate_hand_coded, evaluate_quantised_baseline, start_seeds};
        let seeds = start_seeds(7, 200);
        // (task, least quantised success, most quantised cost over the continuous one's)
        for (name, success, cost_ratio) in [
            ("rotate", 0.95, 1.6),
            ("dribble", 0.25, 12.0),
            ("pass", 0.7, 1.3),
        ] {
            let mut task = tasks::by_name(name).unwrap();
            let continuous = evaluate_hand_coded(task.as_mut(), &seeds);
            let quantised = evaluate_quantised_baseline(task.as_mut(), &seeds);
            assert!(quantised.success_rate >= success, "{name}: {quantised:?}");
            assert!(
                quantised.success_rate <= continuous.success_rate,
                "{name}: {quantised:?} {continuous:?}"
            );
            let ratio = quantised.mean_cost_per_cycle / continuous.mean_cost_per_cycle;
            assert!(
                (1.0..=cost_ratio).contains(&ratio),
                "{name}: cost ratio {ratio}"
            );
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
