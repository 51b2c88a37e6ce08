//! qbatch-sim: the simulated robot, the paper's three learning tasks on it, the classic
//! cart-pole and acrobot benchmarks, and their hand-coded baselines. Synchronous and
//! deterministic given a seed.
//!
//! Layout:
//! - [`physics`]: robot (and ball) physics, one 33 ms control cycle at a time.
//! - [`classic`]: the cart-pole's and the acrobot's dynamics, as Gymnasium's.
//! - [`tasks`]: observation, cost, starts and action mapping per task, behind the
//!   [`tasks::Task`] trait; [`tasks::runner`]: one episode with a controller (a learned policy,
//!   the hand-coded baseline or any rule) and the summaries of many.
//! - [`controllers`]: the hand-coded baselines ([`tasks::quantised`]: through a task's
//!   action set).
//!
//! The networked agent (`robot-agent`) runs these tasks as its simulated robot; the research
//! bench (`qbatch-lab`) learns and evaluates on them in-process.

pub mod classic;
pub mod controllers;
pub mod physics;
pub mod tasks;
