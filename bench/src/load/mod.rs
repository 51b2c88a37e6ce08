//! The load generator: open-loop HTTP uploads and WebSocket step streams against a server on
//! this machine (loopback only), bounded in time and count, reporting acknowledged throughput,
//! acknowledgement latency percentiles from the intended send times, and errors by status.
//!
//! Layout:
//! - [`target`]: the server's address (refusing anything but loopback) and run set-up.
//! - [`episodes`]: synthetic episodes, pre-encoded as JSON.
//! - [`http`]: whole-episode uploads from concurrent clients.
//! - [`ws`]: step streaming from many agents.
//! - [`tally`]: counts, latency percentiles and errors of a run.

pub mod episodes;
pub mod http;
pub mod tally;
pub mod target;
pub mod ws;

pub use episodes::{EpisodeBank, Shape};
pub use tally::Tally;
pub use target::{RunAccess, Target};
