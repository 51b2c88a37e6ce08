//! The WebSocket protocol of `GET /api/runs/{id}/ws`: JSON text frames tagged by `type`.

use serde::{Deserialize, Serialize};
use uuid::Uuid;

use super::{AgentName, EpisodeId, Purpose, RunId, Version};

/// The WebSocket protocol version both sides speak.
pub const WS_PROTOCOL: u32 = 1;

/// Bytes each side reads from its socket at a time. The protocol's messages are a few hundred
/// bytes, and tungstenite zero-fills its read buffer (128 KiB by default) before every read:
/// that default cost 15 % of the server's CPU with 200 streaming agents.
pub const WS_READ_BUFFER_BYTES: usize = 4096;

/// A message from an agent over the WebSocket (a JSON text frame, tagged by `type`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum AgentMessage {
    /// First message: the protocol version, the agent's name (its open episodes are resumed)
    /// and whether its robot has a baseline controller.
    Hello {
        /// Must be 1.
        protocol: u32,
        /// A name unique among the run's agents, 1 to 64 characters.
        agent: AgentName,
        /// Whether the robot can run baseline episodes; absent (unknown) from older agents.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        baseline: Option<bool>,
    },
    /// An episode starts.
    Begin {
        /// Per-connection sequence number, strictly increasing.
        seq: u64,
        /// The agent-chosen episode id.
        episode: Uuid,
        /// The policy version that will choose the actions.
        #[serde(default)]
        policy_version: Option<Version>,
        /// Why it is run (`explore` when absent).
        #[serde(default, skip_serializing_if = "Purpose::is_explore")]
        purpose: Purpose,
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
    /// An open episode that will never end: the recorder that ran it stopped before its end
    /// (an agent that crashed mid-episode sends this for its open episodes that are not in
    /// its outbox). The server drops its streamed steps; an episode that is not open is
    /// acknowledged as it is.
    Abandon {
        /// Per-connection sequence number.
        seq: u64,
        /// The episode.
        episode: Uuid,
    },
}

/// An episode left open by this agent, with its committed step count (from the database).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct OpenEpisode {
    /// The episode id.
    pub episode: EpisodeId,
    /// Steps committed: the next step to send has this index.
    pub committed_steps: u32,
    /// The policy version given at `begin`.
    #[serde(default)]
    pub policy_version: Option<Version>,
    /// The purpose given at `begin`.
    #[serde(default, skip_serializing_if = "Purpose::is_explore")]
    pub purpose: Purpose,
}

/// The newest policy, as announced to agents.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq)]
pub struct PolicyRef {
    /// The version.
    pub version: Version,
    /// Its content hash, `sha256:<hex>`.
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
        run_id: RunId,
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
        version: Version,
        /// Its content hash.
        content_hash: String,
    },
    /// The run's deployment, after `welcome` and whenever it changes: the agent's next
    /// episode runs [`super::assign`]`(deployment, slot, its episode counter)`.
    Deployment {
        /// This agent's slot.
        slot: u32,
        /// The deployment now.
        deployment: super::Deployment,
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_step_message_has_the_documented_json_shape() {
        let step = AgentMessage::Step {
            seq: 7,
            episode: Uuid::nil(),
            index: 2,
            state: vec![0.5, -0.25],
            action: 1,
            cost: 0.01,
        };
        let json = serde_json::to_value(&step).unwrap();
        assert_eq!(
            json,
            serde_json::json!({"type": "step", "seq": 7, "episode": Uuid::nil(), "index": 2,
                "state": [0.5, -0.25], "action": 1, "cost": 0.01_f32})
        );
        assert_eq!(serde_json::from_value::<AgentMessage>(json).unwrap(), step);
    }

    #[test]
    fn an_agent_message_with_an_unknown_field_is_refused() {
        let json = r#"{"type":"hello","protocol":1,"agent":"a","extra":0}"#;
        assert!(serde_json::from_str::<AgentMessage>(json).is_err());
    }

    #[test]
    fn a_welcome_reads_open_episodes_with_or_without_their_policy_version() {
        let json = r#"{"type":"welcome","protocol":1,"run_id":"r","policy":null,
            "open_episodes":[{"episode":"e","committed_steps":3}]}"#;
        let ServerMessage::Welcome { open_episodes, .. } = serde_json::from_str(json).unwrap()
        else {
            panic!("not a welcome");
        };
        assert_eq!(open_episodes[0].committed_steps, 3);
        assert_eq!(open_episodes[0].policy_version, None);
    }
}
