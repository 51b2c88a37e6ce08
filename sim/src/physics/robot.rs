//! The simulated holonomic (omnidirectional) robot base.
//!
//! Set-points are robot-frame velocities (`vx` sideways, +x to the robot's right; `vy`
//! forward; `omega` counter-clockwise). A set-point sent in cycle k acts from cycle
//! k + `delay_cycles` on (the actuation delay); the actual velocity then follows it through a
//! first-order lag with time constant `lag_s`, the change per cycle clipped by the linear and
//! angular acceleration limits, and the result clipped to the top speeds. The measured
//! velocity is the true one plus Gaussian noise, drawn once per cycle.

use std::collections::VecDeque;

use rand::Rng;
use rand_distr::{Distribution, Normal};

use super::geometry::{Vec2, wrap_angle};
use super::{ParamError, check_non_negative, check_positive};

/// The control cycle of the CAMBADA robots, s.
pub const CYCLE_S: f32 = 0.033;

/// Physical parameters of the robot base; every field has a unit and a valid range.
#[derive(Clone, Debug, PartialEq)]
pub struct RobotParams {
    /// Control cycle, s; (0, 1].
    pub cycle_s: f32,
    /// Top linear speed (norm of `vx`, `vy`), m/s; (0, 10].
    pub max_speed: f32,
    /// Top angular speed, rad/s; (0, 50].
    pub max_omega: f32,
    /// Linear acceleration limit (norm of the change of `vx`, `vy`), m/s²; (0, 100].
    pub max_accel: f32,
    /// Angular acceleration limit, rad/s²; (0, 500].
    pub max_alpha: f32,
    /// Time constant of the first-order lag from the acting set-point to the velocity, s; [0, 5].
    pub lag_s: f32,
    /// Cycles between sending a set-point and the motors acting on it; 0 to 10.
    pub delay_cycles: usize,
    /// Standard deviation of the noise on each measured linear velocity component, m/s; [0, 5].
    pub linear_noise_sd: f32,
    /// Standard deviation of the noise on the measured angular velocity, rad/s; [0, 5].
    pub angular_noise_sd: f32,
    /// Radius of the round robot body (the grabber sits on its front), m; (0, 1].
    pub body_radius: f32,
}

impl Default for RobotParams {
    /// A middle-size-league robot: 2.8 m/s, 3 m/s², 10 rad/s², 60 ms lag, one cycle of delay.
    fn default() -> Self {
        Self {
            cycle_s: CYCLE_S,
            max_speed: 2.8,
            max_omega: 6.0,
            max_accel: 3.0,
            max_alpha: 10.0,
            lag_s: 0.06,
            delay_cycles: 1,
            linear_noise_sd: 0.03,
            angular_noise_sd: 0.05,
            body_radius: 0.25,
        }
    }
}

impl RobotParams {
    /// Checks every field against its documented range.
    pub fn validate(&self) -> Result<(), ParamError> {
        check_positive("robot.cycle_s", self.cycle_s, 1.0, "(0, 1] s")?;
        check_positive("robot.max_speed", self.max_speed, 10.0, "(0, 10] m/s")?;
        check_positive("robot.max_omega", self.max_omega, 50.0, "(0, 50] rad/s")?;
        check_positive("robot.max_accel", self.max_accel, 100.0, "(0, 100] m/s²")?;
        check_positive("robot.max_alpha", self.max_alpha, 500.0, "(0, 500] rad/s²")?;
        check_non_negative("robot.lag_s", self.lag_s, 5.0, "[0, 5] s")?;
        if self.delay_cycles > 10 {
            return Err(ParamError {
                field: "robot.delay_cycles",
                range: "0 to 10 cycles",
                value: self.delay_cycles as f32,
            });
        }
        check_non_negative(
            "robot.linear_noise_sd",
            self.linear_noise_sd,
            5.0,
            "[0, 5] m/s",
        )?;
        check_non_negative(
            "robot.angular_noise_sd",
            self.angular_noise_sd,
            5.0,
            "[0, 5] rad/s",
        )?;
        check_positive("robot.body_radius", self.body_radius, 1.0, "(0, 1] m")
    }

