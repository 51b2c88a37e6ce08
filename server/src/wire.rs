//! The JSON types of the HTTP API, the Server-Sent Events and the WebSocket protocol.
//!
//! These are the contract with the robot agents and the dashboard (`docs/protocol.md`);
//! numbers are f32 on the wire wherever the learner uses f32.

use qbatch_core::TaskSpec;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use uuid::Uuid;

/// The answer of `GET /healthz`.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct Health {
    /// Always `ok` when the server answers.
    pub status: String,
    /// The server's version.
    pub version: String,
    /// The bundled SQLite library's version.
    pub sqlite_version: String,
}

/// `POST /api/runs`: a built-in task with overrides, or a full spec.
///
/// Either `{"task": "rotate", "rule": "q-batch", "loops": 5, ...}` where every other key sets
/// the top-level spec field of that name, or `{"name": "mine", "spec": {...}}`.
#[derive(Debug, Deserialize, ToSchema)]
pub struct CreateRun {
    /// A built-in task: `rotate`, `dribble` or `pass`.
    pub task: Option<String>,
    /// The update rule, `q-batch` or `q-learning` (default: the spec's).
    pub rule: Option<String>,
    /// The run's display name (default: the task's name).
    pub name: Option<String>,
    /// A full task spec, instead of `task`.
    #[schema(value_type = Option<Object>)]
    pub spec: Option<serde_json::Value>,
    /// The trainer's RNG seed (default: random, and recorded).
    pub seed: Option<u64>,
    /// Overrides of top-level spec fields (`episodes_per_phase`, `loops`, `epochs`, ...).
    #[serde(flatten)]
    #[schema(value_type = Object)]
    pub overrides: serde_json::Map<String, serde_json::Value>,
}

/// The answer of `POST /api/runs`; the agent token is shown only here.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct RunCreated {
    /// The run's id.
    pub id: String,
    /// The bearer token agents use to upload to this run.
    pub agent_token: String,
    /// The new run.
    pub run: RunSummary,
}

/// The trainer's state for a run.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema, PartialEq)]
pub struct TrainerStatus {
    /// `idle`, `training` or `error` (the last phase diverged or failed).
    pub state: String,
    /// What went wrong, for `error`.
    pub detail: Option<String>,
}

/// A run with its counts.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema, PartialEq)]
pub struct RunSummary {
    /// The run's id (UUID).
    pub id: String,
    /// Display name.
    pub name: String,
    /// The task's name (the spec's `name`).
    pub task: String,
    /// `q-batch` or `q-learning`.
    pub rule: String,
    /// The full task spec.
    #[schema(value_type = Object)]
    pub spec: TaskSpec,
    /// The trainer's RNG seed.
    pub seed: u64,
    /// RFC 3339, UTC.
    pub created_at: String,
    /// Stored episodes.
    pub episodes: u64,
    /// Stored transitions.
    pub transitions: u64,
    /// Training iterations done (including diverged ones).
    pub iterations: u64,
    /// The newest policy version.
    pub policy_version: Option<u64>,
    /// The policy version with the lowest measured cost per cycle.
    pub best_version: Option<u64>,
    /// The trainer's state.
    pub trainer: TrainerStatus,
}

/// `GET /api/runs`.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct RunList {
    /// Every run, oldest first.
    pub runs: Vec<RunSummary>,
}

/// One episode as uploaded.
#[derive(Debug, Clone, Deserialize, Serialize, ToSchema)]
pub struct EpisodeUpload {
    /// Chosen by the agent; the idempotency key.
    #[schema(value_type = String, example = "0b7e4c5e-8d6f-4c8e-9a57-1f2e3d4c5b6a")]
    pub id: Uuid,
    /// States `s_0 .. s_T`, each of the spec's state size.
    pub states: Vec<Vec<f32>>,
    /// Action indices `a_0 .. a_{T-1}`.
    pub actions: Vec<u32>,
    /// Costs `c_1 .. c_T`.
    pub costs: Vec<f32>,
    /// Whether `s_T` is terminal (else the episode was truncated).
    pub terminal: bool,
    /// The policy version that chose the actions (`null` before the first policy).
    #[serde(default)]
    pub policy_version: Option<u64>,
    /// Whether the episode reached its goal, if the agent knows.
    #[serde(default)]
    pub success: Option<bool>,
    /// Optional per-state rows for display (one per state, equal widths of 1 to 16 numbers).
    #[serde(default)]
    pub trace: Option<Vec<Vec<f32>>>,
}

