//! The greedy policy: the action of least Q̂, with optional ε-greedy exploration.

use rand::Rng;

use crate::action_values::ActionValues;
use crate::policy::{PolicyDocument, PolicyError};
use crate::q_function::QFunction;
use crate::scaling::InputScaling;
use crate::spec::{Exploration, TaskSpec};

/// A Q-function ready to decide: scaled action inputs prepared once, every action evaluated in
/// one vector pass per network ([`ActionValues`]) with owned buffers, so a decision allocates
/// nothing. An ensemble decides on the mean of its members' Q̂.
#[derive(Clone, Debug)]
pub struct GreedyPolicy {
    network: QFunction,
    scaling: InputScaling,
    /// Per action, its full raw input row with the state part left to fill.
    actions: Vec<Vec<f32>>,
    /// The scaled state of the current decision.
    input: Vec<f32>,
    /// One evaluator per member.
    values: Vec<ActionValues>,
    /// An ensemble's mean Q̂ per action and one member's Q̂ (unused for a single network).
    mean: Vec<f32>,
    member: Vec<f32>,
    version: u64,
    decision_cycles: u32,
}

impl GreedyPolicy {
    /// The greedy policy of `network` for `spec`, labelled `version`.
    pub fn new(spec: &TaskSpec, network: QFunction, version: u64) -> Self {
        let scaling = spec.input_scaling();
        Self::from_parts(
            network,
            scaling,
            spec.state_dim(),
            spec.actions.clone(),
            version,
            spec.decision_cycles,
        )
    }

    /// The greedy policy of a document already verified against its task.
    pub fn from_document(doc: &PolicyDocument) -> Result<Self, PolicyError> {
        doc.check()?;
        Ok(Self::from_parts(
            doc.q_function(),
            doc.input_scaling.clone(),
            doc.state_dim,
            doc.actions.clone(),
            doc.version,
            doc.decision_cycles,
        ))
    }

    fn from_parts(
        network: QFunction,
        scaling: InputScaling,
        state_dim: usize,
        actions: Vec<Vec<f32>>,
        version: u64,
        decision_cycles: u32,
    ) -> Self {
        let dim = network.first().input_dim();
        // Pre-scale the action part of each input row.
        let actions = actions
            .iter()
            .map(|features| {
                let mut row = vec![0.0; dim];
                for (f, x) in features.iter().enumerate() {
                    let k = state_dim + f;
                    row[k] = (x - scaling.offset[k]) * scaling.scale[k];
                }
                row
            })
            .collect::<Vec<Vec<f32>>>();
        let scaled: Vec<Vec<f32>> = actions
            .iter()
            .map(|row| row[state_dim..].to_vec())
            .collect();
        let values = network
            .members()
            .iter()
            .map(|member| {
                ActionValues::new(member, state_dim, &scaled)
                    .expect("a checked network has one input per state and action feature")
            })
            .collect();
        let count = actions.len();
        Self {
            network,
            scaling,
            actions,
            input: vec![0.0; state_dim],
            values,
            mean: vec![0.0; count],
            member: vec![0.0; count],
            version,
            decision_cycles: decision_cycles.max(1),
        }
    }

    /// The policy's version.
    pub fn version(&self) -> u64 {
        self.version
    }

    /// Control cycles each decision is held, as the policy was learned
    /// ([`TaskSpec::decision_cycles`]); whoever runs the policy decides this often
    /// ([`crate::decisions::HeldDecision`]).
    pub fn decision_cycles(&self) -> u32 {
        self.decision_cycles
    }

    /// The Q-function behind the policy.
    pub fn network(&self) -> &QFunction {
        &self.network
    }

    /// The number of actions.
    pub fn action_count(&self) -> usize {
        self.actions.len()
    }

