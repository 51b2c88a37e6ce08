//! Which version the robots run: per-version measurements (`GET /api/runs/{id}/versions`),
//! the deployment (champion, challenger, pin) and its events, and each agent's assignment
//! (`GET /api/runs/{id}/assignment?agent=NAME`, and the WebSocket's `assignment` message).

use serde::{Deserialize, Serialize};

use super::Purpose;

/// What the episodes of one version and purpose measured, wherever they arrived.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct VersionPurposeStats {
    /// Episodes.
    pub episodes: u64,
    /// Mean over the episodes of each one's cost per cycle (`null` without episodes).
    pub mean_cost_per_cycle: Option<f64>,
    /// Standard deviation of the per-episode cost per cycle (`null` below 2 episodes).
    pub cost_sd: Option<f64>,
    /// Share of the reporting episodes that succeeded (`null` if none reported).
    pub success_rate: Option<f64>,
    /// Episodes that reported success or failure.
    pub reported: u64,
}

/// One policy version's (or, with `version` null, the policy-less and baseline episodes')
/// measurements, per purpose.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct VersionStats {
    /// The version; `null` for episodes run without a policy.
    pub version: Option<u64>,
    /// The iteration that published it (`null` for no version).
    pub iteration: Option<u64>,
    /// ε-greedy episodes.
    pub explore: VersionPurposeStats,
    /// Greedy episodes: the version's measurement.
    pub evaluate: VersionPurposeStats,
    /// Episodes of the baseline controller (counted under `version: null` too when the
    /// agent names no version).
    pub baseline: VersionPurposeStats,
}

/// `GET /api/runs/{id}/versions`.
#[derive(Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct VersionList {
    /// Oldest first; the no-version row first of all, if it has episodes.
    pub versions: Vec<VersionStats>,
}

/// Which version an agent runs for its next episode, and why.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Assignment {
    /// The policy version to run (`null`: no policy, or the baseline controller).
    pub version: Option<u64>,
    /// `explore` (ε-greedy), `evaluate` (greedy) or `baseline` (the hand-coded controller).
    pub purpose: Purpose,
    /// `champion`, `challenger`, `explore`, `baseline` or `pinned`.
    pub role: String,
}

/// The champion against the baseline controller, over their evaluation and baseline episodes.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct BaselineComparison {
    /// The champion's evaluation episodes.
    pub champion_episodes: u64,
    /// The baseline's episodes.
    pub baseline_episodes: u64,
    /// Baseline minus champion mean cost per cycle (positive: the champion is cheaper).
    pub cost_advantage: f64,
    /// The interval of `cost_advantage` at `confidence` (Welch).
    pub cost_advantage_low: f64,
    /// Its upper end.
    pub cost_advantage_high: f64,
    /// Champion minus baseline success rate, if both reported.
    pub success_advantage: Option<f64>,
    /// The interval of `success_advantage` at `confidence` (normal approximation).
    pub success_advantage_low: Option<f64>,
    /// Its upper end.
    pub success_advantage_high: Option<f64>,
    /// The intervals' two-sided confidence.
    pub confidence: f64,
    /// Whether the champion is cheaper per cycle with that confidence (the interval of
    /// `cost_advantage` lies above 0) and does not succeed less often with it.
    pub champion_beats_baseline: bool,
}

/// A change of which version the robots run, as stored and sent on `GET /api/events`
/// (event `deployment`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct DeploymentEvent {
    /// The run.
    pub run_id: String,
    /// 1-based order within the run.
    pub seq: u64,
    /// `trial` (a challenger's trial began), `promote`, `retire`, `pin`, `unpin` or `rollback`.
    pub kind: String,
    /// The version concerned.
    pub version: Option<u64>,
    /// The champion after the change.
    pub champion: Option<u64>,
    /// The figures that decided a promotion or retirement (the rule's verdict, both sides'
    /// measurements and p-values), or who asked for an admin change.
    #[cfg_attr(feature = "openapi", schema(value_type = Object))]
    pub detail: serde_json::Value,
    /// RFC 3339, UTC.
    pub created_at: String,
}

/// `GET /api/runs/{id}/deployment`: the deployment state and its history.
#[derive(Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct DeploymentView {
    /// The version every greedy episode runs (the pinned one, else the champion).
    pub deployed_version: Option<u64>,
    /// The champion.
    pub champion: Option<u64>,
    /// The version on trial.
    pub challenger: Option<u64>,
    /// The admin-pinned version (promotion paused while set).
    pub pinned: Option<u64>,
    /// Every change, oldest first.
    pub events: Vec<DeploymentEvent>,
    /// The assignment of each known agent, by name.
    pub agents: Vec<AgentAssignment>,
}

/// An agent's current assignment.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct AgentAssignment {
    /// The agent's name.
    pub agent: String,
    /// What it runs.
    pub assignment: Assignment,
}

/// `POST /api/runs/{id}/deployment` (admin): `{"action": "pin", "version": 3}`,
/// `{"action": "unpin"}` or `{"action": "rollback"}`.
#[derive(Debug, Deserialize, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct DeploymentAction {
    /// `pin`, `unpin` or `rollback`.
    pub action: String,
    /// The version to pin.
    #[serde(default)]
    pub version: Option<u64>,
}
