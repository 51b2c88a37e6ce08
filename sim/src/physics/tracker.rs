//! The robot's estimate of the ball: noisy position measurements (the camera) smoothed by an
//! α-β filter, whose velocity estimate is what the tasks observe.

use rand::Rng;
use rand_distr::{Distribution, Normal};

use super::geometry::Vec2;
use super::{ParamError, check_non_negative, check_positive};

/// Parameters of the ball measurement and its filter.
#[derive(Clone, Debug, PartialEq)]
pub struct TrackerParams {
    /// Standard deviation of each measured ball position coordinate, m; [0, 1].
    pub position_noise_sd: f32,
    /// Position gain α of the filter; (0, 1].
    pub alpha: f32,
    /// Velocity gain β of the filter; (0, 1].
    pub beta: f32,
}

impl Default for TrackerParams {
    /// 3 cm position noise; α = 0.4, β = 0.1 (velocity noise about 0.1 m/s once settled).
    fn default() -> Self {
        Self {
            position_noise_sd: 0.03,
            alpha: 0.4,
            beta: 0.1,
        }
    }
}

impl TrackerParams {
    /// Checks every field against its documented range.
    pub fn validate(&self) -> Result<(), ParamError> {
        check_non_negative(
            "tracker.position_noise_sd",
            self.position_noise_sd,
            1.0,
            "[0, 1] m",
        )?;
        check_positive("tracker.alpha", self.alpha, 1.0, "(0, 1]")?;
        check_positive("tracker.beta", self.beta, 1.0, "(0, 1]")
    }
}

/// The α-β filter over noisy ball positions.
#[derive(Clone, Debug)]
pub struct BallTracker {
    params: TrackerParams,
    noise: Normal<f32>,
    position: Vec2,
    velocity: Vec2,
}

impl BallTracker {
    /// A tracker that starts from `position` at rest.
    pub fn new(params: TrackerParams, position: Vec2) -> Result<Self, ParamError> {
        params.validate()?;
        let noise = Normal::new(0.0, params.position_noise_sd).map_err(|_| ParamError {
            field: "tracker.position_noise_sd",
            range: "[0, 1] m",
            value: params.position_noise_sd,
        })?;
        Ok(Self {
            params,
            noise,
            position,
            velocity: Vec2::default(),
        })
    }

    /// Restarts the estimate at `position`, at rest.
    pub fn reset(&mut self, position: Vec2) {
        self.position = position;
        self.velocity = Vec2::default();
    }

    /// One measurement of the true ball position `truth`, `dt` seconds after the last.
    pub fn observe(&mut self, truth: Vec2, dt: f32, rng: &mut impl Rng) {
        let z = truth + Vec2::new(self.noise.sample(rng), self.noise.sample(rng));
        let predicted = self.position + self.velocity * dt;
        let r = z - predicted;
        self.position = predicted + r * self.params.alpha;
        self.velocity = self.velocity + r * (self.params.beta / dt);
    }

    /// The estimated ball position, m.
    pub fn position(&self) -> Vec2 {
        self.position
    }

    /// The estimated ball velocity, m/s.
    pub fn velocity(&self) -> Vec2 {
        self.velocity
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn the_estimate_converges_to_a_rolling_ball_with_small_noise() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut t = BallTracker::new(TrackerParams::default(), Vec2::default()).unwrap();
        let v = Vec2::new(-2.0, 0.5);
        let mut err = 0.0f32;
        for k in 1..=130 {
            t.observe(v * (k as f32 * 0.033), 0.033, &mut rng);
            if k > 30 {
                err += (t.velocity() - v).norm() / 100.0;
            }
        }
        assert!(err < 0.25, "mean velocity error {err}");
    }
}
