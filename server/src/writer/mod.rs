//! The one writer: a task that owns the write connection and commits in groups.
//!
//! Handlers validate first, then call a [`Writer`] method, which sends a command over a
//! bounded channel. The task takes every command queued at that moment, runs each inside its
//! own SAVEPOINT of one `BEGIN IMMEDIATE` transaction (so one refused command does not undo
//! the others), commits once, and only then answers each sender: an answer is never sent for
//! data that is not committed. A full queue is refused at once ([`WriteError::Busy`], `503`
//! with `Retry-After`) instead of growing without bound.
//!
//! Layout: [`Writer`] (`handle`) is what handlers call, one method per command (`command`);
//! `task` is the loop; `group` is one transaction, split into parts: `bulk` (streamed steps
//! and uploads with shared statements) and `apply` (any other command, in its own savepoint),
//! each leaving its `answers` (what to send and publish after the commit); `store`, `stream`,
//! `deploy` and `agents` are the writes themselves; `stats` counts the groups, `faults` holds the
//! injected faults ([`WriterFaults`]) and `error` the [`WriteError`]. The files import each
//! other by the file that defines a thing, never through this one, and in one direction only.

mod agents;
mod answers;
mod apply;
mod bulk;
mod command;
mod deploy;
mod error;
mod faults;
mod group;
mod handle;
mod stats;
mod store;
mod stream;
mod task;
#[cfg(test)]
mod test_support;

pub use command::{
    AgentKey, EndWrite, Lease, Pending, Publication, Seen, Sighting, StepOutcome, StepWrite,
};
pub use error::WriteError;
pub use faults::WriterFaults;
pub use handle::Writer;
pub use stats::GroupStats;
