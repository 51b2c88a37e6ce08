//! What a replay reads: everything the run recorded of its training, in one read transaction.

use std::collections::BTreeMap;

use anyhow::{Context, anyhow};
use qbatch_core::wire::{RunId, Version};
use qbatch_core::{PolicyDocument, TaskSpec};
use sqlx::AnyPool;

use crate::db::episodes::{self, Recorded};
use crate::db::metrics::{self, IterationRecord};
use crate::db::policies;
use crate::trainer::batch::run_snapshot;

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
        })
    }

    /// The stored version `v`.
    pub fn version(&self, v: Version) -> anyhow::Result<&StoredVersion> {
        self.versions
            .get(&v.get())
            .ok_or_else(|| anyhow!("version {v} was not loaded"))
    }
}
