//! Target `policy_verifier`: the bytes of a policy document as the agent receives them.
//!
//! Properties:
//! - The agent's verifier (`verify_policy`) accepts a document for a task only if it decodes,
//!   its stated hash is the digest of its content, it has the task's state size, actions and
//!   layer sizes, every number is finite, and it builds a greedy policy that decides an action
//!   in range; an oversized body is refused for its size.
//! - Anything `PolicyDocument::decode` accepts re-encodes to a document that decodes to the
//!   same value with the same digest.
//! - The same content rehashed (so the checks behind the hash are reached) passes `check`
//!   exactly when an independent statement of the document's rules holds; once it passes, a
//!   wrong hash, a changed number, an older version, a reused version or another announced
//!   hash are each refused.

use qbatch_core::policy::{FORMAT, FORMAT_VERSION};
use qbatch_core::{GreedyPolicy, PolicyDocument, PolicyError, TaskSpec, presets};
use robot_agent::agent::http::MAX_POLICY_BYTES;
use robot_agent::agent::policy_source::{PolicyRefusal, verify_policy};

use crate::{Verdict, all_finite};

/// Runs one input through the policy verifier and asserts its properties.
pub fn policy_verifier(data: &[u8]) -> Verdict {
    let specs: Vec<TaskSpec> = presets::Regime::ALL
        .into_iter()
        .flat_map(presets::all)
        .collect();
    let mut accepted = false;
    for spec in &specs {
        match verify_policy(data, spec, None, None) {
            Ok(doc) => {
                accepted = true;
                check_verified(&doc, spec);
            }
            Err(PolicyRefusal::TooLarge(n)) => assert!(n > MAX_POLICY_BYTES && n == data.len()),
            Err(_) => assert!(
                data.len() <= MAX_POLICY_BYTES,
                "an oversized body not refused"
            ),
        }
    }
    if data.len() > MAX_POLICY_BYTES {
        return Verdict::Refused;
    }
    match PolicyDocument::decode(data) {
        Ok(doc) => check_decoded(&doc),
        Err(e) => assert!(!accepted, "verify_policy accepted what decode refuses: {e}"),
    }
    // The same content with a correct hash: the shape and finiteness checks.
    if let Ok(mut raw) = serde_json::from_slice::<PolicyDocument>(data) {
        raw.content_hash = raw.digest();
        let checked = raw.check();
        let expected = well_formed(&raw);
        assert_eq!(
            checked.is_ok(),
            expected.is_ok(),
            "check says {checked:?}, the document's rules say {expected:?}"
        );
        if checked.is_ok() {
            check_decoded(&raw);
            check_tampering_is_refused(&raw, &specs);
        }
    }
    if accepted {
        Verdict::Accepted
    } else {
        Verdict::Refused
    }
}

/// A document `verify_policy` accepted for `spec`.
fn check_verified(doc: &PolicyDocument, spec: &TaskSpec) {
    assert_eq!(doc.content_hash, doc.digest(), "accepted with a wrong hash");
    assert_eq!(doc.state_dim, spec.state_dim());
    assert_eq!(doc.actions, spec.actions);
    let network = doc.q_function();
    assert_eq!(network.first().sizes(), spec.layer_sizes().as_slice());
    assert_eq!(network.len(), spec.network.ensemble as usize);
    assert!(network.is_finite(), "accepted with a non-finite weight");
    let mut policy = GreedyPolicy::from_document(doc).expect("a verified document runs");
    let middle: Vec<f32> = spec
        .state_bounds
        .iter()
        .map(|b| 0.5 * b.low + 0.5 * b.high)
        .collect();
    let lows: Vec<f32> = spec.state_bounds.iter().map(|b| b.low).collect();
    for state in [middle, lows] {
        let action = policy.decide(&state);
        assert!(action < spec.actions.len(), "action {action} out of range");
    }
}

