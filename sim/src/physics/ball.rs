//! The ball and the robot's grabber.
//!
//! A free ball rolls with constant deceleration (rolling friction) until it stops. When it
//! touches the robot it is engaged if it arrives at the grabber (the front, within
//! `grabber_half_width` of the robot's axis) with a speed relative to the grabber of at most
//! `grab_speed_max`; anywhere else, or faster, it bounces off the round body. While engaged
//! it sits at the grabber point and moves with it, until the acceleration that holding it
//! needs (the grabber point's acceleration, which includes the centripetal part v·ω, minus
//! what rolling friction supplies) leaves the grip ellipse: pulling (backward) up to
//! `pull_accel_max`, sideways up to `lateral_accel_max`, both scaled by the episode's grip
//! factor. Pushing (forward) is the robot's front and always holds.

use rand::Rng;

use super::geometry::Vec2;
use super::robot::{Pose, Velocity};
use super::{ParamError, check_non_negative, check_positive};

/// Physical parameters of the ball and the grabber; every field has a unit and a valid range.
#[derive(Clone, Debug, PartialEq)]
pub struct BallParams {
    /// Ball radius, m; (0, 1].
    pub radius: f32,
    /// Deceleration of a freely rolling ball (rolling friction), m/s²; [0, 10].
    pub rolling_decel: f32,
    /// Highest ball speed relative to the grabber at which contact engages it, m/s; (0, 10].
    pub grab_speed_max: f32,
    /// Largest sideways offset of the ball's centre from the robot's axis at which the grabber
    /// catches it, m; (0, 1].
    pub grabber_half_width: f32,
    /// Largest backward (pulling) acceleration the grabber gives a held ball, m/s²; (0, 100].
    pub pull_accel_max: f32,
    /// Largest sideways acceleration the grabber gives a held ball, m/s²; (0, 100].
    pub lateral_accel_max: f32,
    /// Half-width of the per-episode grip factor, drawn uniformly from `[1 − v, 1 + v]`
    /// (ball pressure, carpet and roller wear differ between runs); [0, 0.9].
    pub grip_variation: f32,
    /// Share of the normal relative speed kept when the ball bounces off the body; [0, 1].
    pub restitution: f32,
}

impl Default for BallParams {
    /// A size-5 ball on carpet and an active grabber (values in `docs/simulator.md`).
    fn default() -> Self {
        Self {
            radius: 0.11,
            rolling_decel: 0.4,
            grab_speed_max: 1.5,
            grabber_half_width: 0.07,
            pull_accel_max: 4.5,
            lateral_accel_max: 7.0,
            grip_variation: 0.4,
            restitution: 0.5,
        }
    }
}

impl BallParams {
    /// Checks every field against its documented range.
    pub fn validate(&self) -> Result<(), ParamError> {
        check_positive("ball.radius", self.radius, 1.0, "(0, 1] m")?;
        check_non_negative(
            "ball.rolling_decel",
            self.rolling_decel,
            10.0,
            "[0, 10] m/s²",
        )?;
        check_positive(
            "ball.grab_speed_max",
            self.grab_speed_max,
            10.0,
            "(0, 10] m/s",
        )?;
        check_positive(
            "ball.grabber_half_width",
            self.grabber_half_width,
            1.0,
            "(0, 1] m",
        )?;
        check_positive(
            "ball.pull_accel_max",
            self.pull_accel_max,
            100.0,
            "(0, 100] m/s²",
        )?;
        check_positive(
            "ball.lateral_accel_max",
            self.lateral_accel_max,
            100.0,
            "(0, 100] m/s²",
        )?;
        check_non_negative("ball.grip_variation", self.grip_variation, 0.9, "[0, 0.9]")?;
        check_non_negative("ball.restitution", self.restitution, 1.0, "[0, 1]")
    }
}

/// The robot's motion over one cycle, as the ball needs it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RobotMotion {
    /// Pose at the start of the cycle.
    pub before: Pose,
    /// Pose at the end of the cycle.
    pub after: Pose,
    /// Robot-frame velocity at the start of the cycle.
    pub velocity_before: Velocity,
    /// Robot-frame velocity at the end of the cycle.
    pub velocity_after: Velocity,
    /// Body radius, m.
    pub body_radius: f32,
    /// Cycle length, s.
    pub dt: f32,
}

/// What happened to the ball in one cycle.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BallEvent {
    /// Nothing changed: rolling freely or still held.
    None,
    /// The grabber caught the ball.
    Engaged,
    /// The grabber lost the ball.
    Lost,
    /// The ball bounced off the robot.
    Bounced,
}

