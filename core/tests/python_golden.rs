//! The golden vectors of the Python client (`clients/python/tests/golden/`): policy documents as
//! the server serves them, with their content hashes, states and the actions this library
//! chooses for them (single networks, ensembles, held decisions), and assignments of
//! `wire::assign` (with its baseline episodes on a robot without one, `Assignment::for_robot`).
//! The Python tests load them and must agree exactly on every hash and action.
//!
//! This test is also the program that writes them: `QBATCH_WRITE_GOLDEN=1 cargo test -p
//! qbatch-core --test python_golden` rewrites the files. Without the variable it checks that
//! the committed files are what it would write now, so they cannot drift from the library.
//!
//! Q-values are written too (as f64 of the library's f32), for the Python side to compare
//! within a tolerance: the decision kernel evaluates tanh by a rational fit (error up to 5e-7)
//! with fused multiply-adds where the CPU has them, so Q-values are not bit-identical across
//! instruction sets and are compared here within 1e-5 as well. States whose two best actions
//! lie within [`MIN_GAP`] of each other are not written: there the choice is decided by
//! rounding, not by the policy.

use std::path::{Path, PathBuf};

use qbatch_core::activation::Activation;
use qbatch_core::decisions::HeldDecision;
use qbatch_core::spec::NetworkSpec;
use qbatch_core::wire::{Deployment, DeploymentConfig, Purpose, Serving, Version, assign};
use qbatch_core::{FittedQ, GreedyPolicy, PolicyDocument, TaskSpec, presets};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};

/// The least difference between the best and the second-best Q̂ of a written state.
const MIN_GAP: f32 = 1e-4;
/// States per document for single decisions.
const STATES: usize = 40;
/// Control cycles of the held-decision sequence.
const CYCLES: usize = 30;
/// How far Q-values may differ between instruction sets.
const Q_TOLERANCE: f64 = 1e-5;

fn golden_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../clients/python/tests/golden")
}

/// One golden case: a task spec and the seed of its random Q-function.
struct Case {
    name: &'static str,
    spec: TaskSpec,
    seed: u64,
    version: u64,
}

fn with_network(spec: TaskSpec, network: NetworkSpec) -> TaskSpec {
    TaskSpec { network, ..spec }
}

fn cases() -> Vec<Case> {
    // Wider initial weights than the presets' so the actions' Q̂ differ clearly.
    let wide = |spec: TaskSpec| {
        let network = NetworkSpec {
            init_scale: 3.0,
            ..spec.network.clone()
        };
        with_network(spec, network)
    };
    let cartpole = TaskSpec {
        name: "cartpole".into(),
        state_bounds: vec![
            qbatch_core::spec::Bounds::new(-2.4, 2.4),
            qbatch_core::spec::Bounds::new(-3.0, 3.0),
            qbatch_core::spec::Bounds::new(-0.21, 0.21),
            qbatch_core::spec::Bounds::new(-3.5, 3.5),
        ],
        actions: vec![vec![0.0], vec![1.0]],
        network: NetworkSpec {
            hidden: vec![16],
            hidden_activation: Activation::Tanh,
            output_activation: Activation::Linear,
            init_scale: 3.0,
            ensemble: 3,
            ensemble_fit: Default::default(),
            hidden_activations: None,
        },
        gamma: 0.99,
        target_range: None,
        hints: vec![],
        max_steps: 500,
        ..presets::rotate()
    };
    let linear_hidden = TaskSpec {
        name: "linear-hidden".into(),
        network: NetworkSpec {
            hidden: vec![5, 4],
            hidden_activation: Activation::Linear,
            output_activation: Activation::Sigmoid,
            init_scale: 3.0,
            ensemble: 1,
            ensemble_fit: Default::default(),
            hidden_activations: None,
        },
        ..presets::rotate()
    };
    // The nfq2 regime's layers (ReLU, ReLU, tanh) on a network small enough to commit.
    let relu_layers = TaskSpec {
        name: "relu-layers".into(),
        network: NetworkSpec {
            hidden: vec![6, 5, 4],
            hidden_activation: Activation::Relu,
            hidden_activations: Some(vec![Activation::Relu, Activation::Relu, Activation::Tanh]),
            init_scale: 3.0,
            ensemble: 2,
            ..presets::in_regime("dribble", presets::Regime::Nfq2)
                .expect("a preset")
                .network
        },
        ..presets::in_regime("dribble", presets::Regime::Nfq2).expect("a preset")
    };
    vec![
        Case {
            name: "rotate-paper",
            spec: wide(presets::rotate()),
            seed: 11,
            version: 3,
        },
        Case {
            name: "dribble-ensemble",
            spec: wide(presets::by_name("dribble").expect("a preset")),
            seed: 12,
            version: 17,
        },
        Case {
            name: "pass-paper-held",
            spec: wide(presets::pass()),
            seed: 13,
            version: 1,
        },
        Case {
            name: "cartpole-ensemble",
            spec: cartpole,
            seed: 14,
            version: 42,
        },
        Case {
            name: "linear-hidden",
            spec: linear_hidden,
            seed: 15,
            version: 2,
        },
        Case {
            name: "relu-layers",
            spec: relu_layers,
            seed: 16,
            version: 5,
        },
    ]
}

