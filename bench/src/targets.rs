//! The targets workload: `V(s')` for every stored successor state (one batched pass over all
//! actions) and the Q-learning or Q-Batch sweep, as each loop of a phase builds them.

use std::time::Instant;

use clap::Args;
use qbatch_core::kernel::TrainKernel;
use qbatch_core::successor_values::SuccessorValues;
use qbatch_core::{Mlp, QFunction, UpdateRule};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};

use crate::data;
use crate::isa::IsaChoice;
use crate::stats::{Summary, process_cpu_seconds};

/// Options of `qbatch-bench targets`.
#[derive(Debug, Args)]
pub struct TargetsArgs {
    /// Stored transitions.
    #[arg(long, default_value_t = 20_000, value_parser = clap::value_parser!(u32).range(1..=10_000_000))]
    pub transitions: u32,
    /// Episodes the transitions are spread over.
    #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    pub episodes: u32,
    /// Actions per state (the dribble task's network, 8-20-20-1 with 3 action features).
    #[arg(long, default_value_t = 6, value_parser = clap::value_parser!(u32).range(1..=64))]
    pub actions: u32,
    /// Threads of the batched pass.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=256))]
    pub threads: u32,
    /// Timed builds per rule (after 10 untimed ones).
    #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    pub repeats: u32,
    /// The instruction set of the kernel.
    #[arg(long, value_enum, default_value_t = IsaChoice::Auto)]
    pub isa: IsaChoice,
    /// Seed of the episodes and the network.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Runs the targets workload; one figure per update rule.
pub fn run(args: &TargetsArgs) -> anyhow::Result<Vec<Value>> {
    let spec = data::spec_with_actions(args.actions as usize)?;
    let episodes = data::episodes(
        &spec,
        args.transitions as usize,
        args.episodes as usize,
        args.seed,
    )?;
    let isa = args.isa.resolve()?;
    let acts = spec.network.activations();
    let mut kernel = TrainKernel::new(&spec.layer_sizes(), &acts, args.threads as usize)
        .with_isa(isa)
        .ok_or_else(|| anyhow::anyhow!("instruction set {} unavailable", isa.name()))?;
    let network: QFunction = Mlp::random(
        spec.layer_sizes(),
        acts,
        1.0,
        &mut ChaCha8Rng::seed_from_u64(args.seed + 1),
    )
    .into();
    let packing = Instant::now();
    let mut values = SuccessorValues::new(&spec, &spec.input_scaling(), &episodes);
    let packing_ms = packing.elapsed().as_secs_f64() * 1e3;
    let mut out = vec![0.0; values.transitions()];
    let mut figures = Vec::new();
    for rule in [UpdateRule::QLearning, UpdateRule::QBatch] {
        let mut samples = Vec::with_capacity(args.repeats as usize);
        let mut cpu_began = None;
        for repeat in 0..args.repeats + 10 {
            if repeat == 10 {
                cpu_began = process_cpu_seconds();
            }
            let began = Instant::now();
            values.targets(&mut kernel, &network, rule, spec.gamma, &episodes, &mut out);
            let ms = began.elapsed().as_secs_f64() * 1e3;
            if repeat >= 10 {
                samples.push(ms);
            }
        }
        let cpu_ms = match (cpu_began, process_cpu_seconds()) {
            (Some(a), Some(b)) => Some((b - a) * 1e3 / args.repeats as f64),
            _ => None,
        };
        let ms = Summary::of(&samples).ok_or_else(|| anyhow::anyhow!("no timing samples"))?;
        let passes = values.states() * spec.actions.len();
        figures.push(json!({
            "bench": "targets",
            "rule": rule.name(),
            "isa": isa.name(),
            "threads": args.threads,
            "network": "8-20-20-1",
            "transitions": values.transitions(),
            "episodes": episodes.len(),
            "actions": spec.actions.len(),
            "successor_states": values.states(),
            "forward_passes": passes,
            "ms": ms.to_json_with_p99(),
            "cpu_ms_mean": cpu_ms,
            "ns_per_forward_pass": ms.median * 1e6 / passes as f64,
            "packing_once_ms": packing_ms,
            "mean_target": out.iter().map(|&t| t as f64).sum::<f64>() / out.len() as f64,
        }));
    }
    Ok(figures)
}
