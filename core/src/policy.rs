//! The policy document: a self-describing, versioned Q-network that any client can evaluate.
//!
//! The document carries the layer sizes and activations, the weights and biases, the input
//! scaling and the action features, plus a SHA-256 content hash over a canonical binary
//! encoding (specified in `docs/protocol.md`, reproduced by [`PolicyDocument::digest`]), so a
//! robot can check what it received before it runs it. Weights cross the wire as plain
//! numbers, never as library types.

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::activation::Activation;
use crate::mlp::{Mlp, layer_shapes};
use crate::q_function::QFunction;
use crate::scaling::InputScaling;
use crate::spec::TaskSpec;

/// The value of the `format` field.
pub const FORMAT: &str = "qbatch-policy";
/// The document format version this library writes and reads.
pub const FORMAT_VERSION: u32 = 1;

/// One dense layer: `outputs × inputs` weights (row per unit) and `outputs` biases.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LayerDocument {
    /// Inputs to the layer.
    pub inputs: usize,
    /// Units in the layer.
    pub outputs: usize,
    /// The units' activation.
    pub activation: Activation,
    /// One row of `inputs` weights per unit.
    pub weights: Vec<Vec<f32>>,
    /// One bias per unit.
    pub biases: Vec<f32>,
}

/// A policy as it travels between the server and the robots.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyDocument {
    /// Always `qbatch-policy`.
    pub format: String,
    /// Always 1 for this layout.
    pub format_version: u32,
    /// The task's name.
    pub task: String,
    /// The policy version, numbered per run from 1; never goes backwards.
    pub version: u64,
    /// Observed state size; network inputs are the state followed by the action features.
    pub state_dim: usize,
    /// The action set's feature vectors, in index order.
    pub actions: Vec<Vec<f32>>,
    /// `x' = (x − offset) · scale` per network input.
    pub input_scaling: InputScaling,
    /// The layers from input to output; the last has one unit, Q̂(s, a).
    pub layers: Vec<LayerDocument>,
    /// The further members of an ensemble, each laid out like `layers` with the same sizes and
    /// activations; Q̂(s, a) is then the mean of the outputs of `layers` and every member
    /// ([`TaskSpec`]'s `network.ensemble`). Absent (and not hashed) for a single network, so
    /// such a policy is the same document, with the same hash, as before the field existed.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub ensemble: Vec<Vec<LayerDocument>>,
    /// Control cycles each decision is held, as the policy was learned
    /// ([`TaskSpec::decision_cycles`]); range [1, 100]. Absent (and not hashed) when 1, so a
    /// policy deciding every cycle is the same document, with the same hash, as before the
    /// field existed.
    #[serde(default = "one_cycle", skip_serializing_if = "is_one_cycle")]
    pub decision_cycles: u32,
    /// `sha256:` and the hex digest of the canonical encoding.
    pub content_hash: String,
}

fn one_cycle() -> u32 {
    1
}

fn is_one_cycle(cycles: &u32) -> bool {
    *cycles == 1
}

/// One network's layers as documents.
fn layer_documents(network: &Mlp) -> Vec<LayerDocument> {
    let params = network.params();
    layer_shapes(network.sizes())
        .into_iter()
        .zip(network.activations())
        .map(|(s, &activation)| LayerDocument {
            inputs: s.inputs,
            outputs: s.outputs,
            activation,
            weights: (0..s.outputs)
                .map(|j| params[s.weights + j * s.inputs..s.weights + (j + 1) * s.inputs].to_vec())
                .collect(),
            biases: params[s.biases..s.biases + s.outputs].to_vec(),
        })
        .collect()
}

/// The network of one member's layers (checked to fit together).
fn network_of(layers: &[LayerDocument]) -> Mlp {
    let mut sizes = vec![layers[0].inputs];
    sizes.extend(layers.iter().map(|l| l.outputs));
    let activations = layers.iter().map(|l| l.activation).collect();
    let params = layers
        .iter()
        .flat_map(|l| l.weights.iter().flatten().chain(&l.biases).copied())
        .collect();
    Mlp::from_parts(sizes, activations, params).expect("a checked document has a consistent shape")
}

