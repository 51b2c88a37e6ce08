//! Task specs: everything the learner needs to know about a task, as plain data.
//!
//! A spec is validated once, up front ([`TaskSpec::validate`]); every message names the
//! field, the allowed range and the value given.

use serde::{Deserialize, Serialize};

use crate::activation::Activation;
use crate::adam::AdamConfig;
use crate::field_error::FieldError;
use crate::rprop::RpropConfig;
use crate::scaling::InputScaling;
use crate::targets::UpdateRule;

/// Limits on the size of a spec, so a spec sent over the network cannot ask for unbounded work.
pub mod limits {
    /// Most state dimensions.
    pub const MAX_STATE_DIM: usize = 64;
    /// Most actions in the action set.
    pub const MAX_ACTIONS: usize = 64;
    /// Most features per action.
    pub const MAX_ACTION_FEATURES: usize = 16;
    /// Most hidden layers.
    pub const MAX_HIDDEN_LAYERS: usize = 4;
    /// Most units per hidden layer.
    pub const MAX_HIDDEN_UNITS: usize = 256;
    /// Most evaluation loops per phase.
    pub const MAX_LOOPS: u32 = 100;
    /// Most epochs per fit.
    pub const MAX_EPOCHS: u32 = 10_000;
    /// Most episodes per interaction phase.
    pub const MAX_EPISODES_PER_PHASE: u32 = 10_000;
    /// Most hint-to-goal states.
    pub const MAX_HINTS: usize = 64;
    /// Most repeats of one hint state per action.
    pub const MAX_HINT_REPEATS: u32 = 10_000;
    /// Most steps in one episode.
    pub const MAX_EPISODE_STEPS: usize = 10_000;
    /// Most cycles an exploratory action is held.
    pub const MAX_HOLD_CYCLES: u32 = 1_000;
    /// Largest optimism bonus per unit of the members' spread.
    pub const MAX_OPTIMISM_KAPPA: f32 = 100.0;
    /// Most control cycles one decision of the learned controller is held.
    pub const MAX_DECISION_CYCLES: u32 = 100;
    /// Most networks in a Q-function's ensemble.
    pub const MAX_ENSEMBLE: u32 = 16;
}

/// The inclusive range `[low, high]` a state dimension is expected to lie in; used to scale inputs.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Bounds {
    /// The lowest expected value.
    pub low: f32,
    /// The highest expected value.
    pub high: f32,
}

impl Bounds {
    /// The range `[low, high]`.
    pub const fn new(low: f32, high: f32) -> Self {
        Self { low, high }
    }
}

/// The shape of the Q-function network (inputs are the state followed by the action features).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NetworkSpec {
    /// Units per hidden layer, e.g. `[20, 20]`.
    pub hidden: Vec<usize>,
    /// Activation of every hidden unit.
    #[serde(default = "default_hidden_activation")]
    pub hidden_activation: Activation,
    /// Activation of the single output unit.
    #[serde(default = "default_output_activation")]
    pub output_activation: Activation,
    /// Initial weights are drawn uniformly from `±init_scale / sqrt(fan_in)`; range (0, 10].
    #[serde(default = "default_init_scale")]
    pub init_scale: f32,
    /// Networks of this shape in the Q-function, each initialised independently and fitted to
    /// the same targets; Q̂ is their mean ([`crate::q_function::QFunction`]). Range [1, 16];
    /// 1 is the paper's single network, and a spec without the field reads (and writes) as 1.
    #[serde(default = "default_ensemble", skip_serializing_if = "is_single")]
    pub ensemble: u32,
    /// How the members of an ensemble are fitted ([`EnsembleFit`]); a spec without the field
    /// reads (and writes) as `independent`.
    #[serde(default, skip_serializing_if = "EnsembleFit::is_independent")]
    pub ensemble_fit: EnsembleFit,
    /// One activation per hidden layer, in place of `hidden_activation` (NFQ2.0's ReLU, ReLU,
    /// tanh); absent (the default, and not written): every hidden layer's is `hidden_activation`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hidden_activations: Option<Vec<Activation>>,
}

