//! robot-agent: the robot side of qbatch, the part that runs on a robot.
//!
//! It joins a run on the server, executes the newest (or the assigned) policy every 33 ms
//! control cycle on a [`robot::Robot`] and streams the episodes it records to the server,
//! keeping each on disk until the server acknowledges it. A real robot implements the
//! `Robot` trait; [`robot::SimulatedRobot`] runs the simulated tasks of [`qbatch_sim`].
//!
//! Layout:
//! - [`robot`]: the `Robot` trait (observe, act, reset) and the simulated robot.
//! - [`agent`]: the networked agent (`robot-agent run`): control loop, outbox, uplink, policy
//!   verification.
//! - [`cli`]: the command line.
//!
//! The research bench (in-process learning, evaluation, sweeps, figures, calibration) is the
//! `qbatch-lab` crate.

pub mod agent;
pub mod cli;
pub mod robot;