/// The layer sizes, input first, and the activations of one member's layers.
fn shape_of(layers: &[LayerDocument]) -> (Vec<usize>, Vec<Activation>) {
    let sizes = std::iter::once(layers[0].inputs)
        .chain(layers.iter().map(|l| l.outputs))
        .collect();
    (sizes, layers.iter().map(|l| l.activation).collect())
}

/// Why a policy document is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PolicyError {
    /// Not JSON of this format.
    #[error("the document does not decode: {0}")]
    Decode(String),
    /// An unknown `format` or `format_version`.
    #[error("unsupported format {0}")]
    Format(String),
    /// The stated hash is not the hash of the content.
    #[error("content hash mismatch: stated {stated}, computed {computed}")]
    Hash {
        /// The hash in the document.
        stated: String,
        /// The hash of the content.
        computed: String,
    },
    /// Layer sizes, weights, scaling or actions do not fit together or the expected task.
    #[error("shape: {0}")]
    Shape(String),
    /// A weight, bias, scaling value or action feature is NaN or infinite.
    #[error("non-finite value in {0}")]
    NonFinite(String),
    /// The version is older than the one already in use.
    #[error("version {got} is older than the version {current} in use")]
    Stale {
        /// The document's version.
        got: u64,
        /// The version in use.
        current: u64,
    },
}

impl PolicyDocument {
    /// The document of a Q-function learned for `spec`, as version `version`, with its hash.
    pub fn from_network(spec: &TaskSpec, network: &QFunction, version: u64) -> Self {
        let mut members = network.members().iter().map(layer_documents);
        let layers = members.next().expect("a Q-function has a first member");
        let mut doc = Self {
            format: FORMAT.into(),
            format_version: FORMAT_VERSION,
            task: spec.name.clone(),
            version,
            state_dim: spec.state_dim(),
            actions: spec.actions.clone(),
            input_scaling: spec.input_scaling(),
            layers,
            ensemble: members.collect(),
            decision_cycles: spec.decision_cycles,
            content_hash: String::new(),
        };
        doc.content_hash = doc.digest();
        doc
    }

    /// Decodes and fully checks a document received as bytes (see [`PolicyDocument::verify`]).
    pub fn decode(bytes: &[u8]) -> Result<Self, PolicyError> {
        let doc: Self =
            serde_json::from_slice(bytes).map_err(|e| PolicyError::Decode(e.to_string()))?;
        doc.check()?;
        Ok(doc)
    }

    /// The canonical SHA-256 digest, `sha256:<hex>`, of everything but the hash field.
    ///
    /// Encoding (little-endian): the bytes `qbatch-policy/1\n`; the task name as u32 length and
    /// UTF-8; version u64; state_dim u32; action count u32 and feature count u32, then every
    /// feature f32 in order; input count u32, then every offset f32, then every scale f32;
    /// layer count u32, then per layer inputs u32, outputs u32, activation name as u32 length
    /// and UTF-8, weights f32 row by row, biases f32; then, only when `decision_cycles` is not
    /// 1, the bytes `decision_cycles` and the value as u32; then, only when `ensemble` is not
    /// empty, the bytes `ensemble`, the member count u32 and every member's layers encoded as
    /// the layers above (layer count, then per layer).
    pub fn digest(&self) -> String {
        let mut h = Sha256::new();
        let u32le = |h: &mut Sha256, v: usize| h.update((v as u32).to_le_bytes());
        let f32s = |h: &mut Sha256, vs: &[f32]| {
            for v in vs {
                h.update(v.to_le_bytes());
            }
        };
        h.update(format!("{}/{}\n", self.format, self.format_version).as_bytes());
        u32le(&mut h, self.task.len());
        h.update(self.task.as_bytes());
        h.update(self.version.to_le_bytes());
        u32le(&mut h, self.state_dim);
        u32le(&mut h, self.actions.len());
        u32le(&mut h, self.actions.first().map_or(0, Vec::len));
        for a in &self.actions {
            f32s(&mut h, a);
        }
        u32le(&mut h, self.input_scaling.offset.len());
        f32s(&mut h, &self.input_scaling.offset);
        f32s(&mut h, &self.input_scaling.scale);
        let layers = |h: &mut Sha256, layers: &[LayerDocument]| {
            u32le(h, layers.len());
            for l in layers {
                u32le(h, l.inputs);
                u32le(h, l.outputs);
                let name = l.activation.name();
                u32le(h, name.len());
                h.update(name.as_bytes());
                for row in &l.weights {
                    f32s(h, row);
                }
                f32s(h, &l.biases);
            }
        };
        layers(&mut h, &self.layers);
        if self.decision_cycles != 1 {
            h.update(b"decision_cycles");
            u32le(&mut h, self.decision_cycles as usize);
        }
        if !self.ensemble.is_empty() {
            h.update(b"ensemble");
            u32le(&mut h, self.ensemble.len());
            for member in &self.ensemble {
                layers(&mut h, member);
            }
        }
        format!("sha256:{}", hex::encode(h.finalize()))
    }