    /// Q̂(state, a) for every action (an ensemble's mean), written to `out`.
    pub fn q_values(&mut self, state: &[f32], out: &mut [f32]) {
        self.scale(state);
        if let [single] = self.values.as_mut_slice() {
            single.evaluate(&self.input, out);
        } else {
            self.ensemble_mean();
            let n = self.mean.len().min(out.len());
            out[..n].copy_from_slice(&self.mean[..n]);
        }
    }

    /// An ensemble's mean Q̂ of the scaled state, per action, into `mean`: the members summed in
    /// order, then divided by their count.
    fn ensemble_mean(&mut self) {
        self.mean.fill(0.0);
        for values in &mut self.values {
            values.evaluate(&self.input, &mut self.member);
            for (m, q) in self.mean.iter_mut().zip(&self.member) {
                *m += q;
            }
        }
        let count = self.values.len() as f32;
        for m in &mut self.mean {
            *m /= count;
        }
    }

    /// Scales `state` into the input buffer.
    fn scale(&mut self, state: &[f32]) {
        let scaled = self.input.iter_mut().zip(state);
        for ((x, s), (off, scale)) in
            scaled.zip(self.scaling.offset.iter().zip(&self.scaling.scale))
        {
            *x = (s - off) * scale;
        }
    }

    /// The index of the action of least Q̂ (the first on ties; a NaN value is never chosen).
    pub fn decide(&mut self, state: &[f32]) -> usize {
        self.scale(state);
        if let [single] = self.values.as_mut_slice() {
            return single.argmin(&self.input);
        }
        self.ensemble_mean();
        let mut best = (0, f32::INFINITY);
        for (a, &q) in self.mean.iter().enumerate() {
            if q < best.1 {
                best = (a, q);
            }
        }
        best.0
    }
}

/// ε-greedy exploration whose random actions are held: when no random action is running,
/// each cycle starts one with probability ε (drawn uniformly from the action set) and keeps
/// it for [`Exploration::hold_cycles`] cycles; otherwise the greedy action is taken.
///
/// With `hold_cycles = 1` this is plain ε-greedy: one draw per cycle, and a second for the
/// random action. Under held decisions ([`TaskSpec::decision_cycles`] > 1) it is asked once
/// per decision, so ε is a probability per decision and `hold_cycles` counts decisions.
/// Create one per episode (or call [`Explorer::restart`]) so no hold crosses episodes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Explorer {
    exploration: Exploration,
    action: usize,
    left: u32,
}

impl Explorer {
    /// An explorer with nothing held yet.
    pub fn new(exploration: Exploration) -> Self {
        Self {
            exploration,
            action: 0,
            left: 0,
        }
    }

    /// Drops a held action (call at the start of an episode).
    pub fn restart(&mut self) {
        self.left = 0;
    }

