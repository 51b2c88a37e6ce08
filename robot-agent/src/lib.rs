//! robot-agent: the robot side of qbatch.
//!
//! It simulates an omnidirectional soccer robot, defines the paper's three learning tasks on
//! it with their hand-coded baselines, runs in-process learning experiments with the shared
//! learning library, and (on the network) executes the newest policy every 33 ms control
//! cycle while streaming its episodes to the server.
//!
//! Layout:
//! - `sim`: robot (and ball) physics; `tasks`: observation, cost, starts and action mapping
//!   per task, behind the [`tasks::Task`] trait; `controllers`: the hand-coded baselines.
//! - [`evaluation`]: a controller on fixed starts (one episode: [`tasks::runner`]).
//! - [`experiment`]: in-process learning (collect, fit, evaluate); [`compare`]: the paper's
//!   Fig. 7 protocol for both update rules; [`sweep`]: one experiment per seed, each kept policy
//!   against the hand-coded controller; [`figures`]: the learned-versus-hand-coded figures;
//!   [`calibration`]: the hand-coded baselines' tuning sweeps (`robot-agent calibrate`).
//! - [`robot`]: the `Robot` trait (observe, act, reset) and the simulated robot; [`agent`]: the
//!   networked agent (`robot-agent run`): control loop, outbox, uplink, policy verification.
//! - [`cli`]: the command line.

pub mod agent;
pub mod calibration;
pub mod cli;
pub mod compare;
pub mod controllers;
pub mod evaluation;
pub mod experiment;
pub mod figures;
pub mod robot;
pub mod sim;
pub mod sweep;
pub mod tasks;
