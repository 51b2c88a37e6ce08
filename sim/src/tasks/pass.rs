//! Receive a pass (paper section 4.3): get onto the path of an incoming ball and absorb its
//! speed so the grabber holds it, moving as little as possible.
//!
//! The robot stands at the centre; the ball starts 4 to 6 m away rolling toward a point at
//! most 1 m from the robot. A few cycles pass before the episode starts so the ball-velocity
//! estimate settles. The facing of the ball is delegated to a PD controller in both the
//! learned and the hand-coded case; the learner picks only the linear velocity.
//!
//! The ball-centred frame: origin at the (estimated) ball, x along its motion (toward the
//! robot if it has stopped), y to the left of x. The state is
//! ⟨‖v_ball‖, px, |py|, vx, −sign(py)·vy, cycles engaged⟩: the second velocity is signed so
//! that **positive means toward the ball's path** (the paper's sign(py)·vy with the y axis
//! reversed), and the actions' vy use the same convention; +vx moves away from the ball along
//! its path. Observations are predicted one cycle ahead. Cost: 0 and terminal once engaged
//! for more than 5 cycles; 1 and terminal when px < −0.5 m; else 0.01 + r_y(|py|) + r_x(vx).

use std::f32::consts::PI;

use qbatch_core::{TaskSpec, presets};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::cost::smooth_cost;
use super::{Control, EpisodeMeasures, StepResult, Task, TracePoint};
use crate::controllers::pass::PassView;
use crate::controllers::{Receiver, RotationPd};
use crate::physics::{
    BallParams, ParamError, Pose, RobotParams, TrackerParams, Vec2, Velocity, World, sign,
    wrap_angle,
};

/// The factor applied to the paper's immediate costs (0.01 + r_y + r_x, up to 0.03 a cycle).
///
/// At the paper's scale an episode sums to 1 to 3 before the ball arrives, as much as or
/// more than a lost pass (1), so with γ = 1 losing looked no worse than receiving and the
/// targets of early states were clipped at the sigmoid's top. Scaled by ¼, the longest
/// episode's summed cost (100 × 0.0075) stays below the failure cost, as Riedmiller's
/// guidance asks; the three terms keep their proportions. See `docs/deviations.md`.
pub const COST_SCALE: f32 = 0.25;
/// Constant cost per cycle (keeps the robot moving if the ball stops): the paper's 0.01, scaled.
pub const STEP_COST: f32 = 0.01 * COST_SCALE;
/// Base of the position and velocity penalties r_y, r_x: the paper's 0.01, scaled.
pub const PENALTY_BASE: f32 = 0.01 * COST_SCALE;
/// Width δ of the penalties' smooth region (m for r_y, m/s for r_x).
pub const PENALTY_DELTA: f32 = 0.1;
/// Cost of a lost pass (terminal).
pub const LOSS_COST: f32 = 1.0;
/// The pass is lost when the robot is this far behind the ball along its motion, m.
pub const LOSS_PX: f32 = -0.5;
/// The pass is received when held for more than this many cycles.
pub const RECEIVED_AFTER: u32 = 5;
/// Range of the ball's starting distance from the robot, m.
pub const START_DISTANCE: (f32, f32) = (4.0, 6.0);
/// Largest distance of the ball's aim point from the robot, m.
pub const AIM_RADIUS: f32 = 1.0;
/// Range of the speed the ball would have on reaching its aim point, m/s; its starting speed
/// follows from the distance and the rolling deceleration.
pub const ARRIVAL_SPEED: (f32, f32) = (1.6, 2.75);
/// Cycles the ball rolls (and is tracked) before the episode starts.
pub const LEAD_IN_CYCLES: usize = 8;
/// Below this estimated speed the ball counts as stopped (x then points to the robot), m/s.
pub const STOPPED_SPEED: f32 = 0.3;
/// Turn rate limit of the ball-facing controller, rad/s.
pub const FACING_MAX_OMEGA: f32 = 4.0;

/// The ball-centred, mirrored frame.
#[derive(Clone, Copy, Debug, PartialEq)]
struct BallFrame {
    origin: Vec2,
    x: Vec2,
    speed: f32,
}

impl BallFrame {
    fn new(ball: Vec2, velocity: Vec2, robot: Vec2) -> Self {
        let speed = velocity.norm();
        let x = if speed >= STOPPED_SPEED {
            velocity.unit()
        } else {
            (robot - ball).unit()
        }
        .unwrap_or(Vec2::new(1.0, 0.0));
        Self {
            origin: ball,
            x,
            speed,
        }
    }

    fn y(&self) -> Vec2 {
        self.x.perp()
    }

    fn position(&self, p: Vec2) -> (f32, f32) {
        let d = p - self.origin;
        (d.dot(self.x), d.dot(self.y()))
    }

    fn velocity(&self, v: Vec2) -> (f32, f32) {
        (v.dot(self.x), v.dot(self.y()))
    }
}

