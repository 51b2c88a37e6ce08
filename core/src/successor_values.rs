//! The training targets of a phase: `V(s') = min_b Q̂(s', b)` for every stored successor state,
//! then the update rule per episode.
//!
//! The successor states never change within a phase, so they are scaled and packed once
//! ([`SuccessorValues::new`]); each loop then costs one batched pass of
//! [`TrainKernel::min_over_actions`] (the state's part of the first layer shared by all
//! actions) and one sweep of [`episode_targets`] per episode. Nothing is allocated per loop.
//! An ensemble's `V(s')` is the least *mean* Q̂ over the actions: one pass per member and
//! action, summed per action, then the minimum.

use crate::episode::Episode;
use crate::kernel::{PackedPatterns, TrainKernel};
use crate::q_function::QFunction;
use crate::scaling::InputScaling;
use crate::spec::TaskSpec;
use crate::targets::{UpdateRule, episode_targets};

/// The packed successor states of a set of episodes and the buffers to turn them into targets.
#[derive(Clone, Debug)]
pub struct SuccessorValues {
    /// `s_1 .. s_T` of every episode (without `s_T` when terminal), scaled and packed.
    states: PackedPatterns,
    /// Every action's scaled input features, row after row.
    actions: Vec<f32>,
    /// `V(s')` per packed state.
    values: Vec<f32>,
    /// An ensemble's per-action sums of Q̂ over the members, `actions × states` (empty until needed).
    sums: Vec<f32>,
    /// The members evaluated by the last loop: their parameters and their Q̂ per action and
    /// packed state (`actions × states`). The states never change within a phase and a rolling
    /// ensemble replaces one member a loop, so the others' values are reused, not recomputed.
    evaluated: Vec<(Vec<f32>, Vec<f32>)>,
    /// One episode's `V(s_{j+1})`, with 0 for a terminal last state.
    next: Vec<f32>,
    /// Stored transitions.
    transitions: usize,
}

impl SuccessorValues {
    /// Packs the successor states of `episodes` for `spec`, scaled with `scaling`.
    pub fn new(spec: &TaskSpec, scaling: &InputScaling, episodes: &[Episode]) -> Self {
        let state_dim = spec.state_dim();
        let mut inputs = Vec::new();
        let mut longest = 0;
        for episode in episodes {
            longest = longest.max(episode.len());
            let last = if episode.terminal() {
                episode.len() - 1
            } else {
                episode.len()
            };
            for j in 1..=last {
                for (k, x) in episode.state(j).iter().enumerate() {
                    inputs.push((x - scaling.offset[k]) * scaling.scale[k]);
                }
            }
        }
        let count = inputs.len() / state_dim.max(1);
        let mut actions = Vec::with_capacity(spec.actions.len() * spec.action_dim());
        for features in &spec.actions {
            for (f, x) in features.iter().enumerate() {
                let k = state_dim + f;
                actions.push((x - scaling.offset[k]) * scaling.scale[k]);
            }
        }
        Self {
            states: PackedPatterns::new(state_dim, &inputs, &vec![0.0; count]),
            actions,
            values: vec![0.0; count],
            sums: Vec::new(),
            evaluated: Vec::new(),
            next: Vec::with_capacity(longest),
            transitions: episodes.iter().map(Episode::len).sum(),
        }
    }

    /// The number of successor states whose value a loop evaluates.
    pub fn states(&self) -> usize {
        self.states.len()
    }

    /// The stored transitions (one target each).
    pub fn transitions(&self) -> usize {
        self.transitions
    }

