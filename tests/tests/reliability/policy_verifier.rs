//! The robot never runs a bad policy: thousands of random mutations of a valid policy document
//! (bit flips, truncation, a swapped hash, NaN/Inf weights with and without a recomputed hash,
//! wrong layer sizes, an older version, another task's document) are all refused by the agent's
//! verifier, `robot_agent::agent::policy_source::verify_policy`, while the original passes.

use qbatch_core::{FitOptions, FittedQ, PolicyDocument, TaskSpec, presets};
use rand::Rng;
use robot_agent::agent::policy_source::verify_policy;

use crate::support;

const MUTATIONS: usize = 5000;

pub fn document(spec: &TaskSpec, version: u64, rng: &mut impl Rng) -> PolicyDocument {
    let network = FittedQ::new(spec, FitOptions::default()).fresh_network(rng);
    PolicyDocument::from_network(spec, &network, version)
}

pub fn encode(doc: &PolicyDocument) -> Vec<u8> {
    serde_json::to_vec(doc).expect("a document serialises")
}

/// Rehashes after an edit, so only the edit itself can make the document bad.
fn rehashed(mut doc: PolicyDocument) -> Vec<u8> {
    doc.content_hash = doc.digest();
    encode(&doc)
}

/// Makes mutated documents of one valid document (`next`, the version after `current`).
pub struct Mutator {
    /// The valid document's bytes.
    pub good: Vec<u8>,
    /// The valid document.
    pub next: PolicyDocument,
    /// The document in use.
    pub current: PolicyDocument,
    /// A valid document of another task.
    pub other_task: Vec<u8>,
}

/// The kinds of mutation [`Mutator::mutation`] makes.
pub const KINDS: usize = 8;

impl Mutator {
    /// A mutator of a fresh valid document of `spec` with version `current.version + 1`.
    pub fn new(spec: &TaskSpec, current: PolicyDocument, rng: &mut impl Rng) -> Self {
        let next = document(spec, current.version + 1, rng);
        let other_spec = if spec.name == "dribble" {
            presets::rotate()
        } else {
            presets::dribble()
        };
        Self {
            good: encode(&next),
            other_task: encode(&document(&other_spec, current.version + 1, rng)),
            next,
            current,
        }
    }

    /// Mutation `kind` (0..[`KINDS`]): bit flips, truncation, a swapped hash, non-finite text,
    /// a non-finite weight rehashed, wrong layer sizes, an old or reused version, another task.
    pub fn mutation(&self, kind: usize, rng: &mut impl Rng) -> Vec<u8> {
        match kind {
            0 => {
                let mut b = self.good.clone();
                let flips = rng.random_range(1..=3);
                for _ in 0..flips {
                    let at = rng.random_range(0..b.len());
                    b[at] ^= 1 << rng.random_range(0..8);
                }
                b
            }
            1 => self.good[..rng.random_range(0..self.good.len())].to_vec(),
            2 => {
                let mut d = self.next.clone();
                d.content_hash = if rng.random_bool(0.5) {
                    self.current.content_hash.clone()
                } else {
                    format!("sha256:{:064x}", rng.random::<u128>())
                };
                encode(&d)
            }
            3 => {
                // A non-finite weight written as JSON text (`NaN`, `Infinity`, `1e39`).
                let text = String::from_utf8(self.good.clone()).unwrap();
                let w = self.next.layers[0].weights[0][0];
                let needle = serde_json::to_string(&w).unwrap();
                let bad = ["NaN", "Infinity", "-Infinity", "1e39", "null"][rng.random_range(0..5)];
                text.replacen(&needle, bad, 1).into_bytes()
            }
            4 => {
                // A non-finite weight with a correctly recomputed hash.
                let mut d = self.next.clone();
                let l = rng.random_range(0..d.layers.len());
                let r = rng.random_range(0..d.layers[l].weights.len());
                let c = rng.random_range(0..d.layers[l].weights[r].len());
                d.layers[l].weights[r][c] =
                    [f32::NAN, f32::INFINITY, f32::NEG_INFINITY][rng.random_range(0..3)];
                rehashed(d)
            }
            5 => {
                // Wrong layer sizes, rehashed.
                let mut d = self.next.clone();
                let l = rng.random_range(0..d.layers.len());
                match rng.random_range(0..4) {
                    0 => {
                        d.layers[l].weights.pop();
                    }
                    1 => {
                        let row = d.layers[l].weights[0].clone();
                        d.layers[l].weights.push(row);
                        d.layers[l].biases.push(0.0);
                        d.layers[l].outputs += 1;
                    }
                    2 => {
                        d.layers[l].weights[0].push(0.1);
                    }
                    _ => {
                        d.layers[l].inputs += 1;
                    }
                }
                rehashed(d)
            }
            6 => {
                // An older version, rehashed; or the same version as in use with other content.
                let mut d = self.next.clone();
                d.version = if rng.random_bool(0.5) {
                    rng.random_range(0..self.current.version)
                } else {
                    self.current.version
                };
                rehashed(d)
            }
            _ => self.other_task.clone(),
        }
    }
}

#[test]
fn thousands_of_mutated_policy_documents_are_all_refused() {
    let seed = support::seed("policy verifier");
    let mut rng = support::rng(seed);
    let spec = presets::rotate();
    let current = document(&spec, 5, &mut rng);
    let mutator = Mutator::new(&spec, current.clone(), &mut rng);
    let (next, good) = (mutator.next.clone(), mutator.good.clone());
    let current_ref = Some((current.version, current.content_hash.as_str()));
    verify_policy(&good, &spec, current_ref, None).expect("the unmutated document passes");
    verify_policy(&good, &spec, current_ref, Some(&next.content_hash))
        .expect("with its announced hash too");
    let original = serde_json::to_value(&next).unwrap();

    let mut refused = [0usize; KINDS];
    let mut benign = 0;
    for i in 0..MUTATIONS {
        let kind = i % KINDS;
        let bytes = mutator.mutation(kind, &mut rng);
        if serde_json::from_slice::<PolicyDocument>(&bytes)
            .is_ok_and(|d| serde_json::to_value(&d).is_ok_and(|v| v == original))
        {
            // A flip that leaves the same content (e.g. `e` to `E` in an exponent, or a last
            // digit that rounds to the same f32): not a mutation.
            benign += 1;
            continue;
        }
        let verdict = verify_policy(&bytes, &spec, current_ref, None);
        assert!(
            verdict.is_err(),
            "mutation {i} (kind {kind}) was accepted; changed bytes {:?}",
            (
                diff(&good, &bytes),
                String::from_utf8_lossy(&good[good.len().min(1930)..good.len().min(1990)])
            )
        );
        refused[kind] += 1;
    }
    let total: usize = refused.iter().sum();
    println!(
        "policy verifier: {total} mutations refused (bit flips {}, truncations {}, swapped hashes {}, non-finite text {}, non-finite rehashed {}, layer sizes {}, versions {}, other task {}), {benign} flips left the content unchanged",
        refused[0],
        refused[1],
        refused[2],
        refused[3],
        refused[4],
        refused[5],
        refused[6],
        refused[7]
    );
    assert!(total >= MUTATIONS - benign && total >= 4000);
}

/// The changed bytes (position, original, mutated) when the lengths agree.
fn diff(a: &[u8], b: &[u8]) -> Vec<(usize, char, char)> {
    a.iter()
        .zip(b)
        .enumerate()
        .filter(|(_, (x, y))| x != y)
        .map(|(i, (x, y))| (i, *x as char, *y as char))
        .collect()
}