impl NetworkSpec {
    /// The activation of every layer, the hidden ones first and the output unit's last.
    pub fn activations(&self) -> Vec<Activation> {
        let mut acts = match &self.hidden_activations {
            Some(per_layer) => per_layer.clone(),
            None => vec![self.hidden_activation; self.hidden.len()],
        };
        acts.push(self.output_activation);
        acts
    }
}

/// How each fit moves the network's weights.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Optimizer {
    /// The paper's: `epochs` full-batch iRprop⁻ epochs with the spec's `rprop` parameters.
    #[default]
    Rprop,
    /// NFQ2.0's: `epochs` passes of Adam over reshuffled minibatches ([`AdamConfig`]).
    Adam(AdamConfig),
}

impl Optimizer {
    fn is_rprop(&self) -> bool {
        *self == Optimizer::Rprop
    }
}

/// How each policy-evaluation loop fits an ensemble's members.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EnsembleFit {
    /// Every loop fits every member, each from its own initial weights: `ensemble` fits a loop.
    #[default]
    Independent,
    /// Every loop fits one network, which replaces the oldest member: Q̂ is the mean of the
    /// last `ensemble` fits (Averaged-DQN's average over the latest estimates), at the cost of
    /// one fit a loop.
    Rolling,
}

impl EnsembleFit {
    fn is_independent(&self) -> bool {
        *self == EnsembleFit::Independent
    }
}

fn default_ensemble() -> u32 {
    1
}

fn is_single(members: &u32) -> bool {
    *members == 1
}

fn default_hidden_activation() -> Activation {
    Activation::Tanh
}
fn default_output_activation() -> Activation {
    Activation::Sigmoid
}
fn default_init_scale() -> f32 {
    1.0
}

/// Whether each policy-evaluation loop fits a freshly initialised network or continues from the last fit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FitStart {
    /// New random weights for every loop (the default: warm starts with γ = 1 drift and diverge).
    Fresh,
    /// Start every fit from the previous loop's weights.
    Warm,
}

/// A hint-to-goal state: added with every action and target 0, `repeat` times per action.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Hint {
    /// The goal state, in the learner's (observed) state space.
    pub state: Vec<f32>,
    /// Copies per action; range [1, 10000].
    pub repeat: u32,
}

/// How the agent explores while collecting episodes.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Exploration {
    /// Probability per control cycle of starting a uniformly random action; range [0, 1].
    pub epsilon: f32,
    /// Control cycles a random action is held once started (1: plain ε-greedy); range
    /// [1, 1000]. One cycle of a different set-point barely changes where a task goes, so
    /// held random actions are what shows the learner the return of *doing* an action.
    #[serde(default = "default_hold_cycles")]
    pub hold_cycles: u32,
    /// Which action an exploring episode takes when it does not take a random one
    /// ([`EnsembleExploration`]); absent (the default, and not written): the greedy action of
    /// the members' mean, plain ε-greedy. Needs `network.ensemble` ≥ 2.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ensemble: Option<EnsembleExploration>,
}

impl Exploration {
    /// ε-greedy with each random action held for one cycle.
    pub const fn epsilon_greedy(epsilon: f32) -> Self {
        Self {
            epsilon,
            hold_cycles: 1,
            ensemble: None,
        }
    }
}

/// Exploration that uses an ensemble's disagreement: where the data is thin the members'
/// Q̂ differ, so acting on one member, or on the members' spread, tries what the mean would not.
/// ε-greedy's random actions still apply on top (`epsilon` 0 turns them off).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "mode", rename_all = "snake_case")]
pub enum EnsembleExploration {
    /// Each episode follows one member greedily, drawn uniformly when it first decides
    /// (bootstrapped DQN's exploration, Osband et al. 2016).
    FollowMember,
    /// Greedy on `mean − kappa · spread` of the members' Q̂ per action (spread: their standard
    /// deviation), an optimism bonus: costs are minimised, so an action the members disagree
    /// on looks cheaper.
    Optimism {
        /// The bonus per unit of spread; range (0, 100].
        kappa: f32,
    },
}

