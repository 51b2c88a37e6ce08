//! The command line: one subcommand per workload, each printing one JSON object per figure.
//!
//! Each workload module owns its `clap::Args` struct and a `run` returning its figures;
//! `ingest`, `stream`, `memory` and `scale-out` measure the real server (see [`crate::harness`]).

use clap::{Parser, Subcommand};
use serde_json::Value;

use crate::{
    decision, deploy_sim, export, fit, fit_wide, ingest, memory, phase, scale_out, stream, targets,
};

/// Benchmarks of the qbatch trainer and policy; every figure is one JSON line on stdout.
#[derive(Debug, Parser)]
#[command(name = "qbatch-bench", version, about)]
pub struct Cli {
    /// The workload to measure.
    #[command(subcommand)]
    pub command: Command,
}

/// The workloads.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// One full-batch RProp fit of the 8-20-20-1 network, repeated.
    Fit(fit::FitArgs),
    /// Adam on minibatches of the wide 8-256-256-100-1 network (the `nfq2` regime's fit),
    /// and its forward pass over six times the patterns.
    FitWide(fit_wide::FitWideArgs),
    /// Building the Q-Batch and Q-learning targets of a stored transition set.
    Targets(targets::TargetsArgs),
    /// One control-cycle decision of the greedy policy.
    Decision(decision::DecisionArgs),
    /// One learning phase (K loops of targets + fit) end to end.
    Phase(phase::PhaseArgs),
    /// Durable whole-episode uploads over HTTP into the real server, beside raw SQLite.
    Ingest(ingest::IngestArgs),
    /// Step streaming over the WebSocket: nominal load, a sweep upward, and while training.
    Stream(stream::StreamArgs),
    /// Resident memory of the server (a million stored transitions, a phase running) and agent.
    Memory(memory::MemoryArgs),
    /// Ingest, training and streaming on SQLite, PostgreSQL and two instances on one
    /// PostgreSQL database, alternating in one sitting.
    ScaleOut(scale_out::ScaleOutArgs),
    /// The promotion rules on synthetic champion/challenger trials: false promotions, power
    /// and episodes to a decision, the fixed-look rule beside the sequential one.
    DeploySim(deploy_sim::DeploySimArgs),
    /// A run of a million transitions exported by the server (NDJSON, plain and gzip) on
    /// SQLite and PostgreSQL: throughput and the server's peak memory.
    Export(export::ExportArgs),
}

/// Runs the chosen workload and prints its figures, one JSON object per line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    let figures: Vec<Value> = match cli.command {
        Command::Fit(args) => fit::run(&args)?,
        Command::FitWide(args) => fit_wide::run(&args)?,
        Command::Targets(args) => targets::run(&args)?,
        Command::Decision(args) => decision::run(&args)?,
        Command::Phase(args) => phase::run(&args)?,
        Command::Ingest(args) => ingest::run(&args)?,
        Command::Stream(args) => stream::run(&args)?,
        Command::Memory(args) => memory::run(&args)?,
        Command::ScaleOut(args) => scale_out::run(&args)?,
        Command::DeploySim(args) => deploy_sim::run(&args)?,
        Command::Export(args) => export::run(&args)?,
    };
    for figure in figures {
        println!("{figure}");
    }
    Ok(())
}
