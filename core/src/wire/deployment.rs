//! Which version the robots run: a run's deployment (champion, challenger, pin), its settings,
//! each agent's assignment and the stored deployment events (`docs/deployment.md`).
//!
//! The assignment of an agent's next episode is a pure function of the run's [`Deployment`],
//! the agent's slot (a number the server gives each agent name once, kept across restarts) and
//! the agent's own episode counter: [`assign`]. The server pushes the deployment over the
//! WebSocket whenever it changes and answers `GET /api/runs/{id}/assignment`; the agent
//! evaluates [`assign`] at the start of each episode, so an assignment never changes
//! mid-episode and is the same after a reconnect or a server restart.

use serde::{Deserialize, Serialize};

use super::{AgentName, Purpose, RunId, Version};
use crate::FieldError;

/// Who decides which version the robots run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum Serving {
    /// The measured champion runs greedily; challengers are evaluated before promotion.
    #[default]
    Champion,
    /// Every episode explores with the newest version (the behaviour before deployments).
    Newest,
}

/// A run's deployment settings (`"deployment"` of `POST /api/runs`; every field optional).
///
/// The shares are of each agent's episodes: `challenger_share` evaluates the challenger on
/// trial, `explore_share` explores with the newest version, `baseline_share` runs the robot's
/// own (hand-coded) controller; the rest run the champion greedily.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct DeploymentConfig {
    /// `champion` (default) or `newest`.
    pub serving: Serving,
    /// Share of episodes evaluating the challenger (default 1/3).
    pub challenger_share: f64,
    /// Share of episodes exploring with the newest version (default 1/3).
    pub explore_share: f64,
    /// Share of episodes run by the baseline controller (default 0.1; 0 for robots without one).
    pub baseline_share: f64,
    /// Evaluation episodes each side needs before a promotion (default 20, at least 2).
    pub min_episodes: u64,
    /// Challenger evaluation episodes after which a clearly worse one is retired (default 6,
    /// from 2 to `min_episodes`).
    pub retire_episodes: u64,
    /// Challenger evaluation episodes after which a trial without a verdict ends (default 100).
    pub max_episodes: u64,
    /// Confidence that the promotion rule's two confidence sequences both hold over the whole
    /// trial, in (0.5, 1) (default 0.95).
    pub confidence: f64,
}

impl Default for DeploymentConfig {
    fn default() -> Self {
        Self {
            serving: Serving::Champion,
            challenger_share: 1.0 / 3.0,
            explore_share: 1.0 / 3.0,
            baseline_share: 0.1,
            min_episodes: 20,
            retire_episodes: 6,
            max_episodes: 100,
            confidence: 0.95,
        }
    }
}

impl DeploymentConfig {
    /// Checks the ranges; the error names the field, its range and the value.
    pub fn validate(&self) -> Result<(), FieldError> {
        let shares = [
            ("challenger_share", self.challenger_share),
            ("explore_share", self.explore_share),
            ("baseline_share", self.baseline_share),
        ];
        for (name, share) in shares {
            if !(0.0..=1.0).contains(&share) {
                return Err(FieldError::new(
                    name,
                    format!("must be in [0, 1], got {share}"),
                ));
            }
        }
        let sum: f64 = shares.iter().map(|s| s.1).sum();
        if sum > 1.0 + 1e-9 {
            return Err(FieldError::new(
                "challenger_share",
                format!("the three shares add up to {sum}, more than 1"),
            ));
        }
        if self.min_episodes < 2 {
            return Err(FieldError::new(
                "min_episodes",
                format!("must be at least 2, got {}", self.min_episodes),
            ));
        }
        if !(2..=self.min_episodes).contains(&self.retire_episodes) {
            return Err(FieldError::new(
                "retire_episodes",
                format!(
                    "must be from 2 to min_episodes ({}), got {}",
                    self.min_episodes, self.retire_episodes
                ),
            ));
        }
        if self.max_episodes < self.min_episodes {
            return Err(FieldError::new(
                "max_episodes",
                format!(
                    "must be at least min_episodes ({}), got {}",
                    self.min_episodes, self.max_episodes
                ),
            ));
        }
        if !(self.confidence > 0.5 && self.confidence < 1.0) {
            return Err(FieldError::new(
                "confidence",
                format!("must be in (0.5, 1), got {}", self.confidence),
            ));
        }
        Ok(())
    }
}

