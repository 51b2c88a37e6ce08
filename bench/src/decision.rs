//! The decision workload: one control-cycle decision of the greedy policy (scale the state,
//! evaluate the network for every action, take the argmin), timed one by one, with the
//! process's allocations counted around the timed loop.

use std::hint::black_box;
use std::time::Instant;

use clap::Args;
use qbatch_core::presets::TaskName;
use qbatch_core::{GreedyPolicy, Mlp};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};

use crate::alloc_count;
use crate::stats::Summary;

/// Options of `qbatch-bench decision`.
#[derive(Debug, Args)]
pub struct DecisionArgs {
    /// Timed decisions (after 10,000 untimed ones).
    #[arg(long, default_value_t = 100_000, value_parser = clap::value_parser!(u32).range(1..=100_000_000))]
    pub samples: u32,
    /// The task whose network and action set decide (rotate, dribble, pass, cartpole, acrobot).
    #[arg(long, default_value = "dribble")]
    pub task: TaskName,
    /// Seed of the network and the states.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Runs the decision workload; one figure.
pub fn run(args: &DecisionArgs) -> anyhow::Result<Vec<Value>> {
    let spec = args.task.paper_spec();
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let network = Mlp::random(
        spec.layer_sizes(),
        spec.network.activations(),
        1.0,
        &mut rng,
    );
    let mut policy = GreedyPolicy::new(&spec, network.into(), 1);
    let states: Vec<Vec<f32>> = (0..1024)
        .map(|_| {
            spec.state_bounds
                .iter()
                .map(|b| rng.random_range(b.low..=b.high))
                .collect()
        })
        .collect();
    let mut chosen = 0usize;
    for k in 0..10_000 {
        chosen += policy.decide(&states[k % states.len()]);
    }
    let n = args.samples as usize;
    let mut samples = vec![0.0f64; n];
    let allocations_before = alloc_count::allocations();
    let loop_began = Instant::now();
    for (k, sample) in samples.iter_mut().enumerate() {
        let state = black_box(&states[k % states.len()]);
        let began = Instant::now();
        chosen += black_box(policy.decide(state));
        *sample = began.elapsed().as_nanos() as f64;
    }
    let loop_ns = loop_began.elapsed().as_nanos() as f64;
    let allocations = alloc_count::allocations() - allocations_before;
    // The cost of the two clock reads themselves, to read the figures against.
    let timer_began = Instant::now();
    for _ in 0..n {
        black_box(Instant::now().elapsed());
    }
    let timer_ns = timer_began.elapsed().as_nanos() as f64 / n as f64;
    let to_us: Vec<f64> = samples.iter().map(|ns| ns / 1e3).collect();
    let us = Summary::of(&to_us).ok_or_else(|| anyhow::anyhow!("no timing samples"))?;
    Ok(vec![json!({
        "bench": "decision",
        "task": spec.name,
        "network": spec.layer_sizes().iter().map(usize::to_string).collect::<Vec<_>>().join("-"),
        "actions": spec.actions.len(),
        "us": us.to_json_with_p99(),
        "loop_mean_us": loop_ns / n as f64 / 1e3,
        "timer_overhead_us": timer_ns / 1e3,
        "allocations": allocations,
        "allocations_per_decision": allocations as f64 / n as f64,
        "checksum": chosen,
    })])
}
