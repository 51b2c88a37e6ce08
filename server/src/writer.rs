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

use crate::db::{self, episodes, metrics, policies, runs};
use crate::error::ApiError;
use crate::hub::{Hub, ServerEvent};
use crate::ingest::{self, NewEpisode};
use crate::wire::{EpisodeStatus, MetricEntry, MetricEvent, PolicyEvent};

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
    /// Insert a run.
    CreateRun(runs::NewRun, Reply<()>),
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
        /// The version choosing the actions.
        policy_version: Option<u64>,
        /// The answer.
        reply: Reply<u32>,
    },
    /// Append a streamed step.
    Step(StepWrite, Reply<StepOutcome>),
    /// Close a streamed episode into a stored one.
    End(EndWrite, Reply<EpisodeStatus>),
    /// Record an iteration and publish its policy.
    Publish(Box<Publication>, Reply<MetricEntry>),
    /// Set a run's trainer state.
    TrainerState(String, &'static str, Option<String>, Reply<()>),
    /// Replace a run's agent-token digest.
    SetToken(String, [u8; 32], Reply<bool>),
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
            Command::StoreEpisodes(_, eps, _) => g.episodes += eps.len() as u64,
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
        let task = tokio::spawn(run(conn, rx, hub, stop, faults, counters.clone()));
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
        self.try_request(|r| Command::CreateRun(run, r)).await
    }

    /// Stores uploaded episodes (all or none).
    pub async fn store_episodes(
        &self,
        run_id: String,
        episodes: Vec<NewEpisode>,
    ) -> Result<Vec<EpisodeStatus>, WriteError> {
        self.try_request(|r| Command::StoreEpisodes(run_id, episodes, r))
            .await
    }

    /// Opens a streamed episode; answers its committed step count.
    pub async fn begin(
        &self,
        run_id: String,
        agent: String,
        episode_id: String,
        policy_version: Option<u64>,
    ) -> Result<u32, WriteError> {
        self.request(|reply| Command::Begin {
            run_id,
            agent,
            episode_id,
            policy_version,
            reply,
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
        self.request(|r| Command::End(end, r)).await
    }

    /// Records an iteration and publishes its policy.
    pub async fn publish(&self, p: Publication) -> Result<MetricEntry, WriteError> {
        self.request(|r| Command::Publish(Box::new(p), r)).await
    }

    /// Sets a run's trainer state.
    pub async fn trainer_state(
        &self,
        run_id: &str,
        state: &'static str,
        detail: Option<String>,
    ) -> Result<(), WriteError> {
        let run_id = run_id.to_string();
        self.request(|r| Command::TrainerState(run_id, state, detail, r))
            .await
    }

    /// Replaces a run's agent-token digest; false if the run does not exist.
    pub async fn set_token(&self, run_id: String, digest: [u8; 32]) -> Result<bool, WriteError> {
        self.try_request(|r| Command::SetToken(run_id, digest, r))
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

/// Something to do once the transaction is committed.
enum Effect {
    RunChanged(String),
    WakeTrainer(String),
    Event(ServerEvent),
}

/// An answer waiting for the commit: given the commit's failure, if any, it sends.
type Finisher = Box<dyn FnOnce(Option<WriteError>) + Send>;

fn finisher<T: Send + 'static>(reply: Reply<T>, result: Result<T, WriteError>) -> Finisher {
    Box::new(move |commit_failure| {
        let _ = reply.send(match commit_failure {
            Some(e) => Err(e),
            None => result,
        });
    })
}

async fn exec(conn: &mut SqliteConnection, sql: &str) -> anyhow::Result<()> {
    sqlx::query(sql).execute(conn).await?;
    Ok(())
}

async fn run(
    mut conn: SqliteConnection,
    mut rx: mpsc::Receiver<Command>,
    hub: Hub,
    stop: CancellationToken,
    faults: WriterFaults,
    counters: Arc<Counters>,
) {
    let early_ack = faults.ack_before_commit;
    if early_ack {
        tracing::warn!("failpoint ack-before-commit is active: acknowledgements are NOT durable");
    }
    let mut closing = false;
    loop {
        let next = tokio::select! {
            c = rx.recv() => c,
            _ = stop.cancelled(), if !closing => {
                // Refuse new commands; what is queued is still received, committed and answered.
                rx.close();
                closing = true;
                continue;
            }
        };
        let Some(first) = next else { break };
        if let Some(stall) = faults.stall {
            tokio::time::sleep(stall).await;
        }
        let mut group = vec![first];
        while group.len() < MAX_GROUP {
            match rx.try_recv() {
                Ok(c) => group.push(c),
                Err(_) => break,
            }
        }
        let carried = group_stats(&group);
        let mut finishers: Vec<Finisher> = Vec::with_capacity(group.len());
        let mut effects = Vec::new();
        if let Err(e) = exec(&mut conn, "BEGIN IMMEDIATE").await {
            let err = WriteError::from_db(&e);
            tracing::error!(error = %e, "cannot begin a write transaction");
            for cmd in group {
                fail(cmd, err.clone());
            }
            continue;
        }
        // SQLite rolls the whole transaction back on SQLITE_FULL: the rest of the group is
        // refused the same way, and the failed commit below is reported as a full store.
        let mut full = false;
        for cmd in group {
            if full {
                fail(cmd, WriteError::StorageFull);
                continue;
            }
            let (fin, err, fx) = apply_in_savepoint(&mut conn, cmd).await;
            finishers.push(fin);
            match err {
                None => effects.extend(fx),
                Some(WriteError::StorageFull) => full = true,
                Some(_) => {}
            }
        }
        if early_ack {
            for f in finishers.drain(..) {
                f(None);
            }
            tokio::time::sleep(Duration::from_millis(250)).await;
        }
        match exec(&mut conn, "COMMIT").await {
            Ok(()) => {
                counters.add(&carried);
                for f in finishers {
                    f(None);
                }
                for fx in effects {
                    match fx {
                        Effect::RunChanged(id) => hub.run_changed(&id),
                        Effect::WakeTrainer(id) => hub.wake_trainer(&id),
                        Effect::Event(ev) => hub.send(ev),
                    }
                }
            }
            Err(e) => {
                let err = if full {
                    WriteError::StorageFull
                } else {
                    WriteError::from_db(&e)
                };
                tracing::error!(error = %e, "commit failed; nothing in this group is acknowledged");
                let _ = exec(&mut conn, "ROLLBACK").await;
                for f in finishers {
                    f(Some(err.clone()));
                }
            }
        }
    }
    db::close(conn).await;
    tracing::debug!("writer stopped");
}

fn fail(cmd: Command, e: WriteError) {
    match cmd {
        Command::CreateRun(_, r) => drop(r.send(Err(e))),
        Command::StoreEpisodes(_, _, r) => drop(r.send(Err(e))),
        Command::Begin { reply, .. } => drop(reply.send(Err(e))),
        Command::Step(_, r) => drop(r.send(Err(e))),
        Command::End(_, r) => drop(r.send(Err(e))),
        Command::Publish(_, r) => drop(r.send(Err(e))),
        Command::TrainerState(_, _, _, r) => drop(r.send(Err(e))),
        Command::SetToken(_, _, r) => drop(r.send(Err(e))),
    }
}

/// Runs one command in a savepoint, rolled back if the command fails; returns its answer to
/// come, its error if it failed, and what to do after the commit.
async fn apply_in_savepoint(
    conn: &mut SqliteConnection,
    cmd: Command,
) -> (Finisher, Option<WriteError>, Vec<Effect>) {
    if let Err(e) = exec(conn, "SAVEPOINT command").await {
        let err = WriteError::from_db(&e);
        let answer = err.clone();
        let fin: Finisher = Box::new(move |_| fail(cmd, answer));
        return (fin, Some(err), Vec::new());
    }
    let mut fx = Vec::new();
    let (err, fin) = match cmd {
        Command::CreateRun(run, r) => {
            let res = runs::insert(&mut *conn, &run)
                .await
                .map_err(|e| WriteError::from_db(&e));
            fx.push(Effect::RunChanged(run.id.clone()));
            (res.as_ref().err().cloned(), finisher(r, res))
        }
        Command::StoreEpisodes(run_id, eps, r) => {
            let res = store_episodes(conn, &run_id, eps).await;
            if res
                .as_ref()
                .is_ok_and(|s| s.iter().any(|e| e.status == "stored"))
            {
                fx.push(Effect::RunChanged(run_id.clone()));
                fx.push(Effect::WakeTrainer(run_id));
            }
            (res.as_ref().err().cloned(), finisher(r, res))
        }
        Command::Begin {
            run_id,
            agent,
            episode_id,
            policy_version,
            reply,
        } => {
            let res = begin(conn, &run_id, &agent, &episode_id, policy_version).await;
            (res.as_ref().err().cloned(), finisher(reply, res))
        }
        Command::Step(step, r) => {
            let res = append_step(conn, &step).await;
            (res.as_ref().err().cloned(), finisher(r, res))
        }
        Command::End(end, r) => {
            let res = end_episode(conn, &end).await;
            if res.as_ref().is_ok_and(|s| s.status == "stored") {
                fx.push(Effect::RunChanged(end.run_id.clone()));
                fx.push(Effect::WakeTrainer(end.run_id.clone()));
            }
            (res.as_ref().err().cloned(), finisher(r, res))
        }
        Command::Publish(p, r) => {
            let res = publish(conn, &p).await;
            if let Ok(metric) = &res {
                fx.push(Effect::RunChanged(p.run_id.clone()));
                fx.push(Effect::Event(ServerEvent::Metric(Box::new(MetricEvent {
                    run_id: p.run_id.clone(),
                    metric: metric.clone(),
                }))));
                if let (Some((hash, _)), Some(version)) = (&p.policy, p.metric.policy_version) {
                    fx.push(Effect::Event(ServerEvent::Policy(PolicyEvent {
                        run_id: p.run_id.clone(),
                        version,
                        content_hash: hash.clone(),
                    })));
                }
            }
            (res.as_ref().err().cloned(), finisher(r, res))
        }
        Command::TrainerState(run_id, state, detail, r) => {
            let res = runs::set_trainer_state(&mut *conn, &run_id, state, detail.as_deref())
                .await
                .map_err(|e| WriteError::from_db(&e));
            fx.push(Effect::RunChanged(run_id));
            (res.as_ref().err().cloned(), finisher(r, res))
        }
        Command::SetToken(run_id, digest, r) => {
            let res = runs::set_token_digest(&mut *conn, &run_id, &digest)
                .await
                .map_err(|e| WriteError::from_db(&e));
            (res.as_ref().err().cloned(), finisher(r, res))
        }
    };
    let end = if err.is_none() {
        exec(conn, "RELEASE command").await
    } else {
        match exec(conn, "ROLLBACK TO command").await {
            Ok(()) => exec(conn, "RELEASE command").await,
            Err(e) => Err(e),
        }
    };
    if let Err(e) = end {
        // The transaction is broken; the commit will fail and answer everyone with an error.
        tracing::error!(error = %e, "savepoint failed");
    }
    (fin, err, fx)
}

fn db_err(e: anyhow::Error) -> WriteError {
    WriteError::from_db(&e)
}

async fn episode_count(conn: &mut SqliteConnection, run_id: &str) -> Result<u64, WriteError> {
    let n: Option<i64> = sqlx::query_scalar("SELECT episode_count FROM runs WHERE id = ?")
        .bind(run_id)
        .fetch_optional(&mut *conn)
        .await
        .map_err(|e| db_err(e.into()))?;
    n.map(|n| n as u64).ok_or(WriteError::UnknownRun)
}

async fn check_version(
    conn: &mut SqliteConnection,
    run_id: &str,
    version: Option<u64>,
    field: &str,
) -> Result<(), WriteError> {
    let Some(v) = version else { return Ok(()) };
    let latest = policies::latest_version(&mut *conn, run_id)
        .await
        .map_err(db_err)?;
    if v == 0 || latest.is_none_or(|l| v > l) {
        return Err(WriteError::invalid(
            "invalid_episode",
            field,
            format!(
                "{field}: no policy version {v} in this run (newest: {})",
                latest.map_or("none".into(), |l| l.to_string())
            ),
        ));
    }
    Ok(())
}

async fn store_episodes(
    conn: &mut SqliteConnection,
    run_id: &str,
    eps: Vec<NewEpisode>,
) -> Result<Vec<EpisodeStatus>, WriteError> {
    let mut next = episode_count(conn, run_id).await?;
    let mut statuses = Vec::with_capacity(eps.len());
    let (mut stored, mut transitions) = (0u64, 0u64);
    for (i, ep) in eps.iter().enumerate() {
        let field = format!("episodes[{i}].id");
        if let Some(known) = episodes::find(&mut *conn, &ep.id).await.map_err(db_err)? {
            if known.run_id != run_id {
                return Err(WriteError::conflict(
                    field.clone(),
                    format!("{field}: episode {} is stored in another run", ep.id),
                ));
            }
            if known.digest != ep.digest {
                return Err(WriteError::conflict(
                    field.clone(),
                    format!(
                        "{field}: episode {} is stored with different content",
                        ep.id
                    ),
                ));
            }
            statuses.push(EpisodeStatus {
                id: ep.id.clone(),
                status: "duplicate".into(),
                index: known.index,
            });
            continue;
        }
        if episodes::open_find(&mut *conn, &ep.id)
            .await
            .map_err(db_err)?
            .is_some()
        {
            return Err(WriteError::conflict(
                field.clone(),
                format!(
                    "{field}: episode {} is being streamed over the WebSocket",
                    ep.id
                ),
            ));
        }
        check_version(
            conn,
            run_id,
            ep.policy_version,
            &format!("episodes[{i}].policy_version"),
        )
        .await?;
        episodes::insert(&mut *conn, run_id, next, ep)
            .await
            .map_err(db_err)?;
        statuses.push(EpisodeStatus {
            id: ep.id.clone(),
            status: "stored".into(),
            index: next,
        });
        next += 1;
        stored += 1;
        transitions += ep.episode.len() as u64;
    }
    if stored > 0 {
        runs::add_counts(&mut *conn, run_id, stored, transitions)
            .await
            .map_err(db_err)?;
    }
    Ok(statuses)
}

async fn begin(
    conn: &mut SqliteConnection,
    run_id: &str,
    agent: &str,
    episode_id: &str,
    policy_version: Option<u64>,
) -> Result<u32, WriteError> {
    episode_count(conn, run_id).await?;
    if let Some(known) = episodes::find(&mut *conn, episode_id)
        .await
        .map_err(db_err)?
    {
        if known.run_id != run_id {
            return Err(WriteError::conflict(
                "episode",
                "the episode is stored in another run",
            ));
        }
        return Ok(known.steps as u32);
    }
    if let Some(open) = episodes::open_find(&mut *conn, episode_id)
        .await
        .map_err(db_err)?
    {
        if open.run_id != run_id {
            return Err(WriteError::conflict(
                "episode",
                "the episode is open in another run",
            ));
        }
        if open.policy_version != policy_version {
            return Err(WriteError::conflict(
                "policy_version",
                "the episode was begun with another policy version",
            ));
        }
        return episodes::open_step_count(&mut *conn, episode_id)
            .await
            .map_err(db_err);
    }
    check_version(conn, run_id, policy_version, "policy_version").await?;
    episodes::open_insert(&mut *conn, episode_id, run_id, agent, policy_version)
        .await
        .map_err(db_err)?;
    Ok(0)
}

async fn append_step(
    conn: &mut SqliteConnection,
    s: &StepWrite,
) -> Result<StepOutcome, WriteError> {
    if let Some(known) = episodes::find(&mut *conn, &s.episode_id)
        .await
        .map_err(db_err)?
    {
        if known.run_id != s.run_id {
            return Err(WriteError::conflict(
                "episode",
                "the episode is stored in another run",
            ));
        }
        return Ok(StepOutcome::EpisodeStored);
    }
    let Some(open) = episodes::open_find(&mut *conn, &s.episode_id)
        .await
        .map_err(db_err)?
    else {
        return Err(WriteError::invalid(
            "invalid_message",
            "episode",
            "episode: not open; send begin first",
        ));
    };
    if open.run_id != s.run_id {
        return Err(WriteError::conflict(
            "episode",
            "the episode is open in another run",
        ));
    }
    let committed = episodes::open_step_count(&mut *conn, &s.episode_id)
        .await
        .map_err(db_err)?;
    if s.index < committed {
        let existing = episodes::open_step(&mut *conn, &s.episode_id, s.index)
            .await
            .map_err(db_err)?;
        let same = existing.is_some_and(|(state, action, cost)| {
            state == s.state && action == s.action && cost.to_bits() == s.cost.to_bits()
        });
        return if same {
            Ok(StepOutcome::Duplicate)
        } else {
            Err(WriteError::conflict(
                "index",
                format!(
                    "index: step {} is committed with different content",
                    s.index
                ),
            ))
        };
    }
    if s.index > committed {
        return Err(WriteError::invalid(
            "invalid_message",
            "index",
            format!(
                "index: step {} would leave a gap; {committed} steps are committed",
                s.index
            ),
        ));
    }
    episodes::open_step_insert(
        &mut *conn,
        &s.episode_id,
        s.index,
        &s.state,
        s.action,
        s.cost,
    )
    .await
    .map_err(db_err)?;
    Ok(StepOutcome::Stored)
}

async fn end_episode(
    conn: &mut SqliteConnection,
    e: &EndWrite,
) -> Result<EpisodeStatus, WriteError> {
    if let Some(known) = episodes::find(&mut *conn, &e.episode_id)
        .await
        .map_err(db_err)?
    {
        if known.run_id != e.run_id {
            return Err(WriteError::conflict(
                "episode",
                "the episode is stored in another run",
            ));
        }
        return Ok(EpisodeStatus {
            id: e.episode_id.clone(),
            status: "duplicate".into(),
            index: known.index,
        });
    }
    let Some(open) = episodes::open_find(&mut *conn, &e.episode_id)
        .await
        .map_err(db_err)?
    else {
        return Err(WriteError::invalid(
            "invalid_message",
            "episode",
            "episode: not open; send begin first",
        ));
    };
    if open.run_id != e.run_id {
        return Err(WriteError::conflict(
            "episode",
            "the episode is open in another run",
        ));
    }
    let steps = episodes::open_steps(&mut *conn, &e.episode_id)
        .await
        .map_err(db_err)?;
    let mut states = Vec::with_capacity((steps.len() + 1) * e.spec.state_dim());
    let mut actions = Vec::with_capacity(steps.len());
    let mut costs = Vec::with_capacity(steps.len());
    for (state, action, cost) in steps {
        states.extend(state);
        actions.push(action);
        costs.push(cost);
    }
    states.extend(&e.final_state);
    let episode = qbatch_core::Episode::from_flat(&e.spec, states, actions, costs, e.terminal)
        .map_err(|err| {
            WriteError::invalid("invalid_episode", err.field.clone(), err.to_string())
        })?;
    let new = ingest::assemble(
        e.episode_id.clone(),
        episode,
        open.policy_version,
        e.success,
        e.trace.clone(),
        "",
    )
    .map_err(|err| {
        let body = err.body();
        WriteError::Invalid {
            code: "invalid_episode",
            field: body.field,
            detail: body.detail,
        }
    })?;
    let index = episode_count(conn, &e.run_id).await?;
    episodes::insert(&mut *conn, &e.run_id, index, &new)
        .await
        .map_err(db_err)?;
    episodes::open_delete(conn, &e.episode_id)
        .await
        .map_err(db_err)?;
    runs::add_counts(&mut *conn, &e.run_id, 1, new.episode.len() as u64)
        .await
        .map_err(db_err)?;
    Ok(EpisodeStatus {
        id: e.episode_id.clone(),
        status: "stored".into(),
        index,
    })
}

async fn publish(conn: &mut SqliteConnection, p: &Publication) -> Result<MetricEntry, WriteError> {
    let done = metrics::count(&mut *conn, &p.run_id)
        .await
        .map_err(db_err)?;
    if p.metric.iteration != done + 1 {
        return Err(WriteError::Failed(format!(
            "iteration {} recorded after {done}",
            p.metric.iteration
        )));
    }
    if let Some((hash, document)) = &p.policy {
        let latest = policies::latest_version(&mut *conn, &p.run_id)
            .await
            .map_err(db_err)?
            .unwrap_or(0);
        let version = p.metric.policy_version.unwrap_or(0);
        if version != latest + 1 {
            return Err(WriteError::Failed(format!(
                "policy version {version} published after {latest}"
            )));
        }
        policies::insert(
            &mut *conn,
            &p.run_id,
            version,
            hash,
            document,
            p.metric.iteration,
        )
        .await
        .map_err(db_err)?;
    }
    let time = metrics::insert(&mut *conn, &p.run_id, &p.metric)
        .await
        .map_err(db_err)?;
    runs::set_trained_episodes(&mut *conn, &p.run_id, p.trained_episodes)
        .await
        .map_err(db_err)?;
    runs::set_trainer_state(
        &mut *conn,
        &p.run_id,
        p.trainer_state,
        p.trainer_detail.as_deref(),
    )
    .await
    .map_err(db_err)?;
    Ok(MetricEntry {
        time,
        ..p.metric.clone()
    })
}
