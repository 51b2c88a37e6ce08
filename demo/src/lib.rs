//! qbatch-demo: the main job in one command.
//!
//! Starts the training server in-process on the embedded SQLite store, creates one run per
//! built-in task, starts several simulated robot agents per run (each a real agent with its own
//! outbox, talking to the server over loopback exactly as a robot would), prints the dashboard
//! URL and runs until Ctrl-C or a stop condition, saying live and at the end what the robots
//! learned.
//!
//! Layout:
//! - [`args`]: the command line; [`admin`]: creating runs and reading their progress over the API;
//! - [`launcher`]: the server, the runs and the agents, and the clean stop;
//!   [`propagation`]: how long a published policy takes to reach every agent.
//! - [`learned`]: the version the robots run (the deployed champion, or the newest under newest
//!   serving) and the best one against the continuous hand-coded controller, on fresh starts;
//!   [`comparison`]: the paired figures, intervals and verdict; [`baseline`]: the champion
//!   against the quantised baseline as the server measured them on the robots' episodes.
//! - [`deployment_report`]: after the robots' controller first reaches the task's level, the
//!   share of greedy episodes run by clearly worse versions and the champion's stability.

pub mod admin;
pub mod args;
pub mod baseline;
pub mod comparison;
pub mod deployment_report;
pub mod launcher;
pub mod learned;
pub mod propagation;

pub use args::DemoArgs;
pub use launcher::run;