/// A state drawn around the spec's bounds (a quarter of the range beyond each side too).
fn state(spec: &TaskSpec, rng: &mut ChaCha8Rng) -> Vec<f32> {
    spec.state_bounds
        .iter()
        .map(|b| {
            let span = b.high - b.low;
            rng.random_range(b.low - 0.25 * span..=b.high + 0.25 * span)
        })
        .collect()
}

fn q_values(policy: &mut GreedyPolicy, s: &[f32]) -> Vec<f32> {
    let mut q = vec![0.0; policy.action_count()];
    policy.q_values(s, &mut q);
    q
}

/// Whether the two least Q̂ are at least [`MIN_GAP`] apart.
fn clear(q: &[f32]) -> bool {
    let mut sorted = q.to_vec();
    sorted.sort_by(f32::total_cmp);
    sorted.len() < 2 || sorted[1] - sorted[0] >= MIN_GAP
}

fn f64s(v: &[f32]) -> Value {
    json!(v.iter().map(|&x| f64::from(x)).collect::<Vec<f64>>())
}

/// The policy document's bytes as the server serves them, and the cases file.
fn write_case(case: &Case) -> (Vec<u8>, Value) {
    case.spec.validate().expect("a valid golden spec");
    let mut rng = ChaCha8Rng::seed_from_u64(case.seed);
    let learner = FittedQ::new(&case.spec, Default::default());
    let network = learner.fresh_network(&mut rng);
    let doc = PolicyDocument::from_network(&case.spec, &network, case.version);
    let bytes = serde_json::to_vec(&doc).expect("a document serialises");
    let mut policy = GreedyPolicy::from_document(&doc).expect("a fresh document checks");

    // Single decisions.
    let mut decisions = Vec::new();
    while decisions.len() < STATES {
        let s = state(&case.spec, &mut rng);
        let q = q_values(&mut policy, &s);
        if !clear(&q) {
            continue;
        }
        let action = policy.decide(&s);
        decisions.push(json!({"state": s, "action": action, "q_values": f64s(&q)}));
    }

    // A held sequence: a decision on the first cycle of every `decision_cycles`, the action
    // held in between, as the robot agent's control loop does.
    let mut held = HeldDecision::new(doc.decision_cycles);
    let (mut states, mut actions) = (Vec::new(), Vec::new());
    while states.len() < CYCLES {
        let s = state(&case.spec, &mut rng);
        if held.deciding() && !clear(&q_values(&mut policy, &s)) {
            continue;
        }
        let action = held.action(|| policy.decide(&s));
        states.push(json!(s));
        actions.push(action);
    }

    let ensemble = ensemble_decisions(case, &network, &mut policy, &mut rng);

    let mut cases = json!({
        "name": case.name,
        "policy_file": format!("{}.policy.json", case.name),
        "content_hash": doc.content_hash,
        "spec": case.spec,
        "members": doc.ensemble.len() + 1,
        "decision_cycles": doc.decision_cycles,
        "decisions": decisions,
        "held": {"states": states, "actions": actions},
    });
    if let Some(ensemble) = ensemble {
        cases["ensemble_exploration"] = ensemble;
    }
    (bytes, cases)
}

/// The optimism bonuses of the golden optimistic decisions.
const KAPPAS: [f32; 2] = [0.5, 2.0];

