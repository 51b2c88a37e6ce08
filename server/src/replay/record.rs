//! What a replay reads: everything the run recorded of its training, in one read transaction.

use std::collections::BTreeMap;

use anyhow::{Context, anyhow};
use qbatch_core::wire::{RunId, Version};
use qbatch_core::{PolicyDocument, TaskSpec};
use sqlx::{Any, AnyPool, Transaction};

use crate::db::episodes::{self, Recorded};
use crate::db::metrics::{self, IterationRecord};
use crate::db::policies;
use crate::trainer::batch::run_snapshot;
use crate::validation::{Draft, States, validate};

/// A stored policy version.
#[derive(Debug, Clone)]
pub struct StoredVersion {
    /// `sha256:<hex>`, as published.
    pub content_hash: String,
    /// The document.
    pub document: PolicyDocument,
}

/// A run's training as recorded.
#[derive(Debug)]
pub struct TrainingRecord {
    /// The run.
    pub run_id: RunId,
    /// Its spec (fixed when the run is created).
    pub spec: TaskSpec,
    /// Its seed; iteration `n` ran with `iteration_seed(seed, n)`.
    pub seed: u64,
    /// Every iteration, in order.
    pub iterations: Vec<IterationRecord>,
    /// Every published version's document, by version number.
    pub versions: BTreeMap<u64, StoredVersion>,
    /// The stored episodes the last iteration read, in storage order.
    pub recorded: Vec<Recorded>,
    /// The indices of those whose stored content no longer has the digest stored at ingestion
    /// (or no longer passes the checks of an incoming episode): changed since, in order.
    pub changed: Vec<u64>,
}

impl TrainingRecord {
    /// Reads the run's record from one snapshot of the store.
    pub async fn load(readers: &AnyPool, run_id: &RunId) -> anyhow::Result<Self> {
        let (mut tx, run) = run_snapshot(readers, run_id).await?;
        let iterations = metrics::records(&mut *tx, run_id).await?;
        let mut versions = BTreeMap::new();
        for v in iterations.iter().filter_map(|i| i.entry.policy_version) {
            if versions.contains_key(&v.get()) {
                continue;
            }
            let stored = policies::get(&mut *tx, run_id, Some(v))
                .await?
                .ok_or_else(|| anyhow!("version {v} of run {run_id} is not stored"))?;
            let document = PolicyDocument::decode(stored.document.as_bytes())
                .with_context(|| format!("the stored version {v} does not decode"))?;
            let content_hash = stored.content_hash;
            versions.insert(
                v.get(),
                StoredVersion {
                    content_hash,
                    document,
                },
            );
        }
        let read = iterations
            .iter()
            .map(|i| i.entry.episodes)
            .max()
            .unwrap_or(0);
        let recorded = episodes::load_recorded(&mut *tx, run_id, read).await?;
        let changed = changed(&mut tx, &run.spec, run_id, read).await?;
        tx.commit().await?;
        anyhow::ensure!(
            recorded.len() as u64 == read,
            "run {run_id} has {} stored episodes, but its iterations read {read}",
            recorded.len()
        );
        Ok(Self {
            run_id: run_id.clone(),
            spec: run.spec,
            seed: run.seed,
            iterations,
            versions,
            recorded,
            changed,
        })
    }

    /// The stored version `v`.
    pub fn version(&self, v: Version) -> anyhow::Result<&StoredVersion> {
        self.versions
            .get(&v.get())
            .ok_or_else(|| anyhow!("version {v} was not loaded"))
    }
}

/// Episodes read per query while the digests are checked.
const PAGE: u32 = 500;

/// The indices among the run's first `count` episodes whose content, validated and digested
/// as an incoming episode is, no longer gives the digest stored with it.
async fn changed(
    tx: &mut Transaction<'_, Any>,
    spec: &TaskSpec,
    run_id: &RunId,
    count: u64,
) -> anyhow::Result<Vec<u64>> {
    let stored = episodes::stored_digests(&mut **tx, run_id, count).await?;
    let mut changed = Vec::new();
    let mut after = None;
    while after.is_none_or(|a: u64| a + 1 < count) {
        let page = episodes::page_after(&mut **tx, run_id, after, PAGE).await?;
        let Some(last) = page.last() else { break };
        after = Some(last.index);
        for e in page.into_iter().filter(|e| e.index < count) {
            let index = e.index;
            let draft = Draft {
                id: e.id,
                states: States::Flat(e.states.concat()),
                actions: e.actions,
                costs: e.costs,
                terminal: e.terminal,
                policy_version: e.policy_version,
                success: e.success,
                trace: e.trace,
                purpose: e.purpose,
            };
            let now = validate(spec, draft, "episode").map(|n| n.digest);
            let kept =
                now.is_ok_and(|d| stored.get(index as usize).map(Vec::as_slice) == Some(&d[..]));
            if !kept {
                changed.push(index);
            }
        }
    }
    Ok(changed)
}
