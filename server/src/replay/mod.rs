//! Deterministic replay (`qbatch-server replay`, `docs/replay.md`): a run's training re-run
//! offline from what it recorded, phase by phase, with the trainer's own fold and phase code.
//!
//! - [`record`]: what the run recorded (spec, seed, iterations with their kernels, versions,
//!   the episodes read), in one read transaction;
//! - [`phases`]: the re-run itself, each phase from the replayed previous version;
//! - [`check`]: the check that every replayed version has its stored content hash;
//! - [`what_if`] and [`curve`]: the same episodes under another rule, regime or spec patch, and
//!   both learning curves (fit loss, greedy evaluation on the simulator) as CSV and SVG.

pub mod check;
pub mod curve;
pub mod phases;
pub mod record;
pub mod what_if;

pub use check::verify;
pub use curve::EvalSet;
pub use record::TrainingRecord;
pub use what_if::{Alternative, what_if};
