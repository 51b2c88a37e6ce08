//! The JSON protocol between the server and its clients (`docs/protocol.md`), defined once.
//!
//! The server serves these shapes and the robot agent sends and reads them; both import them from
//! here, so the two sides cannot drift apart. Numbers are f32 on the wire wherever the learner uses
//! f32. With the `openapi` feature every HTTP body also derives `utoipa::ToSchema`, for the
//! server's `/api/openapi.json`.
//!
//! Layout:
//! - [`ids`]: the identities (run, episode, agent, policy version), each its own type.
//! - [`health`]: `GET /healthz` and `GET /readyz`.
//! - [`runs`]: creating, listing and showing runs.
//! - [`episodes`]: whole-episode uploads and their answers, episode listings and details.
//! - [`policies`]: the listing of a run's policy versions.
//! - [`deployment`]: champion, challenger and pin, each agent's assignment, deployment events.
//! - [`metrics`]: the learning curve; [`versions`]: each version measured per purpose.
//! - [`events`]: the Server-Sent Events.
//! - [`ws`]: the WebSocket messages of both directions.
//! - [`errors`]: the error envelope of every refusal and which of its kinds are transient.

pub mod deployment;
pub mod episodes;
pub mod errors;
pub mod events;
pub mod health;
pub mod ids;
pub mod metrics;
pub mod policies;
pub mod runs;
pub mod versions;
pub mod ws;

pub use deployment::{
    AgentActivity, AgentState, Assignment, AssignmentAnswer, BaselineComparison, Deployment,
    DeploymentConfig, DeploymentEvent, DeploymentEventList, DeploymentStatus, EventKind, Interval,
    PinRequest, Role, Serving, assign,
};
pub use episodes::{
    EpisodeDetail, EpisodeList, EpisodeStatus, EpisodeSummary, EpisodeUpload, ImportResult,
    Purpose, StoredAs, UploadRequest, UploadResult,
};
pub use errors::{ErrorBody, ErrorCode, is_transient};
pub use events::{MetricEvent, PolicyEvent};
pub use health::{Health, Ready};
pub use ids::{AgentName, EpisodeId, RunId, Version};
pub use metrics::{MetricEntry, MetricList};
pub use policies::{PolicyList, PolicySummary};
pub use runs::{BestBasis, BestVersion, CreateRun, RunCreated, RunList, RunSummary, TrainerStatus};
pub use versions::{VersionList, VersionPurposeStats, VersionStats};
pub use ws::{
    AgentMessage, OpenEpisode, PolicyRef, ServerMessage, WS_PROTOCOL, WS_READ_BUFFER_BYTES,
};
