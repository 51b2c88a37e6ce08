//! Neural Fitted Q iteration: one policy-evaluation phase over all stored episodes.
//!
//! A phase runs K loops. Each loop (1) evaluates `V(s) = min_b Q̂(s, b)` for every stored
//! successor state with the current Q-function, (2) builds the targets with the spec's update
//! rule plus the hint-to-goal patterns, and (3) fits each network of the Q-function (one, or
//! the members of an ensemble, in order) to them with E epochs of RProp, fresh or
//! warm-started as the spec says. The last loop's fits are the phase's Q-function.
//! The pattern inputs never change within a phase, so they are packed once.

use std::time::Instant;

use rand::Rng;

use crate::episode::Episode;
use crate::fit::{fit, fit_minibatches};
use crate::kernel::{Isa, PackedPatterns, TrainKernel};
use crate::mlp::Mlp;
use crate::q_function::QFunction;
use crate::scaling::InputScaling;
use crate::spec::{EnsembleFit, FitStart, Optimizer, TaskSpec};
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
    /// Final mean squared error of the loop's fit (the members' mean for an ensemble).
    pub fit_mse: f32,
    /// Wall time of the loop (targets and fit), seconds.
    pub seconds: f64,
    /// Mean training target over the stored transitions.
    pub mean_target: f32,
}

