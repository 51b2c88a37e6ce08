//! The one writer: a task that owns the write connection and commits in groups.
//!
//! Handlers validate first, then send a [`Command`] over a bounded channel. The task takes
//! every command queued at that moment, runs each inside its own SAVEPOINT of one
//! `BEGIN IMMEDIATE` transaction (so one refused command does not undo the others), commits
//! once, and only then answers each sender: an answer is never sent for data that is not
//! committed. A full queue is refused at once ([`WriteError::Busy`], `503` with `Retry-After`)
//! instead of growing without bound.
//!
//! Test builds with the `failpoints` feature can set [`crate::settings::Failpoints`]'s
//! `ack_before_commit`: the answers go out before the commit, which is then delayed, so a crash
//! loses acknowledged data.
//! The reliability tests use it to show that their harness notices such a loss. Its
//! `writer_stall` holds each group for a while before the transaction, so the queue fills.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use qbatch_core::TaskSpec;
use sqlx::SqliteConnection;
use tokio::sync::{mpsc, oneshot};
use tokio_util::sync::CancellationToken;

use crate::db::episodes::Begun;
use crate::db::runs;
use crate::deployment::transition::{Action, Stored};
use crate::error::ApiError;
use crate::hub::Hub;
use crate::ingest::NewEpisode;
use crate::wire::{DeploymentEvent, EpisodeStatus, MetricEntry};

mod deploy;
mod store;
mod stream;
mod task;

/// Most commands committed in one transaction.
const MAX_GROUP: usize = 512;

/// Why a write was not done. Cheap to clone: one commit failure answers many requests.
#[derive(Debug, Clone, thiserror::Error)]
pub enum WriteError {
    /// The input conflicts with what is stored (`409`).
    #[error("{detail}")]
    Conflict {
        /// The field to blame.
        field: Option<String>,
        /// What conflicts.
        detail: String,
    },
    /// The input refers to something that does not exist or is invalid here (`400`).
    #[error("{detail}")]
    Invalid {
        /// The envelope's error code.
        code: &'static str,
        /// The field to blame.
        field: Option<String>,
        /// What is wrong.
        detail: String,
    },
    /// No such run (`404`).
    #[error("no such run")]
    UnknownRun,
    /// The queue is full (`503`).
    #[error("the write queue is full")]
    Busy,
    /// The database cannot grow (`507`).
    #[error("the store is full")]
    StorageFull,
    /// The writer has stopped (`503`).
    #[error("the server is shutting down")]
    Closed,
    /// The database failed (`500`).
    #[error("database failure: {0}")]
    Failed(String),
}

impl WriteError {
    fn conflict(field: impl Into<String>, detail: impl Into<String>) -> Self {
        Self::Conflict {
            field: Some(field.into()),
            detail: detail.into(),
        }
    }

    fn invalid(code: &'static str, field: impl Into<String>, detail: impl Into<String>) -> Self {
        Self::Invalid {
            code,
            field: Some(field.into()),
            detail: detail.into(),
        }
    }

    /// Maps a database failure: a full disk or page limit is [`WriteError::StorageFull`].
    fn from_db(e: &anyhow::Error) -> Self {
        for cause in e.chain() {
            if let Some(sqlx::Error::Database(d)) = cause.downcast_ref::<sqlx::Error>() {
                // SQLITE_FULL is 13 (extended codes keep it in the low byte).
                if d.code()
                    .and_then(|c| c.parse::<i64>().ok())
                    .is_some_and(|c| c & 0xff == 13)
                {
                    return Self::StorageFull;
                }
            }
        }
        Self::Failed(format!("{e:#}"))
    }

    /// The API error for this failure, with `retry_after` for load and space refusals.
    pub fn into_api(self, retry_after: Duration) -> ApiError {
        match self {
            Self::Conflict { field, detail } => ApiError::Conflict { field, detail },
            Self::Invalid {
                code,
                field,
                detail,
            } => ApiError::Invalid {
                code,
                field,
                detail,
            },
            Self::UnknownRun => ApiError::NotFound("no such run".into()),
            Self::Busy => ApiError::Overloaded("the write queue is full".into(), retry_after),
            Self::Closed => ApiError::Overloaded("the server is shutting down".into(), retry_after),
            Self::StorageFull => ApiError::StorageFull(retry_after),
            Self::Failed(m) => ApiError::Internal(anyhow::anyhow!(m)),
        }
    }
}

/// Where the writer sends a command's answer.
pub type Reply<T> = oneshot::Sender<Result<T, WriteError>>;