    /// The share of the remaining set-point error the lag closes in one cycle, `1 − e^(−T/τ)`.
    pub fn lag_gain(&self) -> f32 {
        if self.lag_s <= 0.0 {
            1.0
        } else {
            1.0 - (-self.cycle_s / self.lag_s).exp()
        }
    }

    /// The velocity one cycle after `v` while `target` acts: the lag step, clipped by the
    /// acceleration limits, then by the top speeds.
    pub fn track(&self, v: Velocity, target: Velocity) -> Velocity {
        let target = self.limit(target);
        let k = self.lag_gain();
        let dv = Vec2::new(target.vx - v.vx, target.vy - v.vy) * k;
        let dv = dv.clamp_norm(self.max_accel * self.cycle_s);
        let dw = ((target.omega - v.omega) * k).clamp(
            -self.max_alpha * self.cycle_s,
            self.max_alpha * self.cycle_s,
        );
        self.limit(Velocity {
            vx: v.vx + dv.x,
            vy: v.vy + dv.y,
            omega: v.omega + dw,
        })
    }

    /// The velocity clipped to the top linear and angular speeds.
    pub fn limit(&self, v: Velocity) -> Velocity {
        let lin = Vec2::new(v.vx, v.vy).clamp_norm(self.max_speed);
        Velocity {
            vx: lin.x,
            vy: lin.y,
            omega: v.omega.clamp(-self.max_omega, self.max_omega),
        }
    }
}

/// A robot-frame velocity or velocity set-point.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Velocity {
    /// Sideways, m/s (+x to the robot's right).
    pub vx: f32,
    /// Forward, m/s.
    pub vy: f32,
    /// Angular, rad/s (counter-clockwise positive).
    pub omega: f32,
}

impl Velocity {
    /// The velocity `⟨vx, vy, omega⟩`.
    pub const fn new(vx: f32, vy: f32, omega: f32) -> Self {
        Self { vx, vy, omega }
    }
}

/// A world-frame pose: position in m and heading in rad (the direction the robot's front
/// faces, counter-clockwise from world +x).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Pose {
    /// Position, m.
    pub position: Vec2,
    /// Heading, rad, kept in (−π, π].
    pub theta: f32,
}

impl Pose {
    /// The robot's forward unit vector (its +y axis) in the world frame.
    pub fn forward(&self) -> Vec2 {
        Vec2::from_angle(self.theta)
    }

    /// The robot's right unit vector (its +x axis) in the world frame.
    pub fn right(&self) -> Vec2 {
        -self.forward().perp()
    }

    /// A robot-frame linear velocity expressed in the world frame.
    pub fn to_world(&self, vx: f32, vy: f32) -> Vec2 {
        self.right() * vx + self.forward() * vy
    }

    /// A world-frame vector expressed in the robot frame, as `(x right, y forward)`.
    pub fn to_robot(&self, w: Vec2) -> Vec2 {
        Vec2::new(w.dot(self.right()), w.dot(self.forward()))
    }
}

/// The simulated robot: true pose and velocity, the set-points still in the actuation
/// pipeline, and the last (noisy) velocity measurement.
#[derive(Clone, Debug)]
pub struct Robot {
    params: RobotParams,
    pose: Pose,
    velocity: Velocity,
    measured: Velocity,
    pipeline: VecDeque<Velocity>,
    linear_noise: Normal<f32>,
    angular_noise: Normal<f32>,
}

impl Robot {
    /// A robot at rest at `pose`, with nothing in its actuation pipeline.
    pub fn new(params: RobotParams, pose: Pose) -> Result<Self, ParamError> {
        params.validate()?;
        let linear_noise = Normal::new(0.0, params.linear_noise_sd).map_err(|_| ParamError {
            field: "robot.linear_noise_sd",
            range: "[0, 5] m/s",
            value: params.linear_noise_sd,
        })?;
        let angular_noise = Normal::new(0.0, params.angular_noise_sd).map_err(|_| ParamError {
            field: "robot.angular_noise_sd",
            range: "[0, 5] rad/s",
            value: params.angular_noise_sd,
        })?;
        Ok(Self {
            pipeline: VecDeque::from(vec![Velocity::default(); params.delay_cycles]),
            params,
            pose: Pose {
                position: pose.position,
                theta: wrap_angle(pose.theta),
            },
            velocity: Velocity::default(),
            measured: Velocity::default(),
            linear_noise,
            angular_noise,
        })
    }

