//! Synthetic episodes the load generator sends, pre-encoded as JSON so the client spends its
//! CPU on sending, not on formatting numbers: only the ids (and, for streaming, `seq`) are
//! written per request.

use std::fmt::Write as _;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The shape of the episodes sent: the workload is 100 steps of 5-dim states (the
/// dribble task, 6 actions).
#[derive(Debug, Clone, Copy)]
pub struct Shape {
    /// Transitions per episode.
    pub steps: usize,
    /// State size.
    pub state_dim: usize,
    /// Actions to choose from.
    pub actions: u32,
}

impl Shape {
    /// The dribble task's shape: 100 steps, 5-dim states, 6 actions.
    pub const DRIBBLE: Shape = Shape {
        steps: 100,
        state_dim: 5,
        actions: 6,
    };
}

/// One episode, its numbers and their JSON text.
#[derive(Debug, Clone)]
pub struct Template {
    /// `"states": ..., "actions": ..., ...}`: an upload's episode object after its id.
    pub upload_tail: String,
    /// The JSON array of each state s_0 .. s_T.
    pub state_json: Vec<String>,
    /// a_0 .. a_{T-1}.
    pub actions: Vec<u32>,
    /// c_1 .. c_T, as JSON numbers.
    pub cost_json: Vec<String>,
}

/// A few distinct episodes, reused with fresh ids.
#[derive(Debug, Clone)]
pub struct EpisodeBank {
    /// The episodes' shape.
    pub shape: Shape,
    templates: Vec<Template>,
}

impl EpisodeBank {
    /// `count` random episodes of `shape` (at least one), deterministic in `seed`.
    pub fn new(shape: Shape, count: usize, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let templates = (0..count.max(1))
            .map(|_| template(shape, &mut rng))
            .collect();
        Self { shape, templates }
    }

    /// The `i`-th template (cycling).
    pub fn template(&self, i: usize) -> &Template {
        &self.templates[i % self.templates.len()]
    }

    /// An upload body `{"episodes": [...]}` of `n` episodes with fresh random ids, starting
    /// at template `first`.
    pub fn upload_body(&self, first: usize, n: usize) -> String {
        let per = self.templates[0].upload_tail.len() + 60;
        let mut body = String::with_capacity(16 + n * per);
        body.push_str("{\"episodes\":[");
        for k in 0..n {
            if k > 0 {
                body.push(',');
            }
            let _ = write!(body, "{{\"id\":\"{}\",", uuid::Uuid::new_v4());
            body.push_str(&self.template(first + k).upload_tail);
        }
        body.push_str("]}");
        body
    }
}

fn template(shape: Shape, rng: &mut ChaCha8Rng) -> Template {
    let state_json: Vec<String> = (0..=shape.steps)
        .map(|_| {
            let values: Vec<String> = (0..shape.state_dim)
                .map(|_| format!("{}", rng.random_range(-3.0f32..3.0)))
                .collect();
            format!("[{}]", values.join(","))
        })
        .collect();
    let actions: Vec<u32> = (0..shape.steps)
        .map(|_| rng.random_range(0..shape.actions))
        .collect();
    let cost_json: Vec<String> = (0..shape.steps)
        .map(|_| format!("{}", rng.random_range(0.0f32..0.01)))
        .collect();
    let upload_tail = format!(
        "\"states\":[{}],\"actions\":[{}],\"costs\":[{}],\"terminal\":false,\"policy_version\":null}}",
        state_json.join(","),
        actions
            .iter()
            .map(u32::to_string)
            .collect::<Vec<_>>()
            .join(","),
        cost_json.join(",")
    );
    Template {
        upload_tail,
        state_json,
        actions,
        cost_json,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_upload_body_is_json_with_the_requested_shape() {
        let bank = EpisodeBank::new(Shape::DRIBBLE, 3, 7);
        let body: serde_json::Value = serde_json::from_str(&bank.upload_body(1, 4)).unwrap();
        let eps = body["episodes"].as_array().unwrap();
        assert_eq!(eps.len(), 4);
        for e in eps {
            assert_eq!(e["states"].as_array().unwrap().len(), 101);
            assert_eq!(e["states"][0].as_array().unwrap().len(), 5);
            assert_eq!(e["actions"].as_array().unwrap().len(), 100);
            assert!(
                e["actions"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .all(|a| a.as_u64().unwrap() < 6)
            );
            assert!(uuid::Uuid::parse_str(e["id"].as_str().unwrap()).is_ok());
        }
        assert_ne!(eps[0]["id"], eps[1]["id"]);
        assert_eq!(eps[0]["states"], eps[3]["states"], "templates cycle");
    }
}
