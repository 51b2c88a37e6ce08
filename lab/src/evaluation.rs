//! Evaluating a controller on a fixed set of episode starts.

use std::collections::BTreeMap;

use qbatch_core::decisions::HeldDecision;
use qbatch_core::{GreedyPolicy, PolicyDocument, TaskSpec};
use serde::Serialize;

use qbatch_sim::tasks::Task;
use qbatch_sim::tasks::quantised::QuantisedHandCoded;
use qbatch_sim::tasks::runner::{self, EpisodeRun};

/// The start seeds of an evaluation set: `count` starts derived from `seed`, the same for
/// every controller evaluated with that seed.
pub fn start_seeds(seed: u64, count: usize) -> Vec<u64> {
    (0..count as u64)
        .map(|i| seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(i))
        .collect()
}

/// The figures of a controller over an evaluation set.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Evaluation {
    /// Episodes run.
    pub episodes: usize,
    /// Share of successful episodes.
    pub success_rate: f64,
    /// Total cost over total control cycles.
    pub mean_cost_per_cycle: f64,
    /// Mean of each task measure over the episodes.
    pub measures: BTreeMap<&'static str, f64>,
}

impl Evaluation {
    /// The summary of a set of finished episodes.
    pub fn of(runs: &[EpisodeRun]) -> Self {
        let summary = runner::summarise(runs);
        Self {
            episodes: summary.episodes,
            success_rate: summary.success_rate,
            mean_cost_per_cycle: summary.mean_cost_per_cycle,
            measures: summary.values.into_iter().collect(),
        }
    }
}

/// The greedy policy of a saved document, checked against the task's spec with the spec
/// patch it was learned with (`patch`: its network shape and output unit). A policy runs the
/// way it was learned: the document's `decision_cycles` and ensemble size are the spec's
/// unless the patch names them, in which case they must agree.
pub fn policy_from_document(
    task_spec: &TaskSpec,
    patch: Option<&serde_json::Value>,
    doc: &PolicyDocument,
) -> anyhow::Result<GreedyPolicy> {
    let mut spec = match patch {
        Some(patch) => qbatch_sim::tasks::patched_spec(task_spec, patch)?,
        None => task_spec.clone(),
    };
    if patch.is_none_or(|p| p.get("decision_cycles").is_none()) {
        spec.decision_cycles = doc.decision_cycles;
    }
    if patch.is_none_or(|p| p.pointer("/network/ensemble").is_none()) {
        spec.network.ensemble = (doc.ensemble.len() + 1) as u32;
    }
    spec.validate()?;
    doc.verify(&spec, None)?;
    Ok(GreedyPolicy::from_document(doc)?)
}

/// Runs the greedy `policy` (no exploration) from every start seed, deciding as often as it
/// was learned to ([`GreedyPolicy::decision_cycles`]).
pub fn evaluate_policy(
    task: &mut dyn Task,
    policy: &mut GreedyPolicy,
    seeds: &[u64],
) -> Evaluation {
    Evaluation::of(&policy_runs(task, policy, seeds))
}

/// The episodes of [`evaluate_policy`], one per start seed in order (for paired comparisons).
pub fn policy_runs(
    task: &mut dyn Task,
    policy: &mut GreedyPolicy,
    seeds: &[u64],
) -> Vec<EpisodeRun> {
    seeds
        .iter()
        .map(|&s| runner::greedy(task, s, policy, false))
        .collect()
}

/// Runs the hand-coded controller through the learner's action set and decision period from
/// every start seed: at each decision it chooses one of the set's actions
/// ([`QuantisedHandCoded`]: the nearest set-point, on dribble a lookahead that keeps the ball),
/// held for the spec's `decision_cycles` (the baseline the networked agent runs on a
/// simulated robot).
pub fn evaluate_quantised_baseline(task: &mut dyn Task, seeds: &[u64]) -> Evaluation {
    Evaluation::of(&quantised_baseline_runs(task, seeds))
}

/// The episodes of [`evaluate_quantised_baseline`], one per start seed in order.
pub fn quantised_baseline_runs(task: &mut dyn Task, seeds: &[u64]) -> Vec<EpisodeRun> {
    let cycles = task.spec().decision_cycles;
    seeds
        .iter()
        .map(|&s| {
            let mut held = HeldDecision::new(cycles);
            let mut baseline = QuantisedHandCoded::default();
            runner::with_rule(task, s, |task| {
                let action = held.action(|| baseline.choose(task));
                task.action_control(action)
            })
        })
        .collect()
}

