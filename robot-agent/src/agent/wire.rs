//! The messages the agent exchanges with the server, as `docs/protocol.md` specifies them.
//!
//! The agent does not depend on the server crate (the two meet only on the wire), so these are
//! its own copies of the protocol's JSON shapes: whole-episode uploads, the run summary it reads
//! its spec from, and the WebSocket messages.

use qbatch_core::TaskSpec;
use serde::{Deserialize, Serialize};
use uuid::Uuid;

/// The WebSocket protocol version this agent speaks.
pub const WS_PROTOCOL: u32 = 1;

/// One recorded episode: what the outbox stores and what `POST /api/runs/{id}/episodes` takes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Chosen by the agent when the episode is recorded; the idempotency key on the server.
    pub id: Uuid,
    /// States `s_0 .. s_T`.
    pub states: Vec<Vec<f32>>,
    /// Action indices `a_0 .. a_{T-1}`.
    pub actions: Vec<u32>,
    /// Costs `c_1 .. c_T`.
    pub costs: Vec<f32>,
    /// Whether `s_T` is terminal (else the episode was truncated).
    pub terminal: bool,
    /// The policy version that chose the actions (`None` before the first policy).
    pub policy_version: Option<u64>,
    /// Whether the episode reached its goal, if the robot knows.
    pub success: Option<bool>,
    /// One display row per state, if the robot has them.
    pub trace: Option<Vec<Vec<f32>>>,
}

impl EpisodeRecord {
    /// The number of transitions.
    pub fn steps(&self) -> usize {
        self.actions.len()
    }
}

/// `POST /api/runs/{id}/episodes`.
#[derive(Debug, Serialize)]
pub struct UploadRequest<'a> {
    /// The episodes, in outbox order.
    pub episodes: &'a [EpisodeRecord],
}

/// What the server did with one uploaded episode.
#[derive(Clone, Debug, Deserialize)]
pub struct EpisodeStatus {
    /// The episode id.
    pub id: String,
    /// `stored` or `duplicate`.
    pub status: String,
}

/// The answer of an upload, sent after the commit.
#[derive(Debug, Deserialize)]
pub struct UploadResult {
    /// Per episode, in request order.
    pub episodes: Vec<EpisodeStatus>,
}

/// The part of `GET /api/runs/{id}` the agent uses.
#[derive(Clone, Debug, Deserialize)]
pub struct RunInfo {
    /// The run's id.
    pub id: String,
    /// The run's full task spec.
    pub spec: TaskSpec,
}

/// The JSON error envelope of every refused request.
#[derive(Clone, Debug, Default, Deserialize)]
pub struct ErrorEnvelope {
    /// Machine-readable kind.
    pub error: String,
    /// What is wrong.
    #[serde(default)]
    pub detail: String,
    /// The offending field.
    #[serde(default)]
    pub field: Option<String>,
}

/// A message from the agent over the WebSocket.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum AgentMessage {
    /// First message of a connection.
    Hello {
        /// The protocol version.
        protocol: u32,
        /// This agent's stable name (its open episodes are resumed under it).
        agent: String,
    },
    /// An episode starts.
    Begin {
        /// Per-connection sequence number, strictly increasing.
        seq: u64,
        /// The episode id.
        episode: Uuid,
        /// The policy version that chose the actions.
        policy_version: Option<u64>,
    },
    /// One transition.
    Step {
        /// Per-connection sequence number.
        seq: u64,
        /// The episode id.
        episode: Uuid,
        /// 0-based step index.
        index: u32,
        /// State `s_index`.
        state: Vec<f32>,
        /// Action `a_index`.
        action: u32,
        /// Cost `c_{index+1}`.
        cost: f32,
    },
    /// The episode ends.
    End {
        /// Per-connection sequence number.
        seq: u64,
        /// The episode id.
        episode: Uuid,
        /// State `s_T`.
        final_state: Vec<f32>,
        /// Whether `s_T` is terminal.
        terminal: bool,
        /// Whether it succeeded, if known.
        success: Option<bool>,
        /// Display rows, if any.
        trace: Option<Vec<Vec<f32>>>,
    },
}

/// An episode the server holds open for this agent, with its committed step count.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OpenEpisode {
    /// The episode id.
    pub episode: String,
    /// The next step to send has this index.
    pub committed_steps: u32,
}

/// A policy version as announced by the server.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct PolicyRef {
    /// The version.
    pub version: u64,
    /// Its content hash, `sha256:<hex>`.
    pub content_hash: String,
}

/// A message from the server over the WebSocket.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ServerMessage {
    /// The answer to `hello`.
    Welcome {
        /// The protocol version spoken.
        protocol: u32,
        /// The run.
        run_id: String,
        /// The newest policy, if any.
        policy: Option<PolicyRef>,
        /// This agent's open episodes, to resume from.
        open_episodes: Vec<OpenEpisode>,
    },
    /// Every message up to and including `seq` is committed (or was refused with an `error`).
    Ack {
        /// The highest committed sequence number.
        seq: u64,
    },
    /// A new policy version was published.
    Policy {
        /// The version.
        version: u64,
        /// Its content hash.
        content_hash: String,
    },
    /// A message was refused, or the session ends.
    Error {
        /// The refused message's sequence number.
        seq: Option<u64>,
        /// Machine-readable kind.
        error: String,
        /// What is wrong.
        detail: String,
        /// The offending field.
        #[serde(default)]
        field: Option<String>,
    },
}

/// Whether an error kind from the server means "try again later" rather than "this data is bad".
pub fn is_transient(error: &str) -> bool {
    matches!(
        error,
        "overloaded" | "storage_full" | "internal" | "rate_limited"
    )
}