    /// Puts the robot at `pose` with the true velocity `velocity`, measured exactly, and fills
    /// the actuation pipeline with `velocity` as if it had been commanded for a while.
    pub fn place(&mut self, pose: Pose, velocity: Velocity) {
        self.pose = Pose {
            position: pose.position,
            theta: wrap_angle(pose.theta),
        };
        self.velocity = self.params.limit(velocity);
        self.measured = self.velocity;
        self.pipeline.iter_mut().for_each(|v| *v = self.velocity);
    }

    /// The physical parameters.
    pub fn params(&self) -> &RobotParams {
        &self.params
    }

    /// The true pose.
    pub fn pose(&self) -> Pose {
        self.pose
    }

    /// The true robot-frame velocity.
    pub fn velocity(&self) -> Velocity {
        self.velocity
    }

    /// The measured robot-frame velocity (true plus noise), as the robot's software sees it.
    pub fn measured_velocity(&self) -> Velocity {
        self.measured
    }

    /// The true linear velocity in the world frame, m/s.
    pub fn world_velocity(&self) -> Vec2 {
        self.pose.to_world(self.velocity.vx, self.velocity.vy)
    }

    /// The set-point that acts in the next cycle whatever is sent now (the first one still in
    /// the actuation pipeline), or `None` without actuation delay.
    pub fn pending_set_point(&self) -> Option<Velocity> {
        self.pipeline.front().copied()
    }

    /// Advances one cycle: `set_point` enters the actuation pipeline, the oldest set-point in
    /// it acts on the velocity, the pose integrates the mean velocity over the cycle, and a
    /// new noisy measurement is drawn from `rng`.
    pub fn step(&mut self, set_point: Velocity, rng: &mut impl Rng) {
        let acting = if self.params.delay_cycles == 0 {
            set_point
        } else {
            self.pipeline.push_back(set_point);
            self.pipeline.pop_front().unwrap_or(set_point)
        };
        let before = self.velocity;
        let after = self.params.track(before, acting);
        self.pose = advance_pose(&self.params, self.pose, before, after);
        self.velocity = after;
        self.measured = Velocity {
            vx: after.vx + self.linear_noise.sample(rng),
            vy: after.vy + self.linear_noise.sample(rng),
            omega: after.omega + self.angular_noise.sample(rng),
        };
    }

    /// The predicted pose and velocity one cycle ahead, from the measured velocity and the
    /// set-point already in the pipeline (the current command only acts after it): the model
    /// the agent uses to make its observation Markov over the actuation delay.
    pub fn predict(&self) -> (Pose, Velocity) {
        let acting = self.pending_set_point().unwrap_or(self.measured);
        let after = self.params.track(self.measured, acting);
        (
            advance_pose(&self.params, self.pose, self.measured, after),
            after,
        )
    }
}

