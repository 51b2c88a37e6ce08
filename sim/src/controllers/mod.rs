//! The hand-coded baselines the learned controllers are compared with. Each is a small pure
//! function of what the robot measures (predicted over the actuation delay, like the learner's
//! observation), limited to the same speeds as the task's action set so the comparison is fair.
//!
//! Layout:
//! - [`rotate`]: the saturated PD controller on the heading error (also faces the ball in the
//!   pass task).
//! - [`dribble`]: turn-while-dribbling that slows down for large turns.
//! - [`pass`]: the pass receiver that moves onto the ball's path and backs off on contact.
//! - [`cartpole`]: bang-bang linear state feedback; [`acrobot`]: energy pumping.

pub mod acrobot;
pub mod cartpole;
pub mod dribble;
pub mod pass;
pub mod rotate;

pub use acrobot::EnergyPump;
pub use cartpole::PoleFeedback;
pub use dribble::Dribbler;
pub use pass::Receiver;
pub use rotate::RotationPd;
