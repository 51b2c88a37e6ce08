//! A robot, a ball and the ball tracker, stepped together one control cycle at a time.

use rand::Rng;

use super::ParamError;
use super::ball::{Ball, BallEvent, BallParams, RobotMotion};
use super::geometry::Vec2;
use super::robot::{Pose, Robot, RobotParams, Velocity};
use super::tracker::{BallTracker, TrackerParams};

/// The simulated world of one robot and one ball.
#[derive(Clone, Debug)]
pub struct World {
    /// The robot.
    pub robot: Robot,
    /// The ball.
    pub ball: Ball,
    /// The robot's estimate of the ball.
    pub tracker: BallTracker,
}

impl World {
    /// A robot at rest at the origin facing +x, and a ball at rest at `ball`.
    pub fn new(
        robot: RobotParams,
        ball_params: BallParams,
        tracker: TrackerParams,
        ball: Vec2,
    ) -> Result<Self, ParamError> {
        Ok(Self {
            robot: Robot::new(robot, Pose::default())?,
            ball: Ball::new(ball_params, ball)?,
            tracker: BallTracker::new(tracker, ball)?,
        })
    }

    /// The world with every default parameter.
    pub fn with_defaults() -> Self {
        Self::new(
            RobotParams::default(),
            BallParams::default(),
            TrackerParams::default(),
            Vec2::new(3.0, 0.0),
        )
        .unwrap_or_else(|e| unreachable!("default parameters are valid: {e}"))
    }

    /// Advances one cycle: the robot tracks its set-points, the ball reacts to the robot's
    /// motion, and the tracker takes one measurement.
    pub fn step(&mut self, set_point: Velocity, rng: &mut impl Rng) -> BallEvent {
        let before = self.robot.pose();
        let velocity_before = self.robot.velocity();
        self.robot.step(set_point, rng);
        let motion = RobotMotion {
            before,
            after: self.robot.pose(),
            velocity_before,
            velocity_after: self.robot.velocity(),
            body_radius: self.robot.params().body_radius,
            dt: self.robot.params().cycle_s,
        };
        let event = self.ball.step(&motion);
        self.tracker
            .observe(self.ball.position, self.robot.params().cycle_s, rng);
        event
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn thousands_of_simulated_seconds_run_in_a_wall_second() {
        let mut world = World::with_defaults();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let cycles = 100_000; // 3,300 simulated seconds
        let start = std::time::Instant::now();
        for k in 0..cycles {
            let w = if k % 60 < 30 { 2.0 } else { -2.0 };
            world.step(Velocity::new(0.2, 1.0, w), &mut rng);
        }
        let wall = start.elapsed().as_secs_f64();
        assert!(wall < 1.0, "{cycles} cycles took {wall} s");
    }
}
