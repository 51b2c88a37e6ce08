//! The wide-network fit workload: Adam on minibatches of an 8-256-256-100-1 network (ReLU,
//! ReLU, tanh, sigmoid), 8 epochs over 100,000 patterns, and one forward pass over six times
//! as many inputs (the targets' V(s') sweep); the specification of the shared bench folder's
//! `bench_big.py`, the NFQ2.0-style regime (`nfq2` preset).

use std::time::Instant;

use clap::Args;
use qbatch_core::adam::AdamConfig;
use qbatch_core::fit::fit_minibatches;
use qbatch_core::kernel::{PackedPatterns, TrainKernel};
use qbatch_core::{Activation, Mlp};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};

use crate::data;
use crate::isa::IsaChoice;
use crate::stats::{Summary, process_cpu_seconds};

/// Options of `qbatch-bench fit-wide`.
#[derive(Debug, Args)]
pub struct FitWideArgs {
    /// Patterns in the training set.
    #[arg(long, default_value_t = 100_000, value_parser = clap::value_parser!(u32).range(1..=10_000_000))]
    pub patterns: u32,
    /// Passes over the patterns per fit.
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u32).range(1..=10_000))]
    pub epochs: u32,
    /// Patterns per minibatch.
    #[arg(long, default_value_t = 2048, value_parser = clap::value_parser!(u32).range(1..=65_536))]
    pub batch: u32,
    /// Layer sizes from input to output; hidden units ReLU except the last hidden layer's
    /// (tanh), a sigmoid output.
    #[arg(long, default_value = "8,256,256,100,1", value_parser = parse_sizes)]
    pub sizes: Sizes,
    /// Threads the minibatch is split over.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=256))]
    pub threads: u32,
    /// Timed fits (after one untimed warm-up epoch); the forward pass is timed this many
    /// times plus two.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..=1000))]
    pub repeats: u32,
    /// The instruction set of the kernel.
    #[arg(long, value_enum, default_value_t = IsaChoice::Auto)]
    pub isa: IsaChoice,
    /// Seed of the patterns, the initial weights and the shuffles.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Layer sizes, input first, output (1) last.
#[derive(Clone, Debug)]
pub struct Sizes(pub Vec<usize>);

fn parse_sizes(text: &str) -> Result<Sizes, String> {
    let sizes = text
        .split(',')
        .map(|s| s.trim().parse::<usize>().map_err(|e| format!("{s:?}: {e}")))
        .collect::<Result<Vec<_>, _>>()?;
    if sizes.len() < 3 || sizes.contains(&0) || sizes.last() != Some(&1) {
        return Err("needs an input size, at least one hidden layer and an output of 1, e.g. 8,256,256,100,1".into());
    }
    Ok(Sizes(sizes))
}

/// The activations `bench_big.py` gives these sizes.
pub fn activations(sizes: &[usize]) -> Vec<Activation> {
    let hidden = sizes.len() - 2;
    let mut acts = vec![Activation::Relu; hidden - 1];
    acts.extend([Activation::Tanh, Activation::Sigmoid]);
    acts
}

/// Multiply-adds of one forward pass per pattern.
fn macs(sizes: &[usize]) -> usize {
    sizes.windows(2).map(|w| w[0] * w[1]).sum()
}

/// Runs the workload; a fit figure and a forward figure.
pub fn run(args: &FitWideArgs) -> anyhow::Result<Vec<Value>> {
    let sizes = &args.sizes.0;
    let acts = activations(sizes);
    let n = args.patterns as usize;
    let set = data::patterns(n, sizes[0], args.seed);
    let packed = PackedPatterns::new(sizes[0], &set.inputs, &set.targets);
    let start = Mlp::random(
        sizes.clone(),
        acts.clone(),
        1.0,
        &mut ChaCha8Rng::seed_from_u64(args.seed + 1),
    );
    let isa = args.isa.resolve()?;
    let mut kernel = TrainKernel::new(sizes, &acts, args.threads as usize)
        .with_isa(isa)
        .ok_or_else(|| anyhow::anyhow!("instruction set {} unavailable", isa.name()))?;
    let config = AdamConfig {
        learning_rate: 1e-3,
        batch_size: args.batch,
    };
    let mut shuffles = ChaCha8Rng::seed_from_u64(args.seed + 2);
    fit_minibatches(
        &mut start.clone(),
        &mut kernel,
        &packed,
        1,
        config,
        &mut shuffles,
    );
    let (mut times, mut cpu, mut mse) = (Vec::new(), Vec::new(), f32::NAN);
    let mut fitted = start.clone();
    for _ in 0..args.repeats {
        fitted = start.clone();
        let (cpu_began, began) = (process_cpu_seconds(), Instant::now());
        let report = fit_minibatches(
            &mut fitted,
            &mut kernel,
            &packed,
            args.epochs,
            config,
            &mut shuffles,
        );
        times.push(began.elapsed().as_secs_f64());
        if let (Some(a), Some(b)) = (cpu_began, process_cpu_seconds()) {
            cpu.push(b - a);
        }
        anyhow::ensure!(!report.diverged, "the fit diverged");
        mse = report.mse;
    }
    let fit_s = Summary::of(&times).ok_or_else(|| anyhow::anyhow!("no timing samples"))?;
    let flops = 6.0 * macs(sizes) as f64 * n as f64 * args.epochs as f64;
    let network = sizes
        .iter()
        .map(usize::to_string)
        .collect::<Vec<_>>()
        .join("-");

    let sweep = data::patterns(6 * n, sizes[0], args.seed + 3);
    let sweep = PackedPatterns::new(sizes[0], &sweep.inputs, &sweep.targets);
    let mut out = vec![0.0; sweep.len()];
    kernel.forward(fitted.params(), &sweep, &mut out);
    let mut forward = Vec::new();
    for _ in 0..args.repeats + 2 {
        let began = Instant::now();
        kernel.forward(fitted.params(), &sweep, &mut out);
        forward.push(began.elapsed().as_secs_f64());
    }
    let forward_s = Summary::of(&forward).ok_or_else(|| anyhow::anyhow!("no timing samples"))?;
    Ok(vec![
        json!({
            "bench": "fit_wide",
            "isa": isa.name(),
            "threads": args.threads,
            "network": network,
            "patterns": n,
            "epochs": args.epochs,
            "batch": args.batch,
            "fit_s": fit_s.to_json(),
            "cpu_s": Summary::of(&cpu).map(|c| c.to_json()),
            "gflops": flops / fit_s.median / 1e9,
            "final_mse": mse,
        }),
        json!({
            "bench": "fit_wide_forward",
            "isa": isa.name(),
            "threads": args.threads,
            "network": network,
            "rows": sweep.len(),
            "s": forward_s.to_json(),
        }),
    ])
}