/// An answer still to come (after the commit).
pub type Pending<T> = oneshot::Receiver<Result<T, WriteError>>;

/// A training iteration to record, with the policy it publishes (none if the fit diverged).
#[derive(Debug, Clone)]
pub struct Publication {
    /// The run.
    pub run_id: String,
    /// The iteration's entry (its `time` is set on commit).
    pub metric: MetricEntry,
    /// The new version's hash and document JSON; its version is `metric.policy_version`.
    pub policy: Option<(String, String)>,
    /// Episodes the phase used (the next phase waits for `episodes_per_phase` more).
    pub trained_episodes: u64,
    /// The trainer state to leave: `idle`, or `error` with a detail.
    pub trainer_state: &'static str,
    /// Why, for `error`.
    pub trainer_detail: Option<String>,
}

/// A streamed step to append.
#[derive(Debug, Clone)]
pub struct StepWrite {
    /// The run.
    pub run_id: String,
    /// The episode.
    pub episode_id: String,
    /// The step index.
    pub index: u32,
    /// State s_index (validated).
    pub state: Vec<f32>,
    /// Action a_index (validated).
    pub action: u32,
    /// Cost c_{index+1} (validated).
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
    pub run_id: String,
    /// The run's spec, to validate the assembled episode.
    pub spec: Arc<TaskSpec>,
    /// The episode.
    pub episode_id: String,
    /// State s_T.
    pub final_state: Vec<f32>,
    /// Whether s_T is terminal.
    pub terminal: bool,
    /// Whether it succeeded, if known.
    pub success: Option<bool>,
    /// Display rows.
    pub trace: Option<Vec<Vec<f32>>>,
}

/// A request to the writer.
pub enum Command {
    /// Append a streamed step. Consecutive steps are validated in memory and inserted with
    /// one statement.
    Step(StepWrite, Reply<StepOutcome>),
    /// Any other write, each in its own savepoint.
    Change(Change),
}

/// A write other than a streamed step.
pub enum Change {
    /// Insert a run.
    CreateRun(Box<runs::NewRun>, Reply<()>),
    /// Store uploaded episodes, all or none.
    StoreEpisodes(String, Vec<NewEpisode>, Reply<Vec<EpisodeStatus>>),
    /// Open a streamed episode; answers its committed step count.
    Begin {
        /// The run.
        run_id: String,
        /// The agent's name.
        agent: String,
        /// The episode.
        episode_id: String,
        /// The version choosing the actions and the purpose.
        begun: Begun,
        /// The answer.
        reply: Reply<u32>,
    },
    /// Close a streamed episode into a stored one.
    End(EndWrite, Reply<EpisodeStatus>),
    /// Record an iteration and publish its policy.
    Publish(Box<Publication>, Reply<MetricEntry>),
    /// Set a run's trainer state.
    TrainerState(String, &'static str, Option<String>, Reply<()>),
    /// Replace a run's agent-token digest.
    SetToken(String, [u8; 32], Reply<bool>),
    /// Change a run's deployment; answers the event, or `None` when `expected` is given and
    /// the stored state is no longer that one.
    Deploy {
        /// The run.
        run_id: String,
        /// The state the action was decided on (the referee's), if it must still hold.
        expected: Option<Stored>,
        /// What to do.
        action: Action,
        /// The answer.
        reply: Reply<Option<DeploymentEvent>>,
    },
    /// Give an agent name its slot in the run (once; later calls answer the same slot).
    AgentSlot(String, String, Reply<u32>),
}

impl From<Change> for Command {
    fn from(change: Change) -> Self {
        Self::Change(change)
    }
}

/// The handlers' side of the writer.
#[derive(Clone)]
pub struct Writer {
    tx: mpsc::Sender<Command>,
    counters: Arc<Counters>,
}

/// Totals of the writer's committed groups since it started, for benchmarks and diagnostics
/// (how much each `synchronous=FULL` commit carries).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GroupStats {
    /// Transactions committed.
    pub commits: u64,
    /// Commands in them.
    pub commands: u64,
    /// Uploaded episodes in them (stored or answered as duplicates).
    pub episodes: u64,
    /// Streamed steps in them.
    pub steps: u64,
}

impl GroupStats {
    /// What was committed between `earlier` and this reading.
    pub fn since(&self, earlier: &GroupStats) -> GroupStats {
        GroupStats {
            commits: self.commits - earlier.commits,
            commands: self.commands - earlier.commands,
            episodes: self.episodes - earlier.episodes,
            steps: self.steps - earlier.steps,
        }
    }
}