/// The pass task on the simulated robot.
#[derive(Clone, Debug)]
pub struct Pass {
    spec: TaskSpec,
    world: World,
    rng: ChaCha8Rng,
    start: Vec2,
    engaged_cycles: u32,
    received: bool,
    lost: bool,
    receiver: Receiver,
    facing: RotationPd,
    arrival_speed: (f32, f32),
}

impl Default for Pass {
    fn default() -> Self {
        Self::new()
    }
}

impl Pass {
    /// The task with the default simulator.
    pub fn new() -> Self {
        Self::with_params(
            RobotParams::default(),
            BallParams::default(),
            TrackerParams::default(),
        )
        .unwrap_or_else(|e| unreachable!("default parameters are valid: {e}"))
    }

    /// The task on a simulator with these parameters.
    pub fn with_params(
        robot: RobotParams,
        ball: BallParams,
        tracker: TrackerParams,
    ) -> Result<Self, ParamError> {
        let mut task = Self {
            spec: presets::pass(),
            world: World::new(robot, ball, tracker, Vec2::default())?,
            rng: ChaCha8Rng::seed_from_u64(0),
            start: Vec2::default(),
            engaged_cycles: 0,
            received: false,
            lost: false,
            receiver: Receiver::default(),
            facing: RotationPd {
                max_omega: FACING_MAX_OMEGA,
                ..RotationPd::default()
            },
            arrival_speed: ARRIVAL_SPEED,
        };
        task.reset(0);
        Ok(task)
    }

    /// Replaces the hand-coded receiver (for tuning).
    pub fn set_receiver(&mut self, receiver: Receiver) {
        self.receiver = receiver;
    }

    /// Changes the range of arrival speeds for the following episodes (m/s, low ≤ high).
    pub fn set_arrival_speed(&mut self, low: f32, high: f32) {
        if low.is_finite() && high.is_finite() && 0.0 < low && low <= high {
            self.arrival_speed = (low, high);
        }
    }

    /// The simulated world.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The predicted robot pose and world velocity, ball position and velocity (estimates),
    /// one cycle ahead.
    fn predicted(&self) -> (Pose, Velocity, Vec2, Vec2) {
        let (pose, vel) = self.world.robot.predict();
        let dt = self.world.robot.params().cycle_s;
        let v = self.world.tracker.velocity();
        let ball = self.world.tracker.position() + v * dt;
        (pose, vel, ball, v)
    }

    /// The (signed) view of the situation one cycle ahead, and the frame it is in.
    fn view(&self) -> (PassView, BallFrame, Pose, Velocity) {
        let (pose, vel, ball, ball_v) = self.predicted();
        let frame = BallFrame::new(ball, ball_v, pose.position);
        let (px, py) = frame.position(pose.position);
        let (vx, vy) = frame.velocity(pose.to_world(vel.vx, vel.vy));
        let view = PassView {
            ball_speed: frame.speed,
            px,
            py,
            vx,
            vy,
            engaged_cycles: self.engaged_cycles,
        };
        (view, frame, pose, vel)
    }

    /// The robot-frame set-point for a velocity `(ux, uy)` in the ball frame, plus the
    /// ball-facing turn.
    fn to_control(
        &self,
        ux: f32,
        uy: f32,
        frame: &BallFrame,
        pose: Pose,
        vel: Velocity,
    ) -> Control {
        let w = frame.x * ux + frame.y() * uy;
        let local = pose.to_robot(w);
        let to_ball = frame.origin - pose.position;
        let face = if to_ball.norm() > 1e-3 {
            wrap_angle(to_ball.angle() - pose.theta)
        } else {
            0.0
        };
        Control {
            vx: local.x,
            vy: local.y,
            omega: self.facing.omega(face, vel.omega),
        }
    }

    /// The current (not predicted) ball-frame position and velocity of the robot.
    fn current(&self) -> (f32, f32, f32) {
        let r = &self.world.robot;
        let pose = r.pose();
        let m = r.measured_velocity();
        let frame = BallFrame::new(
            self.world.tracker.position(),
            self.world.tracker.velocity(),
            pose.position,
        );
        let (px, py) = frame.position(pose.position);
        let (vx, _) = frame.velocity(pose.to_world(m.vx, m.vy));
        (px, py, vx)
    }
}

