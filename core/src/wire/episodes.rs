//! Episodes: whole-episode uploads (`POST /api/runs/{id}/episodes`), imports
//! (`POST /api/runs/{id}/import`) and the listings.

use serde::{Deserialize, Serialize};
use uuid::Uuid;

use super::{EpisodeId, Version};
use crate::rows::Rows;

/// Why an episode was run. Every purpose is stored and learned from; a version is measured on
/// its `evaluate` episodes only.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Deserialize, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum Purpose {
    /// ε-greedy exploration with the given version (the default when absent).
    #[default]
    Explore,
    /// Greedy (ε = 0), to measure the version.
    Evaluate,
    /// Run by the task's hand-coded controller (or the robot's own), to measure it.
    Baseline,
}

impl Purpose {
    /// Every purpose, in a fixed order.
    pub const ALL: [Purpose; 3] = [Self::Explore, Self::Evaluate, Self::Baseline];

    /// The name on the wire and in the store.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Explore => "explore",
            Self::Evaluate => "evaluate",
            Self::Baseline => "baseline",
        }
    }

    /// The purpose of this name, if any.
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.as_str() == name)
    }

    /// Whether this is the default (`explore`), which the wire may leave out.
    pub fn is_explore(&self) -> bool {
        *self == Self::Explore
    }
}

/// One episode as uploaded: what the agent records (and keeps in its outbox) and the server
/// validates and stores.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct EpisodeUpload {
    /// Chosen by the agent; the idempotency key.
    #[cfg_attr(
        feature = "openapi",
        schema(value_type = String, example = "0b7e4c5e-8d6f-4c8e-9a57-1f2e3d4c5b6a")
    )]
    pub id: Uuid,
    /// States `s_0 .. s_T`, each of the spec's state size.
    #[cfg_attr(feature = "openapi", schema(value_type = Vec<Vec<f32>>))]
    pub states: Rows,
    /// Action indices `a_0 .. a_{T-1}`.
    pub actions: Vec<u32>,
    /// Costs `c_1 .. c_T`.
    pub costs: Vec<f32>,
    /// Whether `s_T` is terminal (else the episode was truncated).
    pub terminal: bool,
    /// The policy version that chose the actions (`null` before the first policy).
    #[serde(default)]
    pub policy_version: Option<Version>,
    /// Whether the episode reached its goal, if the agent knows.
    #[serde(default)]
    pub success: Option<bool>,
    /// Optional per-state rows for display (one per state, equal widths of 1 to 16 numbers).
    #[serde(default)]
    pub trace: Option<Vec<Vec<f32>>>,
    /// Why it was run (`explore` when absent).
    #[serde(default, skip_serializing_if = "Purpose::is_explore")]
    pub purpose: Purpose,
}

impl EpisodeUpload {
    /// The number of transitions (actions).
    pub fn steps(&self) -> usize {
        self.actions.len()
    }
}

/// `POST /api/runs/{id}/episodes`.
#[derive(Debug, Deserialize, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct UploadRequest {
    /// One or more episodes.
    pub episodes: Vec<EpisodeUpload>,
}

/// What happened to one uploaded episode.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct EpisodeStatus {
    /// The episode id.
    pub id: EpisodeId,
    /// `stored` (new) or `duplicate` (already stored with the same content).
    pub status: StoredAs,
    /// Its index within the run.
    pub index: u64,
}

/// How an episode the server answers for is stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum StoredAs {
    /// Newly stored by this request.
    Stored,
    /// Already stored with the same content.
    Duplicate,
}

/// The answer of an upload, sent after the commit.
#[derive(Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct UploadResult {
    /// Newly stored episodes.
    pub stored: u64,
    /// Episodes that were already stored.
    pub duplicates: u64,
    /// Per episode, in request order.
    pub episodes: Vec<EpisodeStatus>,
}

/// The answer of `POST /api/runs/{id}/import`, sent after the last commit.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ImportResult {
    /// Episodes newly stored by this import.
    pub imported: u64,
    /// Episodes that were already stored in the run with the same content.
    pub already_stored: u64,
    /// Transitions of the newly stored episodes.
    pub transitions: u64,
}