#[derive(Debug, Default)]
struct Counters {
    commits: AtomicU64,
    commands: AtomicU64,
    episodes: AtomicU64,
    steps: AtomicU64,
}

impl Counters {
    fn add(&self, group: &GroupStats) {
        self.commits.fetch_add(group.commits, Ordering::Relaxed);
        self.commands.fetch_add(group.commands, Ordering::Relaxed);
        self.episodes.fetch_add(group.episodes, Ordering::Relaxed);
        self.steps.fetch_add(group.steps, Ordering::Relaxed);
    }
}

/// What one group carries, counted before it is applied.
fn group_stats(group: &[Command]) -> GroupStats {
    let mut g = GroupStats {
        commits: 1,
        commands: group.len() as u64,
        ..GroupStats::default()
    };
    for cmd in group {
        match cmd {
            Command::Change(Change::StoreEpisodes(_, eps, _)) => g.episodes += eps.len() as u64,
            Command::Step(..) => g.steps += 1,
            _ => {}
        }
    }
    g
}

impl Writer {
    /// Starts the writer task over `conn`. It ends when `stop` is cancelled (or every handle
    /// is dropped), after committing and answering what was already queued; later commands
    /// are refused with [`WriteError::Closed`].
    pub fn start(
        conn: SqliteConnection,
        queue: usize,
        hub: Hub,
        stop: CancellationToken,
        ack_before_commit: bool,
    ) -> (Self, tokio::task::JoinHandle<()>) {
        let faults = WriterFaults {
            ack_before_commit,
            stall: None,
        };
        Self::start_with_faults(conn, queue, hub, stop, faults)
    }

    /// [`Writer::start`] with injected faults (test builds with the `failpoints` feature).
    pub fn start_with_faults(
        conn: SqliteConnection,
        queue: usize,
        hub: Hub,
        stop: CancellationToken,
        faults: WriterFaults,
    ) -> (Self, tokio::task::JoinHandle<()>) {
        let (tx, rx) = mpsc::channel(queue.max(1));
        let counters = Arc::new(Counters::default());
        // Its own thread and runtime: every statement is an await on SQLite's worker thread,
        // and on the shared runtime each wake-up queued behind hundreds of socket tasks (a
        // group of 60 streamed steps took 57 ms to apply under 200 streaming agents).
        let run = task::run(conn, rx, hub, stop, faults, counters.clone());
        let task =
            tokio::task::spawn_blocking(
                move || match tokio::runtime::Builder::new_current_thread()
                    .enable_all()
                    .build()
                {
                    Ok(runtime) => runtime.block_on(run),
                    Err(e) => tracing::error!(error = %e, "cannot start the writer's runtime"),
                },
            );
        (Self { tx, counters }, task)
    }

    /// Totals of the groups committed so far.
    pub fn stats(&self) -> GroupStats {
        let c = &self.counters;
        GroupStats {
            commits: c.commits.load(Ordering::Relaxed),
            commands: c.commands.load(Ordering::Relaxed),
            episodes: c.episodes.load(Ordering::Relaxed),
            steps: c.steps.load(Ordering::Relaxed),
        }
    }

    /// Sends a command, refusing at once when the queue is full.
    async fn try_request<T>(
        &self,
        make: impl FnOnce(Reply<T>) -> Command,
    ) -> Result<T, WriteError> {
        let (reply, answer) = oneshot::channel();
        self.tx.try_send(make(reply)).map_err(|e| match e {
            mpsc::error::TrySendError::Full(_) => WriteError::Busy,
            mpsc::error::TrySendError::Closed(_) => WriteError::Closed,
        })?;
        answer.await.unwrap_or(Err(WriteError::Closed))
    }

    /// Sends a command, waiting for room in the queue (back-pressure for streams and the trainer).
    async fn request<T>(&self, make: impl FnOnce(Reply<T>) -> Command) -> Result<T, WriteError> {
        let (reply, answer) = oneshot::channel();
        self.tx
            .send(make(reply))
            .await
            .map_err(|_| WriteError::Closed)?;
        answer.await.unwrap_or(Err(WriteError::Closed))
    }

    /// Inserts a run.
    pub async fn create_run(&self, run: runs::NewRun) -> Result<(), WriteError> {
        self.try_request(|r| Change::CreateRun(Box::new(run), r).into())
            .await
    }

