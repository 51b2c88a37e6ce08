//! Where the agent's policies come from, and the check every one passes before it may run.
//!
//! New versions are announced over the WebSocket (`welcome` and `policy` messages) and also
//! polled with `If-None-Match`, so a lost push or a missing WebSocket only delays a policy by
//! one poll interval. Every document is verified ([`verify_policy`]) before it is offered to
//! the control loop through a `watch` channel; the control loop swaps only between episodes.
//! A refused document is logged and counted, and the previous policy stays in use.

use std::sync::Arc;
use std::time::Duration;

use qbatch_core::{PolicyDocument, TaskSpec};
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;

use super::http::{MAX_POLICY_BYTES, PolicyFetch, ServerClient};
use super::stats::{AgentStats, unix_ms};
use qbatch_core::wire::PolicyRef;

/// A policy that passed [`verify_policy`].
#[derive(Clone, Debug)]
pub struct VerifiedPolicy {
    /// The document.
    pub document: PolicyDocument,
    /// When it was received and verified (Unix time, ms).
    pub received_unix_ms: u64,
}

/// The newest verified policy, if any; the control loop reads it between episodes.
pub type PolicySlot = watch::Receiver<Option<Arc<VerifiedPolicy>>>;

/// Why a received document was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PolicyRefusal {
    /// Longer than [`MAX_POLICY_BYTES`].
    #[error("the document has {0} bytes, more than the {MAX_POLICY_BYTES} allowed")]
    TooLarge(usize),
    /// Not a valid document for this task (decoding, hash, shape, finiteness or age).
    #[error(transparent)]
    Invalid(#[from] qbatch_core::PolicyError),
    /// Its hash is not the one the server announced or sent as `ETag`.
    #[error("the content hash {got} is not the announced {expected}")]
    NotAnnounced {
        /// The announced hash.
        expected: String,
        /// The document's hash.
        got: String,
    },
    /// The same version number as the policy in use, with other content.
    #[error("version {0} is already in use with other content")]
    VersionReused(u64),
}

/// Checks a received policy document before the robot may run it: its length; that it decodes;
/// its content hash (and that it is the hash announced, if one was); its shape against the
/// task (state size, actions, layer sizes, activations); that every number is finite; and
/// that its version is not older than `current` (the newest accepted so far).
pub fn verify_policy(
    bytes: &[u8],
    spec: &TaskSpec,
    current: Option<(u64, &str)>,
    announced_hash: Option<&str>,
) -> Result<PolicyDocument, PolicyRefusal> {
    if bytes.len() > MAX_POLICY_BYTES {
        return Err(PolicyRefusal::TooLarge(bytes.len()));
    }
    let document = PolicyDocument::decode(bytes)?;
    document.verify(spec, current.map(|c| c.0))?;
    if let Some(expected) = announced_hash
        && expected != document.content_hash
    {
        return Err(PolicyRefusal::NotAnnounced {
            expected: expected.into(),
            got: document.content_hash.clone(),
        });
    }
    if let Some((version, hash)) = current
        && version == document.version
        && hash != document.content_hash
    {
        return Err(PolicyRefusal::VersionReused(version));
    }
    Ok(document)
}

/// Fetches, verifies and offers new policy versions.
pub struct PolicySource {
    client: ServerClient,
    spec: TaskSpec,
    slot: watch::Sender<Option<Arc<VerifiedPolicy>>>,
    announcements: mpsc::Receiver<PolicyRef>,
    poll_interval: Duration,
    stats: Arc<AgentStats>,
    pinned: Option<u64>,
}

impl PolicySource {
    /// A source for `spec`'s run; `announcements` carries the versions the WebSocket announces.
    pub fn new(
        client: ServerClient,
        spec: TaskSpec,
        announcements: mpsc::Receiver<PolicyRef>,
        poll_interval: Duration,
        stats: Arc<AgentStats>,
    ) -> (Self, PolicySlot) {
        let (slot, rx) = watch::channel(None);
        (
            Self {
                client,
                spec,
                slot,
                announcements,
                poll_interval,
                stats,
                pinned: None,
            },
            rx,
        )
    }

