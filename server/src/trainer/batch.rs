//! The first stage of a phase: everything it reads, in one read transaction.

use anyhow::{Context, anyhow};
use qbatch_core::decisions::fold_cycles;
use qbatch_core::wire::{RunId, Version};
use qbatch_core::{Episode, PolicyDocument, TaskSpec};
use sqlx::{Any, AnyPool, Transaction};

use crate::db::episodes::{self, Collected, Recorded};
use crate::db::runs::{self, RunRecord};
use crate::db::{metrics, policies};

/// What a phase learns from.
#[derive(Debug)]
pub struct PhaseInput {
    /// The run's spec.
    pub spec: TaskSpec,
    /// Every stored episode, as recorded (one step per control cycle).
    pub recorded: Vec<Recorded>,
    /// The newest published policy, the phase's start (fresh weights before the first).
    pub start: Option<PolicyDocument>,
    /// The phase's RNG seed ([`iteration_seed`]).
    pub seed: u64,
}

/// What the iteration records beside the phase's result.
#[derive(Debug, Clone)]
pub struct Iteration {
    /// The run.
    pub run_id: RunId,
    /// The run's spec.
    pub spec: TaskSpec,
    /// Its number: the iterations recorded so far, plus one.
    pub number: u64,
    /// Episodes stored when the batch was read (the phase learns from all of them).
    pub upto: u64,
    /// The version the phase starts from, if any.
    pub previous_version: Option<Version>,
    /// What the episodes collected with that version since the last phase measured.
    pub measured: Collected,
}

/// One phase's batch: its input and the iteration it records.
#[derive(Debug)]
pub struct Batch {
    /// What the phase learns from.
    pub input: PhaseInput,
    /// What the iteration records.
    pub iteration: Iteration,
}

/// The RNG seed of one iteration of a run: the run's seed mixed with the iteration, so a
/// restarted phase draws the same numbers.
pub fn iteration_seed(run_seed: u64, iteration: u64) -> u64 {
    run_seed ^ iteration.wrapping_mul(0x9E37_79B9_7F4A_7C15)
}

/// A read transaction over one snapshot of the store, and the run as it sees it.
pub async fn run_snapshot<'c>(
    readers: &'c AnyPool,
    run_id: &RunId,
) -> anyhow::Result<(Transaction<'c, Any>, RunRecord)> {
    let mut tx = readers.begin().await?;
    crate::db::tx::snapshot(&mut tx).await?;
    let run = runs::get(&mut *tx, run_id)
        .await?
        .ok_or_else(|| anyhow!("no run {run_id}"))?;
    Ok((tx, run))
}

impl Batch {
    /// Reads the run's batch from one snapshot of the store, so the episodes, the start policy
    /// and the iteration count agree with each other.
    pub async fn load(readers: &AnyPool, run_id: &RunId) -> anyhow::Result<Self> {
        let (mut tx, run) = run_snapshot(readers, run_id).await?;
        let upto = run.episode_count;
        let recorded = episodes::load_recorded(&mut *tx, run_id, upto).await?;
        let latest = policies::get(&mut *tx, run_id, None).await?;
        let number = metrics::count(&mut *tx, run_id).await? + 1;
        let previous_version = latest.as_ref().map(|p| p.version);
        let measured = episodes::collected_with(
            &mut *tx,
            run_id,
            run.trained_episodes,
            upto,
            previous_version,
        )
        .await?;
        tx.commit().await?;
        let start = latest
            .map(|p| PolicyDocument::decode(p.document.as_bytes()))
            .transpose()
            .context("the stored newest policy does not decode")?;
        Ok(Self {
            input: PhaseInput {
                spec: run.spec.clone(),
                recorded,
                start,
                seed: iteration_seed(run.seed, number),
            },
            iteration: Iteration {
                run_id: run_id.clone(),
                spec: run.spec,
                number,
                upto,
                previous_version,
                measured,
            },
        })
    }
}

/// The learner's episodes: one step per decision of the spec's `decision_cycles`
/// ([`fold_cycles`]; unchanged for one cycle per decision).
pub fn fold(spec: &TaskSpec, recorded: Vec<Recorded>) -> anyhow::Result<Vec<Episode>> {
    recorded
        .into_iter()
        .map(|r| {
            let index = r.index;
            fold_cycles(spec, r.states, r.actions, r.costs, r.terminal)
                .with_context(|| format!("stored episode {index}"))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use qbatch_core::presets;

    #[test]
    fn a_run_with_held_decisions_gives_the_learner_one_step_per_decision() {
        let mut spec = presets::rotate();
        spec.decision_cycles = 3;
        spec.gamma = 0.5;
        // 7 cycles recorded: decisions at cycles 0 and 3, and a truncated one at 6.
        let recorded = Recorded {
            index: 0,
            states: (0..8).flat_map(|k| [k as f32, 0.0]).collect(),
            actions: vec![2, 2, 2, 0, 0, 0, 1],
            costs: vec![1.0; 7],
            terminal: false,
        };
        let folded = fold(&spec, vec![recorded.clone()]).unwrap();
        assert_eq!(folded[0].actions(), &[2, 0]);
        assert_eq!(
            folded[0].costs(),
            &[1.75, 1.75],
            "1 + 0.5 + 0.25 per decision"
        );
        assert_eq!(folded[0].states(), &[0.0, 0.0, 3.0, 0.0, 6.0, 0.0]);

        spec.decision_cycles = 1;
        let one = fold(&spec, vec![recorded]).unwrap();
        assert_eq!(
            one[0].actions(),
            &[2, 2, 2, 0, 0, 0, 1],
            "one step per cycle"
        );
    }

    #[test]
    fn a_corrupt_stored_episode_names_its_index() {
        let spec = presets::rotate();
        let bad = Recorded {
            index: 41,
            states: vec![0.0; 3],
            actions: vec![0],
            costs: vec![0.0],
            terminal: false,
        };
        let e = fold(&spec, vec![bad]).unwrap_err();
        assert!(format!("{e:#}").contains("stored episode 41"), "{e:#}");
    }
}
