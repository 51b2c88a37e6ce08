//! Running one episode of a task with a controller, the learned policy or the hand-coded
//! baseline, recording what the learner needs (observations and action indices).

use qbatch_core::decisions::{HeldDecision, fold_cycles};
use qbatch_core::greedy::Explorer;
use qbatch_core::spec::Exploration;
use qbatch_core::{Episode, EpisodeError, GreedyPolicy, TaskSpec};
use rand::Rng;

use crate::tasks::Task;
use crate::tasks::runner::{self, EpisodeRun};

/// Who chooses the set-point each cycle.
pub enum Controller<'a, R: Rng> {
    /// The task's hand-coded baseline.
    HandCoded,
    /// A learned greedy policy, exploring as `exploration` says with draws from `rng`.
    Policy {
        /// The policy.
        policy: &'a mut GreedyPolicy,
        /// How it explores ([`Exploration::epsilon_greedy`]`(0.0)`: never).
        exploration: Exploration,
        /// The exploration randomness.
        rng: &'a mut R,
    },
}

/// What one episode recorded.
#[derive(Clone, Debug)]
pub struct Rollout {
    /// Observations `s_0 .. s_T`, flat.
    pub states: Vec<f32>,
    /// Action indices `a_0 .. a_{T-1}`, one per cycle (a held decision repeats its action;
    /// empty for the hand-coded controller).
    pub actions: Vec<u32>,
    /// Cycles each decision was held (the policy's [`GreedyPolicy::decision_cycles`]; 1 for
    /// the hand-coded controller).
    pub decision_cycles: u32,
    /// Costs, terminal flag, the task's measures and the trajectory (when asked for).
    pub run: EpisodeRun,
}

impl Rollout {
    /// The rollout as a stored episode for the learner: one transition per decision
    /// ([`fold_cycles`]; with one cycle per decision, one per cycle as recorded).
    pub fn to_episode(&self, spec: &TaskSpec) -> Result<Episode, EpisodeError> {
        if spec.decision_cycles != self.decision_cycles {
            return Err(EpisodeError {
                field: "decision_cycles".into(),
                message: format!(
                    "the episode was run deciding every {} cycles, the spec learns from decisions of {}",
                    self.decision_cycles, spec.decision_cycles
                ),
            });
        }
        fold_cycles(
            spec,
            self.states.clone(),
            self.actions.clone(),
            self.run.costs.clone(),
            self.run.terminal,
        )
    }
}