    /// Follows only `version` (`robot-agent run --version N`): announcements are ignored and
    /// the version is fetched until it is verified.
    pub fn pinned_to(mut self, version: Option<u64>) -> Self {
        self.pinned = version;
        self
    }

    fn current(&self) -> Option<(u64, String)> {
        self.slot
            .borrow()
            .as_ref()
            .map(|p| (p.document.version, p.document.content_hash.clone()))
    }

    /// Polls and follows announcements until cancelled.
    pub async fn run(mut self, cancel: CancellationToken) {
        let mut poll = tokio::time::interval(self.poll_interval);
        poll.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            let wanted = tokio::select! {
                _ = cancel.cancelled() => return,
                _ = poll.tick() => None,
                a = self.announcements.recv() => match a {
                    Some(a) => Some(a),
                    None => {
                        // No more announcements (the uplink stopped): keep polling.
                        self.announcements = mpsc::channel(1).1;
                        continue;
                    }
                },
            };
            let current = self.current();
            if self.pinned.is_some() {
                if current.is_none() {
                    self.fetch(None, None).await;
                }
                continue;
            }
            if let (Some(a), Some((v, _))) = (&wanted, &current)
                && a.version <= *v
            {
                continue;
            }
            self.fetch(wanted, current).await;
        }
    }

    async fn fetch(&mut self, wanted: Option<PolicyRef>, current: Option<(u64, String)>) {
        let if_none_match = current.as_ref().map(|c| c.1.as_str());
        let version = self.pinned.or(wanted.as_ref().map(|w| w.version));
        let fetched = match self.client.policy(version, if_none_match).await {
            Ok(f) => f,
            Err(e) => {
                tracing::debug!(error = %e, "policy fetch failed; the next poll retries");
                return;
            }
        };
        let PolicyFetch::Document { bytes, etag } = fetched else {
            return;
        };
        let announced = wanted.map(|w| w.content_hash).or(etag);
        let current_ref = current.as_ref().map(|(v, h)| (*v, h.as_str()));
        match verify_policy(&bytes, &self.spec, current_ref, announced.as_deref()) {
            Ok(document) if current_ref.is_some_and(|c| c.0 == document.version) => {}
            Ok(document) => {
                tracing::info!(
                    version = document.version,
                    hash = %document.content_hash,
                    "policy verified; used from the next episode"
                );
                self.slot.send_replace(Some(Arc::new(VerifiedPolicy {
                    document,
                    received_unix_ms: unix_ms(),
                })));
            }
            Err(refusal) => {
                tracing::warn!(
                    reason = %refusal,
                    in_use = ?current_ref.map(|c| c.0),
                    "policy refused; the previous one stays in use"
                );
                self.stats.refused(refusal.to_string());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use qbatch_core::{PolicyError, presets};
    use rand::SeedableRng;

    fn spec() -> TaskSpec {
        presets::by_name("dribble").unwrap()
    }

    fn document(spec: &TaskSpec, version: u64) -> PolicyDocument {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(version);
        let learner = qbatch_core::FittedQ::new(spec, Default::default());
        PolicyDocument::from_network(spec, &learner.fresh_network(&mut rng), version)
    }

    fn bytes(doc: &PolicyDocument) -> Vec<u8> {
        serde_json::to_vec(doc).unwrap()
    }

    #[test]
    fn a_valid_newer_policy_is_accepted() {
        let spec = spec();
        let doc = document(&spec, 4);
        let ok = verify_policy(
            &bytes(&doc),
            &spec,
            Some((3, "sha256:x")),
            Some(&doc.content_hash),
        );
        assert_eq!(ok.unwrap(), doc);
    }

    #[test]
    fn a_tampered_weight_fails_the_hash_check() {
        let spec = spec();
        let mut doc = document(&spec, 2);
        doc.layers[0].weights[0][0] += 0.5;
        let err = verify_policy(&bytes(&doc), &spec, None, None).unwrap_err();
        assert!(
            matches!(err, PolicyRefusal::Invalid(PolicyError::Hash { .. })),
            "{err}"
        );
    }

    #[test]
    fn a_nan_weight_is_refused_even_with_a_matching_hash() {
        let spec = spec();
        let mut doc = document(&spec, 2);
        doc.layers[1].biases[3] = f32::NAN;
        doc.content_hash = doc.digest();
        // serde_json writes NaN as null, which does not decode as f32: refused either way.
        let err = verify_policy(&bytes(&doc), &spec, None, None).unwrap_err();
        assert!(matches!(err, PolicyRefusal::Invalid(_)), "{err}");
        // Checked on the decoded document too, where a NaN can exist.
        assert!(matches!(doc.check(), Err(PolicyError::NonFinite(_))));
    }

    #[test]
    fn a_policy_of_another_task_has_the_wrong_shape() {
        let spec = spec();
        let rotate = presets::by_name("rotate").unwrap();
        let doc = document(&rotate, 5);
        let err = verify_policy(&bytes(&doc), &spec, None, None).unwrap_err();
        assert!(
            matches!(err, PolicyRefusal::Invalid(PolicyError::Shape(_))),
            "{err}"
        );
    }

    #[test]
    fn an_older_version_than_the_one_in_use_is_refused() {
        let spec = spec();
        let doc = document(&spec, 2);
        let err = verify_policy(&bytes(&doc), &spec, Some((3, "sha256:x")), None).unwrap_err();
        assert!(
            matches!(
                err,
                PolicyRefusal::Invalid(PolicyError::Stale { got: 2, current: 3 })
            ),
            "{err}"
        );
    }

    #[test]
    fn a_document_other_than_the_announced_one_is_refused() {
        let spec = spec();
        let doc = document(&spec, 2);
        let err = verify_policy(&bytes(&doc), &spec, None, Some("sha256:00")).unwrap_err();
        assert!(matches!(err, PolicyRefusal::NotAnnounced { .. }), "{err}");
    }

    #[test]
    fn the_same_version_with_other_content_is_refused() {
        let spec = spec();
        let doc = document(&spec, 3);
        let err = verify_policy(&bytes(&doc), &spec, Some((3, "sha256:other")), None).unwrap_err();
        assert_eq!(err, PolicyRefusal::VersionReused(3));
    }

    #[test]
    fn truncated_and_oversized_documents_are_refused() {
        let spec = spec();
        let full = bytes(&document(&spec, 1));
        for cut in [0, 1, full.len() / 2, full.len() - 1] {
            assert!(
                verify_policy(&full[..cut], &spec, None, None).is_err(),
                "cut at {cut}"
            );
        }
        let huge = vec![b' '; MAX_POLICY_BYTES + 1];
        assert_eq!(
            verify_policy(&huge, &spec, None, None).unwrap_err(),
            PolicyRefusal::TooLarge(MAX_POLICY_BYTES + 1)
        );
    }

    #[test]
    fn random_byte_flips_never_pass() {
        use rand::Rng;
        let spec = spec();
        let full = bytes(&document(&spec, 1));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(99);
        for _ in 0..300 {
            let mut b = full.clone();
            let i = rng.random_range(0..b.len());
            let flip = 1u8 << rng.random_range(0..8);
            b[i] ^= flip;
            if let Ok(doc) = verify_policy(&b, &spec, None, None) {
                // A flip in insignificant JSON (e.g. whitespace that stays whitespace) may decode to
                // the very same document; anything that decodes must be the original.
                assert_eq!(
                    bytes(&doc),
                    full,
                    "flip at byte {i} passed with other content"
                );
            }
        }
    }
}
