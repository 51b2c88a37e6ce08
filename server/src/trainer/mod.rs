//! The background trainer: one job per run, each a loop around [`Trainer::run_once`].
//!
//! A step looks at the run's counts; once `episodes_per_phase` episodes have been stored since
//! the last phase it runs a phase in three stages:
//! - [`batch`]: everything the phase reads (the stored episodes, the newest policy, the
//!   iteration count, what that policy's episodes measured), in one read transaction;
//! - [`fit`]: folds the episodes into learner steps and runs the fitted-Q phase of the run's
//!   spec on a blocking thread, from the newest published policy (fresh weights before the
//!   first);
//! - [`publish`]: the iteration's metrics and the next policy version, which the writer
//!   commits in one transaction before the agents and the dashboard are notified.
//!
//! A phase that diverges, or produces a non-finite weight, publishes nothing: the iteration is
//! recorded as diverged, the run's trainer state says so, and the next phase starts again from
//! the last good (published) weights. Everything a step needs is read from the database, so
//! after a restart training resumes where it stopped. Injected faults (test builds) sit behind
//! one hook, [`faults::TrainerFaults`].

pub mod batch;
pub mod faults;
pub mod fit;
pub mod publish;

use std::collections::HashSet;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow};
use tokio::sync::Semaphore;

use crate::db::runs::{self, TrainerState};
use crate::settings::{Failpoints, Settings};
use crate::state::Handles;
use crate::telemetry::PhaseOutcome;
pub use batch::{Batch, fold};
use faults::TrainerFaults;

/// What one [`Trainer::run_once`] did.
#[derive(Debug, Clone, PartialEq)]
pub enum Step {
    /// Not enough new episodes yet.
    Waiting {
        /// Episodes stored since the last phase.
        pending: u64,
        /// Episodes a phase needs.
        needed: u64,
    },
    /// A phase ran and published a version.
    Published {
        /// The iteration recorded.
        iteration: u64,
        /// The version published.
        version: u64,
    },
    /// A phase diverged; nothing was published.
    Diverged {
        /// The iteration recorded.
        iteration: u64,
    },
    /// The server is shutting down; the phase was abandoned and will run again after a restart.
    Cancelled,
}

/// How the trainer runs.
#[derive(Debug, Clone, Copy)]
pub struct TrainerConfig {
    /// Kernel threads per fit.
    pub fit_threads: usize,
    /// Fits running at once, over all runs.
    pub max_concurrent_fits: usize,
    /// `false` starts no jobs (tests then call [`Trainer::run_once`]).
    pub enabled: bool,
    /// Injected faults (test builds only; [`Failpoints::active`]).
    pub failpoints: Failpoints,
}

impl From<&Settings> for TrainerConfig {
    fn from(s: &Settings) -> Self {
        Self {
            fit_threads: s.fit_threads,
            max_concurrent_fits: s.max_concurrent_fits,
            enabled: s.trainer_enabled,
            failpoints: s.failpoints.active(),
        }
    }
}

/// A cheap handle to the trainer.
#[derive(Clone)]
pub struct Trainer {
    inner: Arc<Inner>,
}

struct Inner {
    handles: Handles,
    fit_threads: usize,
    fits: Semaphore,
    enabled: bool,
    faults: TrainerFaults,
    // std Mutex: only inserted into, never held across an await.
    jobs: Mutex<HashSet<String>>,
}

impl Trainer {
    /// A trainer over the server's shared handles.
    pub fn new(handles: Handles, config: TrainerConfig) -> Self {
        Self {
            inner: Arc::new(Inner {
                handles,
                fit_threads: config.fit_threads.max(1),
                fits: Semaphore::new(config.max_concurrent_fits.max(1)),
                enabled: config.enabled,
                faults: TrainerFaults::new(config.failpoints),
                jobs: Mutex::new(HashSet::new()),
            }),
        }
    }

    /// Starts the run's job unless it runs already (or the trainer is disabled).
    pub fn start_job(&self, run_id: &str) {
        if !self.inner.enabled {
            return;
        }
        let mut jobs = self.inner.jobs.lock().unwrap_or_else(|p| p.into_inner());
        if !jobs.insert(run_id.to_string()) {
            return;
        }
        let this = self.clone();
        let run_id = run_id.to_string();
        self.inner
            .handles
            .tracker
            .spawn(async move { this.job(run_id).await });
    }

