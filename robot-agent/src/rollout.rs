//! Running one episode of a task with a controller, the learned policy or the hand-coded
//! baseline, recording what the learner needs (observations and action indices).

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
    /// Action indices `a_0 .. a_{T-1}` (empty for the hand-coded controller).
    pub actions: Vec<u32>,
    /// Costs, terminal flag, the task's measures and the trajectory (when asked for).
    pub run: EpisodeRun,
}

impl Rollout {
    /// The rollout as a stored episode for the learner.
    pub fn to_episode(&self, spec: &TaskSpec) -> Result<Episode, EpisodeError> {
        Episode::from_flat(
            spec,
            self.states.clone(),
            self.actions.clone(),
            self.run.costs.clone(),
            self.run.terminal,
        )
    }
}

/// Runs one episode from the start drawn by `seed`, until a terminal state or the spec's step limit.
pub fn run_episode<R: Rng>(
    task: &mut dyn Task,
    seed: u64,
    controller: &mut Controller<'_, R>,
    record_trace: bool,
) -> Rollout {
    let mut states = Vec::new();
    let mut actions = Vec::new();
    let mut explorer = match controller {
        Controller::Policy { exploration, .. } => Explorer::new(*exploration),
        Controller::HandCoded => Explorer::new(Exploration::epsilon_greedy(0.0)),
    };
    let run = runner::run(task, seed, record_trace, |task| {
        let observation = task.observation();
        states.extend_from_slice(&observation);
        match controller {
            Controller::HandCoded => task.hand_coded_control(),
            Controller::Policy { policy, rng, .. } => {
                let action = explorer.decide(policy, &observation, *rng);
                actions.push(action as u32);
                task.action_control(action)
            }
        }
    });
    states.extend_from_slice(&task.observation());
    Rollout {
        states,
        actions,
        run,
    }
}
