//! The hand-written seed inputs of every target, built from the real types: valid uploads,
//! sessions, policy documents and specs of the built-in tasks, and the edge cases next to them.
//!
//! `cargo run -p qbatch-fuzz-harness --example write_seeds` writes them to
//! `fuzz/corpus/<target>/seed-<name>`; the tests check each gets the verdict it is meant to.

use qbatch_core::{FittedQ, PolicyDocument, TaskSpec, presets};
use rand::SeedableRng;
use serde_json::{Value, json};

use crate::Verdict;

/// One seed input.
pub struct Seed {
    /// The target it is for.
    pub target: &'static str,
    /// A short file-name-safe name.
    pub name: &'static str,
    /// The input.
    pub bytes: Vec<u8>,
    /// The verdict the target must reach.
    pub expected: Verdict,
}

fn seed(target: &'static str, name: &'static str, value: &Value, expected: Verdict) -> Seed {
    Seed {
        target,
        name,
        bytes: serde_json::to_vec_pretty(value).expect("a seed encodes"),
        expected,
    }
}

/// Every seed of every target.
pub fn all() -> Vec<Seed> {
    let mut seeds = upload_seeds();
    seeds.extend(stream_seeds());
    seeds.extend(policy_seeds());
    seeds.extend(spec_seeds());
    seeds
}

const ID_A: &str = "0b7e4c5e-8d6f-4c8e-9a57-1f2e3d4c5b6a";
const ID_B: &str = "5f0c6a3e-2b1d-4e8f-9c7a-6d5e4f3a2b1c";

fn rotate_episode(id: &str) -> Value {
    json!({"id": id, "states": [[1.0, 0.0], [0.9, 0.5], [0.8, 0.5]], "actions": [1, 2],
           "costs": [0.01, 0.01], "terminal": false, "success": false})
}

fn upload_seeds() -> Vec<Seed> {
    use Verdict::{Accepted, Refused};
    let t = "episode_upload";
    let dribble = json!({"id": ID_B, "states": [[0.1, 0.2, 0.0, 0.1, 1.0], [0.1, 0.1, 0.0, 0.0, 1.0]],
        "actions": [5], "costs": [0.02], "terminal": true, "policy_version": 3, "success": true,
        "trace": [[0.0, 0.0, 0.1], [0.1, 0.0, 0.1]]});
    let mut wrong_width = rotate_episode(ID_A);
    wrong_width["states"][1] = json!([0.9]);
    let mut out_of_range = rotate_episode(ID_A);
    out_of_range["actions"][1] = json!(7);
    let mut too_big = rotate_episode(ID_A);
    too_big["costs"][0] = json!(1e39);
    let mut short_trace = rotate_episode(ID_A);
    short_trace["trace"] = json!([[0.0], [0.0]]);
    let mut fewer_costs = rotate_episode(ID_A);
    fewer_costs["costs"] = json!([0.01]);
    vec![
        seed(t, "two-rotate", &json!({"episodes": [rotate_episode(ID_A), rotate_episode(ID_B)]}), Accepted),
        seed(t, "dribble-trace", &json!({"episodes": [dribble]}), Accepted),
        seed(t, "empty", &json!({"episodes": []}), Refused),
        seed(t, "wrong-state-size", &json!({"episodes": [wrong_width]}), Refused),
        seed(t, "action-out-of-range", &json!({"episodes": [out_of_range]}), Refused),
        seed(t, "cost-over-f32", &json!({"episodes": [too_big]}), Refused),
        seed(t, "short-trace", &json!({"episodes": [short_trace]}), Refused),
        seed(t, "fewer-costs", &json!({"episodes": [fewer_costs]}), Refused),
        Seed {
            target: t,
            name: "nan-literal",
            bytes: br#"{"episodes": [{"id": "0b7e4c5e-8d6f-4c8e-9a57-1f2e3d4c5b6a", "states": [[NaN, 0.0], [0.9, 0.5]], "actions": [1], "costs": [0.01], "terminal": false}]}"#.to_vec(),
            expected: Refused,
        },
    ]
}

fn lines(messages: &[Value]) -> Vec<u8> {
    let mut out = Vec::new();
    for m in messages {
        out.extend(serde_json::to_vec(m).expect("a message encodes"));
        out.push(b'\n');
    }
    out
}