/// A run's deployment now: what [`assign`] needs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Deployment {
    /// The run's deployment events so far: with `newest`, orders two answers in time (neither
    /// ever goes down), so an agent keeps the later of a push and a poll that crossed it.
    #[serde(default)]
    pub revision: u64,
    /// The deployed version (none before the first promotion).
    pub champion: Option<Version>,
    /// The version on trial, if any.
    pub challenger: Option<Version>,
    /// A version an admin pinned: every agent runs it greedily, promotion is paused.
    pub pinned: Option<Version>,
    /// The newest published version (exploration runs it).
    pub newest: Option<Version>,
    /// The run's settings.
    pub config: DeploymentConfig,
}

/// Why an agent runs what it runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// The champion, greedily.
    Champion,
    /// The challenger, greedily, to measure it.
    Challenger,
    /// The newest version, ε-greedily, to learn from.
    Explore,
    /// The baseline controller.
    Baseline,
    /// The pinned version, greedily.
    Pinned,
}

impl Role {
    /// The name in the store and on the wire.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Champion => "champion",
            Self::Challenger => "challenger",
            Self::Explore => "explore",
            Self::Baseline => "baseline",
            Self::Pinned => "pinned",
        }
    }

    /// The role of this name, if any.
    pub fn parse(name: &str) -> Option<Self> {
        [
            Self::Champion,
            Self::Challenger,
            Self::Explore,
            Self::Baseline,
            Self::Pinned,
        ]
        .into_iter()
        .find(|r| r.as_str() == name)
    }
}

/// What one episode runs: the version (none for the baseline, or before any version) and why.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Assignment {
    /// The policy version choosing the actions.
    pub version: Option<Version>,
    /// The episode's purpose.
    pub purpose: Purpose,
    /// The role that gave it.
    pub role: Role,
}

impl Deployment {
    /// Whether this deployment is at least as recent as `other`.
    pub fn is_not_older_than(&self, other: &Deployment) -> bool {
        (self.revision, self.newest) >= (other.revision, other.newest)
    }
}

impl Assignment {
    fn new(version: Option<Version>, purpose: Purpose, role: Role) -> Self {
        Self {
            version,
            purpose,
            role,
        }
    }

    /// This assignment on a robot with or without a baseline controller: a baseline episode
    /// that a robot without one cannot run explores with the deployment's newest version.
    pub fn for_robot(self, d: &Deployment, has_baseline: bool) -> Self {
        match self.purpose {
            Purpose::Baseline if !has_baseline => {
                Self::new(d.newest, Purpose::Explore, Role::Explore)
            }
            _ => self,
        }
    }
}

/// The assignment of episode `episode` (the agent's own counter, from 0) of the agent in
/// `slot`.
///
/// Newest serving explores with the newest version. A pin runs the pinned version greedily.
/// Otherwise the episode draws its role from a low-discrepancy sequence over the agent's
/// episodes, offset per slot so that agents at the same count take different roles, with the
/// configured shares: the challenger (the champion when no trial is open), exploration, the
/// baseline, or the champion. Before the first champion, the champion's share runs the
/// baseline, the deployed controller until then; in a run without a baseline share it
/// evaluates the challenger on trial (so a first version is decided sooner), or explores
/// when no trial is open.
pub fn assign(d: &Deployment, slot: u32, episode: u64) -> Assignment {
    let c = &d.config;
    if c.serving == Serving::Newest {
        return Assignment::new(d.newest, Purpose::Explore, Role::Explore);
    }
    if let Some(v) = d.pinned {
        return Assignment::new(Some(v), Purpose::Evaluate, Role::Pinned);
    }
    let u = draw(slot, episode);
    let champion = || match (d.champion, d.challenger) {
        (Some(v), _) => Assignment::new(Some(v), Purpose::Evaluate, Role::Champion),
        (None, _) if c.baseline_share > 0.0 => {
            Assignment::new(None, Purpose::Baseline, Role::Baseline)
        }
        (None, Some(v)) => Assignment::new(Some(v), Purpose::Evaluate, Role::Challenger),
        (None, None) => Assignment::new(d.newest, Purpose::Explore, Role::Explore),
    };
    if u < c.challenger_share {
        match d.challenger {
            Some(v) => Assignment::new(Some(v), Purpose::Evaluate, Role::Challenger),
            None => champion(),
        }
    } else if u < c.challenger_share + c.explore_share {
        Assignment::new(d.newest, Purpose::Explore, Role::Explore)
    } else if u < c.challenger_share + c.explore_share + c.baseline_share {
        Assignment::new(None, Purpose::Baseline, Role::Baseline)
    } else {
        champion()
    }
}

