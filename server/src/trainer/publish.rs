//! The last stage of a phase: what the writer commits in one transaction, the iteration's
//! metrics and, unless anything is non-finite, the next policy version.

use qbatch_core::wire::{MetricEntry, Version};
use qbatch_core::{PhaseOutcome, PolicyDocument, TaskSpec};

use super::batch::Iteration;
use super::fit::Fitted;
use crate::db::runs::TrainerState;
use crate::writer::Publication;

/// The publication of a phase's result. A diverged phase, or one whose network or document
/// is not finite, publishes no policy: the iteration is recorded as diverged, the trainer
/// state says so, and the next phase starts again from the last published version.
pub fn publication(it: &Iteration, fitted: &Fitted) -> anyhow::Result<Publication> {
    let outcome = &fitted.outcome;
    let version = it.previous_version.map_or(0, Version::get) + 1;
    let document = document(&it.spec, outcome, version);
    let diverged = document.is_none();
    let metric = MetricEntry {
        iteration: it.number,
        policy_version: if diverged {
            it.previous_version
        } else {
            Some(Version::new(version))
        },
        episodes: it.upto,
        transitions: outcome.transitions as u64,
        mean_cost_per_cycle: it.measured.mean_cost_per_cycle(),
        success_rate: it.measured.success_rate(),
        fit_loss: fit_loss(outcome),
        fit_seconds: fitted.seconds,
        diverged,
        time: String::new(),
    };
    let policy = match &document {
        Some(doc) => Some((doc.content_hash.clone(), serde_json::to_string(doc)?)),
        None => None,
    };
    Ok(Publication {
        run_id: it.run_id.clone(),
        metric,
        policy,
        kernel: Some(fitted.kernel),
        trained_episodes: it.upto,
        trainer_state: if diverged {
            TrainerState::Error
        } else {
            TrainerState::Idle
        },
        trainer_detail: diverged.then(|| {
            format!(
                "iteration {} diverged; kept {}",
                it.number,
                it.previous_version
                    .map_or("no policy".into(), |v| format!("version {v}"))
            )
        }),
        lease: None,
    })
}

/// A phase's fit loss: its last loop's fit error, if finite.
pub fn fit_loss(outcome: &PhaseOutcome) -> Option<f64> {
    outcome
        .loops
        .last()
        .map(|l| f64::from(l.fit_mse))
        .filter(|l| l.is_finite())
}

/// The policy document a phase publishes as `version`: none when the phase diverged or its
/// network (or document) is not finite.
pub fn document(spec: &TaskSpec, outcome: &PhaseOutcome, version: u64) -> Option<PolicyDocument> {
    (!outcome.diverged && outcome.network.is_finite())
        .then(|| PolicyDocument::from_network(spec, &outcome.network, version))
        .filter(|d| d.check().is_ok())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::db::episodes::Collected;
    use crate::db::metrics::FitKernel;
    use qbatch_core::{FitOptions, FittedQ, PhaseOutcome, presets};
    use rand::SeedableRng;

    fn fitted(finite: bool, diverged: bool) -> (Iteration, Fitted) {
        let spec = presets::rotate();
        let learner = FittedQ::new(&spec, FitOptions { threads: 1 });
        let mut network = learner.fresh_network(&mut rand_chacha::ChaCha8Rng::seed_from_u64(1));
        if !finite {
            network.params_mut().next().unwrap()[0] = f32::NAN;
        }
        let iteration = Iteration {
            run_id: "run".into(),
            spec,
            number: 4,
            upto: 12,
            previous_version: Some(Version::new(3)),
            measured: Collected {
                episodes: 2,
                steps: 10,
                cost_sum: 1.0,
                reported: 2,
                succeeded: 1,
            },
        };
        let outcome = PhaseOutcome {
            network,
            loops: Vec::new(),
            diverged,
            cancelled: false,
            transitions: 300,
            patterns: 300,
        };
        (
            iteration,
            Fitted {
                outcome,
                kernel: FitKernel {
                    threads: 1,
                    isa: qbatch_core::kernel::Isa::Portable,
                },
                seconds: 0.5,
            },
        )
    }

    #[test]
    fn a_good_phase_publishes_the_next_version_with_the_iterations_figures() {
        let (it, f) = fitted(true, false);
        let p = publication(&it, &f).unwrap();
        assert_eq!(p.metric.policy_version, Some(Version::new(4)));
        assert_eq!(p.metric.iteration, 4);
        assert_eq!(p.metric.episodes, 12);
        assert_eq!(p.metric.mean_cost_per_cycle, Some(0.1));
        assert_eq!(p.metric.success_rate, Some(0.5));
        assert!(!p.metric.diverged);
        assert_eq!(p.trainer_state, TrainerState::Idle);
        assert_eq!(p.kernel, Some(f.kernel), "the kernel is recorded");
        let (hash, text) = p.policy.expect("a document");
        let doc = PolicyDocument::decode(text.as_bytes()).unwrap();
        assert_eq!((doc.version, doc.content_hash), (4, hash));
    }

    #[test]
    fn a_diverged_or_non_finite_phase_publishes_nothing_and_keeps_the_last_version() {
        for (finite, diverged) in [(true, true), (false, false)] {
            let (it, f) = fitted(finite, diverged);
            let p = publication(&it, &f).unwrap();
            assert!(p.policy.is_none());
            assert!(p.metric.diverged);
            assert_eq!(p.metric.policy_version, Some(Version::new(3)));
            assert_eq!(p.trainer_state, TrainerState::Error);
            assert_eq!(
                p.trainer_detail.as_deref(),
                Some("iteration 4 diverged; kept version 3")
            );
        }
    }
}
