//! The update rules that turn stored episodes into training targets, in cost form.
//!
//! With `V(s) = min_b Q̂(s, b)`, for an episode with costs `c_1 .. c_T`:
//! - batch Q-learning (paper Eq. 3): `Q̄_j = c_{j+1} + γ·V(s_{j+1})`, or `c_{j+1}` when
//!   `s_{j+1}` is terminal;
//! - Q-Batch (paper Eq. 8), backwards per episode with memoization: the last transition as
//!   in Q-learning, then `Q̄_j = c_{j+1} + γ·min(V(s_{j+1}), Q̄_{j+1})` for `j = T−2 .. 0`,
//!   which is the least n-step return along the episode (Eq. 6).

use serde::{Deserialize, Serialize};

/// How training targets are built from the stored episodes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum UpdateRule {
    /// Batch Q-learning, the one-step target of NFQ (paper Eq. 3).
    #[serde(rename = "q-learning")]
    QLearning,
    /// Q-Batch, the best n-step return along the episode (paper Eq. 8).
    #[serde(rename = "q-batch")]
    QBatch,
}

impl UpdateRule {
    /// The rule's name on the wire and in reports.
    pub fn name(self) -> &'static str {
        match self {
            UpdateRule::QLearning => "q-learning",
            UpdateRule::QBatch => "q-batch",
        }
    }

    /// The rule with this wire name.
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "q-learning" => Some(UpdateRule::QLearning),
            "q-batch" => Some(UpdateRule::QBatch),
            _ => None,
        }
    }
}

/// Writes the targets of one episode into `out` (length T).
///
/// `costs[j]` is `c_{j+1}`; `next_values[j]` is `V(s_{j+1})` (for a terminal episode the last
/// entry is ignored, as the terminal state's value is 0).
pub fn episode_targets(
    rule: UpdateRule,
    gamma: f32,
    costs: &[f32],
    next_values: &[f32],
    terminal: bool,
    out: &mut [f32],
) {
    let t = costs.len();
    debug_assert_eq!(next_values.len(), t);
    debug_assert_eq!(out.len(), t);
    if t == 0 {
        return;
    }
    let last = if terminal {
        costs[t - 1]
    } else {
        costs[t - 1] + gamma * next_values[t - 1]
    };
    out[t - 1] = last;
    match rule {
        UpdateRule::QLearning => {
            for j in 0..t - 1 {
                out[j] = costs[j] + gamma * next_values[j];
            }
        }
        UpdateRule::QBatch => {
            let mut ahead = last;
            for j in (0..t - 1).rev() {
                ahead = costs[j] + gamma * next_values[j].min(ahead);
                out[j] = ahead;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn targets(rule: UpdateRule, gamma: f32, c: &[f32], v: &[f32], terminal: bool) -> Vec<f32> {
        let mut out = vec![0.0; c.len()];
        episode_targets(rule, gamma, c, v, terminal, &mut out);
        out
    }

    fn close(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6)
    }

    #[test]
    fn q_learning_on_a_truncated_episode_bootstraps_every_step() {
        // c = [1, 2, 3], V(s1..s3) = [10, 0.5, 4], γ = 0.5:
        // Q̄0 = 1 + 0.5·10 = 6, Q̄1 = 2 + 0.5·0.5 = 2.25, Q̄2 = 3 + 0.5·4 = 5.
        let q = targets(
            UpdateRule::QLearning,
            0.5,
            &[1.0, 2.0, 3.0],
            &[10.0, 0.5, 4.0],
            false,
        );
        assert!(close(&q, &[6.0, 2.25, 5.0]), "{q:?}");
    }

    #[test]
    fn q_learning_on_a_terminal_episode_ends_with_the_last_cost() {
        let q = targets(
            UpdateRule::QLearning,
            0.5,
            &[1.0, 2.0, 3.0],
            &[10.0, 0.5, 4.0],
            true,
        );
        assert!(close(&q, &[6.0, 2.25, 3.0]), "{q:?}");
    }

    #[test]
    fn q_batch_on_a_truncated_episode_takes_the_better_rollout() {
        // Q̄2 = 3 + 0.5·4 = 5; Q̄1 = 2 + 0.5·min(0.5, 5) = 2.25; Q̄0 = 1 + 0.5·min(10, 2.25) = 2.125.
        let q = targets(
            UpdateRule::QBatch,
            0.5,
            &[1.0, 2.0, 3.0],
            &[10.0, 0.5, 4.0],
            false,
        );
        assert!(close(&q, &[2.125, 2.25, 5.0]), "{q:?}");
    }

    #[test]
    fn q_batch_on_a_terminal_episode_propagates_the_final_cost() {
        // Q̄2 = 3 (terminal); Q̄1 = 2 + 1·min(9, 3) = 5; Q̄0 = 1 + 1·min(10, 5) = 6.
        let q = targets(
            UpdateRule::QBatch,
            1.0,
            &[1.0, 2.0, 3.0],
            &[10.0, 9.0, 123.0],
            true,
        );
        assert!(close(&q, &[6.0, 5.0, 3.0]), "{q:?}");
    }

    #[test]
    fn a_single_transition_is_the_same_under_both_rules() {
        for terminal in [false, true] {
            let a = targets(UpdateRule::QBatch, 0.9, &[0.3], &[2.0], terminal);
            let b = targets(UpdateRule::QLearning, 0.9, &[0.3], &[2.0], terminal);
            assert_eq!(a, b);
        }
    }

    /// The least n-step return of Eq. 6, by brute force over every horizon n.
    fn brute_force(gamma: f32, c: &[f32], v: &[f32], terminal: bool) -> Vec<f32> {
        let t = c.len();
        (0..t)
            .map(|j| {
                (1..=t - j)
                    .map(|n| {
                        let mut ret = 0.0f64;
                        for l in 0..n {
                            ret += (gamma as f64).powi(l as i32) * c[j + l] as f64;
                        }
                        let end = j + n; // state s_end
                        let value = if end == t && terminal {
                            0.0
                        } else {
                            v[end - 1] as f64
                        };
                        ret + (gamma as f64).powi(n as i32) * value
                    })
                    .fold(f64::INFINITY, f64::min) as f32
            })
            .collect()
    }

    proptest! {
        #[test]
        fn q_batch_is_the_least_n_step_return_and_never_above_q_learning(
            data in prop::collection::vec((0.0f32..1.0, -1.0f32..2.0), 1..40),
            gamma in 0.0f32..=1.0,
            terminal in any::<bool>(),
        ) {
            let c: Vec<f32> = data.iter().map(|d| d.0).collect();
            let v: Vec<f32> = data.iter().map(|d| d.1).collect();
            let qb = targets(UpdateRule::QBatch, gamma, &c, &v, terminal);
            let ql = targets(UpdateRule::QLearning, gamma, &c, &v, terminal);
            let bf = brute_force(gamma, &c, &v, terminal);
            for j in 0..c.len() {
                prop_assert!((qb[j] - bf[j]).abs() < 1e-4, "j={} q-batch {} brute force {}", j, qb[j], bf[j]);
                prop_assert!(qb[j] <= ql[j] + 1e-6, "j={} q-batch {} above q-learning {}", j, qb[j], ql[j]);
            }
        }
    }
}
