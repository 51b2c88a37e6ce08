//! The pass receiver: move sideways onto the ball's path, then back off along it just before
//! contact so the ball arrives slowly enough for the grabber.
//!
//! Everything is in the ball-centred frame (x along the ball's motion, the robot at
//! `(px, py)`); the output is the velocity to command in that frame.

/// The receiver's gains and limits.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Receiver {
    /// Sideways gain toward the path, (m/s) per m.
    pub kp_lateral: f32,
    /// Damping on the sideways velocity, (m/s) per (m/s).
    pub kd_lateral: f32,
    /// Largest sideways speed, m/s (the action set's largest, 1 m/s).
    pub max_lateral: f32,
    /// Largest backing-off speed along the path, m/s (the action set's largest, 1 m/s).
    pub max_back: f32,
    /// Time before contact at which backing off starts, s (covers delay, lag and acceleration).
    pub back_off_lead_s: f32,
    /// Distance from the robot's centre to a ball at its grabber, m.
    pub reach: f32,
}

impl Default for Receiver {
    /// The values tuned on the pass task (see `docs/simulator.md`, "Calibration").
    fn default() -> Self {
        Self {
            kp_lateral: 2.0,
            kd_lateral: 0.3,
            max_lateral: 1.0,
            max_back: 1.0,
            back_off_lead_s: 0.5,
            reach: 0.36,
        }
    }
}

/// What the receiver looks at, in the ball-centred frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PassView {
    /// Ball speed, m/s.
    pub ball_speed: f32,
    /// Robot position along the ball's motion, m.
    pub px: f32,
    /// Robot position across the ball's motion, m (signed).
    pub py: f32,
    /// Robot velocity along the ball's motion, m/s.
    pub vx: f32,
    /// Robot velocity across the ball's motion, m/s (signed, same axis as `py`).
    pub vy: f32,
    /// Cycles the ball has been held.
    pub engaged_cycles: u32,
}

impl Receiver {
    /// The velocity `(ux, uy)` to command in the ball-centred frame.
    pub fn control(&self, v: &PassView) -> (f32, f32) {
        if v.engaged_cycles > 0 {
            // Held: stop (slowing down pushes the ball, which the front always holds).
            return (0.0, 0.0);
        }
        let uy = (-self.kp_lateral * v.py - self.kd_lateral * v.vy)
            .clamp(-self.max_lateral, self.max_lateral);
        let closing = (v.ball_speed - v.vx).max(1e-3);
        let time_to_contact = (v.px - self.reach).max(0.0) / closing;
        let ux = if v.px > 0.0 && time_to_contact <= self.back_off_lead_s {
            v.ball_speed.min(self.max_back)
        } else {
            0.0
        };
        (ux, uy)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn view(px: f32, py: f32) -> PassView {
        PassView {
            ball_speed: 2.0,
            px,
            py,
            vx: 0.0,
            vy: 0.0,
            engaged_cycles: 0,
        }
    }

    #[test]
    fn it_moves_toward_the_path_and_waits_while_the_ball_is_far() {
        let r = Receiver::default();
        let (ux, uy) = r.control(&view(4.0, 0.5));
        assert_eq!(ux, 0.0);
        assert!(uy < 0.0);
        let (_, uy) = r.control(&view(4.0, -0.5));
        assert!(uy > 0.0);
    }

    #[test]
    fn it_backs_off_just_before_contact_and_stops_once_holding() {
        let r = Receiver::default();
        let (ux, _) = r.control(&view(0.9, 0.0));
        assert_eq!(ux, 1.0);
        let held = PassView {
            engaged_cycles: 2,
            ..view(0.36, 0.0)
        };
        assert_eq!(r.control(&held), (0.0, 0.0));
    }
}
