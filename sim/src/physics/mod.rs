//! The simulated world: an omnidirectional robot base and a ball, advanced one 33 ms control
//! cycle at a time. Synchronous and deterministic given a seed; every physical parameter is a
//! named, documented field (see `docs/simulator.md`).
//!
//! Layout:
//! - [`robot`]: the holonomic base (delay, lag, acceleration limits, measurement noise).
//! - [`ball`]: the rolling ball and the grabber (engagement, holding, loss, bounces).
//! - [`tracker`]: the noisy ball position measurement and its α-β velocity estimate.
//! - [`world`]: a robot, a ball and a tracker stepped together.
//! - [`geometry`]: 2-D vectors and angle helpers shared by the above.

pub mod ball;
pub mod geometry;
pub mod robot;
pub mod tracker;
pub mod world;

pub use ball::{Ball, BallEvent, BallParams};
pub use geometry::{Vec2, sign, wrap_angle};
pub use robot::{Pose, Robot, RobotParams, Velocity};
pub use tracker::{BallTracker, TrackerParams};
pub use world::World;

/// A simulator parameter outside its allowed range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: must be in {range}, got {value}")]
pub struct ParamError {
    /// The parameter, e.g. `robot.max_accel`.
    pub field: &'static str,
    /// The allowed range, e.g. `(0, 100] m/s²`.
    pub range: &'static str,
    /// The value given.
    pub value: f32,
}

/// Checks `low < value <= high` (finite), naming the field on failure.
pub(crate) fn check_positive(
    field: &'static str,
    value: f32,
    high: f32,
    range: &'static str,
) -> Result<(), ParamError> {
    if value.is_finite() && value > 0.0 && value <= high {
        Ok(())
    } else {
        Err(ParamError {
            field,
            range,
            value,
        })
    }
}

/// Checks `0 <= value <= high` (finite), naming the field on failure.
pub(crate) fn check_non_negative(
    field: &'static str,
    value: f32,
    high: f32,
    range: &'static str,
) -> Result<(), ParamError> {
    if value.is_finite() && (0.0..=high).contains(&value) {
        Ok(())
    } else {
        Err(ParamError {
            field,
            range,
            value,
        })
    }
}