/// Runs one episode from the start drawn by `seed`, until a terminal state or the spec's step
/// limit. A policy decides every [`GreedyPolicy::decision_cycles`] cycles (exploring at each
/// decision) and its action is held in between.
pub fn run_episode<R: Rng>(
    task: &mut dyn Task,
    seed: u64,
    controller: &mut Controller<'_, R>,
    record_trace: bool,
) -> Rollout {
    let mut states = Vec::new();
    let mut actions = Vec::new();
    let (mut explorer, decision_cycles) = match controller {
        Controller::Policy {
            exploration,
            policy,
            ..
        } => (Explorer::new(*exploration), policy.decision_cycles()),
        Controller::HandCoded => (Explorer::new(Exploration::epsilon_greedy(0.0)), 1),
    };
    let mut held = HeldDecision::new(decision_cycles);
    let run = runner::run(task, seed, record_trace, |task| {
        let observation = task.observation();
        states.extend_from_slice(&observation);
        match controller {
            Controller::HandCoded => task.hand_coded_control(),
            Controller::Policy { policy, rng, .. } => {
                let action = held.action(|| explorer.decide(policy, &observation, *rng));
                actions.push(action as u32);
                task.action_control(action)
            }
        }
    });
    states.extend_from_slice(&task.observation());
    Rollout {
        states,
        actions,
        decision_cycles,
        run,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::evaluation::{evaluate_policy, policy_from_document, start_seeds};
    use crate::tasks;
    use qbatch_core::{FittedQ, PolicyDocument, presets};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use serde_json::json;

    /// The dribble preset deciding every cycle (the preset holds its decisions).
    fn dribble_every_cycle() -> TaskSpec {
        TaskSpec {
            decision_cycles: 1,
            ..presets::dribble()
        }
    }

    fn policy(spec: &TaskSpec) -> GreedyPolicy {
        let learner = FittedQ::new(spec, Default::default());
        let network = learner.fresh_network(&mut ChaCha8Rng::seed_from_u64(11));
        GreedyPolicy::new(spec, network, 1)
    }

    fn explore(policy: &mut GreedyPolicy, epsilon: f32, seed: u64) -> Rollout {
        let mut task = tasks::by_name("dribble").unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut controller = Controller::Policy {
            policy,
            exploration: Exploration::epsilon_greedy(epsilon),
            rng: &mut rng,
        };
        run_episode(task.as_mut(), 3, &mut controller, false)
    }

    #[test]
    fn one_cycle_per_decision_runs_and_records_every_cycle_as_before() {
        let spec = dribble_every_cycle();
        let mut p = policy(&spec);
        let rollout = explore(&mut p, 0.3, 8);
        // The loop before held decisions, stated directly: ε-greedy every cycle.
        let mut task = tasks::by_name("dribble").unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let mut explorer = Explorer::new(Exploration::epsilon_greedy(0.3));
        let (mut states, mut actions) = (Vec::new(), Vec::new());
        let run = runner::run(task.as_mut(), 3, false, |task| {
            let observation = task.observation();
            states.extend_from_slice(&observation);
            let action = explorer.decide(&mut p, &observation, &mut rng);
            actions.push(action as u32);
            task.action_control(action)
        });
        states.extend_from_slice(&task.observation());
        assert_eq!(rollout.actions, actions);
        assert_eq!(rollout.run, run);
        let episode = rollout.to_episode(&spec).unwrap();
        let plain =
            Episode::from_flat(&spec, states, actions, run.costs.clone(), run.terminal).unwrap();
        assert_eq!(episode, plain);
    }

    #[test]
    fn a_held_policy_decides_every_n_cycles_and_learns_one_transition_per_decision() {
        let mut spec = presets::dribble();
        spec.decision_cycles = 3;
        let mut p = policy(&spec);
        // Exploring every decision: the random actions change between decisions only.
        let rollout = explore(&mut p, 1.0, 5);
        let cycles = rollout.actions.len();
        for block in rollout.actions.chunks(3) {
            assert!(
                block.iter().all(|&a| a == block[0]),
                "{:?}",
                rollout.actions
            );
        }
        assert!(
            rollout
                .actions
                .chunks(3)
                .any(|b| b[0] != rollout.actions[0]),
            "{:?}",
            rollout.actions
        );
        let episode = rollout.to_episode(&spec).unwrap();
        let decisions = if rollout.run.terminal {
            cycles.div_ceil(3)
        } else {
            cycles / 3
        };
        assert_eq!(episode.len(), decisions);
        assert_eq!(episode.terminal(), rollout.run.terminal);
        let undiscounted: f32 = episode.costs().iter().sum();
        assert!(undiscounted <= rollout.run.total_cost() as f32 + 1e-5);
        // Learning from it with a spec that decides every cycle is refused.
        let e = rollout.to_episode(&dribble_every_cycle()).unwrap_err();
        assert_eq!(e.field, "decision_cycles");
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
        let rollout = explore(&mut saved, 0.0, 1);
        for block in rollout.actions.chunks(4) {
            assert!(
                block.iter().all(|&a| a == block[0]),
                "{:?}",
                rollout.actions
            );
        }
        // The evaluation of the saved policy is the evaluation of the policy as learned ...
        let mut task = tasks::for_evaluation("dribble", true).unwrap();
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
}
