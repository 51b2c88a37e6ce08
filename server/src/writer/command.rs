//! What the handlers send the writer, and the answer each gets back after the commit.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};

use qbatch_core::TaskSpec;
use tokio::sync::oneshot;

use super::error::WriteError;
use crate::db::episodes::Begun;
use crate::db::metrics::FitKernel;
use crate::db::runs::{NewRun, TrainerState};
use crate::deployment::transition::Action;
use crate::domain::{NewEpisode, Stored};
use qbatch_core::wire::{
    AgentName, Assignment, DeploymentEvent, EpisodeId, EpisodeStatus, MetricEntry, RunId,
};

/// Where the writer sends a command's answer.
pub(super) type Reply<T> = oneshot::Sender<Result<T, WriteError>>;

/// An answer still to come (after the commit). A writer that stopped before answering
/// answers [`WriteError::Closed`].
pub struct Pending<T>(pub(super) oneshot::Receiver<Result<T, WriteError>>);

impl<T> Future for Pending<T> {
    type Output = Result<T, WriteError>;

    fn poll(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Self::Output> {
        Pin::new(&mut self.0)
            .poll(cx)
            .map(|r| r.unwrap_or(Err(WriteError::Closed)))
    }
}

/// A training iteration to record, with the policy it publishes (none if the fit diverged).
#[derive(Debug, Clone)]
pub struct Publication {
    /// The run.
    pub run_id: RunId,
    /// The iteration's entry (its `time` is set on commit).
    pub metric: MetricEntry,
    /// The new version's hash and document JSON; its version is `metric.policy_version`.
    pub policy: Option<(String, String)>,
    /// The kernel the phase's fit ran on (recorded for replays).
    pub kernel: Option<FitKernel>,
    /// Episodes the phase used (the next phase waits for `episodes_per_phase` more).
    pub trained_episodes: u64,
    /// The trainer state to leave: `idle`, or `error` with a detail.
    pub trainer_state: TrainerState,
    /// Why, for `error`.
    pub trainer_detail: Option<String>,
    /// The trainer lease the phase ran under: the publication is refused unless it still
    /// holds (it is renewed in the same transaction), so an instance that lost its lease mid-phase
    /// never publishes after the one that took over.
    pub lease: Option<Lease>,
}

/// A run's trainer lease as one instance holds it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Lease {
    /// The instance.
    pub holder: String,
    /// How long a claim or renewal holds.
    pub ttl: std::time::Duration,
}

/// A streamed step to append, its state, action and cost already checked against the spec.
#[derive(Debug, Clone)]
pub struct StepWrite {
    /// The run.
    pub run_id: RunId,
    /// The episode.
    pub episode_id: EpisodeId,
    /// The step index.
    pub index: u32,
    /// State s_index.
    pub state: Vec<f32>,
    /// Action a_index.
    pub action: u32,
    /// Cost c_{index+1}.
    pub cost: f32,
}

/// What happened to a streamed step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepOutcome {
    /// Newly committed.
    Stored,
    /// The same step was already committed (a resend).
    Duplicate,
    /// The episode is already stored whole.
    EpisodeStored,
}

/// A streamed episode's end.
#[derive(Debug, Clone)]
pub struct EndWrite {
    /// The run.
    pub run_id: RunId,
    /// The run's spec, to validate the assembled episode.
    pub spec: Arc<TaskSpec>,
    /// The episode.
    pub episode_id: EpisodeId,
    /// State s_T.
    pub final_state: Vec<f32>,
    /// Whether s_T is terminal.
    pub terminal: bool,
    /// Whether it succeeded, if known.
    pub success: Option<bool>,
    /// Display rows.
    pub trace: Option<Vec<Vec<f32>>>,
}

/// Uploaded episodes of a run, stored all or none.
#[derive(Debug, Clone)]
pub struct UploadWrite {
    /// The run.
    pub run_id: RunId,
    /// The validated episodes, in request order.
    pub episodes: Vec<NewEpisode>,
    /// How a refusal names an episode.
    pub origin: Origin,
}

/// Where stored episodes come from, which says how a refusal names one of them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Origin {
    /// An upload's `episodes` array: `episodes[i]`.
    Upload,
    /// The lines of an import from line `first` on (1-based): `line N`.
    Import {
        /// The line of the first episode.
        first: u64,
    },
}

impl Origin {
    /// The name of the `i`-th episode in errors.
    pub fn name(self, i: usize) -> String {
        match self {
            Self::Upload => format!("episodes[{i}]"),
            Self::Import { first } => format!("line {}", first + i as u64),
        }
    }
}

/// A streamed episode of a run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EpisodeKey {
    /// The run.
    pub run: RunId,
    /// The episode.
    pub episode: EpisodeId,
}