fn default_hold_cycles() -> u32 {
    1
}

/// Everything the learner needs to know about a task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TaskSpec {
    /// A short name, e.g. `rotate`.
    pub name: String,
    /// Expected range of each observed state dimension (its length is the state size).
    pub state_bounds: Vec<Bounds>,
    /// The action set: one feature vector per action (e.g. commanded velocities), all the same length.
    pub actions: Vec<Vec<f32>>,
    /// The Q-network's shape.
    pub network: NetworkSpec,
    /// Discount factor γ; range [0, 1].
    pub gamma: f32,
    /// The update rule that builds the training targets.
    pub rule: UpdateRule,
    /// Policy-evaluation loops K per phase; range [1, 100].
    pub loops: u32,
    /// Epochs E per fit (full-batch RProp epochs, or Adam passes over the patterns); range
    /// [1, 10000].
    pub epochs: u32,
    /// New episodes that trigger a learning phase; range [1, 10000].
    pub episodes_per_phase: u32,
    /// Hint-to-goal states (may be empty).
    #[serde(default)]
    pub hints: Vec<Hint>,
    /// Exploration while collecting.
    pub exploration: Exploration,
    /// Fresh or warm-started fits.
    pub fit_start: FitStart,
    /// Training targets are clipped to this range (needed for a bounded output unit).
    #[serde(default)]
    pub target_range: Option<Bounds>,
    /// Steps after which an episode is truncated; range [1, 10000].
    pub max_steps: u32,
    /// RProp parameters.
    #[serde(default)]
    pub rprop: RpropConfig,
    /// How each fit moves the weights ([`Optimizer`]); absent (the default, and not written):
    /// full-batch RProp.
    #[serde(default, skip_serializing_if = "Optimizer::is_rprop")]
    pub optimizer: Optimizer,
    /// Control cycles each decision of the learned controller is held (1: a decision every
    /// cycle, the paper's); range [1, 100] and at most `max_steps`. The learner's step is then
    /// this many cycles: a stored transition runs from one decision to the next, its cost is
    /// the discounted sum of the cycles' costs and its successor is discounted by
    /// γ^decision_cycles ([`TaskSpec::step_discount`]). Exploration decides per decision too
    /// (`exploration.hold_cycles` then counts decisions). A spec without the field reads as 1.
    #[serde(default = "default_decision_cycles")]
    pub decision_cycles: u32,
}

fn default_decision_cycles() -> u32 {
    1
}

fn err(field: impl Into<String>, message: impl Into<String>) -> FieldError {
    FieldError::new(field, message)
}

fn check_range<T: PartialOrd + std::fmt::Display>(
    field: &str,
    value: T,
    low: T,
    high: T,
) -> Result<(), FieldError> {
    if value >= low && value <= high {
        Ok(())
    } else {
        Err(err(
            field,
            format!("must be in [{low}, {high}], got {value}"),
        ))
    }
}

impl TaskSpec {
    /// The number of observed state dimensions.
    pub fn state_dim(&self) -> usize {
        self.state_bounds.len()
    }

    /// The number of features per action.
    pub fn action_dim(&self) -> usize {
        self.actions.first().map_or(0, Vec::len)
    }

    /// The network's input size: state followed by action features.
    pub fn input_dim(&self) -> usize {
        self.state_dim() + self.action_dim()
    }

    /// The discount of one learner step: γ per control cycle over the
    /// [`TaskSpec::decision_cycles`] cycles of a decision, γ^decision_cycles (γ itself for 1).
    pub fn step_discount(&self) -> f32 {
        if self.decision_cycles == 1 {
            self.gamma
        } else {
            f64::from(self.gamma).powi(self.decision_cycles as i32) as f32
        }
    }