/// The ball: world position and velocity, whether the grabber holds it, and this episode's
/// grip factor.
#[derive(Clone, Debug, PartialEq)]
pub struct Ball {
    params: BallParams,
    /// Centre position, m (world frame).
    pub position: Vec2,
    /// Velocity, m/s (world frame).
    pub velocity: Vec2,
    engaged: bool,
    grip: f32,
}

/// The distance from the robot's centre to the centre of a ball in its grabber, m.
fn hold_distance(params: &BallParams, body_radius: f32) -> f32 {
    body_radius + params.radius
}

/// Where a held ball sits and how fast that point moves (world frame).
fn grabber_point(pose: Pose, velocity: Velocity, reach: f32) -> (Vec2, Vec2) {
    let arm = pose.forward() * reach;
    let v = pose.to_world(velocity.vx, velocity.vy) + arm.perp() * velocity.omega;
    (pose.position + arm, v)
}

impl Ball {
    /// A free ball at rest at `position`, with the nominal grip.
    pub fn new(params: BallParams, position: Vec2) -> Result<Self, ParamError> {
        params.validate()?;
        Ok(Self {
            params,
            position,
            velocity: Vec2::default(),
            engaged: false,
            grip: 1.0,
        })
    }

    /// The parameters.
    pub fn params(&self) -> &BallParams {
        &self.params
    }

    /// Whether the grabber holds the ball.
    pub fn engaged(&self) -> bool {
        self.engaged
    }

    /// This episode's grip factor (scales both holding limits).
    pub fn grip(&self) -> f32 {
        self.grip
    }

    /// Sets the grip factor (a model that assumes a grip rather than knowing the episode's).
    pub fn set_grip(&mut self, grip: f32) {
        self.grip = grip;
    }

    /// Draws a new grip factor for a new episode.
    pub fn draw_grip(&mut self, rng: &mut impl Rng) {
        let v = self.params.grip_variation;
        self.grip = if v > 0.0 {
            rng.random_range(1.0 - v..=1.0 + v)
        } else {
            1.0
        };
    }

    /// Puts the ball free at `position` with `velocity`.
    pub fn place(&mut self, position: Vec2, velocity: Vec2) {
        self.position = position;
        self.velocity = velocity;
        self.engaged = false;
    }

    /// Puts the ball into the grabber of a robot at `pose` moving with `velocity`.
    pub fn engage_at(&mut self, pose: Pose, velocity: Velocity, body_radius: f32) {
        let (p, v) = grabber_point(pose, velocity, hold_distance(&self.params, body_radius));
        self.position = p;
        self.velocity = v;
        self.engaged = true;
    }

    /// The world-frame acceleration the grabber would have to give the ball to hold it over
    /// this motion, split into the robot frame as `(sideways, forward)`, m/s².
    pub fn holding_acceleration(&self, m: &RobotMotion) -> Vec2 {
        let reach = hold_distance(&self.params, m.body_radius);
        let (_, v0) = grabber_point(m.before, m.velocity_before, reach);
        let (_, v1) = grabber_point(m.after, m.velocity_after, reach);
        let needed = (v1 - v0) * (1.0 / m.dt);
        let friction = v0
            .unit()
            .map_or(Vec2::default(), |u| u * -self.params.rolling_decel);
        let mid = Pose {
            position: m.after.position,
            theta: m.before.theta + 0.5 * super::wrap_angle(m.after.theta - m.before.theta),
        };
        mid.to_robot(needed - friction)
    }

    /// Whether the grabber can supply this robot-frame acceleration `(sideways, forward)`.
    pub fn grip_holds(&self, accel: Vec2) -> bool {
        let pull = (-accel.y).max(0.0) / (self.params.pull_accel_max * self.grip);
        let side = accel.x / (self.params.lateral_accel_max * self.grip);
        pull * pull + side * side <= 1.0
    }

    /// Advances one cycle given the robot's motion in it.
    pub fn step(&mut self, m: &RobotMotion) -> BallEvent {
        let reach = hold_distance(&self.params, m.body_radius);
        if self.engaged {
            let accel = self.holding_acceleration(m);
            if self.grip_holds(accel) {
                let (p, v) = grabber_point(m.after, m.velocity_after, reach);
                self.position = p;
                self.velocity = v;
                return BallEvent::None;
            }
            // Released: the ball keeps the grabber point's motion from the start of the cycle.
            let (p0, v0) = grabber_point(m.before, m.velocity_before, reach);
            self.engaged = false;
            self.position = p0;
            self.velocity = v0;
            self.roll(m.dt);
            self.separate(m, reach);
            return BallEvent::Lost;
        }
        let start = self.position;
        self.roll(m.dt);
        self.contact(start, m, reach)
    }