    /// Evaluates `V(s')` with `q` and writes one target per transition to `out`, episode
    /// after episode. `episodes` must be the ones given to [`SuccessorValues::new`].
    pub fn targets(
        &mut self,
        kernel: &mut TrainKernel,
        q: &QFunction,
        rule: UpdateRule,
        gamma: f32,
        episodes: &[Episode],
        out: &mut [f32],
    ) {
        assert_eq!(out.len(), self.transitions, "one target per transition");
        if q.len() == 1 {
            kernel.min_over_actions(
                q.first().params(),
                &self.states,
                &self.actions,
                &mut self.values,
            );
        } else {
            self.ensemble_values(kernel, q);
        }
        let mut state = 0;
        let mut offset = 0;
        for episode in episodes {
            let t = episode.len();
            let evaluated = if episode.terminal() { t - 1 } else { t };
            self.next.clear();
            self.next
                .extend_from_slice(&self.values[state..state + evaluated]);
            state += evaluated;
            if episode.terminal() {
                self.next.push(0.0);
            }
            episode_targets(
                rule,
                gamma,
                episode.costs(),
                &self.next,
                episode.terminal(),
                &mut out[offset..offset + t],
            );
            offset += t;
        }
    }
}

impl SuccessorValues {
    /// `V(s') = min_b mean_m Q̂_m(s', b)`: each member's Q̂ of one action at a time (the
    /// kernel's minimum over a single action is that action's value; a member the last loop
    /// evaluated keeps its values), summed per action in member order, then the least sum
    /// divided by the number of members.
    fn ensemble_values(&mut self, kernel: &mut TrainKernel, q: &QFunction) {
        let count = self.values.len();
        let features = kernel.input_dim() - self.states.dim();
        let action_count = self.actions.len() / features;
        self.sums.clear();
        self.sums.resize(action_count * count, 0.0);
        let mut evaluated = Vec::with_capacity(q.len());
        for member in q.members() {
            let known = self
                .evaluated
                .iter()
                .position(|(p, _)| p == member.params());
            let values = match known {
                Some(i) => self.evaluated.swap_remove(i),
                None => {
                    let mut values = vec![0.0; action_count * count];
                    for (action, out) in self
                        .actions
                        .chunks_exact(features)
                        .zip(values.chunks_exact_mut(count))
                    {
                        kernel.min_over_actions(member.params(), &self.states, action, out);
                    }
                    (member.params().to_vec(), values)
                }
            };
            for (sum, v) in self.sums.iter_mut().zip(&values.1) {
                *sum += v;
            }
            evaluated.push(values);
        }
        self.evaluated = evaluated;
        let members = q.len() as f32;
        for (i, value) in self.values.iter_mut().enumerate() {
            // A NaN is kept, not skipped as `f32::min` would: a broken member must show up
            // in the targets, where the fit's divergence check catches it.
            let least = (0..action_count).map(|a| self.sums[a * count + i]).fold(
                f32::INFINITY,
                |least, q| {
                    if q.is_nan() || least.is_nan() {
                        f32::NAN
                    } else {
                        least.min(q)
                    }
                },
            );
            *value = least / members;
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::mlp::Mlp;
    use crate::presets;
    use rand::{Rng, SeedableRng};

    fn episodes(spec: &TaskSpec, rng: &mut impl Rng) -> Vec<Episode> {
        (0..13)
            .map(|e| {
                let steps = 1 + e * 7 % 40;
                let dim = spec.state_dim();
                let states = (0..(steps + 1) * dim)
                    .map(|k| {
                        let b = spec.state_bounds[k % dim];
                        rng.random_range(b.low..=b.high)
                    })
                    .collect();
                let actions = (0..steps)
                    .map(|_| rng.random_range(0..spec.actions.len() as u32))
                    .collect();
                let costs = (0..steps).map(|_| rng.random_range(0.0..0.02)).collect();
                Episode::from_flat(spec, states, actions, costs, e % 3 == 0).unwrap()
            })
            .collect()
    }

    /// The straightforward version: every (successor state, action) through
    /// [`QFunction::output`] (the members' mean) one at a time, the minimum, then
    /// [`episode_targets`] with discount `gamma`.
    pub(crate) fn reference_targets(
        spec: &TaskSpec,
        network: &QFunction,
        rule: UpdateRule,
        gamma: f32,
        episodes: &[Episode],
    ) -> Vec<f32> {
        let scaling = spec.input_scaling();
        let mut row = vec![0.0; spec.input_dim()];
        let mut all = Vec::new();
        for episode in episodes {
            let t = episode.len();
            let next: Vec<f32> = (1..=t)
                .map(|j| {
                    if j == t && episode.terminal() {
                        return 0.0;
                    }
                    spec.actions
                        .iter()
                        .map(|a| {
                            scaling.write(episode.state(j), a, &mut row);
                            network.output(&row)
                        })
                        .fold(f32::INFINITY, f32::min)
                })
                .collect();
            let mut out = vec![0.0; t];
            episode_targets(
                rule,
                gamma,
                episode.costs(),
                &next,
                episode.terminal(),
                &mut out,
            );
            all.extend(out);
        }
        all
    }

    #[test]
    fn fast_targets_match_the_one_at_a_time_reference() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(21);
        for spec in [presets::dribble(), presets::rotate(), presets::pass()] {
            let eps = episodes(&spec, &mut rng);
            let scaling = spec.input_scaling();
            let mut draw = || {
                Mlp::random(
                    spec.layer_sizes(),
                    spec.network.activations(),
                    1.0,
                    &mut rng,
                )
            };
            let single = QFunction::from(draw());
            let ensemble = QFunction::new(vec![draw(), draw(), draw()]).unwrap();
            for (network, threads) in [(&single, 1), (&single, 2), (&ensemble, 1), (&ensemble, 2)] {
                for isa in crate::kernel::Isa::supported() {
                    let mut kernel =
                        TrainKernel::new(&spec.layer_sizes(), &spec.network.activations(), threads)
                            .with_isa(isa)
                            .unwrap();
                    let mut values = SuccessorValues::new(&spec, &scaling, &eps);
                    for rule in [UpdateRule::QLearning, UpdateRule::QBatch] {
                        let mut fast = vec![0.0; values.transitions()];
                        values.targets(&mut kernel, network, rule, spec.gamma, &eps, &mut fast);
                        let slow = reference_targets(&spec, network, rule, spec.gamma, &eps);
                        for (k, (f, r)) in fast.iter().zip(&slow).enumerate() {
                            assert!(
                                (f - r).abs() < 1e-5,
                                "{} {rule:?} {isa:?} {} members: target {k} fast {f} reference {r}",
                                spec.name,
                                network.len()
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn reused_member_values_give_the_same_targets_as_evaluating_every_member() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let spec = presets::dribble();
        let eps = episodes(&spec, &mut rng);
        let scaling = spec.input_scaling();
        let nets: Vec<Mlp> = (0..4)
            .map(|_| {
                Mlp::random(
                    spec.layer_sizes(),
                    spec.network.activations(),
                    1.0,
                    &mut rng,
                )
            })
            .collect();
        let before = QFunction::new(nets[..3].to_vec()).unwrap();
        let after = QFunction::new(nets[1..].to_vec()).unwrap();
        let mut kernel = TrainKernel::new(&spec.layer_sizes(), &spec.network.activations(), 1);
        let rule = UpdateRule::QBatch;
        let mut rolling = SuccessorValues::new(&spec, &scaling, &eps);
        let mut out = vec![0.0; rolling.transitions()];
        rolling.targets(&mut kernel, &before, rule, spec.gamma, &eps, &mut out);
        rolling.targets(&mut kernel, &after, rule, spec.gamma, &eps, &mut out);
        let mut fresh = SuccessorValues::new(&spec, &scaling, &eps);
        let mut expected = vec![0.0; fresh.transitions()];
        fresh.targets(&mut kernel, &after, rule, spec.gamma, &eps, &mut expected);
        assert_eq!(out, expected, "bit for bit");
        assert_eq!(
            rolling.evaluated.len(),
            3,
            "only the current members are kept"
        );
    }
}