    /// The scaling of the network's inputs to [−1, 1]: state dimensions from their bounds,
    /// action features from the range they span over the action set.
    pub fn input_scaling(&self) -> InputScaling {
        let state = self.state_bounds.iter().map(|b| (b.low, b.high));
        let features = (0..self.action_dim()).map(|f| {
            let values = self.actions.iter().map(|a| a[f]);
            let low = values.clone().fold(f32::INFINITY, f32::min);
            (low, values.fold(f32::NEG_INFINITY, f32::max))
        });
        InputScaling::from_ranges(state.chain(features))
    }

    /// Layer sizes from input to output, e.g. `[8, 20, 20, 1]`.
    pub fn layer_sizes(&self) -> Vec<usize> {
        let mut sizes = vec![self.input_dim()];
        sizes.extend(&self.network.hidden);
        sizes.push(1);
        sizes
    }

    /// Checks every field; the first problem found is returned.
    pub fn validate(&self) -> Result<(), FieldError> {
        use limits::*;
        if self.name.trim().is_empty() || self.name.len() > 64 {
            return Err(err("name", "must be 1 to 64 characters"));
        }
        check_range("state_bounds", self.state_bounds.len(), 1, MAX_STATE_DIM)
            .map_err(|e| err(e.field, format!("length {}", e.message)))?;
        for (i, b) in self.state_bounds.iter().enumerate() {
            if !(b.low.is_finite() && b.high.is_finite() && b.low < b.high) {
                return Err(err(
                    format!("state_bounds[{i}]"),
                    format!("needs finite low < high, got [{}, {}]", b.low, b.high),
                ));
            }
        }
        check_range("actions", self.actions.len(), 1, MAX_ACTIONS)
            .map_err(|e| err(e.field, format!("length {}", e.message)))?;
        let width = self.action_dim();
        check_range("actions[0]", width, 1, MAX_ACTION_FEATURES)
            .map_err(|e| err(e.field, format!("length {}", e.message)))?;
        for (i, a) in self.actions.iter().enumerate() {
            if a.len() != width {
                return Err(err(
                    format!("actions[{i}]"),
                    format!(
                        "must have {width} features like actions[0], got {}",
                        a.len()
                    ),
                ));
            }
            if let Some(j) = a.iter().position(|x| !x.is_finite()) {
                return Err(err(format!("actions[{i}][{j}]"), "must be finite"));
            }
        }
        check_range(
            "network.hidden",
            self.network.hidden.len(),
            1,
            MAX_HIDDEN_LAYERS,
        )
        .map_err(|e| err(e.field, format!("length {}", e.message)))?;
        for (i, &h) in self.network.hidden.iter().enumerate() {
            check_range(&format!("network.hidden[{i}]"), h, 1, MAX_HIDDEN_UNITS)?;
        }
        if let Some(per_layer) = &self.network.hidden_activations
            && per_layer.len() != self.network.hidden.len()
        {
            return Err(err(
                "network.hidden_activations",
                format!(
                    "needs one activation per hidden layer ({}), got {}",
                    self.network.hidden.len(),
                    per_layer.len()
                ),
            ));
        }
        check_range("network.ensemble", self.network.ensemble, 1, MAX_ENSEMBLE)?;
        let s = self.network.init_scale;
        if !(s.is_finite() && s > 0.0 && s <= 10.0) {
            return Err(err(
                "network.init_scale",
                format!("must be in (0, 10], got {s}"),
            ));
        }
        if !self.gamma.is_finite() {
            return Err(err("gamma", "must be finite"));
        }
        check_range("gamma", self.gamma, 0.0, 1.0)?;
        check_range("loops", self.loops, 1, MAX_LOOPS)?;
        check_range("epochs", self.epochs, 1, MAX_EPOCHS)?;
        check_range(
            "episodes_per_phase",
            self.episodes_per_phase,
            1,
            MAX_EPISODES_PER_PHASE,
        )?;
        check_range("max_steps", self.max_steps as usize, 1, MAX_EPISODE_STEPS)?;
        check_range("hints", self.hints.len(), 0, MAX_HINTS)
            .map_err(|e| err(e.field, format!("length {}", e.message)))?;
        for (i, h) in self.hints.iter().enumerate() {
            if h.state.len() != self.state_dim() {
                return Err(err(
                    format!("hints[{i}].state"),
                    format!(
                        "must have the state size {}, got {}",
                        self.state_dim(),
                        h.state.len()
                    ),
                ));
            }
            if h.state.iter().any(|x| !x.is_finite()) {
                return Err(err(format!("hints[{i}].state"), "must be finite"));
            }
            check_range(&format!("hints[{i}].repeat"), h.repeat, 1, MAX_HINT_REPEATS)?;
        }
        let e = self.exploration.epsilon;
        if !e.is_finite() {
            return Err(err("exploration.epsilon", "must be finite"));
        }
        check_range("exploration.epsilon", e, 0.0, 1.0)?;
        check_range(
            "exploration.hold_cycles",
            self.exploration.hold_cycles,
            1,
            MAX_HOLD_CYCLES,
        )?;
        self.check_ensemble_exploration()?;
        check_range(
            "decision_cycles",
            self.decision_cycles,
            1,
            MAX_DECISION_CYCLES.min(self.max_steps),
        )?;
        if let Some(r) = self.target_range
            && !(r.low.is_finite() && r.high.is_finite() && r.low < r.high)
        {
            return Err(err("target_range", "needs finite low < high"));
        }
        self.rprop.validate().map_err(|m| err("rprop", m))?;
        if let Optimizer::Adam(adam) = self.optimizer {
            adam.validate().map_err(|m| err("optimizer", m))?;
        }
        self.check_input_scaling()
    }

