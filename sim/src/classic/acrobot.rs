//! The acrobot of Sutton (1996) with the dynamics of Sutton and Barto's book, exactly as
//! Gymnasium's Acrobot-v1 computes it: two links hanging from a fixed joint, torque on the
//! middle joint only, one fourth-order Runge–Kutta step of [`DT`] seconds per action, then the
//! angles wrapped into [−π, π] and the velocities bounded by [`MAX_VEL_1`] and [`MAX_VEL_2`].
//! The same expressions are evaluated in the same order as Gymnasium's.

use std::f64::consts::{FRAC_PI_2, PI};

/// Seconds per step.
pub const DT: f64 = 0.2;
/// Length of each link, m.
pub const LINK_LENGTH: f64 = 1.0;
/// Mass of each link, kg.
pub const LINK_MASS: f64 = 1.0;
/// Distance from each link's joint to its centre of mass, m.
pub const LINK_COM: f64 = 0.5;
/// Moment of inertia of each link, kg·m².
pub const LINK_MOI: f64 = 1.0;
/// Gravity, m/s².
pub const GRAVITY: f64 = 9.8;
/// The first joint's speed limit, rad/s (4π).
pub const MAX_VEL_1: f64 = 4.0 * PI;
/// The second joint's speed limit, rad/s (9π).
pub const MAX_VEL_2: f64 = 9.0 * PI;
/// The tip's height above the fixed joint (in link lengths) beyond which the goal is reached.
pub const GOAL_HEIGHT: f64 = 1.0;

/// The acrobot's state: both angles 0 hanging straight down.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct AcrobotState {
    /// Angle of the first link from hanging down, rad in [−π, π].
    pub theta1: f64,
    /// Angle of the second link relative to the first, rad in [−π, π].
    pub theta2: f64,
    /// Angular velocity of the first link, rad/s in [−4π, 4π].
    pub dtheta1: f64,
    /// Angular velocity of the second link, rad/s in [−9π, 9π].
    pub dtheta2: f64,
}

impl AcrobotState {
    /// The state as Gymnasium's array `[theta1, theta2, dtheta1, dtheta2]`.
    pub fn to_array(self) -> [f64; 4] {
        [self.theta1, self.theta2, self.dtheta1, self.dtheta2]
    }

    /// The state of Gymnasium's array `[theta1, theta2, dtheta1, dtheta2]`.
    pub fn from_array([theta1, theta2, dtheta1, dtheta2]: [f64; 4]) -> Self {
        Self {
            theta1,
            theta2,
            dtheta1,
            dtheta2,
        }
    }

    /// Gymnasium's observation: `[cos θ1, sin θ1, cos θ2, sin θ2, θ̇1, θ̇2]`.
    pub fn observation(&self) -> [f64; 6] {
        let s = self;
        [
            s.theta1.cos(),
            s.theta1.sin(),
            s.theta2.cos(),
            s.theta2.sin(),
            s.dtheta1,
            s.dtheta2,
        ]
    }

    /// The tip's height above the fixed joint, in link lengths: `−cos θ1 − cos(θ2 + θ1)`.
    pub fn height(&self) -> f64 {
        -self.theta1.cos() - (self.theta2 + self.theta1).cos()
    }

    /// Whether the tip is above [`GOAL_HEIGHT`] (Gymnasium's `terminated`).
    pub fn at_goal(&self) -> bool {
        self.height() > GOAL_HEIGHT
    }

    /// The state [`DT`] seconds later with `torque` (N·m) on the middle joint.
    pub fn step(self, torque: f64) -> Self {
        let [t1, t2, d1, d2] = rk4(self.to_array(), torque);
        Self {
            theta1: wrap(t1),
            theta2: wrap(t2),
            dtheta1: d1.clamp(-MAX_VEL_1, MAX_VEL_1),
            dtheta2: d2.clamp(-MAX_VEL_2, MAX_VEL_2),
        }
    }
}

