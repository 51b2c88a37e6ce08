//! The synthetic data the workloads run on, deterministic given a seed.

use anyhow::Context;
use qbatch_core::{Episode, TaskSpec, presets};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A supervised pattern set as the peer scripts build it: inputs and targets uniform in [0, 1].
pub struct PatternSet {
    /// Inputs, row-major (`len × dim`).
    pub inputs: Vec<f32>,
    /// One target per pattern.
    pub targets: Vec<f32>,
}

/// `len` random patterns of `dim` inputs.
pub fn patterns(len: usize, dim: usize, seed: u64) -> PatternSet {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    PatternSet {
        inputs: (0..len * dim).map(|_| rng.random::<f32>()).collect(),
        targets: (0..len).map(|_| rng.random::<f32>()).collect(),
    }
}

/// The dribble preset deciding every cycle, as the synthetic episodes do (a random action per
/// cycle): the paper's setting, and the workload every recorded figure was measured on.
pub fn dribble_spec() -> TaskSpec {
    TaskSpec {
        decision_cycles: 1,
        ..presets::dribble()
    }
}

/// [`dribble_spec`] (8-20-20-1, linear output, γ = 0.99) with `actions` actions: the preset's
/// six, or as many distinct ⟨vx, vy, ω⟩ triples spread over the same ranges.
pub fn spec_with_actions(actions: usize) -> anyhow::Result<TaskSpec> {
    let mut spec = dribble_spec();
    if actions != spec.actions.len() {
        spec.actions = (0..actions)
            .map(|a| {
                let f = a as f32 / actions.max(2).saturating_sub(1) as f32;
                vec![1.5 * f, 2.5 - 1.5 * f, 3.0 * f]
            })
            .collect();
    }
    spec.validate().context("the benchmark's task spec")?;
    Ok(spec)
}

/// `count` episodes with `transitions` transitions in all (spread as evenly as possible), states
/// uniform inside the spec's bounds, random actions, small costs; every fourth episode ends
/// in a terminal failure with cost 1.
pub fn episodes(
    spec: &TaskSpec,
    transitions: usize,
    count: usize,
    seed: u64,
) -> anyhow::Result<Vec<Episode>> {
    anyhow::ensure!(count >= 1, "at least one episode, got {count}");
    anyhow::ensure!(
        transitions >= count,
        "at least one transition per episode: {transitions} transitions in {count} episodes"
    );
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let dim = spec.state_dim();
    (0..count)
        .map(|e| {
            let steps = transitions / count + usize::from(e < transitions % count);
            let states: Vec<f32> = (0..(steps + 1) * dim)
                .map(|k| {
                    let b = spec.state_bounds[k % dim];
                    rng.random_range(b.low..=b.high)
                })
                .collect();
            let actions = (0..steps)
                .map(|_| rng.random_range(0..spec.actions.len() as u32))
                .collect();
            let terminal = e % 4 == 3;
            let mut costs: Vec<f32> = (0..steps).map(|_| rng.random_range(0.0..0.01)).collect();
            if terminal {
                costs[steps - 1] = 1.0;
            }
            Episode::from_flat(spec, states, actions, costs, terminal)
                .with_context(|| format!("synthetic episode {e}"))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episodes_hold_exactly_the_requested_transitions() {
        let spec = spec_with_actions(6).unwrap();
        let eps = episodes(&spec, 1003, 10, 1).unwrap();
        assert_eq!(eps.len(), 10);
        assert_eq!(eps.iter().map(Episode::len).sum::<usize>(), 1003);
    }

    #[test]
    fn fewer_transitions_than_episodes_is_an_error() {
        let spec = spec_with_actions(6).unwrap();
        let err = episodes(&spec, 3, 10, 1).err().unwrap();
        assert!(err.to_string().contains("at least one transition"), "{err}");
    }

    #[test]
    fn another_action_count_gives_a_valid_spec() {
        assert_eq!(spec_with_actions(9).unwrap().actions.len(), 9);
    }
}