/// `POST /api/runs/{id}/episodes`.
#[derive(Debug, Deserialize, Serialize, ToSchema)]
pub struct UploadRequest {
    /// One or more episodes.
    pub episodes: Vec<EpisodeUpload>,
}

/// What happened to one uploaded episode.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema, PartialEq)]
pub struct EpisodeStatus {
    /// The episode id.
    pub id: String,
    /// `stored` (new) or `duplicate` (already stored with the same content).
    pub status: String,
    /// Its index within the run.
    pub index: u64,
}

/// The answer of an upload, sent after the commit.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct UploadResult {
    /// Newly stored episodes.
    pub stored: u64,
    /// Episodes that were already stored.
    pub duplicates: u64,
    /// Per episode, in request order.
    pub episodes: Vec<EpisodeStatus>,
}

/// One training iteration of the learning curve.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema, PartialEq)]
pub struct MetricEntry {
    /// 1-based.
    pub iteration: u64,
    /// The version published by this iteration (the kept one if it diverged).
    pub policy_version: Option<u64>,
    /// Episodes used by the phase.
    pub episodes: u64,
    /// Transitions used by the phase.
    pub transitions: u64,
    /// Mean cost per cycle of the episodes collected with the previous policy since the last iteration.
    pub mean_cost_per_cycle: Option<f64>,
    /// Share of those episodes with `success = true` (`null` if none reported success).
    pub success_rate: Option<f64>,
    /// Final fit MSE of the last loop.
    pub fit_loss: Option<f64>,
    /// Wall time of the phase, seconds.
    pub fit_seconds: f64,
    /// Whether the fit diverged (nothing was published).
    pub diverged: bool,
    /// RFC 3339, UTC.
    pub time: String,
}

/// `GET /api/runs/{id}/metrics`.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct MetricList {
    /// The run.
    pub run_id: String,
    /// One entry per iteration, in order.
    pub metrics: Vec<MetricEntry>,
}

/// A published policy version.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema, PartialEq)]
pub struct PolicySummary {
    /// Numbered per run from 1.
    pub version: u64,
    /// `sha256:<hex>` of the canonical encoding; also the `ETag`.
    pub content_hash: String,
    /// RFC 3339, UTC.
    pub created_at: String,
    /// The iteration that produced it.
    pub iteration: u64,
    /// Mean cost per cycle of the episodes collected with this version.
    pub mean_cost_per_cycle: Option<f64>,
    /// Episodes collected with this version.
    pub episodes: u64,
}

/// `GET /api/runs/{id}/policies`.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct PolicyList {
    /// Oldest first.
    pub policies: Vec<PolicySummary>,
}

/// An episode in a listing.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema, PartialEq)]
pub struct EpisodeSummary {
    /// The agent-chosen id.
    pub id: String,
    /// 0-based storage order within the run.
    pub index: u64,
    /// Transitions.
    pub steps: u64,
    /// Whether it ended in a terminal state.
    pub terminal: bool,
    /// The policy version that produced it.
    pub policy_version: Option<u64>,
    /// Mean cost per cycle.
    pub mean_cost: f64,
    /// Whether it succeeded, if reported.
    pub success: Option<bool>,
    /// RFC 3339, UTC.
    pub created_at: String,
}

/// `GET /api/runs/{id}/episodes`.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct EpisodeList {
    /// Newest first.
    pub episodes: Vec<EpisodeSummary>,
}