    /// The action for `state`: the held random one, a new random one, or the greedy one.
    pub fn decide(
        &mut self,
        policy: &mut GreedyPolicy,
        state: &[f32],
        rng: &mut impl Rng,
    ) -> usize {
        if self.left > 0 {
            self.left -= 1;
            return self.action;
        }
        let epsilon = self.exploration.epsilon;
        if epsilon > 0.0 && rng.random::<f32>() < epsilon {
            self.action = rng.random_range(0..policy.action_count());
            self.left = self.exploration.hold_cycles.saturating_sub(1);
            self.action
        } else {
            policy.decide(state)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::activation::Activation;
    use crate::mlp::Mlp;
    use crate::presets;

    #[test]
    fn the_greedy_action_has_the_least_q() {
        // Q(s, a) = linear in the scaled action feature with weight 1: the smallest ω wins.
        let spec = presets::rotate();
        let mlp = Mlp::from_parts(
            vec![3, 1, 1],
            vec![Activation::Linear, Activation::Linear],
            vec![0.0, 0.0, 1.0, 0.0, 1.0, 0.0],
        )
        .unwrap();
        let mut policy = GreedyPolicy::new(&spec, mlp.into(), 1);
        assert_eq!(policy.decide(&[1.0, 0.0]), 0);
        let mut q = [0.0; 3];
        policy.q_values(&[1.0, 0.0], &mut q);
        assert!(q[0] < q[1] && q[1] < q[2], "{q:?}");
    }

    fn constant_policy() -> GreedyPolicy {
        // Q = the scaled action feature: action 0 is always greedy.
        let mlp = Mlp::from_parts(
            vec![3, 1, 1],
            vec![Activation::Linear, Activation::Linear],
            vec![0.0, 0.0, 1.0, 0.0, 1.0, 0.0],
        )
        .unwrap();
        GreedyPolicy::new(&presets::rotate(), mlp.into(), 1)
    }

    #[test]
    fn an_ensemble_decides_on_the_mean_of_its_members() {
        // Member 1 prefers the smallest ω (Q = +ω scaled), member 2 the largest, twice as
        // strongly (Q = −2ω): the mean −ω/2 prefers the largest; each alone decides its own way.
        let spec = presets::rotate();
        let member = |w: f32| {
            Mlp::from_parts(
                vec![3, 1, 1],
                vec![Activation::Linear, Activation::Linear],
                vec![0.0, 0.0, w, 0.0, 1.0, 0.0],
            )
            .unwrap()
        };
        let state = [1.0, 0.0];
        let mut up = GreedyPolicy::new(&spec, member(1.0).into(), 1);
        let mut down = GreedyPolicy::new(&spec, member(-2.0).into(), 1);
        assert_eq!((up.decide(&state), down.decide(&state)), (0, 2));
        let ensemble = QFunction::new(vec![member(1.0), member(-2.0)]).unwrap();
        let mut both = GreedyPolicy::new(&spec, ensemble.clone(), 1);
        assert_eq!(both.decide(&state), 2);
        let mut q = [0.0; 3];
        both.q_values(&state, &mut q);
        // Scaled ω is −1, 0, 1 for 0, π/2, π: the mean is −ω/2.
        for (got, want) in q.iter().zip([0.5, 0.0, -0.5]) {
            assert!((got - want).abs() < 1e-6, "{q:?}");
        }
        let mut input = [0.0; 3];
        spec.input_scaling()
            .write(&state, &spec.actions[2], &mut input);
        assert!((ensemble.output(&input) - q[2]).abs() < 1e-6);
    }

    #[test]
    fn an_explorer_holding_one_cycle_draws_like_epsilon_greedy() {
        use rand::SeedableRng;
        let mut policy = constant_policy();
        let mut a = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut b = a.clone();
        let mut explorer = Explorer::new(Exploration::epsilon_greedy(0.3));
        for _ in 0..200 {
            let x = explorer.decide(&mut policy, &[1.0, 0.0], &mut a);
            // Plain ε-greedy, stated directly.
            let y = if b.random::<f32>() < 0.3 {
                b.random_range(0..policy.action_count())
            } else {
                policy.decide(&[1.0, 0.0])
            };
            assert_eq!(x, y);
        }
    }

    #[test]
    fn an_explorer_holds_each_random_action_for_its_cycles() {
        use rand::SeedableRng;
        let mut policy = constant_policy();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut explorer = Explorer::new(Exploration {
            epsilon: 1.0,
            hold_cycles: 4,
        });
        let actions: Vec<usize> = (0..40)
            .map(|_| explorer.decide(&mut policy, &[1.0, 0.0], &mut rng))
            .collect();
        for block in actions.chunks(4) {
            assert!(block.iter().all(|&a| a == block[0]), "{actions:?}");
        }
        assert!(actions.iter().any(|&a| a != 0), "{actions:?}");
        let mut never = Explorer::new(Exploration {
            epsilon: 0.0,
            hold_cycles: 4,
        });
        assert_eq!(never.decide(&mut policy, &[1.0, 0.0], &mut rng), 0);
    }
}
