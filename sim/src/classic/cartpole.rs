//! The cart-pole of Barto, Sutton and Anderson (1983), exactly as Gymnasium's CartPole-v1
//! computes it: the same constants, the same expressions in the same order, one explicit
//! Euler step of [`TAU`] seconds per action.

/// Gravity, m/s².
pub const GRAVITY: f64 = 9.8;
/// Mass of the cart, kg.
pub const MASS_CART: f64 = 1.0;
/// Mass of the pole, kg.
pub const MASS_POLE: f64 = 0.1;
/// Half the pole's length, m (Gymnasium's `length`).
pub const HALF_LENGTH: f64 = 0.5;
/// The force of one push, N.
pub const FORCE: f64 = 10.0;
/// Seconds per step.
pub const TAU: f64 = 0.02;
/// The pole falls past this angle from upright, rad (12°).
pub const THETA_LIMIT: f64 = 12.0 * 2.0 * std::f64::consts::PI / 360.0;
/// The cart leaves the track past this distance from the centre, m.
pub const X_LIMIT: f64 = 2.4;

const TOTAL_MASS: f64 = MASS_POLE + MASS_CART;
const POLE_MASS_LENGTH: f64 = MASS_POLE * HALF_LENGTH;

/// The cart-pole's state.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CartPoleState {
    /// Cart position, m (+ to the right).
    pub x: f64,
    /// Cart velocity, m/s.
    pub x_dot: f64,
    /// Pole angle from upright, rad (+ leaning to the right, where a push to the right catches it).
    pub theta: f64,
    /// Pole angular velocity, rad/s.
    pub theta_dot: f64,
}

impl CartPoleState {
    /// The state as Gymnasium's array `[x, x_dot, theta, theta_dot]`.
    pub fn to_array(self) -> [f64; 4] {
        [self.x, self.x_dot, self.theta, self.theta_dot]
    }

    /// The state of Gymnasium's array `[x, x_dot, theta, theta_dot]`.
    pub fn from_array([x, x_dot, theta, theta_dot]: [f64; 4]) -> Self {
        Self {
            x,
            x_dot,
            theta,
            theta_dot,
        }
    }

    /// The state [`TAU`] seconds later with `force` (N, + to the right) on the cart.
    pub fn step(self, force: f64) -> Self {
        let Self {
            x,
            x_dot,
            theta,
            theta_dot,
        } = self;
        let (sin, cos) = (theta.sin(), theta.cos());
        let temp = (force + POLE_MASS_LENGTH * (theta_dot * theta_dot) * sin) / TOTAL_MASS;
        let theta_acc = (GRAVITY * sin - cos * temp)
            / (HALF_LENGTH * (4.0 / 3.0 - MASS_POLE * (cos * cos) / TOTAL_MASS));
        let x_acc = temp - POLE_MASS_LENGTH * theta_acc * cos / TOTAL_MASS;
        Self {
            x: x + TAU * x_dot,
            x_dot: x_dot + TAU * x_acc,
            theta: theta + TAU * theta_dot,
            theta_dot: theta_dot + TAU * theta_acc,
        }
    }

    /// Whether the pole has fallen or the cart left the track (Gymnasium's `terminated`).
    pub fn failed(&self) -> bool {
        self.x < -X_LIMIT
            || self.x > X_LIMIT
            || self.theta < -THETA_LIMIT
            || self.theta > THETA_LIMIT
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_push_to_the_right_accelerates_the_cart_right_and_tips_the_pole_left() {
        let next = CartPoleState::default().step(FORCE);
        assert_eq!(
            next.x, 0.0,
            "Euler: the position moves with the old velocity"
        );
        assert!(next.x_dot > 0.0 && next.theta_dot < 0.0, "{next:?}");
        assert_eq!(CartPoleState::default().step(0.0), CartPoleState::default());
    }

    #[test]
    fn it_fails_past_12_degrees_or_2_4_metres() {
        let at = |x, theta| CartPoleState {
            x,
            theta,
            ..CartPoleState::default()
        };
        assert!(!at(2.4, 0.2094).failed());
        assert!(at(2.41, 0.0).failed() && at(-2.41, 0.0).failed());
        assert!(at(0.0, 0.2095).failed() && at(0.0, -0.2095).failed());
    }
}