impl Task for Pass {
    fn spec(&self) -> &TaskSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        let rng = &mut self.rng;
        let distance = rng.random_range(START_DISTANCE.0..=START_DISTANCE.1);
        let bearing = rng.random_range(-PI..PI);
        let ball = Vec2::from_angle(bearing) * distance;
        // Aim point uniform in the disc of radius AIM_RADIUS around the robot.
        let aim = Vec2::from_angle(rng.random_range(-PI..PI))
            * (AIM_RADIUS * rng.random_range(0.0f32..=1.0).sqrt());
        let arrival = rng.random_range(self.arrival_speed.0..=self.arrival_speed.1);
        let run = (aim - ball).norm();
        let speed = (arrival * arrival + 2.0 * self.world.ball.params().rolling_decel * run).sqrt();
        let dir = (aim - ball).unit().unwrap_or(Vec2::new(1.0, 0.0));
        self.world.robot.place(
            Pose {
                position: Vec2::default(),
                theta: bearing,
            },
            Velocity::default(),
        );
        self.world.ball.place(ball, dir * speed);
        self.world.ball.draw_grip(&mut self.rng);
        self.world.tracker.reset(ball);
        self.engaged_cycles = 0;
        self.received = false;
        self.lost = false;
        for _ in 0..LEAD_IN_CYCLES {
            let (_, frame, pose, vel) = self.view();
            let c = self.to_control(0.0, 0.0, &frame, pose, vel);
            self.world.step(c.into(), &mut self.rng);
        }
        self.start = self.world.robot.pose().position;
    }

    fn observation(&self) -> Vec<f32> {
        let (v, ..) = self.view();
        vec![
            v.ball_speed,
            v.px,
            v.py.abs(),
            v.vx,
            -sign(v.py) * v.vy,
            self.engaged_cycles as f32,
        ]
    }

    fn action_control(&self, index: usize) -> Control {
        let (v, frame, pose, vel) = self.view();
        let (ux, toward) = self
            .spec
            .actions
            .get(index)
            .map_or((0.0, 0.0), |a| (a[0], a[1]));
        self.to_control(ux, -sign(v.py) * toward, &frame, pose, vel)
    }

    fn hand_coded_control(&mut self) -> Control {
        let (v, frame, pose, vel) = self.view();
        let (ux, uy) = self.receiver.control(&v);
        self.to_control(ux, uy, &frame, pose, vel)
    }

    fn step(&mut self, control: Control) -> StepResult {
        self.world.step(control.into(), &mut self.rng);
        if self.world.ball.engaged() {
            self.engaged_cycles += 1;
        } else {
            self.engaged_cycles = 0;
        }
        if self.engaged_cycles > RECEIVED_AFTER {
            self.received = true;
            return StepResult {
                cost: 0.0,
                terminal: true,
            };
        }
        let (px, py, vx) = self.current();
        if px < LOSS_PX {
            self.lost = true;
            return StepResult {
                cost: LOSS_COST,
                terminal: true,
            };
        }
        StepResult {
            cost: STEP_COST
                + smooth_cost(py, PENALTY_BASE, PENALTY_DELTA)
                + smooth_cost(vx, PENALTY_BASE, PENALTY_DELTA),
            terminal: false,
        }
    }

    fn measures(&self) -> EpisodeMeasures {
        let moved = (self.world.robot.pose().position - self.start).norm();
        EpisodeMeasures {
            success: self.received,
            values: vec![
                ("received", f64::from(u8::from(self.received))),
                ("lost", f64::from(u8::from(self.lost))),
                ("displacement_m", f64::from(moved)),
            ],
        }
    }

    fn trace_point(&self) -> TracePoint {
        let pose = self.world.robot.pose();
        let (_, py, _) = self.current();
        TracePoint {
            robot_x: pose.position.x,
            robot_y: pose.position.y,
            robot_theta: pose.theta,
            ball_x: self.world.ball.position.x,
            ball_y: self.world.ball.position.y,
            engaged: self.world.ball.engaged(),
            error: py.abs(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tasks::runner::{evaluate, hand_coded};

    #[test]
    fn the_ball_starts_4_to_6_m_away_rolling_at_the_robot() {
        let mut task = Pass::new();
        for seed in 0..30 {
            task.reset(seed);
            let obs = task.observation();
            assert!((3.0..=6.0).contains(&obs[1]), "px {obs:?}");
            assert!(obs[2] <= 1.2, "|py| {obs:?}");
            assert!(obs[0] > 2.0, "speed {obs:?}");
            assert_eq!(obs[5], 0.0);
        }
    }

    #[test]
    fn positive_toward_actions_move_the_robot_onto_the_path() {
        let mut task = Pass::new();
        for seed in 0..10 {
            task.reset(seed);
            let before = task.observation()[2];
            if before < 0.3 {
                continue;
            }
            for _ in 0..15 {
                let c = task.action_control(1); // ⟨0, 1⟩: toward the path
                task.step(c);
            }
            let obs = task.observation();
            assert!(obs[2] < before, "seed {seed}: |py| {before} -> {}", obs[2]);
        }
    }

    #[test]
    fn the_same_seed_replays_the_same_episode() {
        let mut a = Pass::new();
        let mut b = Pass::new();
        assert_eq!(hand_coded(&mut a, 5, true), hand_coded(&mut b, 5, true));
    }

    #[test]
    fn standing_still_loses_most_passes() {
        let mut task = Pass::new();
        let runs: Vec<_> = (0..100)
            .map(|s| crate::tasks::runner::with_rule(&mut task, s, |t| t.action_control(0)))
            .collect();
        let s = crate::tasks::runner::summarise(&runs);
        assert!(s.success_rate < 0.3, "{s:?}");
    }

    #[test]
    fn the_hand_coded_receiver_receives_70_to_90_percent_of_passes() {
        let mut task = Pass::new();
        let s = evaluate(&mut task, 0..300);
        assert!((0.70..=0.90).contains(&s.success_rate), "{s:?}");
    }
}
