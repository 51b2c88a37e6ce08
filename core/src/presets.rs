//! The built-in task specs, as data the server can offer as presets: the paper's three tasks
//! (section 4) and two classic control benchmarks, cart-pole and acrobot, as Gymnasium
//! defines them ([`TaskName`]).
//!
//! The dynamics of these tasks (simulation, observation, cost) live in the simulator
//! (`qbatch-sim`); here is only what the learner needs. Where the paper is silent (bounds,
//! exploration, output unit), the choice is documented in `docs/tasks.md` and
//! `docs/algorithms.md`.
//!
//! Each task is offered under three [`Regime`]s: the paper's ([`rotate`], [`dribble`], [`pass`],
//! [`cartpole`], [`acrobot`] as written here), the project's default and NFQ2.0's, which
//! change only how the Q-function is learned (`docs/algorithms.md`, "Training regimes").
//! [`by_name`] gives the default.

use std::f32::consts::PI;

use serde::{Deserialize, Serialize};

use crate::activation::Activation;
use crate::adam::AdamConfig;
use crate::rprop::RpropConfig;
use crate::spec::{
    Bounds, EnsembleFit, Exploration, FitStart, Hint, NetworkSpec, Optimizer, TaskSpec,
};
use crate::targets::UpdateRule;

/// A built-in task: the paper's three and the two classic control benchmarks. In JSON it is
/// its [`name`](TaskName::name).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TaskName {
    /// Rotate to a point (paper section 4.1).
    Rotate,
    /// Dribble the ball (section 4.2).
    Dribble,
    /// Receive a pass (section 4.3).
    Pass,
    /// Balance a pole on a cart (Gymnasium's CartPole-v1).
    CartPole,
    /// Swing the acrobot's tip up (Gymnasium's Acrobot-v1).
    Acrobot,
}

impl TaskName {
    /// Every built-in task, the paper's first.
    pub const ALL: [TaskName; 5] = [
        TaskName::Rotate,
        TaskName::Dribble,
        TaskName::Pass,
        TaskName::CartPole,
        TaskName::Acrobot,
    ];

    /// The task's name, as on the command line and in the API (`cartpole`, ...).
    pub const fn name(self) -> &'static str {
        match self {
            TaskName::Rotate => "rotate",
            TaskName::Dribble => "dribble",
            TaskName::Pass => "pass",
            TaskName::CartPole => "cartpole",
            TaskName::Acrobot => "acrobot",
        }
    }

    /// The task of this name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.name() == name)
    }

    /// The task's spec in the paper's regime (for the classic tasks: the same learner settings).
    pub fn paper_spec(self) -> TaskSpec {
        match self {
            TaskName::Rotate => rotate(),
            TaskName::Dribble => dribble(),
            TaskName::Pass => pass(),
            TaskName::CartPole => cartpole(),
            TaskName::Acrobot => acrobot(),
        }
    }
}

impl std::fmt::Display for TaskName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for TaskName {
    type Err = String;

    fn from_str(name: &str) -> Result<Self, String> {
        Self::from_name(name)
            .ok_or_else(|| format!("unknown task {name:?}; known: {}", NAMES.join(", ")))
    }
}

/// Names of the built-in tasks, in [`TaskName::ALL`]'s order.
pub const NAMES: [&str; TaskName::ALL.len()] = {
    let mut names = [""; TaskName::ALL.len()];
    let mut i = 0;
    while i < names.len() {
        names[i] = TaskName::ALL[i].name();
        i += 1;
    }
    names
};

/// How a built-in task is learned.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Regime {
    /// The paper's settings (with the deviations of `docs/deviations.md`): one network, fitted
    /// afresh in every loop. Reproduces the project's figures before the ensemble regime.
    Paper,
    /// The project's default: the paper's settings with a rolling ensemble (Q̂ is the mean of
    /// the last [`ENSEMBLE_MEMBERS`] fits, one fit a loop as in the paper's regime), greedy on
    /// that mean. Measured in `docs/results.md` ("Training regimes").
    #[default]
    Ensemble,
    /// NFQ2.0's recipe (Lange, Hafner and Riedmiller, 2025): a wide ReLU network
    /// ([`NFQ2_HIDDEN`], the last hidden layer tanh) trained on across loops and phases with
    /// [`NFQ2_EPOCHS`] passes of Adam on minibatches per loop. What is and is not taken from
    /// it: `docs/algorithms.md` ("The nfq2 regime").
    Nfq2,
}