    /// Checks the format, the hash, that every part fits together and that every number is finite.
    pub fn check(&self) -> Result<(), PolicyError> {
        if self.format != FORMAT || self.format_version != FORMAT_VERSION {
            return Err(PolicyError::Format(format!(
                "{}/{}",
                self.format, self.format_version
            )));
        }
        let computed = self.digest();
        if computed != self.content_hash {
            return Err(PolicyError::Hash {
                stated: self.content_hash.clone(),
                computed,
            });
        }
        let shape = |m: String| Err(PolicyError::Shape(m));
        let most = crate::spec::limits::MAX_DECISION_CYCLES;
        if !(1..=most).contains(&self.decision_cycles) {
            return shape(format!(
                "decision_cycles must be in [1, {most}], got {}",
                self.decision_cycles
            ));
        }
        let action_dim = self.actions.first().map_or(0, Vec::len);
        if self.actions.is_empty() || action_dim == 0 {
            return shape("the action set is empty".into());
        }
        if self.actions.iter().any(|a| a.len() != action_dim) {
            return shape("actions have different feature counts".into());
        }
        let input_dim = self.state_dim + action_dim;
        if self.input_scaling.offset.len() != input_dim
            || self.input_scaling.scale.len() != input_dim
        {
            return shape(format!("input scaling must have {input_dim} entries"));
        }
        if self.layers.is_empty() {
            return shape("no layers".into());
        }
        let mut width = input_dim;
        for (i, l) in self.layers.iter().enumerate() {
            if l.inputs != width || l.outputs == 0 {
                return shape(format!(
                    "layer {i} takes {} inputs, the previous layer gives {width}",
                    l.inputs
                ));
            }
            if l.weights.len() != l.outputs
                || l.weights.iter().any(|r| r.len() != l.inputs)
                || l.biases.len() != l.outputs
            {
                return shape(format!("layer {i} weights or biases do not match its size"));
            }
            width = l.outputs;
        }
        if width != 1 {
            return shape("the last layer must have one output".into());
        }
        let most = crate::spec::limits::MAX_ENSEMBLE as usize;
        if self.ensemble.len() + 1 > most {
            return shape(format!(
                "an ensemble has at most {most} members, got {}",
                self.ensemble.len() + 1
            ));
        }
        for (m, member) in self.ensemble.iter().enumerate() {
            let fits = member.len() == self.layers.len()
                && member.iter().zip(&self.layers).all(|(l, first)| {
                    l.inputs == first.inputs
                        && l.outputs == first.outputs
                        && l.activation == first.activation
                        && l.weights.len() == l.outputs
                        && l.weights.iter().all(|r| r.len() == l.inputs)
                        && l.biases.len() == l.outputs
                });
            if !fits {
                return shape(format!(
                    "ensemble member {} does not have the layers' sizes and activations",
                    m + 1
                ));
            }
        }
        let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
        if !self.actions.iter().all(|a| finite(a)) {
            return Err(PolicyError::NonFinite("actions".into()));
        }
        if !finite(&self.input_scaling.offset) || !finite(&self.input_scaling.scale) {
            return Err(PolicyError::NonFinite("input_scaling".into()));
        }
        for (i, l) in self.layers.iter().enumerate() {
            if !l.weights.iter().all(|r| finite(r)) || !finite(&l.biases) {
                return Err(PolicyError::NonFinite(format!("layers[{i}]")));
            }
        }
        for (m, member) in self.ensemble.iter().enumerate() {
            for (i, l) in member.iter().enumerate() {
                if !l.weights.iter().all(|r| finite(r)) || !finite(&l.biases) {
                    return Err(PolicyError::NonFinite(format!("ensemble[{m}][{i}]")));
                }
            }
        }
        Ok(())
    }

