//! qbatch-bench: the benchmarks of the qbatch trainer and policy, each printing JSON.
//!
//! Every subcommand prints one JSON object per figure (one line each) with the median, the
//! spread and the sample count, so a figure can be put beside a peer's measured in the same
//! sitting. The workloads are the ones of `BENCHMARKS.md`.
//!
//! Layout:
//! - [`cli`]: the command line (one subcommand per workload).
//! - [`stats`]: medians, spread and percentiles of timing samples.
//! - [`data`]: the synthetic pattern sets and episodes the workloads run on.
//! - [`fit`], [`targets`], [`decision`], [`phase`]: the workloads.
//! - [`alloc_count`]: the counting global allocator that proves a decision allocates nothing.

pub mod alloc_count;
pub mod cli;
pub mod data;
pub mod decision;
pub mod fit;
pub mod phase;
pub mod stats;
pub mod targets;

pub use cli::{Cli, Command, run};
