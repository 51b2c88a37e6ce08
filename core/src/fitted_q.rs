//! Neural Fitted Q iteration: one policy-evaluation phase over all stored episodes.
//!
//! A phase runs K loops. Each loop (1) evaluates `V(s) = min_b Q̂(s, b)` for every stored
//! successor state with the current network, (2) builds the targets with the spec's update
//! rule plus the hint-to-goal patterns, and (3) fits a network to them with E epochs of
//! RProp, fresh or warm-started as the spec says. The last fit is the phase's network.
//! The pattern inputs never change within a phase, so they are packed once.

use std::time::Instant;

use rand::Rng;

use crate::episode::Episode;
use crate::fit::fit;
use crate::kernel::{PackedPatterns, TrainKernel};
use crate::mlp::Mlp;
use crate::scaling::InputScaling;
use crate::spec::{FitStart, TaskSpec};
use crate::successor_values::SuccessorValues;

/// How a phase uses the machine.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FitOptions {
    /// Threads for the batched passes; at least 1.
    pub threads: usize,
}

impl Default for FitOptions {
    fn default() -> Self {
        Self { threads: 1 }
    }
}

/// One policy-evaluation loop's figures.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopReport {
    /// Final mean squared error of the loop's fit.
    pub fit_mse: f32,
    /// Wall time of the loop (targets and fit), seconds.
    pub seconds: f64,
    /// Mean training target over the stored transitions.
    pub mean_target: f32,
}

/// The result of a phase.
#[derive(Clone, Debug)]
pub struct PhaseOutcome {
    /// The phase's network: the last good fit (the starting network if none was good).
    pub network: Mlp,
    /// One report per completed loop.
    pub loops: Vec<LoopReport>,
    /// Whether a fit diverged (non-finite loss, gradient or weights); the phase stopped there.
    pub diverged: bool,
    /// Whether the phase was cancelled between loops.
    pub cancelled: bool,
    /// Stored transitions used.
    pub transitions: usize,
    /// Patterns per fit (transitions plus hint patterns).
    pub patterns: usize,
}

/// The fitted-Q learner for one task spec.
#[derive(Clone, Debug)]
pub struct FittedQ {
    spec: TaskSpec,
    scaling: InputScaling,
    kernel: TrainKernel,
}

impl FittedQ {
    /// A learner for a validated spec.
    pub fn new(spec: &TaskSpec, options: FitOptions) -> Self {
        let sizes = spec.layer_sizes();
        let activations = network_activations(spec);
        Self {
            spec: spec.clone(),
            scaling: InputScaling::for_spec(spec),
            kernel: TrainKernel::new(&sizes, &activations, options.threads),
        }
    }

    /// The spec this learner was built for.
    pub fn spec(&self) -> &TaskSpec {
        &self.spec
    }

    /// A freshly initialised network for the spec.
    pub fn fresh_network(&self, rng: &mut impl Rng) -> Mlp {
        Mlp::random(
            self.spec.layer_sizes(),
            network_activations(&self.spec),
            self.spec.network.init_scale,
            rng,
        )
    }

    /// Runs one phase of K loops over `episodes`, starting from `start` (the previous phase's
    /// network). `cancelled` is polled between loops.
    pub fn run_phase(
        &mut self,
        episodes: &[Episode],
        start: &Mlp,
        rng: &mut impl Rng,
        cancelled: &dyn Fn() -> bool,
    ) -> PhaseOutcome {
        let spec = &self.spec;
        let transitions: usize = episodes.iter().map(Episode::len).sum();

        // ---- patterns: the inputs (s_j, a_j) of every transition, then the hints ----------
        let (mut patterns, hint_count) = self.training_patterns(episodes);
        let mut successors = SuccessorValues::new(spec, &self.scaling, episodes);
        let mut targets = vec![0.0f32; transitions + hint_count];
        let mut network = start.clone();
        let mut outcome = PhaseOutcome {
            network: start.clone(),
            loops: Vec::new(),
            diverged: false,
            cancelled: false,
            transitions,
            patterns: transitions + hint_count,
        };

        for _ in 0..spec.loops {
            if cancelled() {
                outcome.cancelled = true;
                break;
            }
            let began = Instant::now();

            // ---- targets: V(s') from the current network, then the update rule -----------
            successors.targets(
                &mut self.kernel,
                &network,
                spec.rule,
                spec.step_discount(),
                episodes,
                &mut targets[..transitions],
            );
            let mean_target =
                targets[..transitions].iter().sum::<f32>() / transitions.max(1) as f32;
            if let Some(range) = spec.target_range {
                for t in &mut targets {
                    *t = t.clamp(range.low, range.high);
                }
            }
            patterns.set_targets(&targets);

            // ---- fit: E epochs of RProp, fresh or warm-started -----------------------------
            let mut candidate = match spec.fit_start {
                FitStart::Fresh => self.fresh_network(rng),
                FitStart::Warm => network.clone(),
            };
            let report = fit(
                &mut candidate,
                &mut self.kernel,
                &patterns,
                spec.epochs,
                spec.rprop,
            );
            if report.diverged || !candidate.is_finite() {
                outcome.diverged = true;
                break;
            }
            network = candidate;

            // ---- metrics ---------------------------------------------------------------
            outcome.loops.push(LoopReport {
                fit_mse: report.mse,
                seconds: began.elapsed().as_secs_f64(),
                mean_target,
            });
        }
        outcome.network = network;
        outcome
    }

