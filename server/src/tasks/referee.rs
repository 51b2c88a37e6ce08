//! The referee: applies the promotion rule to each run's trial as episodes arrive, and opens
//! the next trial ([`crate::deployment::review`] decides what to do).
//!
//! A run is reviewed when its episodes or policies change (the hub's review set, drained every
//! [`REVIEW_PERIOD`]). The review reads the deployment and the measurements from a reader, and
//! sends its action to the writer together with the state it saw: the writer applies it only
//! if the state is still that one, so an admin's change in between is never overwritten.

use std::time::Duration;

use sqlx::AnyPool;
use tokio_util::sync::CancellationToken;

use crate::db;
use crate::deployment::review::{Measurements, review};
use crate::domain::{Measured, Stored};
use crate::hub::Hub;
use crate::writer::Writer;
use qbatch_core::wire::{Purpose, RunId, Version};

/// How often the runs to review are drained.
pub const REVIEW_PERIOD: Duration = Duration::from_millis(200);

/// Reads what [`review`] needs for the run.
pub async fn measure(
    readers: &AnyPool,
    run_id: &RunId,
    stored: &Stored,
) -> anyhow::Result<Measurements> {
    let d = &stored.deployment;
    let evaluated =
        |v: Version| db::deployments::measured(readers, run_id, Some(v), Purpose::Evaluate);
    let baseline = db::deployments::measured(readers, run_id, None, Purpose::Baseline).await?;
    Ok(Measurements {
        challenger: match d.challenger {
            Some(v) => evaluated(v).await?,
            None => Measured::default(),
        },
        champion: match d.champion {
            Some(v) => Some(evaluated(v).await?),
            None => None,
        },
        baseline_runs: baseline.episodes > 0
            || db::deployments::baseline_declared(readers, run_id).await?,
        baseline,
    })
}

/// Reviews one run until it needs nothing more (a verdict may open the next trial at once).
async fn review_run(readers: &AnyPool, writer: &Writer, run_id: &RunId) -> anyhow::Result<()> {
    for _ in 0..4 {
        let mut conn = readers.acquire().await?;
        let Some(stored) = db::deployments::get(&mut conn, run_id).await? else {
            return Ok(());
        };
        drop(conn);
        let measured = measure(readers, run_id, &stored).await?;
        let Some(action) = review(&stored, &measured) else {
            return Ok(());
        };
        if writer
            .deploy(run_id.clone(), Some(stored), action)
            .await?
            .is_none()
        {
            return Ok(()); // the state changed meanwhile; the next review sees it
        }
    }
    Ok(())
}

/// Reviews the runs the hub marks, every [`REVIEW_PERIOD`], until cancelled.
pub async fn run(readers: AnyPool, writer: Writer, hub: Hub, cancel: CancellationToken) {
    let mut tick = tokio::time::interval(REVIEW_PERIOD);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = cancel.cancelled() => return,
            _ = tick.tick() => {}
        }
        for run_id in hub.take_reviews() {
            if let Err(e) = review_run(&readers, &writer, &run_id).await {
                tracing::warn!(error = %e, run = %run_id, "deployment review");
                hub.review(&run_id); // retried at the next tick
            }
        }
    }
}
