//! The classic control benchmarks' dynamics, as Gymnasium defines them, in `f64` like
//! Gymnasium's: the cart-pole (CartPole-v1) and the acrobot (Acrobot-v1). Each is a plain
//! state with a `step`; the tasks of [`crate::tasks::cartpole`] and [`crate::tasks::acrobot`]
//! add starts, observations and costs. `sim/tests/gymnasium.rs` replays trajectories recorded
//! from Gymnasium against them.
//!
//! Layout:
//! - [`cartpole`]: Barto, Sutton and Anderson (1983), Euler steps of 0.02 s.
//! - [`acrobot`]: Sutton (1996) with the book's dynamics, one RK4 step of 0.2 s.

pub mod acrobot;
pub mod cartpole;

pub use acrobot::AcrobotState;
pub use cartpole::CartPoleState;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A start of four state variables, each uniform in [−range, range) and drawn from `seed`
/// (both of Gymnasium's starts are of this kind).
pub fn uniform_start(seed: u64, range: f64) -> [f64; 4] {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    std::array::from_fn(|_| rng.random_range(-range..range))
}