/// The pose after one cycle in which the velocity went from `before` to `after` (trapezoidal
/// integration, the linear velocity taken at the mid-cycle heading).
pub fn advance_pose(params: &RobotParams, pose: Pose, before: Velocity, after: Velocity) -> Pose {
    let dt = params.cycle_s;
    let omega = 0.5 * (before.omega + after.omega);
    let mid = Pose {
        position: pose.position,
        theta: pose.theta + 0.5 * omega * dt,
    };
    let v = mid.to_world(0.5 * (before.vx + after.vx), 0.5 * (before.vy + after.vy));
    Pose {
        position: pose.position + v * dt,
        theta: wrap_angle(pose.theta + omega * dt),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn quiet() -> RobotParams {
        RobotParams {
            linear_noise_sd: 0.0,
            angular_noise_sd: 0.0,
            ..RobotParams::default()
        }
    }

    fn robot(params: RobotParams) -> Robot {
        Robot::new(params, Pose::default()).unwrap()
    }

    #[test]
    fn same_seed_gives_the_same_trajectory_and_measurements() {
        let run = |seed| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut r = robot(RobotParams::default());
            let mut out = Vec::new();
            for k in 0..200 {
                let sp = Velocity::new((k as f32 * 0.1).sin(), 2.0, 3.0 * (k as f32 * 0.05).cos());
                r.step(sp, &mut rng);
                out.push((r.pose(), r.measured_velocity()));
            }
            out
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7), run(8));
    }

    #[test]
    fn a_step_set_point_has_no_effect_for_one_cycle_then_follows_the_lag() {
        let p = quiet();
        let mut r = robot(p.clone());
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        // Small enough that the acceleration limit does not bind.
        let step = 0.05;
        r.step(Velocity::new(0.0, step, 0.0), &mut rng);
        assert_eq!(
            r.velocity(),
            Velocity::default(),
            "the delay cycle must not move"
        );
        for k in 1..=10 {
            r.step(Velocity::new(0.0, step, 0.0), &mut rng);
            let expected = step * (1.0 - (-(k as f32) * p.cycle_s / p.lag_s).exp());
            assert!(
                (r.velocity().vy - expected).abs() < 1e-5,
                "cycle {k}: vy {} expected {expected}",
                r.velocity().vy
            );
        }
    }

    #[test]
    fn speeds_and_accelerations_stay_within_the_limits() {
        let p = quiet();
        let mut r = robot(p.clone());
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut prev = r.velocity();
        let mut fastest = 0.0f32;
        for k in 0..300 {
            let sign = if (k / 40) % 2 == 0 { 1.0 } else { -1.0 };
            r.step(
                Velocity::new(9.0 * sign, -9.0 * sign, 40.0 * sign),
                &mut rng,
            );
            let v = r.velocity();
            assert!(v.vx.hypot(v.vy) <= p.max_speed + 1e-4);
            assert!(v.omega.abs() <= p.max_omega + 1e-4);
            let dv = (v.vx - prev.vx).hypot(v.vy - prev.vy) / p.cycle_s;
            let dw = (v.omega - prev.omega).abs() / p.cycle_s;
            assert!(dv <= p.max_accel + 1e-2, "linear acceleration {dv}");
            assert!(dw <= p.max_alpha + 1e-2, "angular acceleration {dw}");
            prev = v;
            fastest = fastest.max(v.omega.abs());
        }
        assert!((fastest - p.max_omega).abs() < 1e-3, "top speed reached");
    }

    #[test]
    fn forward_motion_follows_the_heading() {
        let mut r = Robot::new(
            quiet(),
            Pose {
                position: Vec2::default(),
                theta: std::f32::consts::FRAC_PI_2,
            },
        )
        .unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        for _ in 0..60 {
            r.step(Velocity::new(0.0, 1.0, 0.0), &mut rng);
        }
        let p = r.pose().position;
        assert!(p.y > 1.0 && p.x.abs() < 1e-4, "{p:?}");
        // +vx is to the right: facing +y, right is +x.
        assert!((r.pose().right().x - 1.0).abs() < 1e-6);
    }

    #[test]
    fn the_prediction_equals_the_next_step_without_noise() {
        let mut r = robot(quiet());
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        for k in 0..30 {
            r.step(Velocity::new(0.3, 1.0 + k as f32 * 0.05, 2.0), &mut rng);
        }
        let (pose, vel) = r.predict();
        r.step(Velocity::new(-1.0, 0.0, -3.0), &mut rng);
        assert!((r.pose().theta - pose.theta).abs() < 1e-6);
        assert!((r.pose().position - pose.position).norm() < 1e-6);
        assert_eq!(r.velocity(), vel);
    }

    #[test]
    fn measured_velocity_is_noisy_with_the_documented_spread() {
        let p = RobotParams::default();
        let mut r = robot(p.clone());
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let n = 4000;
        let mut sq = 0.0f64;
        for _ in 0..n {
            r.step(Velocity::default(), &mut rng);
            sq += f64::from(r.measured_velocity().omega).powi(2);
        }
        let sd = (sq / n as f64).sqrt() as f32;
        assert!(
            (sd - p.angular_noise_sd).abs() < 0.1 * p.angular_noise_sd,
            "sd {sd}"
        );
    }

    #[test]
    fn out_of_range_parameters_are_rejected_with_the_field_named() {
        let p = RobotParams {
            max_accel: -1.0,
            ..RobotParams::default()
        };
        let e = Robot::new(p, Pose::default()).unwrap_err();
        assert_eq!(e.field, "robot.max_accel");
        assert!(e.to_string().contains("-1"), "{e}");
    }
}
