//! The second stage of a phase: the fitted-Q phase itself, on a blocking thread so the async
//! workers keep answering requests.

use std::time::Instant;

use anyhow::Context;
use qbatch_core::{FitOptions, FittedQ, PhaseOutcome};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tokio_util::sync::CancellationToken;

use super::batch::{PhaseInput, fold};
use super::faults::FitFault;

/// A finished (or cancelled) phase and how long it took.
#[derive(Debug)]
pub struct Fitted {
    /// What the learner returned.
    pub outcome: PhaseOutcome,
    /// Wall-clock seconds of the fold and the phase.
    pub seconds: f64,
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
    let mut outcome = tokio::task::spawn_blocking(move || {
        let PhaseInput {
            mut spec,
            recorded,
            start,
            seed,
        } = input;
        let episodes = fold(&spec, recorded)?;
        fault.spec(&mut spec);
        let mut learner = FittedQ::new(&spec, FitOptions { threads });
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut start = match start {
            Some(doc) => doc.q_function(),
            None => learner.fresh_network(&mut rng),
        };
        fault.start(&mut start);
        anyhow::Ok(learner.run_phase(&episodes, &start, &mut rng, &|| cancel.is_cancelled()))
    })
    .await
    .context("the fit panicked")??;
    fault.result(&mut outcome.network);
    Ok(Fitted {
        outcome,
        seconds: began.elapsed().as_secs_f64(),
    })
}
