//! The greedy policy: the action of least Q̂, with optional ε-greedy exploration.

use rand::Rng;

use crate::action_values::ActionValues;
use crate::mlp::Mlp;
use crate::policy::{PolicyDocument, PolicyError};
use crate::scaling::InputScaling;
use crate::spec::TaskSpec;

/// A network ready to decide: scaled action inputs prepared once, every action evaluated in one
/// vector pass ([`ActionValues`]) with owned buffers, so a decision allocates nothing.
#[derive(Clone, Debug)]
pub struct GreedyPolicy {
    network: Mlp,
    scaling: InputScaling,
    /// Per action, its full raw input row with the state part left to fill.
    actions: Vec<Vec<f32>>,
    /// The scaled state of the current decision.
    input: Vec<f32>,
    values: ActionValues,
    version: u64,
}

impl GreedyPolicy {
    /// The greedy policy of `network` for `spec`, labelled `version`.
    pub fn new(spec: &TaskSpec, network: Mlp, version: u64) -> Self {
        let scaling = InputScaling::for_spec(spec);
        Self::from_parts(
            network,
            scaling,
            spec.state_dim(),
            spec.actions.clone(),
            version,
        )
    }

    /// The greedy policy of a document already verified against its task.
    pub fn from_document(doc: &PolicyDocument) -> Result<Self, PolicyError> {
        doc.check()?;
        Ok(Self::from_parts(
            doc.network(),
            doc.input_scaling.clone(),
            doc.state_dim,
            doc.actions.clone(),
            doc.version,
        ))
    }

    fn from_parts(
        network: Mlp,
        scaling: InputScaling,
        state_dim: usize,
        actions: Vec<Vec<f32>>,
        version: u64,
    ) -> Self {
        let dim = network.input_dim();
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
        let values = ActionValues::new(&network, state_dim, &scaled)
            .expect("a checked network has one input per state and action feature");
        Self {
            network,
            scaling,
            actions,
            input: vec![0.0; state_dim],
            values,
            version,
        }
    }

    /// The policy's version.
    pub fn version(&self) -> u64 {
        self.version
    }

    /// The network behind the policy.
    pub fn network(&self) -> &Mlp {
        &self.network
    }

    /// The number of actions.
    pub fn action_count(&self) -> usize {
        self.actions.len()
    }

    /// Q̂(state, a) for every action, written to `out`.
    pub fn q_values(&mut self, state: &[f32], out: &mut [f32]) {
        self.scale(state);
        self.values.evaluate(&self.input, out);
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

    /// The index of the action of least Q̂ (the first on ties).
    pub fn decide(&mut self, state: &[f32]) -> usize {
        self.scale(state);
        self.values.argmin(&self.input)
    }

    /// With probability `epsilon` a uniformly random action, else the greedy one.
    pub fn decide_exploring(&mut self, state: &[f32], epsilon: f32, rng: &mut impl Rng) -> usize {
        if epsilon > 0.0 && rng.random::<f32>() < epsilon {
            rng.random_range(0..self.actions.len())
        } else {
            self.decide(state)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::activation::Activation;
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
        let mut policy = GreedyPolicy::new(&spec, mlp, 1);
        assert_eq!(policy.decide(&[1.0, 0.0]), 0);
        let mut q = [0.0; 3];
        policy.q_values(&[1.0, 0.0], &mut q);
        assert!(q[0] < q[1] && q[1] < q[2], "{q:?}");
    }
}
