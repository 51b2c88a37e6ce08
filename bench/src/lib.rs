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
//! - [`fit`], [`targets`], [`decision`], [`phase`]: the workloads; [`isa`]: their `--isa` choice.
//! - [`alloc_count`]: the counting global allocator that proves a decision allocates nothing.
//! - [`load`]: the open-loop load generator (HTTP uploads, WebSocket streams; loopback only),
//!   also run on its own by the `qbatch-load` binary.
//! - [`harness`]: the server under test, in this process or as a child process.
//! - [`ingest`], [`stream`], [`memory`], [`export`]: the server-side workloads; [`raw_sqlite`]
//!   the raw insert that ingestion is compared with.
//! - [`scale_out`]: ingest, training and streaming on SQLite, PostgreSQL and two instances on
//!   one PostgreSQL database.
//! - [`deploy_sim`]: the promotion rules on synthetic trials ([`trial_sim`]): the server's
//!   sequential rule beside the fixed-look rule it replaced ([`fixed_look`]).

pub mod alloc_count;
pub mod cli;
pub mod data;
pub mod decision;
pub mod deploy_sim;
pub mod export;
pub mod fit;
pub mod fit_wide;
pub mod fixed_look;
pub mod harness;
pub mod ingest;
pub mod isa;
pub mod load;
pub mod memory;
pub mod phase;
pub mod raw_sqlite;
pub mod scale_out;
pub mod stats;
pub mod stream;
pub mod targets;
pub mod trial_sim;

pub use cli::{Cli, Command, run};