/// An agent of a run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AgentKey {
    /// The run.
    pub run: RunId,
    /// The agent's name.
    pub agent: AgentName,
}

/// An agent seen: at its `hello`, or asking for an assignment.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Sighting {
    /// The run and the agent.
    pub key: AgentKey,
    /// Whether its robot has a baseline controller, if it said.
    pub has_baseline: Option<bool>,
    /// The episode counter it asks the assignment of, if any.
    pub episode: Option<u64>,
}

/// What a [`Sighting`] answers: the agent's slot (given on its first sighting), the run's
/// deployment, and the assignment asked for, read and computed in the same transaction.
#[derive(Debug, Clone)]
pub struct Seen {
    /// The agent's slot.
    pub slot: u32,
    /// The run's stored deployment.
    pub stored: Stored,
    /// The assignment of the episode asked for, on the agent's robot: a baseline episode
    /// of a robot that said it has no baseline explores instead (`Assignment::for_robot`).
    pub assignment: Option<Assignment>,
}

/// A run's trainer lease and the instance that holds it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LeaseKey {
    /// The run.
    pub run: RunId,
    /// The instance.
    pub holder: String,
}

/// A request to the writer, with where its answer goes.
pub(super) enum Command {
    /// Insert a run.
    CreateRun(Box<NewRun>, Reply<()>),
    /// Store uploaded episodes of a run, all or none.
    StoreEpisodes(UploadWrite, Reply<Vec<EpisodeStatus>>),
    /// Open a streamed episode; answers its committed step count.
    Begin {
        run_id: RunId,
        agent: AgentName,
        episode_id: EpisodeId,
        begun: Begun,
        reply: Reply<u32>,
    },
    /// Append a streamed step.
    Step(StepWrite, Reply<StepOutcome>),
    /// Close a streamed episode into a stored one.
    End(EndWrite, Reply<EpisodeStatus>),
    /// Drop a streamed episode that will never end.
    Abandon(EpisodeKey, Reply<()>),
    /// Record an iteration and publish its policy.
    Publish(Box<Publication>, Reply<MetricEntry>),
    /// Set a run's trainer state, with a detail for `error`.
    TrainerState {
        run_id: RunId,
        state: TrainerState,
        detail: Option<String>,
        reply: Reply<()>,
    },
    /// Replace a run's agent-token digest; answers whether the run exists.
    SetToken {
        run_id: RunId,
        digest: [u8; 32],
        reply: Reply<bool>,
    },
    /// Change a run's deployment; answers the event, or `None` when `expected` is given and
    /// the stored state is no longer that one.
    Deploy {
        run_id: RunId,
        expected: Option<Stored>,
        action: Action,
        reply: Reply<Option<DeploymentEvent>>,
    },
    /// Give an agent name its slot in the run (once; later calls answer the same slot).
    AgentSlot(AgentKey, Reply<u32>),
    /// Record an agent's sighting (its slot given if it has none); answers what it asked.
    AgentSeen(Sighting, Reply<Seen>),
    /// Claim or renew a run's trainer lease; answers whether it is held.
    ClaimLease {
        run_id: RunId,
        lease: Lease,
        reply: Reply<bool>,
    },
    /// Give a run's trainer lease up.
    ReleaseLease(LeaseKey, Reply<()>),
    /// Forget what is kept of these open episodes (another instance may have changed them).
    Forget(Vec<EpisodeId>, Reply<()>),
}

impl Command {
    /// Answers the command with `e` without running it.
    pub(super) fn refuse(self, e: WriteError) {
        match self {
            Self::CreateRun(_, r) => refuse(r, e),
            Self::StoreEpisodes(_, r) => refuse(r, e),
            Self::Begin { reply, .. } => refuse(reply, e),
            Self::Step(_, r) => refuse(r, e),
            Self::End(_, r) => refuse(r, e),
            Self::Abandon(_, r) => refuse(r, e),
            Self::Publish(_, r) => refuse(r, e),
            Self::TrainerState { reply, .. } => refuse(reply, e),
            Self::SetToken { reply, .. } => refuse(reply, e),
            Self::Deploy { reply, .. } => refuse(reply, e),
            Self::AgentSlot(_, r) => refuse(r, e),
            Self::AgentSeen(_, r) => refuse(r, e),
            Self::ClaimLease { reply, .. } => refuse(reply, e),
            Self::ReleaseLease(_, r) => refuse(r, e),
            Self::Forget(_, r) => refuse(r, e),
        }
    }
}

/// Sends a refusal; a sender that stopped waiting is no one's loss.
pub(super) fn refuse<T>(reply: Reply<T>, e: WriteError) {
    let _ = reply.send(Err(e));
}