    /// Free rolling over `dt` with constant deceleration; the ball stops, never reverses.
    fn roll(&mut self, dt: f32) {
        let speed = self.velocity.norm();
        let new_speed = (speed - self.params.rolling_decel * dt).max(0.0);
        let mean = if speed > 0.0 {
            // Distance covered while decelerating (exact, including a stop inside the cycle).
            let t_stop = if self.params.rolling_decel > 0.0 {
                (speed / self.params.rolling_decel).min(dt)
            } else {
                dt
            };
            (speed * t_stop - 0.5 * self.params.rolling_decel * t_stop * t_stop) / dt
        } else {
            0.0
        };
        if let Some(u) = self.velocity.unit() {
            self.position = self.position + u * (mean * dt);
            self.velocity = u * new_speed;
        }
    }

    /// Pushes a released ball out of the body if the robot's motion put it inside.
    fn separate(&mut self, m: &RobotMotion, reach: f32) {
        let rel = self.position - m.after.position;
        if rel.norm() < reach {
            let n = rel.unit().unwrap_or(m.after.forward());
            self.position = m.after.position + n * reach;
        }
    }

    /// Contact with the robot over the cycle: the first moment the relative path enters the
    /// contact circle decides between a catch and a bounce.
    fn contact(&mut self, start: Vec2, m: &RobotMotion, reach: f32) -> BallEvent {
        let q0 = start - m.before.position;
        let q1 = self.position - m.after.position;
        let Some(s) = first_entry(q0, q1, reach) else {
            return BallEvent::None;
        };
        let q = q0 + (q1 - q0) * s;
        let theta = m.before.theta + s * super::wrap_angle(m.after.theta - m.before.theta);
        let pose = Pose {
            position: m.after.position,
            theta,
        };
        let n = q.unit().unwrap_or(pose.forward());
        let local = pose.to_robot(q);
        let surface = m.after.to_world(m.velocity_after.vx, m.velocity_after.vy)
            + (n * m.body_radius).perp() * m.velocity_after.omega;
        let rel = self.velocity - surface;
        let at_grabber = local.y > 0.0 && local.x.abs() <= self.params.grabber_half_width;
        if at_grabber && rel.norm() <= self.params.grab_speed_max {
            self.engage_at(m.after, m.velocity_after, m.body_radius);
            return BallEvent::Engaged;
        }
        let normal = rel.dot(n);
        self.position = m.after.position + n * reach;
        if normal < 0.0 {
            let bounced = rel - n * ((1.0 + self.params.restitution) * normal);
            self.velocity = bounced + surface;
            BallEvent::Bounced
        } else {
            BallEvent::None
        }
    }
}

