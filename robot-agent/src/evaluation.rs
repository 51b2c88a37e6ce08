//! Evaluating a controller on a fixed set of episode starts.

use std::collections::BTreeMap;

use qbatch_core::GreedyPolicy;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::rollout::{Controller, Rollout, run_episode};
use crate::tasks::Task;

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
    /// The summary of a set of rollouts.
    pub fn of(rollouts: &[Rollout]) -> Self {
        let n = rollouts.len().max(1) as f64;
        let cycles: usize = rollouts.iter().map(Rollout::cycles).sum();
        let cost: f64 = rollouts.iter().map(Rollout::total_cost).sum();
        let mut sums: BTreeMap<&'static str, f64> = BTreeMap::new();
        for r in rollouts {
            for &(name, value) in &r.measures.values {
                *sums.entry(name).or_default() += value;
            }
        }
        Self {
            episodes: rollouts.len(),
            success_rate: rollouts.iter().filter(|r| r.measures.success).count() as f64 / n,
            mean_cost_per_cycle: cost / cycles.max(1) as f64,
            measures: sums.into_iter().map(|(k, v)| (k, v / n)).collect(),
        }
    }
}

/// Runs the greedy `policy` (no exploration) from every start seed.
pub fn evaluate_policy(
    task: &mut dyn Task,
    policy: &mut GreedyPolicy,
    seeds: &[u64],
) -> Evaluation {
    let mut unused = ChaCha8Rng::seed_from_u64(0);
    let rollouts: Vec<Rollout> = seeds
        .iter()
        .map(|&s| {
            let mut controller = Controller::Policy {
                policy,
                epsilon: 0.0,
                rng: &mut unused,
            };
            run_episode(task, s, &mut controller, false)
        })
        .collect();
    Evaluation::of(&rollouts)
}

/// Runs the task's hand-coded baseline from every start seed.
pub fn evaluate_hand_coded(task: &mut dyn Task, seeds: &[u64]) -> Evaluation {
    let rollouts: Vec<Rollout> = seeds
        .iter()
        .map(|&s| run_episode::<ChaCha8Rng>(task, s, &mut Controller::HandCoded, false))
        .collect();
    Evaluation::of(&rollouts)
}