/// The hidden layers of the nfq2 regime's network, as in NFQ2.0's code (psipy).
pub const NFQ2_HIDDEN: [usize; 3] = [256, 256, 100];

/// Passes of Adam over the patterns per loop in the nfq2 regime (psipy's per-iteration count).
pub const NFQ2_EPOCHS: u32 = 8;

/// Fits in the ensemble regime's Q-function: as many as a phase has loops, so a phase's policy
/// is the mean of all its fits.
pub const ENSEMBLE_MEMBERS: u32 = 10;

impl Regime {
    /// Every regime, the paper's first.
    pub const ALL: [Regime; 3] = [Regime::Paper, Regime::Ensemble, Regime::Nfq2];

    /// The regime's name (`paper`, `ensemble`, `nfq2`), as on the command line and in the API.
    pub fn name(self) -> &'static str {
        match self {
            Regime::Paper => "paper",
            Regime::Ensemble => "ensemble",
            Regime::Nfq2 => "nfq2",
        }
    }

    /// The regime of this name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|r| r.name() == name)
    }

    /// The paper's spec of a task turned into this regime's: only the learner's settings change.
    pub fn apply(self, paper: TaskSpec) -> TaskSpec {
        match self {
            Regime::Paper => paper,
            Regime::Ensemble => TaskSpec {
                network: NetworkSpec {
                    ensemble: ENSEMBLE_MEMBERS,
                    ensemble_fit: EnsembleFit::Rolling,
                    ..paper.network
                },
                ..paper
            },
            Regime::Nfq2 => TaskSpec {
                network: NetworkSpec {
                    hidden: NFQ2_HIDDEN.to_vec(),
                    hidden_activation: Activation::Relu,
                    hidden_activations: Some(vec![
                        Activation::Relu,
                        Activation::Relu,
                        Activation::Tanh,
                    ]),
                    ..paper.network
                },
                optimizer: Optimizer::Adam(AdamConfig::default()),
                epochs: NFQ2_EPOCHS,
                fit_start: FitStart::Warm,
                ..paper
            },
        }
    }
}

/// The built-in spec with this name, under the default regime.
pub fn by_name(name: &str) -> Option<TaskSpec> {
    in_regime(name, Regime::default())
}

/// The built-in spec with this name, under `regime`.
pub fn in_regime(name: &str, regime: Regime) -> Option<TaskSpec> {
    TaskName::from_name(name).map(|task| regime.apply(task.paper_spec()))
}

/// Every built-in spec under `regime`.
pub fn all(regime: Regime) -> Vec<TaskSpec> {
    NAMES.iter().filter_map(|n| in_regime(n, regime)).collect()
}

fn network(hidden: usize) -> NetworkSpec {
    NetworkSpec {
        hidden: vec![hidden, hidden],
        hidden_activation: Activation::Tanh,
        output_activation: Activation::Sigmoid,
        init_scale: 1.0,
        ensemble: 1,
        ensemble_fit: EnsembleFit::Independent,
        hidden_activations: None,
    }
}

/// Targets are kept inside the sigmoid's range (Riedmiller's guidance).
const SIGMOID_TARGETS: Bounds = Bounds::new(0.005, 0.995);

/// Rotate to a point, the paper's regime: state ⟨|θe|, sign(θe)·ω⟩, actions ω ∈ {0, π/2, π} rad/s, 3-10-10-1, γ = 1.
pub fn rotate() -> TaskSpec {
    TaskSpec {
        name: "rotate".into(),
        state_bounds: vec![Bounds::new(0.0, PI), Bounds::new(-2.0 * PI, 2.0 * PI)],
        actions: vec![vec![0.0], vec![PI / 2.0], vec![PI]],
        network: network(10),
        gamma: 1.0,
        rule: UpdateRule::QBatch,
        loops: 10,
        epochs: 300,
        episodes_per_phase: 10,
        hints: vec![Hint {
            state: vec![0.0, 0.0],
            repeat: 100,
        }],
        exploration: Exploration::epsilon_greedy(0.1),
        fit_start: FitStart::Fresh,
        target_range: Some(SIGMOID_TARGETS),
        max_steps: 70,
        rprop: RpropConfig::default(),
        optimizer: Optimizer::Rprop,
        decision_cycles: 1,
    }
}