    /// The run's job on this instance, which holds the run while it runs.
    async fn job(self, run_id: String) {
        let telemetry = self.inner.handles.telemetry.clone();
        telemetry.run_held(&run_id, true);
        self.train(&run_id).await;
        telemetry.run_held(&run_id, false);
    }

    async fn train(&self, run_id: &str) {
        let h = &self.inner.handles;
        let signal = h.hub.trainer_signal(run_id);
        loop {
            let wait = match self.run_once(run_id).await {
                Ok(Step::Waiting { .. }) => None,
                Ok(Step::Published { .. } | Step::Diverged { .. }) => continue,
                Ok(Step::Cancelled) => return,
                Err(e) => {
                    tracing::error!(run = %run_id, error = ?e, "training step failed");
                    h.telemetry.trainer_error();
                    let detail = Some(format!("training failed: {e}"));
                    let _ = h
                        .writer
                        .trainer_state(run_id, TrainerState::Error, detail)
                        .await;
                    Some(Duration::from_secs(5))
                }
            };
            let retry = async {
                match wait {
                    Some(d) => tokio::time::sleep(d).await,
                    None => std::future::pending().await,
                }
            };
            tokio::select! {
                _ = h.cancel.cancelled() => return,
                _ = signal.notified() => {}
                _ = retry => {}
            }
        }
    }

    /// Trains the run once if enough new episodes are stored; says what it did.
    pub async fn run_once(&self, run_id: &str) -> anyhow::Result<Step> {
        let inner = &self.inner;
        let h = &inner.handles;
        let run = runs::get(&h.readers, run_id)
            .await?
            .ok_or_else(|| anyhow!("no run {run_id}"))?;
        let pending = run.episode_count - run.trained_episodes.min(run.episode_count);
        let needed = u64::from(run.spec.episodes_per_phase);
        if pending < needed {
            return Ok(Step::Waiting { pending, needed });
        }
        let _permit = tokio::select! {
            p = inner.fits.acquire() => p.context("fit permits closed")?,
            _ = h.cancel.cancelled() => return Ok(Step::Cancelled),
        };
        let started = Instant::now();
        h.writer
            .trainer_state(run_id, TrainerState::Training, None)
            .await
            .map_err(|e| anyhow!("{e}"))?;

        let Batch { input, iteration } = Batch::load(&h.readers, run_id)
            .await
            .with_context(|| format!("loading the batch of run {run_id}"))?;
        tracing::debug!(run = %run_id, episodes = input.recorded.len(), "batch loaded");
        let fault = inner.faults.next_fit(run_id);
        let fitted = fit::fit(input, fault, inner.fit_threads, h.cancel.clone()).await?;
        if fitted.outcome.cancelled
            || !inner
                .faults
                .before_publish(run_id, iteration.number, &h.cancel)
                .await
        {
            let _ = h
                .writer
                .trainer_state(run_id, TrainerState::Idle, None)
                .await;
            return Ok(Step::Cancelled);
        }

        let publication = publish::publication(&iteration, &fitted)?;
        // The version, when the publication holds a policy (a diverged one keeps the last).
        let published = publication
            .policy
            .as_ref()
            .and(publication.metric.policy_version);
        h.writer
            .publish(publication)
            .await
            .map_err(|e| anyhow!("recording iteration {}: {e}", iteration.number))?;
        let iteration = iteration.number;
        let outcome = match published {
            Some(_) => PhaseOutcome::Published,
            None => PhaseOutcome::Diverged,
        };
        h.telemetry.phase(started.elapsed(), outcome);
        match published {
            Some(version) => {
                tracing::info!(run = %run_id, iteration, version, fit_seconds = fitted.seconds, "policy published");
                Ok(Step::Published { iteration, version })
            }
            None => {
                tracing::warn!(run = %run_id, iteration, "fit diverged; nothing published");
                Ok(Step::Diverged { iteration })
            }
        }
    }
}
