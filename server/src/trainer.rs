//! The background trainer: one job per run, each a loop around [`Trainer::run_once`].
//!
//! A step looks at the run's counts; once `episodes_per_phase` episodes have been stored since
//! the last phase it loads every stored episode, runs the fitted-Q phase of the run's spec on a
//! blocking thread (the async workers keep answering requests), and has the writer record the
//! iteration's metrics and publish the next policy version in one transaction, then notifies
//! agents and the dashboard. The phase starts from the newest published policy (fresh weights
//! before the first). A phase that diverges, or produces a non-finite weight, publishes nothing:
//! the iteration is recorded as diverged, the run's trainer state says so, and the next phase
//! starts again from the last good (published) weights. Everything a step needs is read from the
//! database, so after a restart training resumes where it stopped.

use std::collections::HashSet;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow};
use qbatch_core::{FitOptions, FittedQ, PolicyDocument};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sqlx::SqlitePool;
use tokio::sync::Semaphore;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;

use crate::db::runs::TrainerState;
use crate::db::{episodes, metrics, policies, runs};
use crate::hub::Hub;
use crate::settings::{Failpoints, TrainerFaultKind};
use crate::writer::{Publication, Writer};
use qbatch_core::wire::MetricEntry;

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

/// A cheap handle to the trainer.
#[derive(Clone)]
pub struct Trainer {
    inner: Arc<Inner>,
}

struct Inner {
    readers: SqlitePool,
    writer: Writer,
    hub: Hub,
    fit_threads: usize,
    fits: Semaphore,
    cancel: CancellationToken,
    tracker: TaskTracker,
    enabled: bool,
    failpoints: Failpoints,
    /// Fits started by this process (the failpoints' `@N` counts these).
    fits_started: AtomicU64,
    // std Mutex: only inserted into, never held across an await.
    jobs: Mutex<HashSet<String>>,
}

/// The RNG seed of one iteration of a run: the run's seed mixed with the iteration, so a
/// restarted phase draws the same numbers.
pub fn iteration_seed(run_seed: u64, iteration: u64) -> u64 {
    run_seed ^ iteration.wrapping_mul(0x9E37_79B9_7F4A_7C15)
}