/// Dribble the ball, the paper's regime: state ⟨|θe|, sign(θe)·vx, vy, sign(θe)·ω, b⟩, actions ⟨vx, vy, ω⟩, 8-20-20-1, γ = 0.99.
///
/// The paper prints ⟨1, 1, 3⟩ twice; the sixth action here is ⟨0, 1, 3⟩.
///
/// The output unit is linear with unclipped targets, not the paper's sigmoid: in A/B runs
/// (15 iterations, seeds 1 and 2) it raised the greedy policy's mean success over the
/// iterations from 12–22 % to 30–33 % and all but removed the iterations that never turn
/// (`docs/deviations.md`).
///
/// Decisions are held for 3 cycles (99 ms), not made every cycle: over twelve seeds the kept
/// 180° turners lose the ball about half as often (median 13.5 % against 25 %) and three
/// times as many seeds meet issue 4's goals (`docs/deviations.md`).
pub fn dribble() -> TaskSpec {
    TaskSpec {
        name: "dribble".into(),
        state_bounds: vec![
            Bounds::new(0.0, PI),
            Bounds::new(-3.0, 3.0),
            Bounds::new(-3.0, 3.0),
            Bounds::new(-4.0, 4.0),
            Bounds::new(0.0, 1.0),
        ],
        actions: vec![
            vec![0.0, 2.5, 0.0],
            vec![0.0, 2.0, 2.0],
            vec![0.0, 1.5, 2.5],
            vec![1.5, 1.5, 2.5],
            vec![1.0, 1.0, 3.0],
            vec![0.0, 1.0, 3.0],
        ],
        network: NetworkSpec {
            output_activation: Activation::Linear,
            ..network(20)
        },
        gamma: 0.99,
        rule: UpdateRule::QBatch,
        loops: 10,
        epochs: 300,
        episodes_per_phase: 15,
        hints: vec![Hint {
            state: vec![0.0, 0.0, 2.5, 0.0, 1.0],
            repeat: 100,
        }],
        exploration: Exploration::epsilon_greedy(0.1),
        fit_start: FitStart::Fresh,
        target_range: None,
        max_steps: 100,
        rprop: RpropConfig::default(),
        optimizer: Optimizer::Rprop,
        decision_cycles: 3,
    }
}

/// Receive a pass, the paper's regime: state ⟨‖v_ball‖, px, |py|, vx, sign(py)·vy, cycles engaged⟩ in the ball frame,
/// actions ⟨vx, vy⟩ (+vy toward the ball's path), 8-20-20-1, γ = 1, no hints.
///
/// Decisions are held for 8 cycles (264 ms), not made every cycle: over six seeds the kept
/// receivers get 68 % of the passes against 45 % (`docs/deviations.md`).
pub fn pass() -> TaskSpec {
    TaskSpec {
        name: "pass".into(),
        state_bounds: vec![
            Bounds::new(0.0, 5.0),
            Bounds::new(-1.0, 7.0),
            Bounds::new(0.0, 2.0),
            Bounds::new(-2.0, 2.0),
            Bounds::new(-2.0, 2.0),
            Bounds::new(0.0, 6.0),
        ],
        actions: vec![
            vec![0.0, 0.0],
            vec![0.0, 1.0],
            vec![1.0, 0.0],
            vec![1.0, 1.0],
            vec![0.0, 0.5],
            vec![1.0, 0.5],
        ],
        network: network(20),
        gamma: 1.0,
        rule: UpdateRule::QBatch,
        loops: 10,
        epochs: 300,
        episodes_per_phase: 10,
        hints: vec![],
        exploration: Exploration::epsilon_greedy(0.1),
        fit_start: FitStart::Fresh,
        target_range: Some(SIGMOID_TARGETS),
        max_steps: 100,
        rprop: RpropConfig::default(),
        optimizer: Optimizer::Rprop,
        decision_cycles: 8,
    }
}