    /// Checks the document as [`PolicyDocument::check`] does, and that it is a policy for
    /// `spec` (same state size, actions and layer sizes) no older than `current_version`.
    pub fn verify(&self, spec: &TaskSpec, current_version: Option<u64>) -> Result<(), PolicyError> {
        self.check()?;
        if self.state_dim != spec.state_dim() || self.actions != spec.actions {
            return Err(PolicyError::Shape(format!(
                "not a policy for the task {}: state size or action set differ",
                spec.name
            )));
        }
        let (sizes, acts) = shape_of(&self.layers);
        if sizes != spec.layer_sizes() {
            return Err(PolicyError::Shape(format!(
                "layer sizes {sizes:?}, the task needs {:?}",
                spec.layer_sizes()
            )));
        }
        if self.decision_cycles != spec.decision_cycles {
            return Err(PolicyError::Shape(format!(
                "the policy was learned deciding every {} cycles, the task spec decides every {}",
                self.decision_cycles, spec.decision_cycles
            )));
        }
        if acts != spec.network.activations() {
            return Err(PolicyError::Shape(
                "activations differ from the task's".into(),
            ));
        }
        let members = self.ensemble.len() + 1;
        if members != spec.network.ensemble as usize {
            return Err(PolicyError::Shape(format!(
                "the policy has {members} networks, the task spec's ensemble has {}",
                spec.network.ensemble
            )));
        }
        if let Some(current) = current_version
            && self.version < current
        {
            return Err(PolicyError::Stale {
                got: self.version,
                current,
            });
        }
        Ok(())
    }

