//! Step-for-step agreement with Gymnasium's CartPole-v1 and Acrobot-v1.
//!
//! `data/record_gym.py` recorded trajectories from Gymnasium (start state, actions, every next
//! state, reward, terminated, truncated). Each test starts the simulator's task from the
//! recorded start state, replays the actions through the task (`action_control`, `step`) and
//! compares every next state and both flags. Both sides compute in f64 with the same
//! expressions in the same order, so the states agree to the last bits; the only expected
//! difference is the last bit of `sin`/`cos` (numpy's and the platform's libm may round
//! differently, and the recorded decimals are read back to within a bit). The cart-pole's
//! trajectories are checked to 1e-12 absolute after each step (the largest difference seen is
//! 4e-16). The acrobot is chaotic over 500 steps of 0.2 s, so a last-bit difference grows
//! along a free replay (to 8e-13 seen in the 100 steps of the swing-up): its trajectories are
//! checked to 1e-9, and every step also alone from the recorded state before it, to 1e-12.

use qbatch_sim::classic::{AcrobotState, CartPoleState};
use qbatch_sim::tasks::Task;
use qbatch_sim::tasks::acrobot::{Acrobot, STEP_COST};
use qbatch_sim::tasks::cartpole::{CartPole, FAILURE_COST};
use serde::Deserialize;

#[derive(Deserialize)]
struct Recording {
    env: String,
    trajectories: Vec<Trajectory>,
}

#[derive(Deserialize)]
struct Trajectory {
    name: String,
    start_bits: [u64; 4],
    steps: Vec<Step>,
}

#[derive(Deserialize)]
struct Step {
    a: usize,
    s: [f64; 4],
    r: f64,
    terminated: bool,
    truncated: bool,
}

impl Trajectory {
    fn start(&self) -> [f64; 4] {
        self.start_bits.map(f64::from_bits)
    }
}

fn recording(json: &str, env: &str) -> Recording {
    let recording: Recording = serde_json::from_str(json).expect("a recording");
    assert_eq!(recording.env, env);
    assert!(!recording.trajectories.is_empty());
    recording
}

/// The largest absolute difference between two states.
fn distance(a: [f64; 4], b: [f64; 4]) -> f64 {
    a.iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// Replays `trajectory`'s actions through `task` (started at the trajectory's start),
/// asserting that every next state is within `tolerance` and that termination and truncation
/// agree; returns the costs paid and the largest state difference seen.
fn replay<T: Task>(
    task: &mut T,
    trajectory: &Trajectory,
    state: impl Fn(&T) -> [f64; 4],
    tolerance: f64,
) -> (Vec<f32>, f64) {
    let max_steps = task.spec().max_steps as usize;
    let mut costs = Vec::new();
    let mut worst = 0.0f64;
    for (i, step) in trajectory.steps.iter().enumerate() {
        let result = task.step(task.action_control(step.a));
        costs.push(result.cost);
        let d = distance(state(task), step.s);
        worst = worst.max(d);
        let at = format!("{}, step {}", trajectory.name, i + 1);
        assert!(d <= tolerance, "{at}: off by {d:e}");
        assert_eq!(result.terminal, step.terminated, "{at}");
        let truncated = !result.terminal && i + 1 == max_steps;
        assert_eq!(truncated, step.truncated, "{at}");
    }
    (costs, worst)
}

#[test]
fn the_cart_pole_replays_gymnasiums_trajectories_step_for_step() {
    let recording = recording(include_str!("data/cartpole_v1.json"), "CartPole-v1");
    let mut task = CartPole::new();
    for trajectory in &recording.trajectories {
        task.start_from(CartPoleState::from_array(trajectory.start()));
        let (costs, worst) = replay(&mut task, trajectory, |t| t.state().to_array(), 1e-12);
        eprintln!("{}: largest difference {worst:e}", trajectory.name);
        // Gymnasium rewards every step with 1; the task's failure cost marks its last.
        for (cost, step) in costs.iter().zip(&trajectory.steps) {
            assert_eq!(step.r, 1.0);
            assert_eq!(
                *cost == FAILURE_COST,
                step.terminated,
                "{}",
                trajectory.name
            );
        }
        let last = trajectory.steps.last().expect("a step");
        assert_eq!(
            task.measures().success,
            last.truncated,
            "{}",
            trajectory.name
        );
    }
}

#[test]
fn the_acrobot_replays_gymnasiums_trajectories_step_for_step() {
    let recording = recording(include_str!("data/acrobot_v1.json"), "Acrobot-v1");
    let mut task = Acrobot::new();
    for trajectory in &recording.trajectories {
        task.start_from(AcrobotState::from_array(trajectory.start()));
        let (costs, worst) = replay(&mut task, trajectory, |t| t.state().to_array(), 1e-9);
        eprintln!("{}: largest difference {worst:e}", trajectory.name);
        // Gymnasium's reward (−1 a step, 0 at the goal) is the task's cost over −0.01.
        for (cost, step) in costs.iter().zip(&trajectory.steps) {
            assert_eq!(f64::from(*cost), -step.r * f64::from(STEP_COST));
        }
        assert_eq!(
            task.measures().success,
            trajectory.steps.last().expect("a step").terminated
        );
        // Each step alone, from the recorded state before it.
        let mut before = trajectory.start();
        for (i, step) in trajectory.steps.iter().enumerate() {
            let torque = f64::from(task.action_control(step.a).omega);
            let next = AcrobotState::from_array(before).step(torque);
            let d = distance(next.to_array(), step.s);
            assert!(
                d <= 1e-12,
                "{}, step {}: off by {d:e}",
                trajectory.name,
                i + 1
            );
            before = step.s;
        }
    }
}