/// The result of a phase.
#[derive(Clone, Debug)]
pub struct PhaseOutcome {
    /// The phase's Q-function: the last good loop's fits (the starting one if none was good).
    pub network: QFunction,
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
        let activations = spec.network.activations();
        Self {
            spec: spec.clone(),
            scaling: spec.input_scaling(),
            kernel: TrainKernel::new(&sizes, &activations, options.threads),
        }
    }

    /// The same learner on another instruction set (a replay pins the one a phase ran on);
    /// `None` when this CPU lacks it.
    pub fn with_isa(mut self, isa: Isa) -> Option<Self> {
        self.kernel = self.kernel.with_isa(isa)?;
        Some(self)
    }

    /// The instruction set the learner's passes run on.
    pub fn isa(&self) -> Isa {
        self.kernel.isa()
    }

    /// The threads the learner's passes are split over.
    pub fn threads(&self) -> usize {
        self.kernel.threads()
    }

    /// The spec this learner was built for.
    pub fn spec(&self) -> &TaskSpec {
        &self.spec
    }

    /// A freshly initialised Q-function for the spec: its ensemble's members drawn in order.
    pub fn fresh_network(&self, rng: &mut impl Rng) -> QFunction {
        let members = (0..self.spec.network.ensemble.max(1))
            .map(|_| fresh_member(&self.spec, rng))
            .collect();
        QFunction::new(members).expect("members of the spec's one shape")
    }

    /// Runs one phase of K loops over `episodes`, starting from `start` (the previous phase's
    /// Q-function). `cancelled` is polled between loops.
    pub fn run_phase(
        &mut self,
        episodes: &[Episode],
        start: &QFunction,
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

            // ---- fit: E epochs of RProp per member, fresh or warm-started ----------------
            let fitted = fit_members(spec, &mut self.kernel, &network, &patterns, rng);
            let Some((fitted, fit_mse)) = fitted else {
                outcome.diverged = true;
                break;
            };
            network = fitted;

            // ---- metrics ---------------------------------------------------------------
            outcome.loops.push(LoopReport {
                fit_mse,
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

/// One freshly initialised network of the spec's shape.
fn fresh_member(spec: &TaskSpec, rng: &mut impl Rng) -> Mlp {
    Mlp::random(
        spec.layer_sizes(),
        spec.network.activations(),
        spec.network.init_scale,
        rng,
    )
}

/// The fits of one loop ([`EnsembleFit`]): every member of the spec's ensemble in order, or,
/// rolling, one network that replaces `current`'s oldest member. A fit starts from a fresh
/// network (drawn from `rng`) or, warm-started, from `current`'s member of that index (rolling:
/// its newest; fresh when it has none). Returns the new Q-function and the fits' mean final
/// error, or `None` when a fit diverged.
fn fit_members(
    spec: &TaskSpec,
    kernel: &mut TrainKernel,
    current: &QFunction,
    patterns: &PackedPatterns,
    rng: &mut impl Rng,
) -> Option<(QFunction, f32)> {
    let count = spec.network.ensemble.max(1) as usize;
    let mut fit_one = |warm: Option<&Mlp>, rng: &mut _| {
        let mut candidate = match (spec.fit_start, warm) {
            (FitStart::Warm, Some(member)) => member.clone(),
            _ => fresh_member(spec, rng),
        };
        let report = match spec.optimizer {
            Optimizer::Rprop => fit(&mut candidate, kernel, patterns, spec.epochs, spec.rprop),
            Optimizer::Adam(adam) => {
                fit_minibatches(&mut candidate, kernel, patterns, spec.epochs, adam, rng)
            }
        };
        (!report.diverged && candidate.is_finite()).then_some((candidate, report.mse))
    };
    match spec.network.ensemble_fit {
        EnsembleFit::Independent => {
            let mut members = Vec::with_capacity(count);
            let mut mse = 0.0;
            for i in 0..count {
                let (member, error) = fit_one(current.members().get(i), rng)?;
                mse += error;
                members.push(member);
            }
            Some((QFunction::new(members)?, mse / count as f32))
        }
        EnsembleFit::Rolling => {
            let (newest, mse) = fit_one(current.members().last(), rng)?;
            let kept = current.len().min(count - 1);
            let mut members = current.members()[current.len() - kept..].to_vec();
            members.push(newest);
            Some((QFunction::new(members)?, mse))
        }
    }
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

    fn short_episodes(spec: &TaskSpec) -> Vec<Episode> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
        (0..4)
            .map(|e| {
                let steps = 5 + e;
                let states = (0..(steps + 1) * spec.state_dim())
                    .map(|k| {
                        let b = spec.state_bounds[k % spec.state_dim()];
                        rng.random_range(b.low..=b.high)
                    })
                    .collect();
                let actions = (0..steps)
                    .map(|k| (k % spec.actions.len()) as u32)
                    .collect();
                let costs = (0..steps).map(|k| 0.01 * k as f32).collect();
                Episode::from_flat(spec, states, actions, costs, e == 0).unwrap()
            })
            .collect()
    }

    #[test]
    fn an_ensemble_phase_fits_each_member_to_the_targets_of_the_mean() {
        let mut spec = presets::rotate();
        spec.network.ensemble = 3;
        spec.loops = 1;
        spec.epochs = 20;
        spec.hints.clear();
        let episodes = short_episodes(&spec);
        let mut learner = FittedQ::new(&spec, FitOptions::default());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let start = learner.fresh_network(&mut rng);
        assert_eq!(start.len(), 3);
        let mut reference_rng = rng.clone();
        let phase = learner.run_phase(&episodes, &start, &mut rng, &|| false);
        assert_eq!(phase.network.len(), 3);

        // The reference: targets from the start's mean Q̂ one state at a time, then three
        // fresh networks drawn in order from the same generator, each fitted on its own.
        let range = spec.target_range.unwrap();
        let targets: Vec<f32> = crate::successor_values::tests::reference_targets(
            &spec,
            &start,
            spec.rule,
            spec.step_discount(),
            &episodes,
        )
        .iter()
        .map(|t| t.clamp(range.low, range.high))
        .collect();
        let scaling = spec.input_scaling();
        let mut row = vec![0.0; spec.input_dim()];
        let mut inputs = Vec::new();
        for episode in &episodes {
            for (j, &a) in episode.actions().iter().enumerate() {
                scaling.write(episode.state(j), &spec.actions[a as usize], &mut row);
                inputs.extend_from_slice(&row);
            }
        }
        let patterns = PackedPatterns::new(spec.input_dim(), &inputs, &targets);
        let mut kernel = TrainKernel::new(&spec.layer_sizes(), &spec.network.activations(), 1);
        for member in phase.network.members() {
            let mut expected = fresh_member(&spec, &mut reference_rng);
            fit(
                &mut expected,
                &mut kernel,
                &patterns,
                spec.epochs,
                spec.rprop,
            );
            for (got, want) in member.params().iter().zip(expected.params()) {
                assert!(
                    (got - want).abs() < 1e-4,
                    "member differs: {got} against {want}"
                );
            }
        }
        // The members were drawn independently, so they differ.
        assert_ne!(phase.network.members()[0], phase.network.members()[1]);
    }

    #[test]
    fn an_ensemble_phase_is_deterministic_per_seed_and_thread_count() {
        let mut spec = presets::dribble();
        spec.network.ensemble = 2;
        spec.loops = 2;
        spec.epochs = 10;
        let episodes = short_episodes(&spec);
        for threads in [1, 2] {
            let phase = |seed: u64| {
                let mut learner = FittedQ::new(&spec, FitOptions { threads });
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
                let start = learner.fresh_network(&mut rng);
                learner
                    .run_phase(&episodes, &start, &mut rng, &|| false)
                    .network
            };
            assert_eq!(phase(3), phase(3), "{threads} threads");
            assert_ne!(phase(3), phase(4), "{threads} threads");
        }
    }

    #[test]
    fn a_learner_pinned_to_an_instruction_set_runs_on_it_or_is_refused_when_the_cpu_lacks_it() {
        let mut spec = presets::rotate();
        spec.loops = 1;
        spec.epochs = 5;
        let episodes = short_episodes(&spec);
        for isa in [Isa::Avx512, Isa::Avx2, Isa::Portable] {
            let pinned = FittedQ::new(&spec, FitOptions { threads: 2 }).with_isa(isa);
            let Some(mut learner) = pinned else {
                assert!(!isa.is_supported(), "{isa:?} is supported but refused");
                continue;
            };
            assert_eq!((learner.isa(), learner.threads()), (isa, 2));
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
            let start = learner.fresh_network(&mut rng);
            let outcome = learner.run_phase(&episodes, &start, &mut rng, &|| false);
            assert!(!outcome.diverged && outcome.network.is_finite(), "{isa:?}");
        }
    }

    #[test]
    fn a_warm_ensemble_continues_each_member_from_its_own_weights() {
        let mut spec = presets::rotate();
        spec.network.ensemble = 2;
        spec.loops = 1;
        spec.epochs = 1;
        spec.fit_start = FitStart::Warm;
        let episodes = short_episodes(&spec);
        let mut learner = FittedQ::new(&spec, FitOptions::default());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let start = learner.fresh_network(&mut rng);
        let phase = learner.run_phase(&episodes, &start, &mut rng, &|| false);
        // One RProp epoch moves each parameter by at most the initial step (0.1 by default).
        for (member, before) in phase.network.members().iter().zip(start.members()) {
            for (a, b) in member.params().iter().zip(before.params()) {
                assert!((a - b).abs() <= 0.1 + 1e-6, "{a} {b}");
            }
        }
    }

    #[test]
    fn an_nfq2_phase_trains_on_from_its_start_with_adam_steps() {
        let spec = TaskSpec {
            loops: 2,
            ..presets::in_regime("rotate", presets::Regime::Nfq2).unwrap()
        };
        let episodes = short_episodes(&spec);
        let mut learner = FittedQ::new(&spec, FitOptions { threads: 2 });
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let start = learner.fresh_network(&mut rng);
        let phase = learner.run_phase(&episodes, &start, &mut rng, &|| false);
        assert!(!phase.diverged && phase.loops.len() == 2);
        // The patterns fit in one minibatch, so the phase is 16 Adam steps of a few learning
        // rates (10⁻³) each from the start's weights; a fresh network's first layer would differ
        // by up to 1/√3 from them.
        let (after, before) = (phase.network.first().params(), start.first().params());
        let moved = after.iter().zip(before).map(|(a, b)| (a - b).abs());
        let largest = moved.fold(0.0f32, f32::max);
        assert!(largest > 1e-4 && largest <= 0.05, "{largest}");
        // The same phase again from the same seed is the same network (the shuffles are seeded).
        let mut again = FittedQ::new(&spec, FitOptions { threads: 2 });
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let start = again.fresh_network(&mut rng);
        let replay = again.run_phase(&episodes, &start, &mut rng, &|| false);
        assert_eq!(replay.network, phase.network);
    }

    #[test]
    fn a_rolling_ensemble_replaces_its_oldest_member_with_each_loops_fit() {
        let mut spec = presets::rotate();
        spec.network.ensemble = 3;
        spec.network.ensemble_fit = crate::spec::EnsembleFit::Rolling;
        spec.loops = 2;
        spec.epochs = 5;
        let episodes = short_episodes(&spec);
        let mut learner = FittedQ::new(&spec, FitOptions::default());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(6);
        let start = learner.fresh_network(&mut rng);
        let phase = learner.run_phase(&episodes, &start, &mut rng, &|| false);
        let members = phase.network.members();
        assert_eq!(members.len(), 3);
        // Two loops, one fit each: the start's newest member survives, now the oldest.
        assert_eq!(members[0], start.members()[2]);
        assert!(
            start
                .members()
                .iter()
                .all(|m| m != &members[1] && m != &members[2])
        );
        assert_ne!(members[1], members[2]);

        // One fit a loop: the same draws as a single network's phase for the new members.
        spec.loops = 1;
        let mut learner = FittedQ::new(&spec, FitOptions::default());
        let mut a = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let mut b = a.clone();
        let one = learner.run_phase(&episodes, &start, &mut a, &|| false);
        let mut single = spec.clone();
        single.network.ensemble = 1;
        let _ = fresh_member(&single, &mut b);
        let drawn: u64 = a.random();
        assert_eq!(drawn, b.random::<u64>(), "a rolling loop draws one network");
        assert_eq!(one.network.members()[..2], start.members()[1..]);
    }
}