/// One Runge–Kutta step of [`DT`] (Gymnasium's `rk4` over the times `[0, DT]`).
fn rk4(y: [f64; 4], torque: f64) -> [f64; 4] {
    let dt2 = DT / 2.0;
    let along = |k: [f64; 4], h: f64| std::array::from_fn(|i| y[i] + h * k[i]);
    let k1 = derivatives(y, torque);
    let k2 = derivatives(along(k1, dt2), torque);
    let k3 = derivatives(along(k2, dt2), torque);
    let k4 = derivatives(along(k3, DT), torque);
    std::array::from_fn(|i| y[i] + DT / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]))
}

/// The time derivative of `[θ1, θ2, θ̇1, θ̇2]` (Gymnasium's `_dsdt`, the book's dynamics).
fn derivatives([theta1, theta2, dtheta1, dtheta2]: [f64; 4], a: f64) -> [f64; 4] {
    let (m1, m2, l1, lc1, lc2, i1, i2, g) = (
        LINK_MASS,
        LINK_MASS,
        LINK_LENGTH,
        LINK_COM,
        LINK_COM,
        LINK_MOI,
        LINK_MOI,
        GRAVITY,
    );
    let d1 =
        m1 * (lc1 * lc1) + m2 * (l1 * l1 + lc2 * lc2 + 2.0 * l1 * lc2 * theta2.cos()) + i1 + i2;
    let d2 = m2 * (lc2 * lc2 + l1 * lc2 * theta2.cos()) + i2;
    let phi2 = m2 * lc2 * g * (theta1 + theta2 - FRAC_PI_2).cos();
    let phi1 = -m2 * l1 * lc2 * (dtheta2 * dtheta2) * theta2.sin()
        - 2.0 * m2 * l1 * lc2 * dtheta2 * dtheta1 * theta2.sin()
        + (m1 * lc1 + m2 * l1) * g * (theta1 - FRAC_PI_2).cos()
        + phi2;
    let ddtheta2 = (a + d2 / d1 * phi1 - m2 * l1 * lc2 * (dtheta1 * dtheta1) * theta2.sin() - phi2)
        / (m2 * (lc2 * lc2) + i2 - (d2 * d2) / d1);
    let ddtheta1 = -(d2 * ddtheta2 + phi1) / d1;
    [dtheta1, dtheta2, ddtheta1, ddtheta2]
}

/// Gymnasium's `wrap(x, −π, π)`: whole turns added or taken away until x is in [−π, π].
fn wrap(mut x: f64) -> f64 {
    while x > PI {
        x -= 2.0 * PI;
    }
    while x < -PI {
        x += 2.0 * PI;
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hanging_at_rest_without_torque_stays_at_rest() {
        let next = AcrobotState::default().step(0.0);
        assert!(next.to_array().iter().all(|v| v.abs() < 1e-12), "{next:?}");
        assert_eq!(AcrobotState::default().height(), -2.0);
    }

    #[test]
    fn the_goal_is_the_tip_one_link_above_the_joint() {
        let upright = AcrobotState {
            theta1: PI,
            ..AcrobotState::default()
        };
        assert!(upright.at_goal() && (upright.height() - 2.0).abs() < 1e-12);
        let level = AcrobotState {
            theta1: FRAC_PI_2,
            ..AcrobotState::default()
        };
        assert!(!level.at_goal(), "{}", level.height());
    }

    #[test]
    fn angles_wrap_into_minus_pi_to_pi_and_speeds_are_bounded() {
        assert!((wrap(3.5) - (3.5 - 2.0 * PI)).abs() < 1e-15);
        assert!((wrap(-3.5) - (-3.5 + 2.0 * PI)).abs() < 1e-15);
        let fast = AcrobotState {
            dtheta1: 20.0,
            dtheta2: -40.0,
            ..AcrobotState::default()
        }
        .step(1.0);
        assert!(fast.dtheta1.abs() <= MAX_VEL_1 && fast.dtheta2.abs() <= MAX_VEL_2);
        assert!(
            fast.theta1.abs() <= PI && fast.theta2.abs() <= PI,
            "{fast:?}"
        );
    }
}
