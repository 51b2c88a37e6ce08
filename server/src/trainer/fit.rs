//! The second stage of a phase: the fitted-Q phase itself, on a blocking thread so the async
//! workers keep answering requests. [`run_phase`] is the phase alone, which a replay
//! (`crate::replay`) runs again on the kernel the iteration recorded.

use std::time::Instant;

use anyhow::{Context, anyhow};
use qbatch_core::kernel::Isa;
use qbatch_core::{Episode, FitOptions, FittedQ, PhaseOutcome, PolicyDocument, TaskSpec};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tokio_util::sync::CancellationToken;

use super::batch::{PhaseInput, fold};
use super::faults::FitFault;
use crate::db::metrics::FitKernel;

/// A finished (or cancelled) phase, the kernel it ran on and how long it took.
#[derive(Debug)]
pub struct Fitted {
    /// What the learner returned.
    pub outcome: PhaseOutcome,
    /// The kernel the phase ran on.
    pub kernel: FitKernel,
    /// Wall-clock seconds of the fold and the phase.
    pub seconds: f64,
}

/// The kernel a phase is to run on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KernelChoice {
    /// Kernel threads (at least 1).
    pub threads: usize,
    /// The instruction set; `None`: the CPU's best (or the one `QBATCH_ISA` pins).
    pub isa: Option<Isa>,
}

/// Folds the recorded episodes into learner steps and runs the phase from the start policy
/// (fresh weights without one), on `threads` kernel threads; `cancel` stops it between loops.
pub async fn fit(
    input: PhaseInput,
    fault: FitFault,
    threads: usize,
    cancel: CancellationToken,
) -> anyhow::Result<Fitted> {
    let began = Instant::now();
    let (mut outcome, kernel) = tokio::task::spawn_blocking(move || {
        let PhaseInput {
            spec,
            recorded,
            start,
            seed,
        } = input;
        let episodes = fold(&spec, recorded)?;
        let kernel = KernelChoice { threads, isa: None };
        run_phase(
            &spec,
            &episodes,
            start.as_ref(),
            seed,
            kernel,
            fault,
            &|| cancel.is_cancelled(),
        )
    })
    .await
    .context("the fit panicked")??;
    fault.result(&mut outcome.network);
    Ok(Fitted {
        outcome,
        kernel,
        seconds: began.elapsed().as_secs_f64(),
    })
}

/// Runs one phase of `spec` on this thread over the learner's `episodes`, from `start` (fresh
/// weights drawn from the phase's RNG without one), seeded with `seed`, on `kernel`; says the
/// kernel it ran on. Fails when `kernel` pins an instruction set this CPU lacks.
pub fn run_phase(
    spec: &TaskSpec,
    episodes: &[Episode],
    start: Option<&PolicyDocument>,
    seed: u64,
    kernel: KernelChoice,
    fault: FitFault,
    cancelled: &dyn Fn() -> bool,
) -> anyhow::Result<(PhaseOutcome, FitKernel)> {
    let mut spec = spec.clone();
    fault.spec(&mut spec);
    let mut learner = FittedQ::new(
        &spec,
        FitOptions {
            threads: kernel.threads,
        },
    );
    if let Some(isa) = kernel.isa {
        learner = learner
            .with_isa(isa)
            .ok_or_else(|| anyhow!("this CPU lacks the {} instruction set", isa.name()))?;
    }
    let ran_on = FitKernel {
        threads: learner.threads(),
        isa: learner.isa(),
    };
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut start = match start {
        Some(doc) => doc.q_function(),
        None => learner.fresh_network(&mut rng),
    };
    fault.start(&mut start);
    let outcome = learner.run_phase(episodes, &start, &mut rng, cancelled);
    Ok((outcome, ran_on))
}
