//! The greedy policy: the action of least Q̂, with optional ε-greedy exploration, which may
//! follow one ensemble member or an optimism bonus from the members' spread instead of the mean.

use rand::Rng;

use crate::action_values::ActionValues;
use crate::policy::{PolicyDocument, PolicyError};
use crate::q_function::QFunction;
use crate::scaling::InputScaling;
use crate::spec::{EnsembleExploration, Exploration, TaskSpec};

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
    /// An ensemble's mean Q̂ per action, one member's Q̂ and the members' summed squares
    /// (unused for a single network).
    mean: Vec<f32>,
    member: Vec<f32>,
    squares: Vec<f32>,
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
            squares: vec![0.0; count],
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

    /// The number of networks whose mean is Q̂ (1 for a single network).
    pub fn member_count(&self) -> usize {
        self.values.len()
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
        self.ensemble_moments(false);
    }

    /// [`Self::ensemble_mean`], and with `squares` also the members' summed squares of Q̂ per
    /// action into `squares`, from the same evaluations.
    fn ensemble_moments(&mut self, squares: bool) {
        self.mean.fill(0.0);
        if squares {
            self.squares.fill(0.0);
        }
        for values in &mut self.values {
            values.evaluate(&self.input, &mut self.member);
            for (m, q) in self.mean.iter_mut().zip(&self.member) {
                *m += q;
            }
            if squares {
                for (s, q) in self.squares.iter_mut().zip(&self.member) {
                    *s += q * q;
                }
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
        least(&self.mean)
    }

    /// The greedy action of member `member` alone (`member < member_count()`; the first on
    /// ties, never a NaN).
    pub fn decide_member(&mut self, state: &[f32], member: usize) -> usize {
        self.scale(state);
        self.values[member].argmin(&self.input)
    }

    /// The action of least `mean − kappa · spread`, with `spread` the members' (population)
    /// standard deviation of Q̂ for that action: the greedy action with an optimism bonus where
    /// the members disagree. With one network the spread is 0 and this is [`Self::decide`].
    pub fn decide_optimistic(&mut self, state: &[f32], kappa: f32) -> usize {
        self.scale(state);
        self.ensemble_moments(true);
        let count = self.values.len() as f32;
        for (m, s) in self.mean.iter_mut().zip(&self.squares) {
            let spread = (s / count - *m * *m).max(0.0).sqrt();
            *m -= kappa * spread;
        }
        least(&self.mean)
    }
}

/// The index of the least value (the first on ties; a NaN is never chosen).
fn least(values: &[f32]) -> usize {
    let mut best = (0, f32::INFINITY);
    for (a, &q) in values.iter().enumerate() {
        if q < best.1 {
            best = (a, q);
        }
    }
    best.0
}

/// ε-greedy exploration whose random actions are held: when no random action is running,
/// each cycle starts one with probability ε (drawn uniformly from the action set) and keeps
/// it for [`Exploration::hold_cycles`] cycles; otherwise the greedy action is taken.
///
/// With `hold_cycles = 1` this is plain ε-greedy: one draw per cycle, and a second for the
/// random action. Under held decisions ([`TaskSpec::decision_cycles`] > 1) it is asked once
/// per decision, so ε is a probability per decision and `hold_cycles` counts decisions.
///
/// With [`Exploration::ensemble`] set, the action taken when no random one is running is the
/// followed member's greedy action ([`EnsembleExploration::FollowMember`]: the member is drawn
/// uniformly at the episode's first decision, before its ε draw, and kept to the episode's
/// end) or the optimistic one ([`GreedyPolicy::decide_optimistic`]). Without it the draws are
/// plain ε-greedy's, in the same order.
/// Create one per episode (or call [`Explorer::restart`]) so no hold or followed member
/// crosses episodes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Explorer {
    exploration: Exploration,
    action: usize,
    left: u32,
    /// The member this episode follows, once drawn.
    member: Option<usize>,
}

impl Explorer {
    /// An explorer with nothing held yet.
    pub fn new(exploration: Exploration) -> Self {
        Self {
            exploration,
            action: 0,
            left: 0,
            member: None,
        }
    }

    /// Drops a held action and the followed member (call at the start of an episode).
    pub fn restart(&mut self) {
        self.left = 0;
        self.member = None;
    }

    /// The member this episode follows, once drawn (follow-member exploration only).
    pub fn member(&self) -> Option<usize> {
        self.member
    }

