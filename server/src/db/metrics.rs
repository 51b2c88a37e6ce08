//! The `metrics` table: the learning curve, one row per training iteration.

use sqlx::any::AnyRow;
use sqlx::{AnyExecutor, Row};

use anyhow::anyhow;
use qbatch_core::kernel::Isa;
use qbatch_core::wire::{MetricEntry, RunId};

use super::sql::{stored, version};

/// The kernel an iteration's fit ran on: what a replay must run it on to reproduce it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FitKernel {
    /// Kernel threads (the split of the gradient sums depends on it).
    pub threads: usize,
    /// The instruction set.
    pub isa: Isa,
}

/// An iteration as recorded: its entry and, since the kernel was recorded, its fit's kernel.
#[derive(Debug, Clone, PartialEq)]
pub struct IterationRecord {
    /// The learning curve's entry.
    pub entry: MetricEntry,
    /// The fit's kernel; `None` for iterations recorded before it was.
    pub kernel: Option<FitKernel>,
}

/// Inserts an iteration's entry and its fit's kernel, timed now.
pub async fn insert(
    e: impl AnyExecutor<'_>,
    run_id: &RunId,
    m: &MetricEntry,
    kernel: Option<FitKernel>,
) -> anyhow::Result<String> {
    let time: String = sqlx::query_scalar(
        "INSERT INTO metrics (run_id, iteration, policy_version, episodes, transitions,
             mean_cost_per_cycle, success_rate, fit_loss, fit_seconds, diverged, time,
             fit_threads, fit_isa)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13)
         RETURNING time",
    )
    .bind(run_id.as_str())
    .bind(m.iteration as i64)
    .bind(stored(m.policy_version))
    .bind(m.episodes as i64)
    .bind(m.transitions as i64)
    .bind(m.mean_cost_per_cycle)
    .bind(m.success_rate)
    .bind(m.fit_loss)
    .bind(m.fit_seconds)
    .bind(i64::from(m.diverged))
    .bind(super::sql::now())
    .bind(kernel.map(|k| k.threads as i64))
    .bind(kernel.map(|k| k.isa.name()))
    .fetch_one(e)
    .await?;
    Ok(time)
}

/// The number of iterations recorded for the run.
pub async fn count(e: impl AnyExecutor<'_>, run_id: &RunId) -> anyhow::Result<u64> {
    let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM metrics WHERE run_id = $1")
        .bind(run_id.as_str())
        .fetch_one(e)
        .await?;
    Ok(n as u64)
}

fn entry(r: &AnyRow) -> anyhow::Result<MetricEntry> {
    Ok(MetricEntry {
        iteration: r.try_get::<i64, _>("iteration")? as u64,
        policy_version: version(r, "policy_version")?,
        episodes: r.try_get::<i64, _>("episodes")? as u64,
        transitions: r.try_get::<i64, _>("transitions")? as u64,
        mean_cost_per_cycle: r.try_get("mean_cost_per_cycle")?,
        success_rate: r.try_get("success_rate")?,
        fit_loss: r.try_get("fit_loss")?,
        fit_seconds: r.try_get("fit_seconds")?,
        diverged: super::sql::flag(r, "diverged")?,
        time: r.try_get("time")?,
    })
}

fn kernel(r: &AnyRow) -> anyhow::Result<Option<FitKernel>> {
    let threads: Option<i64> = r.try_get("fit_threads")?;
    let isa: Option<String> = r.try_get("fit_isa")?;
    let (Some(threads), Some(isa)) = (threads, isa) else {
        return Ok(None);
    };
    let isa = Isa::from_name(&isa).ok_or_else(|| anyhow!("unknown instruction set {isa:?}"))?;
    Ok(Some(FitKernel {
        threads: threads as usize,
        isa,
    }))
}

/// The run's learning curve, in iteration order.
pub async fn list(e: impl AnyExecutor<'_>, run_id: &RunId) -> anyhow::Result<Vec<MetricEntry>> {
    Ok(records(e, run_id)
        .await?
        .into_iter()
        .map(|r| r.entry)
        .collect())
}

/// The run's iterations with their fits' kernels, in iteration order.
pub async fn records(
    e: impl AnyExecutor<'_>,
    run_id: &RunId,
) -> anyhow::Result<Vec<IterationRecord>> {
    let rows = sqlx::query(
        "SELECT iteration, policy_version, episodes, transitions, mean_cost_per_cycle,
                success_rate, fit_loss, fit_seconds, diverged, time, fit_threads, fit_isa
         FROM metrics WHERE run_id = $1 ORDER BY iteration",
    )
    .bind(run_id.as_str())
    .fetch_all(e)
    .await?;
    rows.iter()
        .map(|r| {
            let entry = entry(r)?;
            let kernel = kernel(r)
                .map_err(|e| e.context(format!("the kernel of iteration {}", entry.iteration)))?;
            Ok(IterationRecord { entry, kernel })
        })
        .collect()
}
