//! The fit workload: one full-batch iRprop⁻ fit of an 8-20-20-1 network (tanh hidden units),
//! the same specification as the peer scripts in the shared bench folder.

use std::time::Instant;

use clap::{Args, ValueEnum};
use qbatch_core::fit::fit;
use qbatch_core::kernel::{PackedPatterns, TrainKernel};
use qbatch_core::linalg;
use qbatch_core::rprop::RpropConfig;
use qbatch_core::{Activation, Mlp};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};

use crate::data;
use crate::isa::IsaChoice;
use crate::stats::{Summary, process_cpu_seconds};

/// Options of `qbatch-bench fit`.
#[derive(Debug, Args)]
pub struct FitArgs {
    /// Patterns in the training set.
    #[arg(long, default_value_t = 20_000, value_parser = clap::value_parser!(u32).range(1..=10_000_000))]
    pub patterns: u32,
    /// RProp epochs per fit.
    #[arg(long, default_value_t = 300, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    pub epochs: u32,
    /// Threads the batch is split over (f32 only; the f64 reference uses faer's default).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=256))]
    pub threads: u32,
    /// f32: the fast kernel; f64: the faer reference.
    #[arg(long, value_enum, default_value_t = Precision::F32)]
    pub precision: Precision,
    /// Timed fits (after one untimed warm-up fit).
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..=1000))]
    pub repeats: u32,
    /// The output unit.
    #[arg(long, value_enum, default_value_t = Output::Linear)]
    pub output: Output,
    /// The instruction set of the f32 kernel.
    #[arg(long, value_enum, default_value_t = IsaChoice::Auto)]
    pub isa: IsaChoice,
    /// Seed of the patterns and the initial weights.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Arithmetic precision of the fit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Precision {
    /// The blocked f32 kernel.
    F32,
    /// The f64 faer reference.
    F64,
}

/// The output unit of the network.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Output {
    /// Linear (the peer scripts' network).
    Linear,
    /// Logistic sigmoid (the task presets' network).
    Sigmoid,
}

/// The network shape of the workload.
pub const SIZES: [usize; 4] = [8, 20, 20, 1];

/// Floating-point operations of one epoch per pattern: 2 × (forward + backward multiply-adds),
/// counted as the peer scripts count them.
pub fn flops_per_pattern_epoch() -> f64 {
    let forward = 8 * 20 + 20 * 20 + 20;
    let backward = 20 + 20 + 20 * 20 + 20 * 20 + 8 * 20;
    2.0 * (forward + backward) as f64
}

/// Runs the fit workload; one figure.
pub fn run(args: &FitArgs) -> anyhow::Result<Vec<Value>> {
    let n = args.patterns as usize;
    let output = match args.output {
        Output::Linear => Activation::Linear,
        Output::Sigmoid => Activation::Sigmoid,
    };
    let acts = [Activation::Tanh, Activation::Tanh, output];
    let set = data::patterns(n, SIZES[0], args.seed);
    let start = Mlp::random(
        SIZES.to_vec(),
        acts.to_vec(),
        1.0,
        &mut ChaCha8Rng::seed_from_u64(args.seed + 1),
    );
    let config = RpropConfig::default();
    let mut times = Vec::new();
    let mut cpu = Vec::new();
    let mut final_mse = f64::NAN;
    let (isa_name, threads) = match args.precision {
        Precision::F32 => {
            let isa = args.isa.resolve()?;
            let packed = PackedPatterns::new(SIZES[0], &set.inputs, &set.targets);
            let mut kernel = TrainKernel::new(&SIZES, &acts, args.threads as usize)
                .with_isa(isa)
                .ok_or_else(|| anyhow::anyhow!("instruction set {} unavailable", isa.name()))?;
            for repeat in 0..=args.repeats {
                let mut mlp = start.clone();
                let cpu_began = process_cpu_seconds();
                let began = Instant::now();
                let report = fit(&mut mlp, &mut kernel, &packed, args.epochs, config);
                let seconds = began.elapsed().as_secs_f64();
                if let (Some(a), Some(b), true) = (cpu_began, process_cpu_seconds(), repeat > 0) {
                    cpu.push(b - a);
                }
                anyhow::ensure!(!report.diverged, "the fit diverged");
                final_mse = report.mse as f64;
                if repeat > 0 {
                    times.push(seconds);
                }
            }
            (isa.name(), args.threads as usize)
        }
        Precision::F64 => {
            for repeat in 0..=args.repeats {
                let cpu_began = process_cpu_seconds();
                let began = Instant::now();
                let report =
                    linalg::fit_reference(&start, &set.inputs, &set.targets, args.epochs, config);
                let seconds = began.elapsed().as_secs_f64();
                if let (Some(a), Some(b), true) = (cpu_began, process_cpu_seconds(), repeat > 0) {
                    cpu.push(b - a);
                }
                final_mse = report.mse;
                if repeat > 0 {
                    times.push(seconds);
                }
            }
            ("faer", 0)
        }
    };
    let fit_s = Summary::of(&times).ok_or_else(|| anyhow::anyhow!("no timing samples"))?;
    let flops = flops_per_pattern_epoch() * n as f64 * args.epochs as f64;
    Ok(vec![json!({
        "bench": "fit",
        "precision": match args.precision { Precision::F32 => "f32", Precision::F64 => "f64" },
        "isa": isa_name,
        "threads": threads,
        "network": "8-20-20-1",
        "output": output.name(),
        "patterns": n,
        "epochs": args.epochs,
        "fit_s": fit_s.to_json(),
        "cpu_s": Summary::of(&cpu).map(|c| c.to_json()),
        "epoch_ms_median": fit_s.median / args.epochs as f64 * 1e3,
        "gflops": flops / fit_s.median / 1e9,
        "final_mse": final_mse,
    })])
}