/// `GET /api/runs/{id}/episodes/{episode_id}`: a full stored episode.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema, PartialEq)]
pub struct EpisodeDetail {
    /// The agent-chosen id.
    pub id: String,
    /// 0-based storage order within the run.
    pub index: u64,
    /// States `s_0 .. s_T`.
    pub states: Vec<Vec<f32>>,
    /// Actions `a_0 .. a_{T-1}`.
    pub actions: Vec<u32>,
    /// Costs `c_1 .. c_T`.
    pub costs: Vec<f32>,
    /// Whether `s_T` is terminal.
    pub terminal: bool,
    /// The policy version that produced it.
    pub policy_version: Option<u64>,
    /// Whether it succeeded, if reported.
    pub success: Option<bool>,
    /// The display rows, if uploaded.
    pub trace: Option<Vec<Vec<f32>>>,
}

/// Server-Sent Event `metric`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema, PartialEq)]
pub struct MetricEvent {
    /// The run.
    pub run_id: String,
    /// The new entry.
    pub metric: MetricEntry,
}

/// Server-Sent Event `policy`, also pushed to agents over the WebSocket.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema, PartialEq)]
pub struct PolicyEvent {
    /// The run.
    pub run_id: String,
    /// The new version.
    pub version: u64,
    /// Its content hash.
    pub content_hash: String,
}

/// The WebSocket protocol version this server speaks.
pub const WS_PROTOCOL: u32 = 1;

/// A message from an agent over the WebSocket (a JSON text frame, tagged by `type`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum AgentMessage {
    /// First message: the protocol version and the agent's name (its open episodes are resumed).
    Hello {
        /// Must be 1.
        protocol: u32,
        /// A name unique among the run's agents, 1 to 64 characters.
        agent: String,
    },
    /// An episode starts.
    Begin {
        /// Per-connection sequence number, strictly increasing.
        seq: u64,
        /// The agent-chosen episode id.
        episode: Uuid,
        /// The policy version that will choose the actions.
        #[serde(default)]
        policy_version: Option<u64>,
    },
    /// One transition: from `state` (s_index) with `action`, paying `cost`.
    Step {
        /// Per-connection sequence number.
        seq: u64,
        /// The episode.
        episode: Uuid,
        /// 0-based step index: the server's committed step count when nothing is missing.
        index: u32,
        /// State s_index.
        state: Vec<f32>,
        /// Action index a_index.
        action: u32,
        /// Cost c_{index+1}.
        cost: f32,
    },
    /// The episode ends: its final state, how it ended, and optional display rows.
    End {
        /// Per-connection sequence number.
        seq: u64,
        /// The episode.
        episode: Uuid,
        /// State s_T.
        final_state: Vec<f32>,
        /// Whether s_T is terminal.
        terminal: bool,
        /// Whether it succeeded, if known.
        #[serde(default)]
        success: Option<bool>,
        /// One row per state (T + 1 rows), optional.
        #[serde(default)]
        trace: Option<Vec<Vec<f32>>>,
    },
}

/// An episode left open by this agent, with its committed step count (from the database).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct OpenEpisode {
    /// The episode id.
    pub episode: String,
    /// Steps committed: the next step to send has this index.
    pub committed_steps: u32,
    /// The policy version given at `begin`.
    pub policy_version: Option<u64>,
}

/// The newest policy, as announced to agents.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PolicyRef {
    /// The version.
    pub version: u64,
    /// Its content hash.
    pub content_hash: String,
}

/// A message from the server over the WebSocket.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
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
        /// This agent's open episodes with their committed steps, to resume from.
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
    /// A message was refused (with its `seq`, if it had one) or the session ends.
    Error {
        /// The refused message's sequence number.
        seq: Option<u64>,
        /// Machine-readable kind, as in the HTTP envelope.
        error: String,
        /// What is wrong.
        detail: String,
        /// The offending field.
        #[serde(skip_serializing_if = "Option::is_none", default)]
        field: Option<String>,
    },
}
