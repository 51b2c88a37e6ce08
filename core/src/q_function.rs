//! The Q-function a phase learns and a policy runs: one network (the paper's), or an ensemble
//! of independently initialised networks fitted to the same targets whose mean output is Q̂.
//!
//! Averaging the members removes most of the fit noise that makes the greedy choice swing
//! between nearly equal actions from one fit to the next (Averaged-DQN, Anschel, Baram and
//! Shimkin 2017; `docs/algorithms.md`).

use crate::mlp::Mlp;

/// One network or an ensemble of networks of one shape; Q̂ is the mean of the members' outputs.
#[derive(Clone, Debug, PartialEq)]
pub struct QFunction {
    members: Vec<Mlp>,
}

impl QFunction {
    /// The Q-function of the members; `None` when there are none or their shapes differ.
    pub fn new(members: Vec<Mlp>) -> Option<Self> {
        let first = members.first()?;
        let same = members
            .iter()
            .all(|m| m.sizes() == first.sizes() && m.activations() == first.activations());
        same.then_some(Self { members })
    }

    /// The members, the first being the network a single-network Q-function holds.
    pub fn members(&self) -> &[Mlp] {
        &self.members
    }

    /// The first member (the only one of a single network).
    pub fn first(&self) -> &Mlp {
        &self.members[0]
    }

    /// Every member's flat parameter vector, to change (the shapes stay).
    pub fn params_mut(&mut self) -> impl Iterator<Item = &mut [f32]> {
        self.members.iter_mut().map(Mlp::params_mut)
    }

    /// The number of members (1 for a single network).
    pub fn len(&self) -> usize {
        self.members.len()
    }

    /// Always false: a Q-function has at least one member.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Whether every parameter of every member is finite.
    pub fn is_finite(&self) -> bool {
        self.members.iter().all(Mlp::is_finite)
    }

    /// Q̂ for one network input: the mean of the members' outputs (allocates; for tests and tools).
    pub fn output(&self, input: &[f32]) -> f32 {
        let sum: f32 = self.members.iter().map(|m| m.output(input)).sum();
        sum / self.members.len() as f32
    }
}

impl From<Mlp> for QFunction {
    fn from(network: Mlp) -> Self {
        Self {
            members: vec![network],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::activation::Activation;

    fn linear(weight: f32, bias: f32) -> Mlp {
        Mlp::from_parts(vec![1, 1], vec![Activation::Linear], vec![weight, bias]).unwrap()
    }

    #[test]
    fn the_output_is_the_mean_of_the_members() {
        let q = QFunction::new(vec![linear(1.0, 0.0), linear(3.0, 1.0)]).unwrap();
        // (2 + 7) / 2 at x = 2.
        assert_eq!(q.output(&[2.0]), 4.5);
        assert_eq!(q.len(), 2);
        let single = QFunction::from(linear(1.0, 0.5));
        assert_eq!(single.output(&[2.0]), 2.5);
    }

    #[test]
    fn members_of_different_shapes_or_none_are_refused() {
        let wide = Mlp::zeros(vec![1, 2, 1], vec![Activation::Tanh, Activation::Linear]);
        assert!(QFunction::new(vec![linear(1.0, 0.0), wide]).is_none());
        assert!(QFunction::new(Vec::new()).is_none());
        let sigmoid = Mlp::zeros(vec![1, 1], vec![Activation::Sigmoid]);
        assert!(QFunction::new(vec![linear(1.0, 0.0), sigmoid]).is_none());
    }
}
