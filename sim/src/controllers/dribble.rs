//! Turn-while-dribbling: turn toward the new direction at the fastest rate the grabber's grip
//! allows at the current speed, and slow down first for large turns, never braking harder than
//! the grabber can pull the ball.
//!
//! Turning at ω with forward speed v and the ball held at distance d ahead, the ball needs
//! about ω·v sideways and ω²·d backward (pull), plus the braking; the controller picks the
//! largest ω whose needs stay inside its budget ellipse (a margin inside the grabber's).

/// The dribbling controller's gains and limits.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Dribbler {
    /// Heading gain, (rad/s) per rad.
    pub kp: f32,
    /// Damping on the measured angular velocity, (rad/s) per (rad/s).
    pub kd: f32,
    /// Largest turn rate, rad/s (the action set's largest, 3 rad/s).
    pub max_omega: f32,
    /// Cruise speed once on the new heading, m/s (the action set's largest, 2.5 m/s).
    pub cruise_speed: f32,
    /// Speed the robot slows to for a turn of π, m/s.
    pub turn_speed: f32,
    /// Sideways acceleration the controller allows the ball, m/s².
    pub lateral_budget: f32,
    /// Backward (pull) acceleration the controller allows the ball, m/s².
    pub pull_budget: f32,
    /// Distance from the robot's centre to the held ball, m.
    pub reach: f32,
    /// Deceleration the controller allows itself while holding the ball, m/s².
    pub brake_budget: f32,
    /// Largest step of the turn-rate set-point away from the measured turn rate, rad/s
    /// (spinning up too abruptly flicks the ball sideways off the grabber).
    pub omega_step: f32,
    /// Control cycle, s.
    pub cycle_s: f32,
}

impl Default for Dribbler {
    /// The values tuned on the 180° turn test (see `docs/simulator.md`, "Calibration").
    fn default() -> Self {
        Self {
            kp: 5.0,
            kd: 0.15,
            max_omega: 3.0,
            cruise_speed: 2.5,
            turn_speed: 0.6,
            lateral_budget: 4.9,
            pull_budget: 3.15,
            reach: 0.36,
            brake_budget: 1.5,
            omega_step: 0.4,
            cycle_s: 0.033,
        }
    }
}

impl Dribbler {
    /// The set-point `(vx, vy, omega)` for heading error `theta_e` (rad) given the measured
    /// forward speed `vy` (m/s) and angular velocity `omega` (rad/s).
    pub fn control(&self, theta_e: f32, vy: f32, omega: f32) -> (f32, f32, f32) {
        let turn = theta_e.abs() / std::f32::consts::PI;
        // Slow down in proportion to the turn still to do, never braking beyond the budget.
        let wanted = self.cruise_speed - (self.cruise_speed - self.turn_speed) * turn.min(1.0);
        let floor = vy - self.brake_budget * self.cycle_s;
        let speed = wanted.max(floor).clamp(0.0, self.cruise_speed);
        // Turn as fast as the grip budget allows at the current speed and braking.
        let braking = ((vy - speed) / self.cycle_s).clamp(0.0, self.brake_budget);
        let rate_limit = self.rate_limit(vy.abs(), braking);
        let omega_sp = (self.kp * theta_e - self.kd * omega)
            .clamp(-rate_limit, rate_limit)
            .clamp(omega - self.omega_step, omega + self.omega_step);
        (0.0, speed, omega_sp)
    }

    /// The largest turn rate whose sideways (ω·v) and pull (ω²·d + braking) needs stay inside
    /// the budget ellipse at forward speed `v` (m/s) while braking at `braking` (m/s²).
    pub fn rate_limit(&self, v: f32, braking: f32) -> f32 {
        let inside = |w: f32| {
            let side = w * v / self.lateral_budget;
            let pull = (w * w * self.reach + braking) / self.pull_budget;
            side * side + pull * pull <= 1.0
        };
        if !inside(0.0) {
            return 0.0;
        }
        if inside(self.max_omega) {
            return self.max_omega;
        }
        let (mut lo, mut hi) = (0.0, self.max_omega);
        for _ in 0..20 {
            let mid = 0.5 * (lo + hi);
            if inside(mid) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        lo
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn large_turns_slow_down_and_small_ones_cruise() {
        let d = Dribbler::default();
        let (_, slow, _) = d.control(std::f32::consts::PI, d.turn_speed, 0.0);
        let (_, fast, _) = d.control(0.0, d.cruise_speed, 0.0);
        assert!(slow <= d.turn_speed + 1e-6 && slow < d.cruise_speed);
        assert!((fast - d.cruise_speed).abs() < 1e-6);
    }

    #[test]
    fn braking_never_exceeds_the_budget() {
        let d = Dribbler::default();
        let (_, v, _) = d.control(3.0, 2.5, 0.0);
        assert!((2.5 - v) / d.cycle_s <= d.brake_budget + 1e-3);
    }

    #[test]
    fn the_turn_rate_respects_the_grip_budget() {
        let d = Dribbler::default();
        let (_, _, w) = d.control(2.0, 2.0, 2.0);
        assert!(w * 2.0 <= d.lateral_budget + 1e-4);
        assert!(w * w * d.reach <= d.pull_budget + 1e-4);
        assert!(d.rate_limit(0.5, 0.0) > d.rate_limit(2.5, 0.0));
    }
}
