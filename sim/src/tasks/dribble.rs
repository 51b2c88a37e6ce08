//! Dribble the ball (paper section 4.2): while carrying the ball at speed, turn into a new
//! direction as fast as possible without losing it, then keep that heading.
//!
//! Each episode starts with an approach that is not part of the episode: the robot drives
//! into a ball lying ahead, catches it and accelerates with it, so it carries speed; then a
//! direction is drawn (uniform, or a fixed turn such as 180° for the comparison test).
//! Observation ⟨|θe|, sign(θe)·vx, vy, sign(θe)·ω, b⟩ predicted one cycle ahead, where b is
//! the engaged flag filtered so it drops only after 5 cycles in a row without the ball (observed
//! as the filter's remaining share, 1 while held).
//! Cost 1 and terminal when b drops; else 0.005·tanh²(|θe|·atanh(√0.95)/0.1) (half the paper's
//! base). ≤ 100 cycles.

use std::f32::consts::PI;

use qbatch_core::{TaskSpec, presets};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::cost::smooth_cost;
use super::{Control, EpisodeMeasures, PlanOutcome, StepResult, Task, TracePoint};
use crate::controllers::Dribbler;
use crate::physics::{
    BallParams, ParamError, Pose, RobotParams, TrackerParams, Vec2, Velocity, World, sign,
    wrap_angle,
};

/// Base cost of the heading error (the paper's is 0.01).
///
/// With γ = 0.99 a heading error held for ever costs 0.01 / (1 − γ) = 1 at the paper's base,
/// as much as losing the ball, and every state far from the target sits at the sigmoid's
/// clipped top; half the base keeps "not turned yet" clearly cheaper than a lost ball
/// (0.5 against 1). See `docs/deviations.md`.
pub const COST_BASE: f32 = 0.005;
/// Width δ of the heading cost's smooth region, rad.
pub const COST_DELTA: f32 = 0.1;
/// Cost of losing the ball (terminal).
pub const LOSS_COST: f32 = 1.0;
/// Cycles in a row without the ball before the filtered flag b drops.
pub const LOSS_FILTER_CYCLES: u32 = 5;
/// The heading error at which the turn counts as done, rad.
pub const TURN_BAND: f32 = 0.1;
/// The heading the robot approaches the ball with (world −y, as in the paper's Fig. 9), rad.
pub const APPROACH_HEADING: f32 = -PI / 2.0;
/// Speed set-point while driving into the ball, m/s (below the grabber's catch speed).
pub const APPROACH_SPEED: f32 = 1.0;
/// Range of the gap between the robot's grabber and the ball at the start of the approach, m.
pub const APPROACH_GAP: (f32, f32) = (0.2, 0.6);
/// Range of the speed set-point after the catch, m/s.
pub const CARRY_SPEED: (f32, f32) = (1.5, 2.5);
/// Cycles driven with the ball after the catch before the episode starts.
pub const CARRY_CYCLES: usize = 30;
/// Most cycles the approach may take before the ball is placed in the grabber directly.
pub const APPROACH_MAX_CYCLES: usize = 120;

/// The grip factor the quantised baseline's lookahead assumes ([`Task::predict_plan`]): the
/// share of the grabber's limits the hand-coded dribbler budgets for (4.9 of 7 m/s² sideways,
/// 3.15 of 4.5 m/s² pulling), since no controller knows the episode's drawn grip.
pub const LOOKAHEAD_GRIP: f32 = 0.7;

/// The dribbling task on the simulated robot.
#[derive(Clone, Debug)]
pub struct Dribble {
    spec: TaskSpec,
    world: World,
    rng: ChaCha8Rng,
    fixed_turn: Option<f32>,
    target: f32,
    cycle: usize,
    without_ball: u32,
    lost: bool,
    turn_cycle: Option<usize>,
    controller: Dribbler,
}

impl Default for Dribble {
    fn default() -> Self {
        Self::new()
    }
}

impl Dribble {
    /// The task with a uniformly random new direction and the default simulator.
    pub fn new() -> Self {
        Self::with_params(
            RobotParams::default(),
            BallParams::default(),
            TrackerParams::default(),
        )
        .unwrap_or_else(|e| unreachable!("default parameters are valid: {e}"))
    }

    /// The comparison test: every episode turns by `turn` rad (e.g. π for the 180° test)
    /// from the approach heading; the turn's side is the sign of `turn` (π turns left).
    pub fn fixed_turn(turn: f32) -> Self {
        let mut task = Self::new();
        task.fixed_turn = Some(turn);
        task.reset(0);
        task
    }

    /// The task on a simulator with these parameters (random directions).
    pub fn with_params(
        robot: RobotParams,
        ball: BallParams,
        tracker: TrackerParams,
    ) -> Result<Self, ParamError> {
        let mut task = Self {
            spec: presets::dribble(),
            world: World::new(robot, ball, tracker, Vec2::default())?,
            rng: ChaCha8Rng::seed_from_u64(0),
            fixed_turn: None,
            target: 0.0,
            cycle: 0,
            without_ball: 0,
            lost: false,
            turn_cycle: None,
            controller: Dribbler::default(),
        };
        task.reset(0);
        Ok(task)
    }