/// For an ensemble: states with each member's greedy action (what follow-member exploration
/// takes) and with the optimistic action for each of [`KAPPAS`], each written only where its
/// two least values are [`MIN_GAP`] apart. Drawn after everything else, so the other vectors
/// stay as they were.
fn ensemble_decisions(
    case: &Case,
    network: &qbatch_core::QFunction,
    policy: &mut GreedyPolicy,
    rng: &mut ChaCha8Rng,
) -> Option<Value> {
    let count = network.members().len();
    if count < 2 {
        return None;
    }
    let mut members: Vec<GreedyPolicy> = network
        .members()
        .iter()
        .map(|m| GreedyPolicy::new(&case.spec, m.clone().into(), case.version))
        .collect();
    let mut by_member = Vec::new();
    while by_member.len() < STATES {
        let s = state(&case.spec, rng);
        let member = by_member.len() % count;
        if !clear(&q_values(&mut members[member], &s)) {
            continue;
        }
        let action = policy.decide_member(&s, member);
        by_member.push(json!({"state": s, "member": member, "action": action}));
    }
    let mut optimistic = Vec::new();
    while optimistic.len() < STATES {
        let s = state(&case.spec, rng);
        let kappa = KAPPAS[optimistic.len() % KAPPAS.len()];
        let q: Vec<Vec<f32>> = members.iter_mut().map(|m| q_values(m, &s)).collect();
        let scores: Vec<f32> = (0..policy.action_count())
            .map(|a| {
                let n = count as f32;
                let mean = q.iter().map(|v| v[a]).sum::<f32>() / n;
                let var = q.iter().map(|v| (v[a] - mean).powi(2)).sum::<f32>() / n;
                mean - kappa * var.sqrt()
            })
            .collect();
        if !clear(&scores) {
            continue;
        }
        let action = policy.decide_optimistic(&s, kappa);
        optimistic.push(json!({"state": s, "kappa": kappa, "action": action,
            "greedy": policy.decide(&s)}));
    }
    Some(json!({"members": by_member, "optimistic": optimistic}))
}

fn deployments() -> Vec<(&'static str, Deployment)> {
    let base = Deployment {
        revision: 4,
        champion: Some(Version::new(3)),
        challenger: Some(Version::new(5)),
        pinned: None,
        newest: Some(Version::new(6)),
        config: DeploymentConfig::default(),
    };
    vec![
        ("trial", base),
        (
            "no-trial",
            Deployment {
                challenger: None,
                ..base
            },
        ),
        (
            "no-champion",
            Deployment {
                champion: None,
                challenger: Some(Version::new(1)),
                newest: Some(Version::new(1)),
                ..base
            },
        ),
        (
            "no-champion-no-baseline",
            Deployment {
                champion: None,
                challenger: None,
                config: DeploymentConfig {
                    baseline_share: 0.0,
                    ..DeploymentConfig::default()
                },
                ..base
            },
        ),
        (
            "nothing-published",
            Deployment {
                champion: None,
                challenger: None,
                newest: None,
                ..base
            },
        ),
        (
            "pinned",
            Deployment {
                pinned: Some(Version::new(2)),
                ..base
            },
        ),
        (
            "newest-serving",
            Deployment {
                config: DeploymentConfig {
                    serving: Serving::Newest,
                    ..DeploymentConfig::default()
                },
                ..base
            },
        ),
        (
            "uneven-shares",
            Deployment {
                config: DeploymentConfig {
                    challenger_share: 0.15,
                    explore_share: 0.6,
                    baseline_share: 0.05,
                    ..DeploymentConfig::default()
                },
                ..base
            },
        ),
    ]
}

fn write_assignments() -> Value {
    let episodes: Vec<u64> = (0..64)
        .chain([
            999,
            1_000_000,
            1_000_000_006,
            1_000_000_007,
            1 << 40,
            u64::MAX,
        ])
        .collect();
    let cases: Vec<Value> = deployments()
        .into_iter()
        .map(|(name, d)| {
            let slots: Vec<Value> = [0u32, 1, 2, 7, 1000]
                .into_iter()
                .map(|slot| {
                    // [episode, version, purpose, role], compact: there are thousands.
                    let assignments: Vec<Value> = episodes
                        .iter()
                        .map(|&k| {
                            let a = assign(&d, slot, k);
                            json!([k, a.version, a.purpose, a.role])
                        })
                        .collect();
                    // The baseline episodes again, on a robot without a baseline.
                    let without_baseline: Vec<Value> = episodes
                        .iter()
                        .map(|&k| (k, assign(&d, slot, k)))
                        .filter(|(_, a)| a.purpose == Purpose::Baseline)
                        .map(|(k, a)| {
                            let a = a.for_robot(&d, false);
                            json!([k, a.version, a.purpose, a.role])
                        })
                        .collect();
                    json!({"slot": slot, "assignments": assignments,
                        "without_baseline": without_baseline})
                })
                .collect();
            json!({"name": name, "deployment": d, "slots": slots})
        })
        .collect();
    json!({"cases": cases})
}