    /// The action for `state`: the held random one, a new random one, or the greedy one (of
    /// the mean, the followed member or the optimistic values).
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
        if self.exploration.ensemble == Some(EnsembleExploration::FollowMember)
            && self.member.is_none()
        {
            self.member = Some(rng.random_range(0..policy.member_count()));
        }
        let epsilon = self.exploration.epsilon;
        if epsilon > 0.0 && rng.random::<f32>() < epsilon {
            self.action = rng.random_range(0..policy.action_count());
            self.left = self.exploration.hold_cycles.saturating_sub(1);
            return self.action;
        }
        match (self.exploration.ensemble, self.member) {
            (Some(EnsembleExploration::FollowMember), Some(member)) => {
                // A policy with fewer members than the one the member was drawn for (a new
                // version within the episode) follows its last member.
                policy.decide_member(state, member.min(policy.member_count() - 1))
            }
            (Some(EnsembleExploration::Optimism { kappa }), _) => {
                policy.decide_optimistic(state, kappa)
            }
            _ => policy.decide(state),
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
            ensemble: None,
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
            ensemble: None,
        });
        assert_eq!(never.decide(&mut policy, &[1.0, 0.0], &mut rng), 0);
    }

    /// A random three-member ensemble for the cart-pole, wide enough that members disagree.
    fn disagreeing_ensemble() -> (TaskSpec, GreedyPolicy) {
        use rand::SeedableRng;
        let mut spec = presets::cartpole();
        spec.network.ensemble = 3;
        spec.network.init_scale = 3.0;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let network = crate::FittedQ::new(&spec, Default::default()).fresh_network(&mut rng);
        let policy = GreedyPolicy::new(&spec, network, 1);
        (spec, policy)
    }

    /// A state anywhere within the cart-pole's bounds.
    fn cartpole_state(rng: &mut impl Rng) -> Vec<f32> {
        presets::cartpole()
            .state_bounds
            .iter()
            .map(|b| rng.random_range(b.low..b.high))
            .collect()
    }

    #[test]
    fn member_exploration_follows_one_member_for_a_whole_episode_and_others_in_others() {
        use rand::SeedableRng;
        let (_, mut policy) = disagreeing_ensemble();
        let exploration = Exploration {
            ensemble: Some(EnsembleExploration::FollowMember),
            ..Exploration::epsilon_greedy(0.0)
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let mut states = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut explorer = Explorer::new(exploration);
        let (mut followed, mut off_the_mean) = (Vec::new(), 0);
        for _ in 0..12 {
            explorer.restart();
            assert_eq!(explorer.member(), None);
            for step in 0..50 {
                let s = cartpole_state(&mut states);
                let action = explorer.decide(&mut policy, &s, &mut rng);
                let member = explorer.member().expect("drawn at the first decision");
                if step > 0 {
                    assert_eq!(Some(&member), followed.last(), "one member per episode");
                } else {
                    followed.push(member);
                }
                assert_eq!(action, policy.decide_member(&s, member));
                off_the_mean += usize::from(action != policy.decide(&s));
            }
        }
        let mut distinct = followed.clone();
        distinct.sort_unstable();
        distinct.dedup();
        assert_eq!(
            distinct,
            vec![0, 1, 2],
            "members over episodes: {followed:?}"
        );
        assert!(
            off_the_mean > 0,
            "the members never disagreed with the mean"
        );

        // Seeded: the same draws follow the same members.
        let mut again = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let mut states = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut replay = Explorer::new(exploration);
        for &member in &followed {
            replay.restart();
            for _ in 0..50 {
                replay.decide(&mut policy, &cartpole_state(&mut states), &mut again);
            }
            assert_eq!(replay.member(), Some(member));
        }
    }

    #[test]
    fn member_exploration_keeps_epsilons_random_actions_on_top() {
        use rand::SeedableRng;
        let (_, mut policy) = disagreeing_ensemble();
        let mut explorer = Explorer::new(Exploration {
            ensemble: Some(EnsembleExploration::FollowMember),
            ..Exploration::epsilon_greedy(0.5)
        });
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(6);
        let mut states = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut random = 0;
        for _ in 0..200 {
            let s = cartpole_state(&mut states);
            let action = explorer.decide(&mut policy, &s, &mut rng);
            let member = explorer.member().expect("drawn");
            random += usize::from(action != policy.decide_member(&s, member));
        }
        // Half the decisions are random, half of those pick the other of two actions.
        assert!(
            (20..80).contains(&random),
            "{random} off the member's greedy action"
        );
    }

    #[test]
    fn optimistic_decisions_take_the_least_mean_minus_kappa_spread() {
        use rand::SeedableRng;
        let (spec, mut policy) = disagreeing_ensemble();
        let mut members: Vec<GreedyPolicy> = policy
            .network()
            .members()
            .iter()
            .map(|m| GreedyPolicy::new(&spec, m.clone().into(), 1))
            .collect();
        let mut states = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let kappa = 1.5;
        let mut changed = 0;
        for _ in 0..300 {
            let s = cartpole_state(&mut states);
            let q: Vec<[f32; 2]> = members
                .iter_mut()
                .map(|m| {
                    let mut q = [0.0; 2];
                    m.q_values(&s, &mut q);
                    q
                })
                .collect();
            // Brute force: mean and population standard deviation per action.
            let score = |a: usize| {
                let n = q.len() as f64;
                let mean = q.iter().map(|v| f64::from(v[a])).sum::<f64>() / n;
                let var = q
                    .iter()
                    .map(|v| (f64::from(v[a]) - mean).powi(2))
                    .sum::<f64>()
                    / n;
                mean - f64::from(kappa) * var.sqrt()
            };
            let (s0, s1) = (score(0), score(1));
            if (s0 - s1).abs() < 1e-4 {
                continue;
            }
            let want = usize::from(s1 < s0);
            assert_eq!(policy.decide_optimistic(&s, kappa), want, "{s:?}");
            changed += usize::from(want != policy.decide(&s));
        }
        assert!(changed > 0, "the bonus never changed a decision");
        assert_eq!(
            (0..50)
                .map(|_| cartpole_state(&mut states))
                .filter(|s| policy.decide_optimistic(s, 0.0) != policy.decide(s))
                .count(),
            0,
            "κ = 0 is the greedy policy"
        );
    }

    #[test]
    fn plain_epsilon_greedy_draws_nothing_more_than_before() {
        use rand::SeedableRng;
        // One draw per decision and one per random action, as stated directly above: the
        // member mode's draw is only made when the mode is set.
        let (_, mut policy) = disagreeing_ensemble();
        let mut a = rand_chacha::ChaCha8Rng::seed_from_u64(10);
        let mut b = a.clone();
        let mut explorer = Explorer::new(Exploration::epsilon_greedy(0.2));
        for _ in 0..100 {
            explorer.decide(&mut policy, &[0.0; 4], &mut a);
            if b.random::<f32>() < 0.2 {
                b.random_range(0..2usize);
            }
        }
        assert_eq!(a.random::<u64>(), b.random::<u64>());
        assert_eq!(explorer.member(), None);
    }
}