/// A point of [0, 1) for the agent's `episode`: the additive sequence of the golden ratio
/// (evenly spread over any stretch of episodes), started at an offset of √2 − 1 per slot.
fn draw(slot: u32, episode: u64) -> f64 {
    const STEP: f64 = 0.618_033_988_749_894_9; // (√5 − 1) / 2
    const OFFSET: f64 = std::f64::consts::SQRT_2 - 1.0;
    // Reduced before multiplying, so large counters keep their precision.
    let e = (episode % 1_000_000_007) as f64;
    (e * STEP + f64::from(slot) * OFFSET).fract()
}

/// `GET /api/runs/{id}/assignment?agent=NAME[&episode=K]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct AssignmentAnswer {
    /// The agent's name.
    pub agent: AgentName,
    /// The agent's slot (given once per name, kept across restarts).
    pub slot: u32,
    /// The run's deployment now.
    pub deployment: Deployment,
    /// The agent's episode counter asked about, if any.
    pub episode: Option<u64>,
    /// [`assign`] for that episode, if one was asked about.
    pub assignment: Option<Assignment>,
}

/// What a deployment event did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum EventKind {
    /// A challenger's trial began.
    Trial,
    /// The challenger became the champion.
    Promote,
    /// The challenger's trial ended without promotion.
    Retire,
    /// An admin pinned a version.
    Pin,
    /// An admin removed the pin.
    Unpin,
    /// An admin made the previous champion the champion again.
    Rollback,
}

impl EventKind {
    /// The name in the store and on the wire.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Trial => "trial",
            Self::Promote => "promote",
            Self::Retire => "retire",
            Self::Pin => "pin",
            Self::Unpin => "unpin",
            Self::Rollback => "rollback",
        }
    }

    /// The kind of this name, if any.
    pub fn parse(name: &str) -> Option<Self> {
        [
            Self::Trial,
            Self::Promote,
            Self::Retire,
            Self::Pin,
            Self::Unpin,
            Self::Rollback,
        ]
        .into_iter()
        .find(|k| k.as_str() == name)
    }
}

/// A stored deployment event (`GET /api/runs/{id}/deployment/events`, and Server-Sent Event
/// `deployment`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct DeploymentEvent {
    /// The run.
    pub run_id: RunId,
    /// 1-based, in order within the run.
    pub seq: u64,
    /// What happened.
    pub kind: EventKind,
    /// The version it concerns (the challenger, the pinned or the restored version).
    pub version: Option<Version>,
    /// The champion before the event.
    pub previous_champion: Option<Version>,
    /// The champion after the event.
    pub champion: Option<Version>,
    /// `referee` (the promotion rule) or `admin`.
    pub actor: String,
    /// The figures that decided a promotion or retirement (the rule's decision).
    #[cfg_attr(feature = "openapi", schema(value_type = Option<Object>))]
    pub figures: Option<serde_json::Value>,
    /// The stored episodes of the run at the time.
    pub episodes: u64,
    /// RFC 3339, UTC.
    pub time: String,
}

/// `GET /api/runs/{id}/deployment/events`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct DeploymentEventList {
    /// Oldest first.
    pub events: Vec<DeploymentEvent>,
}

/// `POST /api/runs/{id}/deployment/pin`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct PinRequest {
    /// A published version of the run.
    pub version: Version,
}

/// An interval of a difference `a − b`, two-sided.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Interval {
    /// The estimate.
    pub estimate: f64,
    /// Lower end.
    pub low: f64,
    /// Upper end.
    pub high: f64,
    /// Its confidence.
    pub confidence: f64,
}

/// Whether the champion beats the quantised baseline (the robot's own controller through the
/// action set, `docs/deployment.md`, "Two references"), on their evaluation and baseline
/// episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct BaselineComparison {
    /// The champion's evaluation episodes.
    pub champion_episodes: u64,
    /// The baseline episodes.
    pub baseline_episodes: u64,
    /// The champion's success rate, if reported.
    pub champion_success: Option<f64>,
    /// The baseline's success rate, if reported.
    pub baseline_success: Option<f64>,
    /// Baseline minus champion mean cost per cycle (positive: the champion is cheaper).
    pub cost_advantage: Option<Interval>,
    /// Champion minus baseline success rate (positive: the champion succeeds more often).
    pub success_difference: Option<Interval>,
    /// `better` (one interval above 0 and none below), `worse` (one below 0) or `level`.
    pub verdict: String,
}

/// A run's deployment in its summary (`GET /api/runs/{id}`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct DeploymentStatus {
    /// The state and settings.
    pub deployment: Deployment,
    /// The champion against the quantised baseline, when both have at least 2 episodes.
    pub champion_vs_baseline: Option<BaselineComparison>,
    /// The run's agents, by slot, with what each is running now.
    #[serde(default)]
    pub agents: Vec<AgentActivity>,
}