/// Runs the task's hand-coded baseline from every start seed.
pub fn evaluate_hand_coded(task: &mut dyn Task, seeds: &[u64]) -> Evaluation {
    Evaluation::of(&hand_coded_runs(task, seeds))
}

/// The episodes of [`evaluate_hand_coded`], one per start seed in order.
pub fn hand_coded_runs(task: &mut dyn Task, seeds: &[u64]) -> Vec<EpisodeRun> {
    seeds
        .iter()
        .map(|&s| runner::hand_coded(task, s, false))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use qbatch_core::FittedQ;
    use qbatch_core::presets::{self, TaskName};
    use qbatch_core::spec::Exploration;
    use qbatch_sim::tasks;
    use qbatch_sim::tasks::runner::{Controller, run_episode};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use serde_json::json;

    fn explore(policy: &mut GreedyPolicy, seed: u64) -> Vec<u32> {
        let mut task = tasks::of(TaskName::Dribble);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut controller = Controller::Policy {
            policy,
            exploration: Exploration::epsilon_greedy(0.0),
            rng: &mut rng,
        };
        run_episode(task.as_mut(), 3, &mut controller, false).actions
    }

    #[test]
    fn a_saved_policy_carries_its_decision_cycles_and_eval_honours_them() {
        let mut spec = presets::dribble();
        spec.decision_cycles = 4;
        let learner = FittedQ::new(&spec, Default::default());
        let network = learner.fresh_network(&mut ChaCha8Rng::seed_from_u64(2));
        let bytes = serde_json::to_vec(&PolicyDocument::from_network(&spec, &network, 3)).unwrap();
        let doc = PolicyDocument::decode(&bytes).unwrap();
        let preset = presets::dribble();
        // No patch: the document's N is used.
        let mut saved = policy_from_document(&preset, None, &doc).unwrap();
        assert_eq!(saved.decision_cycles(), 4);
        let actions = explore(&mut saved, 1);
        for block in actions.chunks(4) {
            assert!(block.iter().all(|&a| a == block[0]), "{actions:?}");
        }
        // The evaluation of the saved policy is the evaluation of the policy as learned ...
        let mut task = tasks::for_evaluation(TaskName::Dribble, true).unwrap();
        let seeds = start_seeds(7, 6);
        let as_saved = evaluate_policy(task.as_mut(), &mut saved, &seeds);
        let mut learned = GreedyPolicy::new(&spec, network.clone(), 3);
        assert_eq!(
            as_saved,
            evaluate_policy(task.as_mut(), &mut learned, &seeds)
        );
        // ... and a patch naming N must agree with the document.
        let patch = json!({"decision_cycles": 4});
        assert!(policy_from_document(&preset, Some(&patch), &doc).is_ok());
        let patch = json!({"decision_cycles": 1});
        let e = policy_from_document(&preset, Some(&patch), &doc).unwrap_err();
        assert!(e.to_string().contains("every 4 cycles"), "{e}");
        let patch = json!({"network": {"output_activation": "sigmoid"}});
        assert!(policy_from_document(&preset, Some(&patch), &doc).is_err());
    }

    /// The figures of `docs/deviations.md` (200 starts of seed 7; `qbatch-lab eval
    /// --controller baseline`), with some slack: the quantised baseline stays near the
    /// continuous controller on every task (on dribble by its lookahead).
    #[test]
    fn the_quantised_baseline_against_the_continuous_controller() {
        let seeds = start_seeds(7, 200);
        // (task, least quantised success, most quantised cost over the continuous one's)
        for (name, success, cost_ratio) in [
            (TaskName::Rotate, 0.95, 1.6),
            (TaskName::Dribble, 0.9, 1.6),
            (TaskName::Pass, 0.7, 1.3),
        ] {
            let mut task = tasks::of(name);
            let continuous = evaluate_hand_coded(task.as_mut(), &seeds);
            let quantised = evaluate_quantised_baseline(task.as_mut(), &seeds);
            assert!(quantised.success_rate >= success, "{name}: {quantised:?}");
            assert!(
                quantised.success_rate <= continuous.success_rate + 0.05,
                "{name}: {quantised:?} {continuous:?}"
            );
            let ratio = quantised.mean_cost_per_cycle / continuous.mean_cost_per_cycle;
            assert!(
                (1.0..=cost_ratio).contains(&ratio),
                "{name}: cost ratio {ratio}"
            );
        }
    }
}