/// A document that passed `check`.
fn check_decoded(doc: &PolicyDocument) {
    assert_eq!(doc.content_hash, doc.digest());
    assert!(well_formed(doc).is_ok(), "{:?}", well_formed(doc));
    let bytes = serde_json::to_vec(doc).expect("a checked document encodes");
    let back = PolicyDocument::decode(&bytes).expect("a re-encoded document decodes");
    assert_eq!(&back, doc, "the re-encoded document differs");
    assert_eq!(
        back.digest(),
        doc.content_hash,
        "the re-encoded digest differs"
    );
    let network = doc.q_function();
    assert_eq!(network.first().input_dim(), doc.input_scaling.len());
}

/// Changes to a checked document that must each be refused.
fn check_tampering_is_refused(doc: &PolicyDocument, specs: &[TaskSpec]) {
    let encode = |d: &PolicyDocument| serde_json::to_vec(d).expect("encodes");

    let mut wrong_hash = doc.clone();
    let last = wrong_hash.content_hash.pop().unwrap_or('0');
    wrong_hash
        .content_hash
        .push(if last == '0' { '1' } else { '0' });
    assert!(matches!(
        PolicyDocument::decode(&encode(&wrong_hash)),
        Err(PolicyError::Hash { .. })
    ));

    // The smallest change of one number, keeping the stated hash.
    let mut changed = doc.clone();
    let first = &mut changed.layers[0].biases[0];
    *first = f32::from_bits(first.to_bits() ^ 1);
    if first.is_finite() {
        assert!(
            matches!(
                PolicyDocument::decode(&encode(&changed)),
                Err(PolicyError::Hash { .. })
            ),
            "a changed bias passed with the old hash"
        );
    }

    let bytes = encode(doc);
    let hash = doc.content_hash.as_str();
    for spec in specs {
        if doc.verify(spec, None).is_err() {
            continue;
        }
        let newer = doc.version.saturating_add(1);
        if newer > doc.version {
            assert!(matches!(
                verify_policy(&bytes, spec, Some((newer, hash)), None),
                Err(PolicyRefusal::Invalid(PolicyError::Stale { .. }))
            ));
        }
        assert_eq!(
            verify_policy(&bytes, spec, Some((doc.version, "sha256:other")), None),
            Err(PolicyRefusal::VersionReused(doc.version))
        );
        assert!(matches!(
            verify_policy(&bytes, spec, None, Some("sha256:other")),
            Err(PolicyRefusal::NotAnnounced { .. })
        ));
        let same = verify_policy(&bytes, spec, Some((doc.version, hash)), Some(hash));
        assert_eq!(
            same.as_ref(),
            Ok(doc),
            "the same document again is accepted"
        );
    }
}

/// The rules of a policy document, stated independently of `PolicyDocument::check`.
fn well_formed(doc: &PolicyDocument) -> Result<(), String> {
    if doc.format != FORMAT || doc.format_version != FORMAT_VERSION {
        return Err("format".into());
    }
    if doc.content_hash != doc.digest() {
        return Err("hash".into());
    }
    let features = doc.actions.first().map_or(0, Vec::len);
    if features == 0 || doc.actions.iter().any(|a| a.len() != features) {
        return Err("actions".into());
    }
    let inputs = doc.state_dim + features;
    let scaling = &doc.input_scaling;
    if scaling.offset.len() != inputs || scaling.scale.len() != inputs {
        return Err("input scaling".into());
    }
    let Some(last) = doc.layers.last() else {
        return Err("no layers".into());
    };
    if last.outputs != 1 {
        return Err("last layer".into());
    }
    let mut width = inputs;
    for l in &doc.layers {
        let rows_fit = l.weights.len() == l.outputs && l.weights.iter().all(|r| r.len() == width);
        if l.inputs != width || l.outputs == 0 || !rows_fit || l.biases.len() != l.outputs {
            return Err("layer shape".into());
        }
        width = l.outputs;
    }
    let numbers_finite = doc.actions.iter().all(all_finite)
        && all_finite(&scaling.offset)
        && all_finite(&scaling.scale)
        && doc
            .layers
            .iter()
            .all(|l| l.weights.iter().all(all_finite) && all_finite(&l.biases));
    if !numbers_finite {
        return Err("non-finite".into());
    }
    Ok(())
}
