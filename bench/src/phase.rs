//! The phase workload: one learning phase (K loops of targets + E-epoch fit) end to end, as the
//! trainer runs it, on episodes held in memory.
//!
//! Reading the episodes from the server's SQLite store is the other half of the figure;
//! it joins this workload once the store's schema exists (`--source` names where the episodes
//! come from, and only `memory` exists so far).

use std::time::Instant;

use clap::{Args, ValueEnum};
use qbatch_core::{FitOptions, FittedQ};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};

use crate::data;
use crate::stats::{Summary, process_cpu_seconds};

/// Options of `qbatch-bench phase`.
#[derive(Debug, Args)]
pub struct PhaseArgs {
    /// Stored transitions.
    #[arg(long, default_value_t = 20_000, value_parser = clap::value_parser!(u32).range(1..=10_000_000))]
    pub transitions: u32,
    /// Episodes the transitions are spread over.
    #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    pub episodes: u32,
    /// Policy-evaluation loops K.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(1..=1000))]
    pub loops: u32,
    /// RProp epochs E per loop.
    #[arg(long, default_value_t = 300, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    pub epochs: u32,
    /// Threads of the batched passes.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=256))]
    pub threads: u32,
    /// Timed phases.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..=1000))]
    pub repeats: u32,
    /// Where the episodes come from.
    #[arg(long, value_enum, default_value_t = Source::Memory)]
    pub source: Source,
    /// Seed of the episodes and the networks.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Where a phase reads its episodes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Source {
    /// Episodes already in memory (no store).
    Memory,
}

/// Runs the phase workload; one figure.
pub fn run(args: &PhaseArgs) -> anyhow::Result<Vec<Value>> {
    let mut spec = data::spec_with_actions(6)?;
    spec.loops = args.loops;
    spec.epochs = args.epochs;
    spec.validate()?;
    let episodes = data::episodes(
        &spec,
        args.transitions as usize,
        args.episodes as usize,
        args.seed,
    )?;
    let mut learner = FittedQ::new(
        &spec,
        FitOptions {
            threads: args.threads as usize,
        },
    );
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed + 1);
    let start = learner.fresh_network(&mut rng);
    let mut samples = Vec::new();
    let mut cpu = Vec::new();
    let mut last = None;
    for _ in 0..args.repeats {
        let cpu_began = process_cpu_seconds();
        let began = Instant::now();
        let outcome = learner.run_phase(&episodes, &start, &mut rng, &|| false);
        samples.push(began.elapsed().as_secs_f64());
        if let (Some(a), Some(b)) = (cpu_began, process_cpu_seconds()) {
            cpu.push(b - a);
        }
        anyhow::ensure!(!outcome.diverged, "a fit diverged");
        last = Some(outcome);
    }
    let outcome = last.ok_or_else(|| anyhow::anyhow!("no phase ran"))?;
    let phase_s = Summary::of(&samples).ok_or_else(|| anyhow::anyhow!("no timing samples"))?;
    let loop_s: Vec<f64> = outcome.loops.iter().map(|l| l.seconds).collect();
    Ok(vec![json!({
        "bench": "phase",
        "source": "memory",
        "task": spec.name,
        "threads": args.threads,
        "loops": args.loops,
        "epochs": args.epochs,
        "transitions": outcome.transitions,
        "patterns": outcome.patterns,
        "phase_s": phase_s.to_json(),
        "cpu_s": Summary::of(&cpu).map(|c| c.to_json()),
        "loop_s_last_phase": Summary::of(&loop_s).map(|s| s.to_json()),
        "final_fit_mse": outcome.loops.last().map(|l| l.fit_mse),
    })])
}