/// An episode in a listing.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct EpisodeSummary {
    /// The agent-chosen id.
    pub id: EpisodeId,
    /// 0-based storage order within the run.
    pub index: u64,
    /// Transitions.
    pub steps: u64,
    /// Whether it ended in a terminal state.
    pub terminal: bool,
    /// The policy version that produced it.
    pub policy_version: Option<Version>,
    /// Why it was run.
    pub purpose: Purpose,
    /// Mean cost per cycle.
    pub mean_cost: f64,
    /// Whether it succeeded, if reported.
    pub success: Option<bool>,
    /// RFC 3339, UTC.
    pub created_at: String,
}

/// `GET /api/runs/{id}/episodes`.
#[derive(Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct EpisodeList {
    /// Newest first.
    pub episodes: Vec<EpisodeSummary>,
}

/// `GET /api/runs/{id}/episodes/{episode_id}`: a full stored episode.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct EpisodeDetail {
    /// The agent-chosen id.
    pub id: EpisodeId,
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
    pub policy_version: Option<Version>,
    /// Whether it succeeded, if reported.
    pub success: Option<bool>,
    /// The display rows, if uploaded.
    pub trace: Option<Vec<Vec<f32>>>,
    /// Why it was run.
    pub purpose: Purpose,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_upload_without_optional_fields_reads_them_as_absent() {
        let json = r#"{"id":"0b7e4c5e-8d6f-4c8e-9a57-1f2e3d4c5b6a","states":[[0.0],[1.0]],
            "actions":[2],"costs":[0.5],"terminal":true}"#;
        let upload: EpisodeUpload = serde_json::from_str(json).unwrap();
        assert_eq!(upload.steps(), 1);
        assert_eq!(upload.policy_version, None);
        assert_eq!(upload.success, None);
        assert_eq!(upload.trace, None);
        assert_eq!(upload.purpose, Purpose::Explore);
    }

    #[test]
    fn a_purpose_reads_and_writes_its_lower_case_name() {
        for p in Purpose::ALL {
            let json = serde_json::to_string(&p).unwrap();
            assert_eq!(json, format!("\"{}\"", p.as_str()));
            assert_eq!(serde_json::from_str::<Purpose>(&json).unwrap(), p);
            assert_eq!(Purpose::parse(p.as_str()), Some(p));
        }
        assert!(serde_json::from_str::<Purpose>("\"greedy\"").is_err());
        assert_eq!(Purpose::parse("Explore"), None);
    }

    #[test]
    fn an_episode_status_reads_and_writes_its_status_as_a_lower_case_name() {
        let status = EpisodeStatus {
            id: "e".into(),
            status: StoredAs::Duplicate,
            index: 4,
        };
        let json = serde_json::to_value(&status).unwrap();
        assert_eq!(
            json,
            serde_json::json!({"id": "e", "status": "duplicate", "index": 4})
        );
        assert_eq!(
            serde_json::from_value::<EpisodeStatus>(json).unwrap(),
            status
        );
        assert_eq!(
            serde_json::to_string(&StoredAs::Stored).unwrap(),
            "\"stored\""
        );
        assert!(serde_json::from_str::<StoredAs>("\"Stored\"").is_err());
    }

    #[test]
    fn an_upload_serializes_every_field_and_reads_back_equal() {
        let upload = EpisodeUpload {
            id: Uuid::nil(),
            states: vec![vec![0.0, 1.0], vec![0.5, 0.25]].into(),
            actions: vec![1],
            costs: vec![0.01],
            terminal: false,
            policy_version: Some(Version::new(3)),
            success: Some(true),
            trace: None,
            purpose: Purpose::Evaluate,
        };
        let value = serde_json::to_value(&upload).unwrap();
        let keys: Vec<&str> = value
            .as_object()
            .unwrap()
            .keys()
            .map(String::as_str)
            .collect();
        for key in [
            "id",
            "states",
            "actions",
            "costs",
            "terminal",
            "policy_version",
            "success",
            "trace",
            "purpose",
        ] {
            assert!(keys.contains(&key), "missing {key} in {value}");
        }
        assert_eq!(
            serde_json::from_value::<EpisodeUpload>(value).unwrap(),
            upload
        );
    }
}