fn stream_seeds() -> Vec<Seed> {
    use Verdict::{Accepted, Refused};
    let t = "ws_stream";
    let hello = json!({"type": "hello", "protocol": 1, "agent": "robot-1"});
    let session = [
        hello.clone(),
        json!({"type": "begin", "seq": 1, "episode": ID_A}),
        json!({"type": "step", "seq": 2, "episode": ID_A, "index": 0, "state": [1.0, 0.0], "action": 1, "cost": 0.01}),
        json!({"type": "step", "seq": 3, "episode": ID_A, "index": 1, "state": [0.9, 0.5], "action": 2, "cost": 0.01}),
        json!({"type": "step", "seq": 4, "episode": ID_A, "index": 1, "state": [0.9, 0.5], "action": 2, "cost": 0.01}),
        json!({"type": "step", "seq": 5, "episode": ID_A, "index": 3, "state": [0.9, 0.5], "action": 2, "cost": 0.01}),
        json!({"type": "step", "seq": 5, "episode": ID_A, "index": 2, "state": [0.8, 0.5], "action": 0, "cost": 0.01}),
        json!({"type": "end", "seq": 6, "episode": ID_A, "final_state": [0.8, 0.5], "terminal": true, "success": true,
               "trace": [[0.0, 1.0], [0.1, 1.0], [0.2, 1.0]]}),
        json!({"type": "end", "seq": 7, "episode": ID_A, "final_state": [0.8, 0.5], "terminal": true}),
    ];
    let dribble = [
        json!({"type": "hello", "protocol": 1, "agent": "dribbler"}),
        json!({"type": "begin", "seq": 10, "episode": ID_B, "policy_version": 2}),
        json!({"type": "step", "seq": 11, "episode": ID_B, "index": 0, "state": [0.1, 0.2, 0.0, 0.1, 1.0], "action": 4, "cost": 0.02}),
        json!({"type": "step", "seq": 12, "episode": ID_B, "index": 1, "state": [0.1, 0.2, 0.0, 0.1, 1.0], "action": 4, "cost": 0.02}),
        json!({"type": "step", "seq": 13, "episode": ID_B, "index": 2, "state": [0.1, 0.1, 0.0, 0.1, 1.0], "action": 4, "cost": 0.02}),
        json!({"type": "end", "seq": 14, "episode": ID_B, "final_state": [0.1, 0.1, 0.0, 0.0, 1.0], "terminal": false}),
    ];
    let no_hello = [
        json!({"type": "begin", "seq": 1, "episode": ID_A}),
        json!({"type": "step", "seq": 2, "episode": ID_A, "index": 0, "state": [1.0, 0.0], "action": 1, "cost": 0.01}),
    ];
    let bad = [
        json!({"type": "hello", "protocol": 2, "agent": "robot-1"}),
        json!({"type": "hello", "protocol": 1, "agent": ""}),
        json!({"type": "hello", "protocol": 1, "agent": "x", "extra": true}),
    ];
    vec![
        seed_lines(t, "rotate-session", &session, Accepted),
        seed_lines(t, "dribble-session", &dribble, Accepted),
        seed_lines(t, "no-hello", &no_hello, Refused),
        seed_lines(t, "bad-hello", &bad, Refused),
    ]
}

fn seed_lines(
    target: &'static str,
    name: &'static str,
    messages: &[Value],
    expected: Verdict,
) -> Seed {
    Seed {
        target,
        name,
        bytes: lines(messages),
        expected,
    }
}

/// The document of a fresh network for `spec`.
pub fn policy_document(spec: &TaskSpec, version: u64) -> PolicyDocument {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(version);
    let learner = FittedQ::new(spec, Default::default());
    PolicyDocument::from_network(spec, &learner.fresh_network(&mut rng), version)
}

fn policy_seeds() -> Vec<Seed> {
    use Verdict::{Accepted, Refused};
    let t = "policy_verifier";
    let paper = |name: &str| presets::in_regime(name, presets::Regime::Paper).expect("a preset");
    let doc = |name: &str, v: u64| policy_document(&paper(name), v);
    let value = |d: &PolicyDocument| serde_json::to_value(d).expect("a document encodes");
    let mut tampered = doc("rotate", 2);
    tampered.layers[0].weights[0][0] += 0.25;
    let mut wrong_sizes = doc("rotate", 3);
    wrong_sizes.layers[1].biases.pop();
    wrong_sizes.content_hash = wrong_sizes.digest();
    let mut other_format = doc("rotate", 4);
    other_format.format_version = 2;
    other_format.content_hash = other_format.digest();
    let full = serde_json::to_vec(&doc("rotate", 5)).expect("encodes");
    vec![
        seed(t, "rotate", &value(&doc("rotate", 1)), Accepted),
        seed(t, "dribble", &value(&doc("dribble", 7)), Accepted),
        seed(t, "pass", &value(&doc("pass", 12)), Accepted),
        seed(t, "tampered-weight", &value(&tampered), Refused),
        seed(t, "wrong-layer-size", &value(&wrong_sizes), Refused),
        seed(t, "other-format", &value(&other_format), Refused),
        Seed {
            target: t,
            name: "truncated",
            bytes: full[..full.len() / 2].to_vec(),
            expected: Refused,
        },
    ]
}

fn spec_seeds() -> Vec<Seed> {
    use Verdict::{Accepted, Refused};
    let t = "task_spec";
    let value = |s: &TaskSpec| serde_json::to_value(s).expect("a spec encodes");
    let mut minimal = value(&presets::rotate());
    for optional in ["hints", "target_range", "rprop"] {
        minimal.as_object_mut().expect("an object").remove(optional);
    }
    let mut gamma = value(&presets::rotate());
    gamma["gamma"] = json!(1.5);
    let mut ragged = value(&presets::dribble());
    ragged["actions"][1] = json!([0.0, 1.0]);
    let mut hint = value(&presets::rotate());
    hint["hints"][0]["state"] = json!([0.0]);
    vec![
        seed(t, "rotate", &value(&presets::rotate()), Accepted),
        seed(t, "dribble", &value(&presets::dribble()), Accepted),
        seed(t, "pass", &value(&presets::pass()), Accepted),
        seed(t, "minimal", &minimal, Accepted),
        seed(t, "gamma-over-one", &gamma, Refused),
        seed(t, "ragged-actions", &ragged, Refused),
        seed(t, "short-hint", &hint, Refused),
    ]
}
