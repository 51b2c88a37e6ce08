//! The built-in task specs (the paper's section 4), as data the server can offer as presets.
//!
//! The dynamics of these tasks (simulation, observation, cost) live in the robot agent; here
//! is only what the learner needs. Where the paper is silent (bounds, exploration, output
//! unit), the choice is documented in `docs/tasks.md` and `docs/algorithms.md`.

use std::f32::consts::PI;

use crate::activation::Activation;
use crate::rprop::RpropConfig;
use crate::spec::{Bounds, Exploration, FitStart, Hint, NetworkSpec, TaskSpec};
use crate::targets::UpdateRule;

/// Names of the built-in tasks.
pub const NAMES: [&str; 3] = ["rotate", "dribble", "pass"];

/// The built-in spec with this name.
pub fn by_name(name: &str) -> Option<TaskSpec> {
    match name {
        "rotate" => Some(rotate()),
        "dribble" => Some(dribble()),
        "pass" => Some(pass()),
        _ => None,
    }
}

/// Every built-in spec.
pub fn all() -> Vec<TaskSpec> {
    NAMES.iter().filter_map(|n| by_name(n)).collect()
}

fn network(hidden: usize) -> NetworkSpec {
    NetworkSpec {
        hidden: vec![hidden, hidden],
        hidden_activation: Activation::Tanh,
        output_activation: Activation::Sigmoid,
        init_scale: 1.0,
    }
}

/// Targets are kept inside the sigmoid's range (Riedmiller's guidance).
const SIGMOID_TARGETS: Bounds = Bounds::new(0.005, 0.995);

/// Rotate to a point: state ⟨|θe|, sign(θe)·ω⟩, actions ω ∈ {0, π/2, π} rad/s, 3-10-10-1, γ = 1.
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
        decision_cycles: 1,
    }
}

/// Dribble the ball: state ⟨|θe|, sign(θe)·vx, vy, sign(θe)·ω, b⟩, actions ⟨vx, vy, ω⟩, 8-20-20-1, γ = 0.99.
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
        decision_cycles: 3,
    }
}

/// Receive a pass: state ⟨‖v_ball‖, px, |py|, vx, sign(py)·vy, cycles engaged⟩ in the ball frame,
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
        decision_cycles: 8,
    }
}
