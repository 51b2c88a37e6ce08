//! Rotate to a point (paper section 4.1): turn on the spot to face a random heading and hold it.
//!
//! Observation ⟨|θe|, sign(θe)·ω⟩ predicted one cycle ahead; actions ω ∈ {0, π/2, π} rad/s
//! mirrored back by sign(θe); cost Eq. 9 with C = 0.01, δ = 0.1 rad; no terminal states;
//! 70 cycles; target heading uniform in [−π, π].

use std::f32::consts::PI;

use qbatch_core::{TaskSpec, presets};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::cost::smooth_cost;
use super::{Control, EpisodeMeasures, StepResult, Task, TracePoint};
use crate::controllers::RotationPd;
use crate::physics::{ParamError, Pose, Robot, RobotParams, Velocity, sign, wrap_angle};

/// Base cost C of Eq. 9.
pub const COST_BASE: f32 = 0.01;
/// Width δ of the cost's smooth region, rad.
pub const COST_DELTA: f32 = 0.1;
/// The heading error counted as "on target", rad.
pub const SUCCESS_BAND: f32 = 0.1;
/// The cycle from which the error must stay within the band for a success.
pub const SUCCESS_FROM_CYCLE: usize = 45;

/// The rotation task on the simulated robot.
#[derive(Clone, Debug)]
pub struct Rotate {
    spec: TaskSpec,
    robot: Robot,
    rng: ChaCha8Rng,
    target: f32,
    errors: Vec<f32>,
    pd: RotationPd,
}

impl Default for Rotate {
    fn default() -> Self {
        Self::new()
    }
}

impl Rotate {
    /// The task with the default robot.
    pub fn new() -> Self {
        Self::with_params(RobotParams::default())
            .unwrap_or_else(|e| unreachable!("default parameters are valid: {e}"))
    }

    /// The task on a robot with these parameters.
    pub fn with_params(params: RobotParams) -> Result<Self, ParamError> {
        let mut task = Self {
            spec: presets::rotate(),
            robot: Robot::new(params, Pose::default())?,
            rng: ChaCha8Rng::seed_from_u64(0),
            target: 0.0,
            errors: Vec::new(),
            pd: RotationPd::default(),
        };
        task.reset(0);
        Ok(task)
    }

    /// Replaces the hand-coded PD gains (for tuning).
    pub fn set_pd(&mut self, pd: RotationPd) {
        self.pd = pd;
    }

    /// The target heading, rad.
    pub fn target(&self) -> f32 {
        self.target
    }

    /// The true heading error now, rad in (−π, π].
    pub fn heading_error(&self) -> f32 {
        wrap_angle(self.target - self.robot.pose().theta)
    }

    /// The heading error and angular velocity one cycle ahead (see `docs/simulator.md`).
    fn predicted(&self) -> (f32, f32) {
        let (pose, vel) = self.robot.predict();
        (wrap_angle(self.target - pose.theta), vel.omega)
    }
}

impl Task for Rotate {
    fn spec(&self) -> &TaskSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        self.robot.place(Pose::default(), Velocity::default());
        self.target = wrap_angle(self.rng.random_range(-PI..=PI));
        self.errors.clear();
    }

    fn observation(&self) -> Vec<f32> {
        let (e, w) = self.predicted();
        vec![e.abs(), sign(e) * w]
    }

    fn action_control(&self, index: usize) -> Control {
        let (e, _) = self.predicted();
        let omega = self.spec.actions.get(index).map_or(0.0, |a| a[0]);
        Control {
            vx: 0.0,
            vy: 0.0,
            omega: sign(e) * omega,
        }
    }

    fn hand_coded_control(&mut self) -> Control {
        let (e, w) = self.predicted();
        Control {
            vx: 0.0,
            vy: 0.0,
            omega: self.pd.omega(e, w),
        }
    }

    fn step(&mut self, control: Control) -> StepResult {
        // Rotation only: linear set-points are ignored.
        let sp = Velocity::new(0.0, 0.0, control.omega);
        self.robot.step(sp, &mut self.rng);
        let e = self.heading_error().abs();
        self.errors.push(e);
        StepResult {
            cost: smooth_cost(e, COST_BASE, COST_DELTA),
            terminal: false,
        }
    }

    fn measures(&self) -> EpisodeMeasures {
        let n = self.errors.len();
        // errors[k] is the error after cycle k + 1.
        let settle = self
            .errors
            .iter()
            .rposition(|&e| e > SUCCESS_BAND)
            .map_or(0, |k| k + 1);
        let held_from_45 = n >= SUCCESS_FROM_CYCLE
            && self.errors[SUCCESS_FROM_CYCLE - 1..]
                .iter()
                .all(|&e| e <= SUCCESS_BAND);
        EpisodeMeasures {
            success: held_from_45,
            values: vec![
                ("settle_cycles", settle as f64),
                ("settled", f64::from(u8::from(settle < n))),
                (
                    "final_error_rad",
                    self.errors.last().map_or(0.0, |&e| f64::from(e)),
                ),
            ],
        }
    }

    fn trace_point(&self) -> TracePoint {
        let pose = self.robot.pose();
        TracePoint {
            robot_x: pose.position.x,
            robot_y: pose.position.y,
            robot_theta: pose.theta,
            ball_x: 0.0,
            ball_y: 0.0,
            engaged: false,
            error: self.heading_error().abs(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tasks::runner::{evaluate, hand_coded};

    #[test]
    fn the_observation_mirrors_the_error_and_the_velocity() {
        let mut task = Rotate::new();
        // Find one start with a negative error and one with a positive error.
        let mut seen = [false, false];
        for seed in 0..50 {
            task.reset(seed);
            let e = task.heading_error();
            let obs = task.observation();
            assert!(
                (obs[0] - e.abs()).abs() < 1e-6,
                "at rest the prediction is the error"
            );
            let a = task.action_control(2);
            assert_eq!(a.omega, sign(e) * PI, "the action turns toward the target");
            // Spin toward the target for a few cycles: the mirrored velocity is positive.
            for _ in 0..5 {
                task.step(a);
            }
            if task.heading_error().abs() > 0.3 {
                assert!(task.observation()[1] > 0.5, "{:?}", task.observation());
            }
            seen[usize::from(e > 0.0)] = true;
        }
        assert_eq!(seen, [true, true]);
    }

    #[test]
    fn the_cost_at_delta_is_95_percent_of_c() {
        assert!((smooth_cost(COST_DELTA, COST_BASE, COST_DELTA) - 0.95 * COST_BASE).abs() < 1e-8);
    }

    #[test]
    fn the_same_seed_replays_the_same_episode() {
        let mut a = Rotate::new();
        let mut b = Rotate::new();
        let ra = hand_coded(&mut a, 9, true);
        let rb = hand_coded(&mut b, 9, true);
        assert_eq!(ra.trace, rb.trace);
        assert_eq!(ra.costs, rb.costs);
    }

    #[test]
    fn the_pd_controller_succeeds_on_most_starts() {
        let mut task = Rotate::new();
        let s = evaluate(&mut task, 0..100);
        assert!(s.success_rate >= 0.9, "{s:?}");
        assert!(s.mean_cost_per_cycle < 0.005, "{s:?}");
    }
}