    /// Stores uploaded episodes (all or none).
    pub async fn store_episodes(
        &self,
        run_id: String,
        episodes: Vec<NewEpisode>,
    ) -> Result<Vec<EpisodeStatus>, WriteError> {
        self.try_request(|r| Change::StoreEpisodes(run_id, episodes, r).into())
            .await
    }

    /// Opens a streamed episode; answers its committed step count.
    pub async fn begin(
        &self,
        run_id: String,
        agent: String,
        episode_id: String,
        begun: Begun,
    ) -> Result<u32, WriteError> {
        self.request(|reply| {
            Change::Begin {
                run_id,
                agent,
                episode_id,
                begun,
                reply,
            }
            .into()
        })
        .await
    }

    /// Queues a command (waiting for room) and returns its answer-to-come, so a stream can
    /// keep sending while earlier commands commit; commands run in the order submitted.
    pub async fn submit<T>(
        &self,
        make: impl FnOnce(Reply<T>) -> Command,
    ) -> Result<Pending<T>, WriteError> {
        let (reply, answer) = oneshot::channel();
        self.tx
            .send(make(reply))
            .await
            .map_err(|_| WriteError::Closed)?;
        Ok(answer)
    }

    /// Closes a streamed episode.
    pub async fn end(&self, end: EndWrite) -> Result<EpisodeStatus, WriteError> {
        self.request(|r| Change::End(end, r).into()).await
    }

    /// Records an iteration and publishes its policy.
    pub async fn publish(&self, p: Publication) -> Result<MetricEntry, WriteError> {
        self.request(|r| Change::Publish(Box::new(p), r).into())
            .await
    }

    /// Sets a run's trainer state.
    pub async fn trainer_state(
        &self,
        run_id: &str,
        state: &'static str,
        detail: Option<String>,
    ) -> Result<(), WriteError> {
        let run_id = run_id.to_string();
        self.request(|r| Change::TrainerState(run_id, state, detail, r).into())
            .await
    }

    /// Changes a run's deployment (see [`Change::Deploy`]).
    pub async fn deploy(
        &self,
        run_id: String,
        expected: Option<Stored>,
        action: Action,
    ) -> Result<Option<DeploymentEvent>, WriteError> {
        self.request(|reply| {
            Change::Deploy {
                run_id,
                expected,
                action,
                reply,
            }
            .into()
        })
        .await
    }

    /// The agent's slot in the run, given now if it has none.
    pub async fn agent_slot(&self, run_id: String, agent: String) -> Result<u32, WriteError> {
        self.try_request(|r| Change::AgentSlot(run_id, agent, r).into())
            .await
    }

    /// Replaces a run's agent-token digest; false if the run does not exist.
    pub async fn set_token(&self, run_id: String, digest: [u8; 32]) -> Result<bool, WriteError> {
        self.try_request(|r| Change::SetToken(run_id, digest, r).into())
            .await
    }
}

/// The writer's injected faults (see [`crate::settings::Failpoints`]).
#[derive(Clone, Copy, Debug, Default)]
pub struct WriterFaults {
    /// Answer before the commit, and delay the commit.
    pub ack_before_commit: bool,
    /// Hold each group this long before its transaction.
    pub stall: Option<Duration>,
}

impl From<crate::settings::Failpoints> for WriterFaults {
    fn from(f: crate::settings::Failpoints) -> Self {
        Self {
            ack_before_commit: f.ack_before_commit,
            stall: f.writer_stall,
        }
    }
}

/// What the writer's tests share.
#[cfg(test)]
pub(crate) mod test_support {
    use qbatch_core::presets;
    use tokio_util::sync::CancellationToken;

    use super::{Hub, Writer, WriterFaults};
    use crate::db::runs::NewRun;

    /// A writer over a fresh database at `path` with the rotation run `run`, whose groups each
    /// wait 300 ms before their transaction, so everything queued meanwhile joins one group.
    pub async fn stalled_writer_with_run(
        path: &std::path::Path,
    ) -> (Writer, CancellationToken, tokio::task::JoinHandle<()>) {
        let store = crate::db::open(path, None).await.unwrap();
        let stop = CancellationToken::new();
        let faults = WriterFaults {
            stall: Some(std::time::Duration::from_millis(300)),
            ..WriterFaults::default()
        };
        let (w, task) =
            Writer::start_with_faults(store.writer, 64, Hub::new(), stop.clone(), faults);
        w.create_run(NewRun {
            id: "run".into(),
            name: "r".into(),
            spec: presets::rotate(),
            seed: 1,
            token_digest: [0; 32],
            deployment: Default::default(),
        })
        .await
        .unwrap();
        (w, stop, task)
    }
}