    /// The packed training inputs (targets set per loop) and the number of hint patterns.
    fn training_patterns(&self, episodes: &[Episode]) -> (PackedPatterns, usize) {
        let spec = &self.spec;
        let dim = spec.input_dim();
        let hint_count: usize = spec
            .hints
            .iter()
            .map(|h| h.repeat as usize * spec.actions.len())
            .sum();
        let transitions: usize = episodes.iter().map(Episode::len).sum();
        let mut inputs = vec![0.0f32; (transitions + hint_count) * dim];
        let mut rows = inputs.chunks_exact_mut(dim);
        for episode in episodes {
            for (j, &a) in episode.actions().iter().enumerate() {
                let row = rows.next().expect("row per transition");
                self.scaling
                    .write(episode.state(j), &spec.actions[a as usize], row);
            }
        }
        for hint in &spec.hints {
            for features in &spec.actions {
                for _ in 0..hint.repeat {
                    let row = rows.next().expect("row per hint pattern");
                    self.scaling.write(&hint.state, features, row);
                }
            }
        }
        let targets = vec![0.0; transitions + hint_count];
        (PackedPatterns::new(dim, &inputs, &targets), hint_count)
    }
}

/// The activations of a spec's network: the hidden one per hidden layer, then the output one.
pub fn network_activations(spec: &TaskSpec) -> Vec<crate::activation::Activation> {
    let mut acts = vec![spec.network.hidden_activation; spec.network.hidden.len()];
    acts.push(spec.network.output_activation);
    acts
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::greedy::GreedyPolicy;
    use crate::presets;
    use crate::targets::UpdateRule;
    use rand::SeedableRng;

    #[test]
    fn a_held_step_discounts_its_successor_by_gamma_to_the_decision_cycles() {
        let mut spec = presets::rotate();
        spec.gamma = 0.5;
        spec.rule = UpdateRule::QLearning;
        spec.loops = 1;
        spec.epochs = 1;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let states = vec![1.0, 0.0, 2.0, 0.5, 0.5, 1.0];
        let costs = vec![0.25, 0.5];
        let mean_target = |spec: &TaskSpec, rng: &mut rand_chacha::ChaCha8Rng| {
            let mut learner = FittedQ::new(spec, FitOptions::default());
            let start = learner.fresh_network(&mut rand_chacha::ChaCha8Rng::seed_from_u64(9));
            let episode =
                Episode::from_flat(spec, states.clone(), vec![0, 2], costs.clone(), false).unwrap();
            let phase = learner.run_phase(&[episode], &start, rng, &|| false);
            let mut policy = GreedyPolicy::new(spec, start, 0);
            let mut q = [0.0; 3];
            let mut value = |s: &[f32]| {
                policy.q_values(s, &mut q);
                q.iter().copied().fold(f32::INFINITY, f32::min)
            };
            let successors = value(&states[2..4]) + value(&states[4..6]);
            (phase.loops[0].mean_target, successors)
        };
        let (one, v) = mean_target(&spec, &mut rng);
        assert!((one - (0.75 + 0.5 * v) / 2.0).abs() < 1e-5, "{one} {v}");
        spec.decision_cycles = 3;
        let (held, v) = mean_target(&spec, &mut rng);
        assert!((held - (0.75 + 0.125 * v) / 2.0).abs() < 1e-5, "{held} {v}");
        assert!((one - held).abs() > 0.05, "{one} {held}");
    }
}