    /// The Q-function in the document: the layers' network, then every ensemble member (call
    /// after a successful check).
    pub fn q_function(&self) -> QFunction {
        let members = std::iter::once(&self.layers)
            .chain(&self.ensemble)
            .map(|layers| network_of(layers))
            .collect();
        QFunction::new(members).expect("a checked document's members share one shape")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::presets;
    use rand::SeedableRng;

    fn document() -> PolicyDocument {
        let spec = presets::dribble();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let learner = crate::fitted_q::FittedQ::new(&spec, Default::default());
        PolicyDocument::from_network(&spec, &learner.fresh_network(&mut rng), 7)
    }

    #[test]
    fn a_document_round_trips_through_json_with_the_same_network_and_hash() {
        let doc = document();
        let bytes = serde_json::to_vec(&doc).unwrap();
        let back = PolicyDocument::decode(&bytes).unwrap();
        assert_eq!(back, doc);
        assert_eq!(back.digest(), doc.content_hash);
        let spec = presets::dribble();
        back.verify(&spec, Some(7)).unwrap();
        let input = [0.1f32; 8];
        assert_eq!(
            back.q_function().output(&input),
            doc.q_function().output(&input)
        );
    }

    #[test]
    fn a_document_carries_its_decision_cycles_and_one_cycle_leaves_it_as_before() {
        let every_cycle = TaskSpec {
            decision_cycles: 1,
            ..presets::dribble()
        };
        let one = PolicyDocument::from_network(&every_cycle, &document().q_function(), 7);
        let json = serde_json::to_value(&one).unwrap();
        assert!(json.get("decision_cycles").is_none(), "{json}");
        assert_eq!(one.decision_cycles, 1);

        let spec = TaskSpec {
            decision_cycles: 3,
            ..presets::dribble()
        };
        let held = PolicyDocument::from_network(&spec, &one.q_function(), 7);
        assert_eq!(held.decision_cycles, 3);
        assert_ne!(held.content_hash, one.content_hash, "N is hashed");
        let bytes = serde_json::to_vec(&held).unwrap();
        let back = PolicyDocument::decode(&bytes).unwrap();
        assert_eq!(back.decision_cycles, 3);
        back.verify(&spec, None).unwrap();
        assert_eq!(
            crate::GreedyPolicy::from_document(&back)
                .unwrap()
                .decision_cycles(),
            3
        );
        // Run the way it was learned, or not at all.
        let e = back.verify(&every_cycle, None).unwrap_err();
        assert!(e.to_string().contains("every 3 cycles"), "{e}");
        assert!(matches!(
            one.verify(&spec, None),
            Err(PolicyError::Shape(_))
        ));
        // The value is covered by the hash and range-checked.
        let mut tampered = back.clone();
        tampered.decision_cycles = 2;
        assert!(matches!(tampered.check(), Err(PolicyError::Hash { .. })));
        tampered.decision_cycles = 0;
        tampered.content_hash = tampered.digest();
        assert!(matches!(tampered.check(), Err(PolicyError::Shape(_))));
    }

    #[test]
    fn tampering_is_detected() {
        let spec = presets::dribble();
        let mut doc = document();
        doc.layers[1].weights[3][4] += 1e-3;
        assert!(matches!(doc.check(), Err(PolicyError::Hash { .. })));

        let mut doc = document();
        doc.layers[0].biases[0] = f32::NAN;
        doc.content_hash = doc.digest();
        assert!(matches!(doc.check(), Err(PolicyError::NonFinite(_))));

        let doc = document();
        assert!(matches!(
            doc.verify(&spec, Some(8)),
            Err(PolicyError::Stale { .. })
        ));
        assert!(matches!(
            doc.verify(&presets::pass(), None),
            Err(PolicyError::Shape(_))
        ));
    }

    #[test]
    fn an_ensemble_travels_as_one_document_whose_hash_covers_every_member() {
        let spec = TaskSpec {
            network: crate::spec::NetworkSpec {
                ensemble: 3,
                ..presets::dribble().network
            },
            ..presets::dribble()
        };
        let learner = crate::fitted_q::FittedQ::new(&spec, Default::default());
        let q = learner.fresh_network(&mut rand_chacha::ChaCha8Rng::seed_from_u64(2));
        let doc = PolicyDocument::from_network(&spec, &q, 4);
        assert_eq!(doc.ensemble.len(), 2);
        let back = PolicyDocument::decode(&serde_json::to_vec(&doc).unwrap()).unwrap();
        back.verify(&spec, None).unwrap();
        assert_eq!(back.q_function(), q);
        let input = [0.2f32; 8];
        assert_eq!(back.q_function().output(&input), q.output(&input));

        // A single network writes no ensemble field and keeps the hash it had before.
        let single =
            PolicyDocument::from_network(&presets::dribble(), &q.first().clone().into(), 4);
        assert!(
            serde_json::to_value(&single)
                .unwrap()
                .get("ensemble")
                .is_none()
        );
        let mut dropped = doc.clone();
        dropped.ensemble.clear();
        assert_eq!(dropped.digest(), single.digest());
        assert_ne!(doc.content_hash, single.content_hash);

        // Every member is hashed, shape-checked and finite-checked; the count must match.
        let mut tampered = doc.clone();
        tampered.ensemble[1][2].biases[0] += 1e-3;
        assert!(matches!(tampered.check(), Err(PolicyError::Hash { .. })));
        let mut short = doc.clone();
        short.ensemble[0][1].weights.pop();
        short.content_hash = short.digest();
        assert!(matches!(short.check(), Err(PolicyError::Shape(_))));
        let mut nan = doc.clone();
        nan.ensemble[0][0].weights[0][0] = f32::NAN;
        nan.content_hash = nan.digest();
        assert!(matches!(nan.check(), Err(PolicyError::NonFinite(_))));
        let e = doc.verify(&presets::dribble(), None).unwrap_err();
        assert!(e.to_string().contains("3 networks"), "{e}");
        assert!(matches!(
            single.verify(&spec, None),
            Err(PolicyError::Shape(_))
        ));
    }
}
