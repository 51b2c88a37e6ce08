//! qbatch-fuzz-harness: the property checks behind the fuzz targets in `fuzz/`.
//!
//! Each target is one entry function taking the raw input bytes. It runs the input through
//! the real decoding and validation code and asserts the properties that code promises
//! (anything accepted is well-formed and survives a re-encode; nothing malformed is accepted);
//! a broken property is a panic, which libFuzzer reports as a crash. The same functions replay
//! the committed corpora on stable in `tests/corpora.rs`, so `cargo test` covers every input
//! the fuzzer ever kept.
//!
//! Layout:
//! - [`upload`]: `episode_upload`, the HTTP upload body (JSON, `validate_upload`, `Episode::new`).
//! - [`stream`]: `ws_stream`, WebSocket frames decoded as `AgentMessage` and assembled into
//!   episodes the way a session and the writer do.
//! - [`policy`]: `policy_verifier`, the agent's check of a received policy document.
//! - [`spec`]: `task_spec`, task-spec JSON and `TaskSpec::validate`.
//! - [`seeds`]: the hand-written seed inputs of every target, built from the real types.

pub mod policy;
pub mod seeds;
pub mod spec;
pub mod stream;
pub mod upload;

pub use policy::policy_verifier;
pub use spec::task_spec;
pub use stream::ws_stream;
pub use upload::episode_upload;

/// What a target made of one input (the property checks have passed either way).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// The input was accepted (at least one episode, message, document or spec got in).
    Accepted,
    /// The input was refused as a whole.
    Refused,
}

/// The names of the targets, as the directories under `fuzz/corpus/` and `fuzz/fuzz_targets/`.
pub const TARGETS: [&str; 4] = [
    "episode_upload",
    "ws_stream",
    "policy_verifier",
    "task_spec",
];

/// The entry function of the target `name`.
pub fn entry(name: &str) -> Option<fn(&[u8]) -> Verdict> {
    match name {
        "episode_upload" => Some(episode_upload),
        "ws_stream" => Some(ws_stream),
        "policy_verifier" => Some(policy_verifier),
        "task_spec" => Some(task_spec),
        _ => None,
    }
}

/// The specs the episode targets check every input against: the presets, whose dribble and
/// pass hold their decisions (3 and 8 cycles), where ingestion also checks that every decision
/// is held (the regime changes only the learner, not what an episode must be).
pub(crate) fn episode_specs() -> Vec<qbatch_core::TaskSpec> {
    qbatch_core::presets::all(qbatch_core::presets::Regime::Paper)
}

/// Whether every number is finite.
pub(crate) fn all_finite<'a>(values: impl IntoIterator<Item = &'a f32>) -> bool {
    values.into_iter().all(|x| x.is_finite())
}