/// Every golden file: name and bytes.
fn golden_files() -> Vec<(String, Vec<u8>)> {
    let pretty = |v: &Value| {
        let mut s = serde_json::to_string_pretty(v).expect("JSON serialises");
        s.push('\n');
        s.into_bytes()
    };
    let mut files = Vec::new();
    let mut index = Vec::new();
    for case in cases() {
        let (policy, cases) = write_case(&case);
        files.push((format!("{}.policy.json", case.name), policy));
        files.push((format!("{}.cases.json", case.name), pretty(&cases)));
        index.push(case.name);
    }
    let mut compact = serde_json::to_string(&write_assignments()).expect("JSON serialises");
    compact.push('\n');
    files.push(("assignments.json".into(), compact.into_bytes()));
    files.push((
        "index.json".into(),
        pretty(&json!({"cases": index, "assignments": "assignments.json"})),
    ));
    files
}

/// Whether two golden JSON values agree: exactly, except numbers under a `q_values` key,
/// which may differ by [`Q_TOLERANCE`].
fn agree(committed: &Value, now: &Value, in_q: bool, at: &str) -> Result<(), String> {
    match (committed, now) {
        (Value::Object(a), Value::Object(b)) => {
            if a.len() != b.len() || a.keys().any(|k| !b.contains_key(k)) {
                return Err(format!("{at}: the keys differ"));
            }
            for (k, v) in a {
                agree(v, &b[k], in_q || k == "q_values", &format!("{at}.{k}"))?;
            }
            Ok(())
        }
        (Value::Array(a), Value::Array(b)) => {
            if a.len() != b.len() {
                return Err(format!("{at}: {} entries, now {}", a.len(), b.len()));
            }
            for (i, (x, y)) in a.iter().zip(b).enumerate() {
                agree(x, y, in_q, &format!("{at}[{i}]"))?;
            }
            Ok(())
        }
        (Value::Number(x), Value::Number(y)) if in_q => {
            let (x, y) = (
                x.as_f64().unwrap_or(f64::NAN),
                y.as_f64().unwrap_or(f64::NAN),
            );
            if (x - y).abs() <= Q_TOLERANCE {
                Ok(())
            } else {
                Err(format!("{at}: {x}, now {y}"))
            }
        }
        (a, b) if a == b => Ok(()),
        (a, b) => Err(format!("{at}: {a}, now {b}")),
    }
}

#[test]
fn the_python_clients_golden_vectors_are_what_the_library_computes() {
    let dir = golden_dir();
    let files = golden_files();
    if std::env::var_os("QBATCH_WRITE_GOLDEN").is_some() {
        std::fs::create_dir_all(&dir).expect("the golden directory can be created");
        for (name, bytes) in &files {
            std::fs::write(dir.join(name), bytes).expect("a golden file can be written");
        }
        return;
    }
    let rewrite =
        "rewrite them with QBATCH_WRITE_GOLDEN=1 cargo test -p qbatch-core --test python_golden";
    for (name, bytes) in &files {
        let path = dir.join(name);
        let committed = std::fs::read(&path)
            .unwrap_or_else(|e| panic!("{} cannot be read ({e}); {rewrite}", path.display()));
        if name.ends_with(".policy.json") {
            // The document the server would serve, byte for byte (its Q-values are not in it).
            assert!(
                committed == *bytes,
                "{name} differs from the document the library writes now; {rewrite}"
            );
            continue;
        }
        let committed: Value = serde_json::from_slice(&committed)
            .unwrap_or_else(|e| panic!("{name} is not JSON ({e}); {rewrite}"));
        let now: Value = serde_json::from_slice(bytes).expect("the generated file is JSON");
        if let Err(e) = agree(&committed, &now, false, name) {
            panic!("{e}; {rewrite}");
        }
    }
}

#[test]
fn every_golden_state_has_a_clear_best_action_and_decide_takes_it() {
    for case in cases() {
        let (_, cases) = write_case(&case);
        for d in cases["decisions"].as_array().expect("decisions") {
            let q: Vec<f64> = d["q_values"]
                .as_array()
                .expect("q_values")
                .iter()
                .map(|v| v.as_f64().expect("a number"))
                .collect();
            let least = (0..q.len())
                .min_by(|&a, &b| q[a].total_cmp(&q[b]))
                .expect("actions");
            assert_eq!(d["action"].as_u64(), Some(least as u64), "{}", case.name);
        }
    }
}