    /// Ensemble exploration needs members to follow, and a positive finite κ.
    fn check_ensemble_exploration(&self) -> Result<(), FieldError> {
        let Some(mode) = self.exploration.ensemble else {
            return Ok(());
        };
        if self.network.ensemble < 2 {
            return Err(err(
                "exploration.ensemble",
                format!(
                    "explores with an ensemble's members, so network.ensemble must be at least 2, got {}",
                    self.network.ensemble
                ),
            ));
        }
        if let EnsembleExploration::Optimism { kappa } = mode
            && !(kappa.is_finite() && kappa > 0.0 && kappa <= limits::MAX_OPTIMISM_KAPPA)
        {
            return Err(err(
                "exploration.ensemble.kappa",
                format!(
                    "must be in (0, {}], got {kappa}",
                    limits::MAX_OPTIMISM_KAPPA
                ),
            ));
        }
        Ok(())
    }

    /// The inputs' scaling to [−1, 1] must be finite: finite bounds can still be so wide (or an
    /// action feature's span so narrow) that the offset or the factor overflows an f32.
    fn check_input_scaling(&self) -> Result<(), FieldError> {
        let scaling = self.input_scaling();
        let bad = scaling
            .offset
            .iter()
            .zip(&scaling.scale)
            .position(|(o, s)| !(o.is_finite() && s.is_finite()));
        match bad {
            None => Ok(()),
            Some(i) if i < self.state_dim() => Err(err(
                format!("state_bounds[{i}]"),
                "range too wide to scale to [-1, 1] in f32",
            )),
            Some(i) => Err(err(
                format!("actions[0][{}]", i - self.state_dim()),
                "this feature's range over the actions cannot be scaled to [-1, 1] in f32",
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::Bounds;
    use crate::presets;

    #[test]
    fn bounds_too_wide_to_scale_are_refused() {
        let mut spec = presets::rotate();
        spec.state_bounds[1] = Bounds {
            low: 3.0e38,
            high: 3.4e38,
        };
        assert_eq!(spec.validate().unwrap_err().field, "state_bounds[1]");
        let mut spec = presets::rotate();
        spec.state_bounds[0] = Bounds {
            low: 0.0,
            high: 1.0e-39,
        };
        assert_eq!(spec.validate().unwrap_err().field, "state_bounds[0]");
    }

    #[test]
    fn built_in_presets_are_valid() {
        for spec in presets::Regime::ALL.into_iter().flat_map(presets::all) {
            spec.validate().unwrap();
        }
    }

    #[test]
    fn validation_names_the_field_and_the_range() {
        let mut spec = presets::rotate();
        spec.gamma = 1.5;
        let e = spec.validate().unwrap_err();
        assert_eq!(e.field, "gamma");
        assert!(
            e.message.contains("[0, 1]") && e.message.contains("1.5"),
            "{e}"
        );

        let mut spec = presets::rotate();
        spec.actions[1].push(0.0);
        assert_eq!(spec.validate().unwrap_err().field, "actions[1]");

        let mut spec = presets::rotate();
        spec.hints[0].state.pop();
        assert_eq!(spec.validate().unwrap_err().field, "hints[0].state");
    }

    #[test]
    fn a_spec_without_hold_cycles_explores_one_cycle_at_a_time_and_zero_is_refused() {
        let mut json = serde_json::to_value(presets::rotate()).unwrap();
        json["exploration"]
            .as_object_mut()
            .unwrap()
            .remove("hold_cycles");
        let spec: crate::TaskSpec = serde_json::from_value(json).unwrap();
        assert_eq!(spec.exploration.hold_cycles, 1);
        let mut spec = spec;
        spec.exploration.hold_cycles = 0;
        let e = spec.validate().unwrap_err();
        assert_eq!(e.field, "exploration.hold_cycles");
        assert!(e.message.contains("[1, 1000]"), "{e}");
    }

    #[test]
    fn a_spec_without_ensemble_exploration_round_trips_to_the_old_json() {
        use super::{EnsembleExploration, Exploration};
        for spec in presets::Regime::ALL.into_iter().flat_map(presets::all) {
            let json = serde_json::to_value(&spec).unwrap();
            assert_eq!(spec.exploration.ensemble, None);
            let exploration = json["exploration"].as_object().unwrap();
            let keys: Vec<&str> = exploration.keys().map(String::as_str).collect();
            assert_eq!(keys, ["epsilon", "hold_cycles"], "{}", spec.name);
            let back: crate::TaskSpec = serde_json::from_value(json.clone()).unwrap();
            assert_eq!(back, spec);
            assert_eq!(serde_json::to_value(&back).unwrap(), json);
        }
        let member: Exploration = serde_json::from_value(serde_json::json!(
            {"epsilon": 0.0, "ensemble": {"mode": "follow_member"}}
        ))
        .unwrap();
        assert_eq!(member.ensemble, Some(EnsembleExploration::FollowMember));
        let optimism = Exploration {
            ensemble: Some(EnsembleExploration::Optimism { kappa: 0.5 }),
            ..member
        };
        let json = serde_json::to_value(optimism).unwrap();
        assert_eq!(
            json["ensemble"],
            serde_json::json!({"mode": "optimism", "kappa": 0.5})
        );
        assert_eq!(
            serde_json::from_value::<Exploration>(json).unwrap(),
            optimism
        );
    }

    #[test]
    fn the_nfq2_fields_are_written_only_when_set_and_checked() {
        use super::Optimizer;
        use crate::activation::Activation;
        let paper = serde_json::to_value(presets::rotate()).unwrap();
        assert!(paper.get("optimizer").is_none());
        assert!(paper["network"].get("hidden_activations").is_none());
        let nfq2 = presets::in_regime("rotate", presets::Regime::Nfq2).unwrap();
        let json = serde_json::to_value(&nfq2).unwrap();
        let text = serde_json::to_string(&nfq2).unwrap();
        assert!(
            text.contains(r#""optimizer":{"kind":"adam","learning_rate":0.001,"batch_size":2048}"#),
            "{text}"
        );
        assert_eq!(
            json["network"]["hidden_activations"],
            serde_json::json!(["relu", "relu", "tanh"])
        );
        assert_eq!(
            serde_json::from_value::<crate::TaskSpec>(json).unwrap(),
            nfq2
        );
        assert_eq!(
            nfq2.network.activations(),
            [
                Activation::Relu,
                Activation::Relu,
                Activation::Tanh,
                Activation::Sigmoid
            ]
        );

        let mut short = nfq2.clone();
        short.network.hidden_activations = Some(vec![Activation::Relu]);
        let e = short.validate().unwrap_err();
        assert_eq!(e.field, "network.hidden_activations");
        assert!(e.message.contains("(3), got 1"), "{e}");
        let mut bad = nfq2;
        bad.optimizer = Optimizer::Adam(crate::adam::AdamConfig {
            learning_rate: 2.0,
            batch_size: 64,
        });
        let e = bad.validate().unwrap_err();
        assert_eq!(e.field, "optimizer");
        assert!(
            e.message.contains("learning_rate") && e.message.contains('2'),
            "{e}"
        );
        let unknown = serde_json::from_value::<Optimizer>(serde_json::json!({"kind": "sgd"}));
        assert!(unknown.unwrap_err().to_string().contains("sgd"));
    }

    #[test]
    fn ensemble_exploration_without_an_ensemble_is_refused_with_its_field() {
        use super::EnsembleExploration;
        let mut spec = presets::by_name("cartpole").unwrap();
        spec.exploration.ensemble = Some(EnsembleExploration::FollowMember);
        spec.validate().unwrap();
        let mut paper = presets::cartpole();
        assert_eq!(paper.network.ensemble, 1);
        paper.exploration.ensemble = Some(EnsembleExploration::FollowMember);
        let e = paper.validate().unwrap_err();
        assert_eq!(e.field, "exploration.ensemble");
        assert!(
            e.message.contains("network.ensemble") && e.message.contains("got 1"),
            "{e}"
        );
        for bad in [0.0, -1.0, f32::NAN, 101.0] {
            spec.exploration.ensemble = Some(EnsembleExploration::Optimism { kappa: bad });
            let e = spec.validate().unwrap_err();
            assert_eq!(e.field, "exploration.ensemble.kappa", "{bad}");
            assert!(e.message.contains("(0, 100]"), "{e}");
        }
    }

    #[test]
    fn a_spec_without_decision_cycles_decides_every_cycle_and_the_range_is_checked() {
        let mut json = serde_json::to_value(presets::dribble()).unwrap();
        json.as_object_mut().unwrap().remove("decision_cycles");
        let spec: crate::TaskSpec = serde_json::from_value(json).unwrap();
        assert_eq!(spec.decision_cycles, 1);
        assert_eq!(spec.step_discount(), spec.gamma);
        let mut held = spec.clone();
        held.decision_cycles = 3;
        held.validate().unwrap();
        assert!((held.step_discount() - 0.99f32.powi(3)).abs() < 1e-7);
        for bad in [0, 101] {
            held.decision_cycles = bad;
            let e = held.validate().unwrap_err();
            assert_eq!(e.field, "decision_cycles");
            assert!(
                e.message.contains("[1, 100]") && e.message.contains(&bad.to_string()),
                "{e}"
            );
        }
        // A decision may not outlast the episode.
        let mut short = presets::rotate();
        short.decision_cycles = 71;
        let e = short.validate().unwrap_err();
        assert!(e.message.contains("[1, 70]"), "{e}");
        short.decision_cycles = 70;
        short.validate().unwrap();
        // The field travels with the spec.
        held.decision_cycles = 3;
        let back: crate::TaskSpec =
            serde_json::from_value(serde_json::to_value(&held).unwrap()).unwrap();
        assert_eq!(back.decision_cycles, 3);
    }

    #[test]
    fn layer_sizes_are_state_plus_action_then_hidden_then_one() {
        assert_eq!(presets::rotate().layer_sizes(), vec![3, 10, 10, 1]);
        assert_eq!(presets::dribble().layer_sizes(), vec![8, 20, 20, 1]);
        assert_eq!(presets::pass().layer_sizes(), vec![8, 20, 20, 1]);
    }
}