    /// Sets the fixed turn (or `None` for random directions) for the following episodes.
    pub fn set_fixed_turn(&mut self, turn: Option<f32>) {
        self.fixed_turn = turn;
    }

    /// Replaces the hand-coded controller (for tuning).
    pub fn set_controller(&mut self, controller: Dribbler) {
        self.controller = controller;
    }

    /// The simulated world.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The true heading error now, rad.
    pub fn heading_error(&self) -> f32 {
        wrap_angle(self.target - self.world.robot.pose().theta)
    }

    /// The filtered engaged flag b.
    pub fn filtered_engaged(&self) -> bool {
        self.without_ball < LOSS_FILTER_CYCLES
    }

    /// The observed ball signal: 1 while the ball is held, falling by 1/5 for each cycle in a
    /// row without it, 0 once the filtered flag b has dropped.
    ///
    /// The paper observes the binary filtered flag; then the four cycles after the ball has
    /// left look the same as holding it, and the loss that follows is not predictable from
    /// the state (see `docs/deviations.md`).
    pub fn ball_signal(&self) -> f32 {
        let left = LOSS_FILTER_CYCLES.saturating_sub(self.without_ball);
        left as f32 / LOSS_FILTER_CYCLES as f32
    }

    /// Heading error, robot-frame velocity one cycle ahead.
    fn predicted(&self) -> (f32, Velocity) {
        let (pose, vel) = self.world.robot.predict();
        (wrap_angle(self.target - pose.theta), vel)
    }

    /// Drives into the ball and accelerates with it (not part of the episode).
    fn approach(&mut self) {
        let robot = &mut self.world.robot;
        robot.place(
            Pose {
                position: Vec2::default(),
                theta: APPROACH_HEADING,
            },
            Velocity::default(),
        );
        let reach = robot.params().body_radius + self.world.ball.params().radius;
        let gap = self.rng.random_range(APPROACH_GAP.0..=APPROACH_GAP.1);
        let heading = Vec2::from_angle(APPROACH_HEADING);
        self.world
            .ball
            .place(heading * (reach + gap), Vec2::default());
        self.world.ball.draw_grip(&mut self.rng);
        let carry = self.rng.random_range(CARRY_SPEED.0..=CARRY_SPEED.1);
        let mut cycles = 0;
        while !self.world.ball.engaged() && cycles < APPROACH_MAX_CYCLES {
            self.world
                .step(Velocity::new(0.0, APPROACH_SPEED, 0.0), &mut self.rng);
            cycles += 1;
        }
        if !self.world.ball.engaged() {
            let r = &self.world.robot;
            self.world
                .ball
                .engage_at(r.pose(), r.velocity(), r.params().body_radius);
        }
        for _ in 0..CARRY_CYCLES {
            self.world
                .step(Velocity::new(0.0, carry, 0.0), &mut self.rng);
            if !self.world.ball.engaged() {
                // Cannot happen when pushing straight ahead; keep the start well defined anyway.
                let r = &self.world.robot;
                self.world
                    .ball
                    .engage_at(r.pose(), r.velocity(), r.params().body_radius);
            }
        }
        let p = self.world.ball.position;
        self.world.tracker.reset(p);
    }
}

