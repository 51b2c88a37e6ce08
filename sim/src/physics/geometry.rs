//! Plane geometry for the simulator: a small 2-D vector and angle helpers.

use std::f32::consts::PI;
use std::ops::{Add, Mul, Neg, Sub};

/// A 2-D vector in metres (positions) or metres per second (velocities), world frame unless
/// a field says otherwise.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Vec2 {
    /// x component.
    pub x: f32,
    /// y component.
    pub y: f32,
}

impl Vec2 {
    /// The vector `(x, y)`.
    pub const fn new(x: f32, y: f32) -> Self {
        Self { x, y }
    }

    /// The unit vector at angle `theta` (rad, counter-clockwise from +x).
    pub fn from_angle(theta: f32) -> Self {
        let (s, c) = theta.sin_cos();
        Self::new(c, s)
    }

    /// Dot product.
    pub fn dot(self, o: Self) -> f32 {
        self.x * o.x + self.y * o.y
    }

    /// Euclidean length.
    pub fn norm(self) -> f32 {
        self.x.hypot(self.y)
    }

    /// The vector turned 90° counter-clockwise (`ẑ × self`).
    pub fn perp(self) -> Self {
        Self::new(-self.y, self.x)
    }

    /// The angle of the vector, rad in (−π, π].
    pub fn angle(self) -> f32 {
        self.y.atan2(self.x)
    }

    /// The unit vector in this direction, or `None` for a (near) zero vector.
    pub fn unit(self) -> Option<Self> {
        let n = self.norm();
        (n > 1e-9).then(|| self * (1.0 / n))
    }

    /// The vector shortened to at most `max` long.
    pub fn clamp_norm(self, max: f32) -> Self {
        let n = self.norm();
        if n > max && n > 0.0 {
            self * (max / n)
        } else {
            self
        }
    }
}

impl Add for Vec2 {
    type Output = Self;
    fn add(self, o: Self) -> Self {
        Self::new(self.x + o.x, self.y + o.y)
    }
}

impl Sub for Vec2 {
    type Output = Self;
    fn sub(self, o: Self) -> Self {
        Self::new(self.x - o.x, self.y - o.y)
    }
}

impl Neg for Vec2 {
    type Output = Self;
    fn neg(self) -> Self {
        Self::new(-self.x, -self.y)
    }
}

impl Mul<f32> for Vec2 {
    type Output = Self;
    fn mul(self, k: f32) -> Self {
        Self::new(self.x * k, self.y * k)
    }
}

/// The angle wrapped to (−π, π], rad.
pub fn wrap_angle(a: f32) -> f32 {
    let mut w = (a + PI).rem_euclid(2.0 * PI) - PI;
    if w <= -PI {
        w += 2.0 * PI;
    }
    w
}

/// The sign used by the symmetry trick: +1 for zero and positive values, −1 for negative.
pub fn sign(x: f32) -> f32 {
    if x < 0.0 { -1.0 } else { 1.0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_angle_maps_into_minus_pi_to_pi() {
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-5);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-5);
        assert!((wrap_angle(0.5 - 4.0 * PI) - 0.5).abs() < 1e-4);
        assert_eq!(wrap_angle(0.0), 0.0);
    }

    #[test]
    fn perp_turns_counter_clockwise() {
        assert_eq!(Vec2::new(1.0, 0.0).perp(), Vec2::new(0.0, 1.0));
    }

    #[test]
    fn sign_of_zero_is_positive() {
        assert_eq!(sign(0.0), 1.0);
        assert_eq!(sign(-0.1), -1.0);
    }
}