/// The first `s` in [0, 1] at which `q0 + (q1 − q0)·s` is within `r` of the origin.
fn first_entry(q0: Vec2, q1: Vec2, r: f32) -> Option<f32> {
    let d = q1 - q0;
    if q0.norm() <= r {
        // Already touching: a contact only while still closing in.
        return (q0.dot(d) < 0.0).then_some(0.0);
    }
    let a = d.dot(d);
    if a <= 1e-12 {
        return None;
    }
    let b = 2.0 * q0.dot(d);
    let c = q0.dot(q0) - r * r;
    let disc = b * b - 4.0 * a * c;
    if disc < 0.0 {
        return None;
    }
    let s = (-b - disc.sqrt()) / (2.0 * a);
    (0.0..=1.0).contains(&s).then_some(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f32 = 0.033;

    fn still_robot(pose: Pose) -> RobotMotion {
        RobotMotion {
            before: pose,
            after: pose,
            velocity_before: Velocity::default(),
            velocity_after: Velocity::default(),
            body_radius: 0.25,
            dt: DT,
        }
    }

    fn far_away() -> RobotMotion {
        still_robot(Pose {
            position: Vec2::new(100.0, 100.0),
            theta: 0.0,
        })
    }

    /// A robot at the origin facing +x and a ball rolling at it along −x from 3 m.
    fn rolling_at_robot(speed: f32, lateral: f32) -> (Ball, RobotMotion) {
        let mut ball = Ball::new(BallParams::default(), Vec2::new(3.0, lateral)).unwrap();
        ball.velocity = Vec2::new(-speed, 0.0);
        (ball, still_robot(Pose::default()))
    }

    #[test]
    fn a_ball_left_alone_decelerates_and_stops() {
        let p = BallParams::default();
        let mut ball = Ball::new(p.clone(), Vec2::default()).unwrap();
        ball.velocity = Vec2::new(2.0, 0.0);
        let m = far_away();
        let mut prev = ball.velocity.norm();
        for _ in 0..30 {
            ball.step(&m);
            let s = ball.velocity.norm();
            assert!(
                (prev - s - p.rolling_decel * DT).abs() < 1e-4,
                "constant deceleration"
            );
            prev = s;
        }
        for _ in 0..1000 {
            ball.step(&m);
        }
        assert_eq!(ball.velocity.norm(), 0.0, "it stops");
        // Rolling distance v²/(2a), never reversing.
        let expected = 2.0 * 2.0 / (2.0 * p.rolling_decel);
        assert!(
            (ball.position.x - expected).abs() < 1e-2,
            "{:?}",
            ball.position
        );
        assert!(ball.position.y.abs() < 1e-6);
    }

    #[test]
    fn a_slow_ball_arriving_at_the_front_is_engaged() {
        let (mut ball, m) = rolling_at_robot(1.7, 0.0);
        let events: Vec<_> = (0..200).map(|_| ball.step(&m)).collect();
        assert!(events.contains(&BallEvent::Engaged), "{events:?}");
        assert!(ball.engaged());
    }

    #[test]
    fn a_fast_ball_bounces_off_the_front() {
        let (mut ball, m) = rolling_at_robot(3.0, 0.0);
        let events: Vec<_> = (0..100).map(|_| ball.step(&m)).collect();
        assert!(events.contains(&BallEvent::Bounced), "{events:?}");
        assert!(!events.contains(&BallEvent::Engaged));
        assert!(ball.velocity.x > 0.0, "it rolls back");
    }

    #[test]
    fn a_slow_ball_beside_the_grabber_is_not_engaged() {
        let (mut ball, m) = rolling_at_robot(1.6, 0.2);
        let events: Vec<_> = (0..200).map(|_| ball.step(&m)).collect();
        assert!(!events.contains(&BallEvent::Engaged), "{events:?}");
        assert!(events.contains(&BallEvent::Bounced));
    }

    #[test]
    fn a_robot_backing_off_catches_a_faster_ball() {
        let (mut ball, _) = rolling_at_robot(2.0, 0.0);
        ball.position = Vec2::new(1.0, 0.0);
        // Facing +x and moving backward at 1 m/s: relative speed about 1 m/s at contact.
        let mut pose = Pose::default();
        let v = Velocity::new(0.0, -1.0, 0.0);
        let mut engaged = false;
        for _ in 0..200 {
            let before = pose;
            pose.position = pose.position + Vec2::new(-1.0, 0.0) * DT;
            let m = RobotMotion {
                before,
                after: pose,
                velocity_before: v,
                velocity_after: v,
                body_radius: 0.25,
                dt: DT,
            };
            engaged |= ball.step(&m) == BallEvent::Engaged;
        }
        assert!(engaged);
    }

    #[test]
    fn a_held_ball_is_lost_when_the_turn_is_too_sharp() {
        let p = BallParams::default();
        let mut ball = Ball::new(p.clone(), Vec2::default()).unwrap();
        let pose = Pose::default();
        let fast = Velocity::new(0.0, 2.5, 0.0);
        ball.engage_at(pose, fast, 0.25);
        // Straight at constant speed: holds.
        let straight = RobotMotion {
            before: pose,
            after: Pose {
                position: Vec2::new(2.5 * DT, 0.0),
                theta: 0.0,
            },
            velocity_before: fast,
            velocity_after: fast,
            body_radius: 0.25,
            dt: DT,
        };
        assert_eq!(ball.step(&straight), BallEvent::None);
        // Turning at 3 rad/s at 2.5 m/s needs about 8 m/s² sideways: lost.
        ball.engage_at(pose, fast, 0.25);
        let turning = RobotMotion {
            after: Pose {
                position: Vec2::new(2.5 * DT, 0.0),
                theta: 3.0 * DT,
            },
            velocity_before: Velocity::new(0.0, 2.5, 3.0),
            velocity_after: Velocity::new(0.0, 2.5, 3.0),
            ..straight
        };
        let a = ball.holding_acceleration(&turning);
        assert!(a.x.abs() > p.lateral_accel_max, "{a:?}");
        assert_eq!(ball.step(&turning), BallEvent::Lost);
        assert!(!ball.engaged());
    }

    #[test]
    fn pushing_the_ball_forward_always_holds_but_pulling_is_limited() {
        let ball = Ball::new(BallParams::default(), Vec2::default()).unwrap();
        assert!(ball.grip_holds(Vec2::new(0.0, 50.0)));
        assert!(ball.grip_holds(Vec2::new(0.0, -4.0)));
        assert!(!ball.grip_holds(Vec2::new(0.0, -5.0)));
    }

    #[test]
    fn out_of_range_parameters_are_rejected() {
        let p = BallParams {
            grab_speed_max: 0.0,
            ..BallParams::default()
        };
        assert_eq!(
            Ball::new(p, Vec2::default()).unwrap_err().field,
            "ball.grab_speed_max"
        );
    }
}