impl Trainer {
    /// A trainer; `enabled = false` starts no jobs (tests then call [`Trainer::run_once`]);
    /// `failpoints` are the injected faults (test builds only; [`Failpoints::active`]).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        readers: SqlitePool,
        writer: Writer,
        hub: Hub,
        fit_threads: usize,
        max_concurrent_fits: usize,
        cancel: CancellationToken,
        tracker: TaskTracker,
        enabled: bool,
        failpoints: Failpoints,
    ) -> Self {
        Self {
            inner: Arc::new(Inner {
                readers,
                writer,
                hub,
                fit_threads: fit_threads.max(1),
                fits: Semaphore::new(max_concurrent_fits.max(1)),
                cancel,
                tracker,
                enabled,
                failpoints,
                fits_started: AtomicU64::new(0),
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
            .tracker
            .spawn(async move { this.job(run_id).await });
    }

    async fn job(self, run_id: String) {
        let signal = self.inner.hub.trainer_signal(&run_id);
        let cancel = self.inner.cancel.clone();
        loop {
            let wait = match self.run_once(&run_id).await {
                Ok(Step::Waiting { .. }) => None,
                Ok(Step::Published { .. } | Step::Diverged { .. }) => continue,
                Ok(Step::Cancelled) => return,
                Err(e) => {
                    tracing::error!(run = %run_id, error = ?e, "training step failed");
                    let detail = Some(format!("training failed: {e}"));
                    let _ = self
                        .inner
                        .writer
                        .trainer_state(&run_id, TrainerState::Error, detail)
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
                _ = cancel.cancelled() => return,
                _ = signal.notified() => {}
                _ = retry => {}
            }
        }
    }

    /// Trains the run once if enough new episodes are stored; says what it did.
    pub async fn run_once(&self, run_id: &str) -> anyhow::Result<Step> {
        let inner = &self.inner;
        let run = runs::get(&inner.readers, run_id)
            .await?
            .ok_or_else(|| anyhow!("no run {run_id}"))?;
        let pending = run.episode_count - run.trained_episodes.min(run.episode_count);
        let needed = u64::from(run.spec.episodes_per_phase);
        if pending < needed {
            return Ok(Step::Waiting { pending, needed });
        }
        let _permit = tokio::select! {
            p = inner.fits.acquire() => p.context("fit permits closed")?,
            _ = inner.cancel.cancelled() => return Ok(Step::Cancelled),
        };
        inner
            .writer
            .trainer_state(run_id, TrainerState::Training, None)
            .await
            .map_err(|e| anyhow!("{e}"))?;

        // ---- inputs: every stored episode, the last good policy, what it measured -----------
        let upto = run.episode_count;
        let spec = run.spec.clone();
        let loaded = Instant::now();
        let stored = episodes::load_for_training(&inner.readers, &spec, run_id, upto).await?;
        tracing::debug!(run = %run_id, episodes = stored.len(), ms = loaded.elapsed().as_millis() as u64, "episodes loaded");
        let latest = policies::get(&inner.readers, run_id, None).await?;
        let start = latest
            .as_ref()
            .map(|p| PolicyDocument::decode(p.document.as_bytes()))
            .transpose()
            .context("the stored newest policy does not decode")?;
        let previous_version = latest.as_ref().map(|p| p.version);
        let iteration = metrics::count(&inner.readers, run_id).await? + 1;
        let measured = episodes::collected_with(
            &inner.readers,
            run_id,
            run.trained_episodes,
            upto,
            previous_version,
        )
        .await?;

        // ---- the phase, off the async threads ------------------------------------------------
        let fit_number = inner.fits_started.fetch_add(1, Ordering::SeqCst) + 1;
        let fault = inner
            .failpoints
            .trainer_fault()
            .filter(|f| f.fires_at(fit_number))
            .map(|f| f.kind);
        if let Some(kind) = fault {
            tracing::warn!(run = %run_id, fit = fit_number, ?kind, "failpoint: injecting a trainer fault");
        }
        let threads = inner.fit_threads;
        let cancel = inner.cancel.clone();
        let seed = iteration_seed(run.seed, iteration);
        let mut phase_spec = spec.clone();
        poison_spec(&mut phase_spec, fault);
        let began = Instant::now();
        let outcome = tokio::task::spawn_blocking(move || {
            let mut learner = FittedQ::new(&phase_spec, FitOptions { threads });
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut start = match start {
                Some(doc) => doc.q_function(),
                None => learner.fresh_network(&mut rng),
            };
            poison_start(&mut start, fault);
            learner.run_phase(&stored, &start, &mut rng, &|| cancel.is_cancelled())
        })
        .await
        .context("the fit panicked")?;
        let fit_seconds = began.elapsed().as_secs_f64();
        if outcome.cancelled {
            let _ = inner
                .writer
                .trainer_state(run_id, TrainerState::Idle, None)
                .await;
            return Ok(Step::Cancelled);
        }
        let mut network = outcome.network;
        if fault == Some(TrainerFaultKind::NanWeight)
            && let Some(w) = network.params_mut().next().and_then(|p| p.first_mut())
        {
            *w = f32::NAN;
        }

        // ---- publish, unless anything is non-finite ------------------------------------------
        let version = previous_version.unwrap_or(0) + 1;
        let document = (!outcome.diverged && network.is_finite())
            .then(|| PolicyDocument::from_network(&spec, &network, version))
            .filter(|d| d.check().is_ok());
        let fit_loss = outcome
            .loops
            .last()
            .map(|l| f64::from(l.fit_mse))
            .filter(|l| l.is_finite());
        let diverged = document.is_none();
        let metric = MetricEntry {
            iteration,
            policy_version: if diverged {
                previous_version
            } else {
                Some(version)
            },
            episodes: upto,
            transitions: outcome.transitions as u64,
            mean_cost_per_cycle: measured.mean_cost_per_cycle(),
            success_rate: measured.success_rate(),
            fit_loss,
            fit_seconds,
            diverged,
            time: String::new(),
        };
        let policy = match &document {
            Some(doc) => Some((doc.content_hash.clone(), serde_json::to_string(doc)?)),
            None => None,
        };
        let detail = diverged.then(|| {
            format!(
                "iteration {iteration} diverged; kept {}",
                previous_version.map_or("no policy".into(), |v| format!("version {v}"))
            )
        });
        if diverged {
            tracing::warn!(run = %run_id, iteration, "fit diverged; nothing published");
        }
        if let Some(delay) = inner.failpoints.trainer_publish_delay {
            tracing::warn!(run = %run_id, iteration, ms = delay.as_millis() as u64, "failpoint: waiting before the publish commit");
            tokio::select! {
                _ = tokio::time::sleep(delay) => {}
                _ = inner.cancel.cancelled() => {
                    let _ = inner.writer.trainer_state(run_id, TrainerState::Idle, None).await;
                    return Ok(Step::Cancelled);
                }
            }
        }
        inner
            .writer
            .publish(Publication {
                run_id: run_id.to_string(),
                metric,
                policy,
                trained_episodes: upto,
                trainer_state: if diverged {
                    TrainerState::Error
                } else {
                    TrainerState::Idle
                },
                trainer_detail: detail,
            })
            .await
            .map_err(|e| anyhow!("recording iteration {iteration}: {e}"))?;
        if diverged {
            Ok(Step::Diverged { iteration })
        } else {
            tracing::info!(run = %run_id, iteration, version, fit_seconds, "policy published");
            Ok(Step::Published { iteration, version })
        }
    }
}

/// `trainer-nan-loss`: the phase's discount γ is NaN, so every training target and the fit's
/// loss are NaN and the fit's own loss check stops it (a NaN weight in the starting network
/// does not do it with fresh fits: the targets stay finite, as `f32::min` in the target rules
/// passes over NaN).
fn poison_spec(spec: &mut qbatch_core::TaskSpec, fault: Option<TrainerFaultKind>) {
    if fault == Some(TrainerFaultKind::NanLoss) {
        spec.gamma = f32::NAN;
    }
}

/// `trainer-inf-gradient`: +∞ on the first output-layer weight of every network of the phase's
/// starting Q-function, so the output saturates (the loss stays finite) and the
/// back-propagated gradient is not finite; the fit's own gradient check stops it. Reaches the
/// fit only with warm starts.
fn poison_start(start: &mut qbatch_core::QFunction, fault: Option<TrainerFaultKind>) {
    let sizes = start.first().sizes().to_vec();
    match fault {
        Some(TrainerFaultKind::InfGradient) => {
            // Every member, so whichever one a warm fit continues from carries it.
            let output = qbatch_core::mlp::layer_shapes(&sizes)
                .last()
                .map(|s| s.weights);
            for params in start.params_mut() {
                if let Some(w) = output.and_then(|i| params.get_mut(i)) {
                    *w = f32::INFINITY;
                }
            }
        }
        Some(TrainerFaultKind::NanWeight | TrainerFaultKind::NanLoss) | None => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use qbatch_core::Episode;
    use qbatch_core::spec::FitStart;

    /// A phase of the rotation task on a few random episodes, from a poisoned start network.
    fn phase(fault: Option<TrainerFaultKind>, fit_start: FitStart) -> qbatch_core::PhaseOutcome {
        let mut spec = qbatch_core::presets::rotate();
        spec.loops = 2;
        spec.epochs = 5;
        spec.fit_start = fit_start;
        poison_spec(&mut spec, fault);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let episodes: Vec<Episode> = (0..4)
            .map(|k| {
                let states: Vec<Vec<f32>> = (0..=10)
                    .map(|i| {
                        vec![
                            (i as f32 * 0.2 + k as f32 * 0.1) % 3.0,
                            0.5 - i as f32 * 0.1,
                        ]
                    })
                    .collect();
                Episode::new(&spec, states.into(), vec![1; 10], vec![0.01; 10], false).unwrap()
            })
            .collect();
        let mut learner = FittedQ::new(&spec, FitOptions { threads: 1 });
        let mut start = learner.fresh_network(&mut rng);
        poison_start(&mut start, fault);
        learner.run_phase(&episodes, &start, &mut rng, &|| false)
    }

    #[test]
    fn the_start_network_faults_trip_the_fits_own_divergence_checks() {
        for fit_start in [FitStart::Fresh, FitStart::Warm] {
            let healthy = phase(None, fit_start);
            assert!(
                !healthy.diverged && healthy.network.is_finite(),
                "{fit_start:?}"
            );
            let nan_loss = phase(Some(TrainerFaultKind::NanLoss), fit_start);
            assert!(
                nan_loss.diverged,
                "a NaN loss stops the fit ({fit_start:?})"
            );
        }
        let inf = phase(Some(TrainerFaultKind::InfGradient), FitStart::Warm);
        assert!(
            inf.diverged,
            "an infinite output weight gives a non-finite gradient"
        );
        assert!(inf.loops.is_empty(), "the first fit already diverged");
    }
}