impl Task for Dribble {
    fn spec(&self) -> &TaskSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        self.approach();
        let heading = self.world.robot.pose().theta;
        self.target = match self.fixed_turn {
            Some(turn) => heading + turn,
            None => self.rng.random_range(-PI..=PI),
        };
        // Keep the target unwrapped only through the error: store it wrapped.
        self.target = wrap_angle(self.target);
        if let Some(turn) = self.fixed_turn {
            // A turn of exactly ±π keeps its side: nudge the target inside it.
            if turn.abs() >= PI - 1e-6 {
                self.target = wrap_angle(heading + sign(turn) * (PI - 1e-3));
            }
        }
        self.cycle = 0;
        self.without_ball = 0;
        self.lost = false;
        self.turn_cycle = None;
    }

    fn observation(&self) -> Vec<f32> {
        let (e, v) = self.predicted();
        let s = sign(e);
        vec![e.abs(), s * v.vx, v.vy, s * v.omega, self.ball_signal()]
    }

    fn action_control(&self, index: usize) -> Control {
        let (e, _) = self.predicted();
        let s = sign(e);
        match self.spec.actions.get(index) {
            Some(a) => Control {
                vx: s * a[0],
                vy: a[1],
                omega: s * a[2],
            },
            None => Control::default(),
        }
    }

    fn hand_coded_control(&mut self) -> Control {
        let (e, v) = self.predicted();
        let (vx, vy, omega) = self.controller.control(e, v.vy, v.omega);
        Control { vx, vy, omega }
    }

    /// The simulator's motion model run on a copy of the world, with the grip the dribbler
    /// assumes ([`LOOKAHEAD_GRIP`]) instead of the episode's: the plan fails if the grabber
    /// releases the ball in any cycle (stricter than the filtered loss), and its error is the
    /// heading error at its end. The copy draws its own noise, not the episode's.
    fn predict_plan(&self, plan: &[Control]) -> Option<PlanOutcome> {
        let mut world = self.world.clone();
        world.ball.set_grip(LOOKAHEAD_GRIP);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let kept = plan.iter().all(|&control| {
            world.step(control.into(), &mut rng);
            world.ball.engaged()
        });
        Some(PlanOutcome {
            fails: !kept,
            error: wrap_angle(self.target - world.robot.pose().theta).abs(),
        })
    }

    fn step(&mut self, control: Control) -> StepResult {
        self.world.step(control.into(), &mut self.rng);
        self.cycle += 1;
        if self.world.ball.engaged() {
            self.without_ball = 0;
        } else {
            self.without_ball += 1;
        }
        let e = self.heading_error().abs();
        if self.turn_cycle.is_none() && e <= TURN_BAND {
            self.turn_cycle = Some(self.cycle);
        }
        if !self.filtered_engaged() {
            self.lost = true;
            return StepResult {
                cost: LOSS_COST,
                terminal: true,
            };
        }
        StepResult {
            cost: smooth_cost(e, COST_BASE, COST_DELTA),
            terminal: false,
        }
    }

    fn measures(&self) -> EpisodeMeasures {
        let turned = self.turn_cycle.is_some();
        let turn_cycles = self.turn_cycle.unwrap_or(self.spec.max_steps as usize);
        EpisodeMeasures {
            success: turned && !self.lost,
            values: vec![
                ("turn_cycles", turn_cycles as f64),
                ("turned", f64::from(u8::from(turned))),
                ("ball_lost", f64::from(u8::from(self.lost))),
            ],
        }
    }

    fn trace_point(&self) -> TracePoint {
        let pose = self.world.robot.pose();
        TracePoint {
            robot_x: pose.position.x,
            robot_y: pose.position.y,
            robot_theta: pose.theta,
            ball_x: self.world.ball.position.x,
            ball_y: self.world.ball.position.y,
            engaged: self.world.ball.engaged(),
            error: self.heading_error().abs(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tasks::runner::{evaluate, hand_coded};

    #[test]
    fn the_episode_starts_with_the_ball_held_at_speed() {
        let mut task = Dribble::new();
        for seed in 0..20 {
            task.reset(seed);
            assert!(task.world().ball.engaged(), "seed {seed}");
            let v = task.world().robot.velocity().vy;
            assert!(v > 1.2, "seed {seed}: carries {v} m/s");
            assert_eq!(task.observation()[4], 1.0);
        }
    }

    #[test]
    fn the_observation_mirrors_the_error_side() {
        let mut left = Dribble::fixed_turn(PI / 2.0);
        let mut right = Dribble::fixed_turn(-PI / 2.0);
        left.reset(4);
        right.reset(4);
        let (a, b) = (left.observation(), right.observation());
        for k in 0..5 {
            assert!((a[k] - b[k]).abs() < 0.2, "dimension {k}: {a:?} vs {b:?}");
        }
        assert_eq!(left.action_control(4).omega, 3.0);
        assert_eq!(right.action_control(4).omega, -3.0);
        assert_eq!(right.action_control(4).vx, -1.0);
    }

    #[test]
    fn the_same_seed_replays_the_same_episode() {
        let mut a = Dribble::new();
        let mut b = Dribble::new();
        assert_eq!(hand_coded(&mut a, 3, true), hand_coded(&mut b, 3, true));
    }

    #[test]
    fn a_sharp_turn_at_speed_loses_the_ball_and_ends_the_episode() {
        let mut task = Dribble::fixed_turn(PI);
        task.reset(1);
        let mut ended = false;
        for _ in 0..100 {
            let r = task.step(Control {
                vx: 0.0,
                vy: 2.5,
                omega: 3.0,
            });
            if r.terminal {
                assert_eq!(r.cost, LOSS_COST);
                ended = true;
                break;
            }
        }
        assert!(ended);
        assert_eq!(task.measures().values[2], ("ball_lost", 1.0));
    }

    #[test]
    fn the_hand_coded_dribbler_loses_5_to_15_percent_of_180_degree_turns() {
        let mut task = Dribble::fixed_turn(PI);
        let s = evaluate(&mut task, 0..300);
        let lost = s.value("ball_lost").unwrap_or(f64::NAN);
        assert!((0.05..=0.15).contains(&lost), "{s:?}");
        assert!(s.value("turned").unwrap_or(0.0) > 0.8, "{s:?}");
    }
}
