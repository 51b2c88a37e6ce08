//! Re-running a run's phases: each with the episodes its iteration read, in stored order, the
//! iteration's seed and the kernel it recorded, from the replayed previous version.

use std::ops::Range;

use anyhow::Context;
use qbatch_core::{Episode, PolicyDocument, TaskSpec};

use super::record::TrainingRecord;
use crate::db::metrics::FitKernel;
use crate::trainer::batch::{fold, iteration_seed};
use crate::trainer::faults::FitFault;
use crate::trainer::fit::{KernelChoice, run_phase};
use crate::trainer::publish::{document, fit_loss};

/// One replayed phase.
#[derive(Debug, Clone)]
pub struct PhaseReplay {
    /// The iteration.
    pub iteration: u64,
    /// The stored episodes it read: `0..upto`.
    pub upto: u64,
    /// The episodes the previous iteration had not read.
    pub new_episodes: Range<u64>,
    /// The kernel it ran on.
    pub kernel: FitKernel,
    /// Whether that kernel is the recorded one (otherwise the iteration recorded none and the
    /// replay ran on this machine's).
    pub kernel_recorded: bool,
    /// The last loop's fit error, if finite.
    pub fit_loss: Option<f64>,
    /// The version it published: the replayed document, `None` when it diverged.
    pub published: Option<PolicyDocument>,
    /// The version the phase's policy is (the previous one when it diverged), if any.
    pub version: Option<u64>,
}

/// How a replay runs.
#[derive(Debug, Clone)]
pub struct ReplayPlan {
    /// The spec the phases run under: the run's own, or a what-if's.
    pub spec: TaskSpec,
    /// Kernel threads for iterations recorded without their kernel.
    pub fallback_threads: usize,
}

/// Replays the record's iterations in order under `plan`, handing each phase to `each` as it
/// finishes; stops early when `each` answers `false`.
pub fn replay(
    record: &TrainingRecord,
    plan: &ReplayPlan,
    mut each: impl FnMut(&PhaseReplay) -> anyhow::Result<bool>,
) -> anyhow::Result<()> {
    let episodes: Vec<Episode> = fold(&plan.spec, record.recorded.clone())?;
    let mut previous: Option<PolicyDocument> = None;
    let mut read = 0;
    for it in &record.iterations {
        let number = it.entry.iteration;
        let upto = it.entry.episodes;
        let kernel = match it.kernel {
            Some(k) => KernelChoice {
                threads: k.threads,
                isa: Some(k.isa),
            },
            None => KernelChoice {
                threads: plan.fallback_threads,
                isa: None,
            },
        };
        let (outcome, ran_on) = run_phase(
            &plan.spec,
            &episodes[..upto as usize],
            previous.as_ref(),
            iteration_seed(record.seed, number),
            kernel,
            FitFault::default(),
            &|| false,
        )
        .with_context(|| format!("replaying iteration {number}"))?;
        let next = previous.as_ref().map_or(0, |d| d.version) + 1;
        let published = document(&plan.spec, &outcome, next);
        if let Some(doc) = &published {
            previous = Some(doc.clone());
        }
        let phase = PhaseReplay {
            iteration: number,
            upto,
            new_episodes: read.min(upto)..upto,
            kernel: ran_on,
            kernel_recorded: it.kernel.is_some(),
            fit_loss: fit_loss(&outcome),
            published,
            version: previous.as_ref().map(|d| d.version),
        };
        read = upto;
        if !each(&phase)? {
            break;
        }
    }
    Ok(())
}