/// Balance a pole on a cart (Gymnasium's CartPole-v1, `docs/tasks.md`): state ⟨x, ẋ, θ, θ̇⟩,
/// actions a push of −10 or +10 N, 5-20-20-1, γ = 0.95 (NFQ's for the pole), 500 steps.
///
/// Costs: 1 and terminal when the pole falls or the cart leaves the track, else up to 0.01 a
/// step outside the target region (pole upright, cart centred), so the longest episode's
/// discounted step costs (0.01/(1 − γ) = 0.2) stay below a failure. The hint: the upright pole
/// on the centred cart at rest costs nothing.
pub fn cartpole() -> TaskSpec {
    classic(
        "cartpole",
        vec![
            Bounds::new(-2.4, 2.4),
            Bounds::new(-3.0, 3.0),
            Bounds::new(-0.21, 0.21),
            Bounds::new(-3.5, 3.5),
        ],
        vec![vec![-10.0], vec![10.0]],
        0.95,
        vec![0.0; 4],
    )
}

/// Swing the acrobot's tip up (Gymnasium's Acrobot-v1, `docs/tasks.md`): state
/// ⟨cos θ1, sin θ1, cos θ2, sin θ2, θ̇1, θ̇2⟩, actions a torque of −1, 0 or +1 N·m,
/// 7-20-20-1, γ = 0.99, at most 500 steps.
///
/// Costs: 0.01 a step until the tip is above the goal height, where the episode ends (0); with
/// γ = 0.99 a state n steps from the goal is worth 1 − 0.99ⁿ, inside the sigmoid's range even
/// from 500 steps away. The hint: the links upright at rest cost nothing.
pub fn acrobot() -> TaskSpec {
    classic(
        "acrobot",
        vec![
            Bounds::new(-1.0, 1.0),
            Bounds::new(-1.0, 1.0),
            Bounds::new(-1.0, 1.0),
            Bounds::new(-1.0, 1.0),
            Bounds::new(-4.0 * PI, 4.0 * PI),
            Bounds::new(-9.0 * PI, 9.0 * PI),
        ],
        vec![vec![-1.0], vec![0.0], vec![1.0]],
        0.99,
        vec![-1.0, 0.0, 1.0, 0.0, 0.0, 0.0],
    )
}

/// A classic benchmark's spec with the paper's learner settings (20-20 networks with a sigmoid
/// output, Q-Batch, 10 episodes then 10 loops of 300 epochs, ε = 0.1, a decision every step),
/// the goal state `hint` costing nothing, 500 steps (Gymnasium's limit).
fn classic(
    name: &str,
    state_bounds: Vec<Bounds>,
    actions: Vec<Vec<f32>>,
    gamma: f32,
    hint: Vec<f32>,
) -> TaskSpec {
    TaskSpec {
        name: name.into(),
        state_bounds,
        actions,
        network: network(20),
        gamma,
        rule: UpdateRule::QBatch,
        loops: 10,
        epochs: 300,
        episodes_per_phase: 10,
        hints: vec![Hint {
            state: hint,
            repeat: 100,
        }],
        exploration: Exploration::epsilon_greedy(0.1),
        fit_start: FitStart::Fresh,
        target_range: Some(SIGMOID_TARGETS),
        max_steps: 500,
        rprop: RpropConfig::default(),
        optimizer: Optimizer::Rprop,
        decision_cycles: 1,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_task_name_reads_back_and_has_a_valid_spec_of_that_name() {
        for task in TaskName::ALL {
            assert_eq!(TaskName::from_name(task.name()), Some(task));
            assert_eq!(task.name().parse::<TaskName>(), Ok(task));
            for regime in Regime::ALL {
                let spec = in_regime(task.name(), regime).expect("a preset");
                assert_eq!(spec.name, task.name());
                spec.validate().unwrap();
            }
        }
        assert_eq!(NAMES, ["rotate", "dribble", "pass", "cartpole", "acrobot"]);
        let e = "kick".parse::<TaskName>().unwrap_err();
        assert!(e.contains("cartpole, acrobot"), "{e}");
        assert!(by_name("CartPole-v1").is_none());
    }

    #[test]
    fn a_task_name_is_its_name_in_json() {
        let json: Vec<String> = TaskName::ALL
            .iter()
            .map(|task| serde_json::to_string(task).unwrap())
            .collect();
        let quoted = NAMES.map(|name| format!("\"{name}\""));
        assert_eq!(json, quoted);
        assert_eq!(json[3], "\"cartpole\"");
        for (task, text) in TaskName::ALL.into_iter().zip(&json) {
            assert_eq!(serde_json::from_str::<TaskName>(text).unwrap(), task);
        }
        assert!(serde_json::from_str::<TaskName>("\"CartPole\"").is_err());
    }
}
