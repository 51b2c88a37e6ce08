//! Running one episode of a task with a controller: the learned policy or the hand-coded baseline.

use qbatch_core::{Episode, EpisodeError, GreedyPolicy, TaskSpec};
use rand::Rng;

use crate::tasks::{EpisodeMeasures, Task, TracePoint};

/// Who chooses the set-point each cycle.
pub enum Controller<'a, R: Rng> {
    /// The task's hand-coded baseline.
    HandCoded,
    /// A learned greedy policy, with ε-greedy exploration drawn from `rng`.
    Policy {
        /// The policy.
        policy: &'a mut GreedyPolicy,
        /// Probability of a random action per cycle.
        epsilon: f32,
        /// The exploration randomness.
        rng: &'a mut R,
    },
}

/// What one episode recorded.
#[derive(Clone, Debug, Default)]
pub struct Rollout {
    /// Observations `s_0 .. s_T`, flat.
    pub states: Vec<f32>,
    /// Action indices `a_0 .. a_{T-1}` (empty for the hand-coded controller).
    pub actions: Vec<u32>,
    /// Costs `c_1 .. c_T`.
    pub costs: Vec<f32>,
    /// Whether the episode ended in a terminal state.
    pub terminal: bool,
    /// The task's measures of the episode.
    pub measures: EpisodeMeasures,
    /// World-frame trajectory, one point per state (only when asked for).
    pub trace: Vec<TracePoint>,
}

impl Rollout {
    /// The number of control cycles.
    pub fn cycles(&self) -> usize {
        self.costs.len()
    }

    /// The sum of the costs.
    pub fn total_cost(&self) -> f64 {
        self.costs.iter().map(|&c| c as f64).sum()
    }

    /// The rollout as a stored episode for the learner.
    pub fn to_episode(&self, spec: &TaskSpec) -> Result<Episode, EpisodeError> {
        Episode::from_flat(
            spec,
            self.states.clone(),
            self.actions.clone(),
            self.costs.clone(),
            self.terminal,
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
    task.reset(seed);
    let max_steps = task.spec().max_steps as usize;
    let mut rollout = Rollout::default();
    let mut observation = task.observation();
    if record_trace {
        rollout.trace.push(task.trace_point());
    }
    for _ in 0..max_steps {
        rollout.states.extend_from_slice(&observation);
        let control = match controller {
            Controller::HandCoded => task.hand_coded_control(),
            Controller::Policy {
                policy,
                epsilon,
                rng,
            } => {
                let action = policy.decide_exploring(&observation, *epsilon, *rng);
                rollout.actions.push(action as u32);
                task.action_control(action)
            }
        };
        let step = task.step(control);
        rollout.costs.push(step.cost);
        observation = task.observation();
        if record_trace {
            rollout.trace.push(task.trace_point());
        }
        if step.terminal {
            rollout.terminal = true;
            break;
        }
    }
    rollout.states.extend_from_slice(&observation);
    rollout.measures = task.measures();
    rollout
}