/// What an agent is doing, as far as the server knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum AgentState {
    /// Streaming an episode over the WebSocket.
    Streaming,
    /// It asked for an episode's assignment (`GET .../assignment?episode=K`) and streams none.
    Assigned,
    /// Neither: nothing is known of its current episode.
    Idle,
}

/// One agent of a run and what it is doing: the episode it is streaming, else the last
/// assignment it asked for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct AgentActivity {
    /// The agent's name.
    pub agent: AgentName,
    /// Its slot.
    pub slot: u32,
    /// Streaming, assigned or idle.
    pub state: AgentState,
    /// The streamed episode's version, else the assigned one.
    pub version: Option<Version>,
    /// The streamed episode's purpose, else the assigned one.
    pub purpose: Option<Purpose>,
    /// The assigned role (the last assignment it asked for).
    pub role: Option<Role>,
    /// The episode counter of the last assignment it asked for.
    pub episode: Option<u64>,
    /// Whether its robot has a baseline controller, if it said (`hello`, or `baseline=` of
    /// the assignment query).
    pub has_baseline: Option<bool>,
    /// When it was last seen (its hello, an assignment query or a streamed `begin`), RFC 3339
    /// UTC.
    pub last_seen: Option<String>,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(n: u64) -> Option<Version> {
        Some(Version::new(n))
    }

    fn deployment() -> Deployment {
        Deployment {
            revision: 0,
            champion: v(3),
            challenger: v(5),
            pinned: None,
            newest: v(6),
            config: DeploymentConfig::default(),
        }
    }

    fn shares(d: &Deployment, slot: u32, episodes: std::ops::Range<u64>) -> [f64; 4] {
        let n = (episodes.end - episodes.start) as f64;
        let mut counts = [0.0; 4];
        for k in episodes {
            let role = assign(d, slot, k).role;
            let i = match role {
                Role::Challenger => 0,
                Role::Explore => 1,
                Role::Baseline => 2,
                Role::Champion => 3,
                Role::Pinned => unreachable!(),
            };
            counts[i] += 1.0;
        }
        counts.map(|c| c / n)
    }

    #[test]
    fn every_agent_gets_the_configured_shares_over_any_stretch_of_episodes() {
        let d = deployment();
        for slot in 0..5 {
            for start in [0, 17, 1_000_000] {
                let s = shares(&d, slot, start..start + 60);
                let want = [1.0 / 3.0, 1.0 / 3.0, 0.1, 1.0 - 2.0 / 3.0 - 0.1];
                for (got, want) in s.iter().zip(want) {
                    assert!((got - want).abs() < 0.04, "slot {slot} from {start}: {s:?}");
                }
            }
        }
    }

    #[test]
    fn agents_at_the_same_count_take_different_roles() {
        let d = deployment();
        for k in 0..20 {
            let roles: Vec<Role> = (0..3).map(|slot| assign(&d, slot, k).role).collect();
            let challengers = roles.iter().filter(|r| **r == Role::Challenger).count();
            assert!(challengers <= 2, "episode {k}: {roles:?}");
        }
        // Over ten consecutive counts, three agents share the challenger's evaluations.
        let per_slot: Vec<usize> = (0..3)
            .map(|slot| {
                (0..10)
                    .filter(|k| assign(&d, slot, *k).role == Role::Challenger)
                    .count()
            })
            .collect();
        assert!(per_slot.iter().all(|n| (2..=5).contains(n)), "{per_slot:?}");
    }

    #[test]
    fn roles_resolve_to_versions_and_purposes() {
        let d = deployment();
        for k in 0..200 {
            let a = assign(&d, 1, k);
            let want = match a.role {
                Role::Challenger => (v(5), Purpose::Evaluate),
                Role::Champion => (v(3), Purpose::Evaluate),
                Role::Explore => (v(6), Purpose::Explore),
                Role::Baseline => (None, Purpose::Baseline),
                Role::Pinned => unreachable!(),
            };
            assert_eq!((a.version, a.purpose), want, "episode {k}");
        }
    }

    #[test]
    fn without_a_trial_the_challengers_share_runs_the_champion() {
        let d = Deployment {
            revision: 0,
            challenger: None,
            ..deployment()
        };
        let s = shares(&d, 0, 0..300);
        assert_eq!(s[0], 0.0);
        assert!((s[3] - (1.0 - 1.0 / 3.0 - 0.1)).abs() < 0.02, "{s:?}");
    }

    /// `d` with the default settings but no baseline share.
    fn without_baseline_share(d: Deployment) -> Deployment {
        Deployment {
            revision: 0,
            config: DeploymentConfig {
                baseline_share: 0.0,
                ..DeploymentConfig::default()
            },
            ..d
        }
    }

    #[test]
    fn before_a_champion_the_baseline_runs_or_exploration_without_one() {
        let d = Deployment {
            revision: 0,
            champion: None,
            challenger: None,
            ..deployment()
        };
        let s = shares(&d, 2, 0..300);
        assert!((s[2] - (1.0 - 1.0 / 3.0)).abs() < 0.02, "{s:?}");
        let no_baseline = without_baseline_share(d);
        let s = shares(&no_baseline, 2, 0..300);
        assert_eq!(s[2], 0.0);
        assert!((s[1] - 1.0).abs() < 1e-9, "{s:?}");
    }

    #[test]
    fn before_a_champion_a_trial_takes_the_champions_share_only_without_a_baseline_share() {
        let d = Deployment {
            revision: 0,
            champion: None,
            ..deployment()
        };
        let s = shares(&d, 1, 0..300);
        assert!((s[0] - 1.0 / 3.0).abs() < 0.02, "{s:?}");
        assert!((s[2] - (1.0 - 1.0 / 3.0 - 1.0 / 3.0)).abs() < 0.02, "{s:?}");
        let no_baseline = without_baseline_share(d);
        let s = shares(&no_baseline, 1, 0..300);
        assert!((s[0] - (1.0 - 1.0 / 3.0)).abs() < 0.02, "{s:?}");
        assert_eq!((s[2], s[3]), (0.0, 0.0));
    }

    #[test]
    fn a_robot_without_a_baseline_explores_the_newest_version_in_its_baseline_episodes() {
        let d = deployment();
        let mut fell_back = 0;
        for k in 0..100 {
            let a = assign(&d, 0, k);
            assert_eq!(a.for_robot(&d, true), a, "episode {k}");
            let without = a.for_robot(&d, false);
            if a.purpose == Purpose::Baseline {
                fell_back += 1;
                assert_eq!(
                    without,
                    Assignment::new(v(6), Purpose::Explore, Role::Explore)
                );
            } else {
                assert_eq!(without, a, "episode {k}");
            }
        }
        assert!(fell_back > 0, "no baseline episode among 100");
    }

    #[test]
    fn a_pin_and_newest_serving_override_the_shares() {
        let pinned = Deployment {
            revision: 0,
            pinned: v(2),
            ..deployment()
        };
        let newest = Deployment {
            revision: 0,
            config: DeploymentConfig {
                serving: Serving::Newest,
                ..DeploymentConfig::default()
            },
            ..deployment()
        };
        for k in 0..50 {
            assert_eq!(
                assign(&pinned, 0, k),
                Assignment::new(v(2), Purpose::Evaluate, Role::Pinned)
            );
            assert_eq!(
                assign(&newest, 0, k),
                Assignment::new(v(6), Purpose::Explore, Role::Explore)
            );
        }
    }

    #[test]
    fn role_names_are_their_wire_names() {
        for role in [
            Role::Champion,
            Role::Challenger,
            Role::Explore,
            Role::Baseline,
            Role::Pinned,
        ] {
            assert_eq!(serde_json::to_value(role).unwrap(), role.as_str());
            assert_eq!(Role::parse(role.as_str()), Some(role));
        }
        assert_eq!(Role::parse("referee"), None);
    }

    #[test]
    fn settings_out_of_range_are_refused_by_name() {
        let bad = |f: fn(&mut DeploymentConfig)| {
            let mut c = DeploymentConfig::default();
            f(&mut c);
            c.validate().unwrap_err()
        };
        assert_eq!(bad(|c| c.explore_share = 1.5).field, "explore_share");
        assert!(bad(|c| c.baseline_share = 0.5).message.contains("add up"));
        assert_eq!(bad(|c| c.min_episodes = 1).field, "min_episodes");
        assert_eq!(bad(|c| c.max_episodes = 5).field, "max_episodes");
        assert_eq!(bad(|c| c.retire_episodes = 21).field, "retire_episodes");
        let confidence = bad(|c| c.confidence = 1.0);
        assert_eq!(
            confidence.to_string(),
            "confidence: must be in (0.5, 1), got 1"
        );
        assert!(DeploymentConfig::default().validate().is_ok());
        let json: DeploymentConfig =
            serde_json::from_str(r#"{"serving": "newest", "baseline_share": 0}"#).unwrap();
        assert_eq!(json.serving, Serving::Newest);
        assert_eq!(json.challenger_share, 1.0 / 3.0);
        assert!(serde_json::from_str::<DeploymentConfig>(r#"{"shares": 1}"#).is_err());
    }
}
