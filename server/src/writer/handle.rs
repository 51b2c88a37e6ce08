//! [`Writer`]: the handlers' side of the writer, one method per command.

use std::sync::Arc;

use crate::db::WriteConnection;
use tokio::sync::{mpsc, oneshot};
use tokio_util::sync::CancellationToken;

use super::command::{
    AgentKey, Command, EndWrite, EpisodeKey, Lease, LeaseKey, Origin, Pending, Publication, Reply,
    Seen, Sighting, StepOutcome, StepWrite, UploadWrite,
};
use super::error::WriteError;
use super::faults::WriterFaults;
use super::stats::{Counters, GroupStats};
use super::task;
use crate::db::episodes::Begun;
use crate::db::runs::{NewRun, TrainerState};
use crate::deployment::transition::Action;
use crate::domain::{NewEpisode, Stored};
use crate::hub::Hub;
use crate::telemetry::Telemetry;
use qbatch_core::wire::{AgentName, DeploymentEvent, EpisodeId, EpisodeStatus, MetricEntry, RunId};

/// The handlers' side of the writer.
///
/// Requests either refuse at once when the queue is full ([`WriteError::Busy`]: uploads and
/// admin changes, answered `503`), or wait for room (back-pressure: streams and the trainer).
/// The streamed-episode methods only queue, returning the answer to come, so a stream keeps
/// sending while earlier commands commit; commands run in the order queued.
#[derive(Clone)]
pub struct Writer {
    tx: mpsc::Sender<Command>,
    counters: Arc<Counters>,
}

impl Writer {
    /// Starts the writer task over `conn`. It ends when `stop` is cancelled (or every handle
    /// is dropped), after committing and answering what was already queued; later commands
    /// are refused with [`WriteError::Closed`].
    pub fn start(
        conn: WriteConnection,
        queue: usize,
        hub: Hub,
        stop: CancellationToken,
        ack_before_commit: bool,
    ) -> (Self, tokio::task::JoinHandle<()>) {
        let faults = WriterFaults {
            ack_before_commit,
            stall: None,
        };
        Self::start_with_faults(conn, queue, hub, stop, faults, Telemetry::new("writer"))
    }

    /// [`Writer::start`] with injected faults (test builds with the `failpoints` feature),
    /// reporting each group's acknowledgement latency and outcome to `telemetry`.
    pub fn start_with_faults(
        conn: WriteConnection,
        queue: usize,
        hub: Hub,
        stop: CancellationToken,
        faults: WriterFaults,
        telemetry: Telemetry,
    ) -> (Self, tokio::task::JoinHandle<()>) {
        let (tx, rx) = mpsc::channel(queue.max(1));
        let counters = Arc::new(Counters::default());
        // Its own thread and runtime: every statement is an await on SQLite's worker thread,
        // and on the shared runtime each wake-up queued behind hundreds of socket tasks (a
        // group of 60 streamed steps took 57 ms to apply under 200 streaming agents).
        let run = task::run(conn, rx, hub, stop, faults, counters.clone(), telemetry);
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
        self.counters.read()
    }

    /// Commands waiting in the queue, and the queue's capacity.
    pub fn queued(&self) -> (usize, usize) {
        let capacity = self.tx.max_capacity();
        (capacity - self.tx.capacity(), capacity)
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
        Pending(answer).await
    }

    /// Queues a command, waiting for room, and returns its answer to come.
    async fn queue<T>(
        &self,
        make: impl FnOnce(Reply<T>) -> Command,
    ) -> Result<Pending<T>, WriteError> {
        let (reply, answer) = oneshot::channel();
        self.tx
            .send(make(reply))
            .await
            .map_err(|_| WriteError::Closed)?;
        Ok(Pending(answer))
    }

    /// Sends a command, waiting for room, and waits for its answer.
    async fn request<T>(&self, make: impl FnOnce(Reply<T>) -> Command) -> Result<T, WriteError> {
        self.queue(make).await?.await
    }

    /// Inserts a run.
    pub async fn create_run(&self, run: NewRun) -> Result<(), WriteError> {
        self.try_request(|r| Command::CreateRun(Box::new(run), r))
            .await
    }

    /// Stores uploaded episodes (all or none).
    pub async fn store_episodes(
        &self,
        run_id: RunId,
        episodes: Vec<NewEpisode>,
    ) -> Result<Vec<EpisodeStatus>, WriteError> {
        let upload = UploadWrite {
            run_id,
            episodes,
            origin: Origin::Upload,
        };
        self.try_request(|r| Command::StoreEpisodes(upload, r))
            .await
    }

    /// Stores imported episodes (all or none), the first from line `first_line`, which names
    /// them in a refusal. Unlike an upload it waits for room in the queue: an import is one
    /// long request that should slow down, not fail, when the writer is busy.
    pub async fn import_episodes(
        &self,
        run_id: RunId,
        episodes: Vec<NewEpisode>,
        first_line: u64,
    ) -> Result<Vec<EpisodeStatus>, WriteError> {
        let upload = UploadWrite {
            run_id,
            episodes,
            origin: Origin::Import { first: first_line },
        };
        self.request(|r| Command::StoreEpisodes(upload, r)).await
    }

    /// Queues the opening of a streamed episode; its answer is the committed step count.
    pub async fn begin(
        &self,
        run_id: RunId,
        agent: AgentName,
        episode_id: EpisodeId,
        begun: Begun,
    ) -> Result<Pending<u32>, WriteError> {
        self.queue(|reply| Command::Begin {
            run_id,
            agent,
            episode_id,
            begun,
            reply,
        })
        .await
    }

    /// Queues a streamed step.
    pub async fn step(&self, step: StepWrite) -> Result<Pending<StepOutcome>, WriteError> {
        self.queue(|r| Command::Step(step, r)).await
    }

    /// Queues the end of a streamed episode; its answer is the stored episode's status.
    pub async fn end(&self, end: EndWrite) -> Result<Pending<EpisodeStatus>, WriteError> {
        self.queue(|r| Command::End(end, r)).await
    }

    /// Queues dropping a streamed episode of the run that will never end.
    pub async fn abandon(
        &self,
        run_id: RunId,
        episode_id: EpisodeId,
    ) -> Result<Pending<()>, WriteError> {
        let key = EpisodeKey {
            run: run_id,
            episode: episode_id,
        };
        self.queue(|r| Command::Abandon(key, r)).await
    }

    /// Records an iteration and publishes its policy.
    pub async fn publish(&self, p: Publication) -> Result<MetricEntry, WriteError> {
        self.request(|r| Command::Publish(Box::new(p), r)).await
    }

    /// Claims or renews a run's trainer lease; answers whether it is held.
    pub async fn claim_lease(&self, run_id: &RunId, lease: Lease) -> Result<bool, WriteError> {
        let run_id = run_id.clone();
        self.request(|reply| Command::ClaimLease {
            run_id,
            lease,
            reply,
        })
        .await
    }

    /// Gives a run's trainer lease up, if `holder` has it.
    pub async fn release_lease(&self, run_id: &RunId, holder: &str) -> Result<(), WriteError> {
        let key = LeaseKey {
            run: run_id.clone(),
            holder: holder.to_string(),
        };
        self.request(|r| Command::ReleaseLease(key, r)).await
    }

    /// Forgets what the writer keeps of these open episodes, so that it reads them again.
    pub async fn forget(&self, episode_ids: Vec<EpisodeId>) -> Result<(), WriteError> {
        self.request(|r| Command::Forget(episode_ids, r)).await
    }

    /// Sets a run's trainer state.
    pub async fn trainer_state(
        &self,
        run_id: &RunId,
        state: TrainerState,
        detail: Option<String>,
    ) -> Result<(), WriteError> {
        let run_id = run_id.clone();
        self.request(|reply| Command::TrainerState {
            run_id,
            state,
            detail,
            reply,
        })
        .await
    }

    /// Changes a run's deployment; answers the event, or `None` when `expected` is given and
    /// the stored state is no longer that one.
    pub async fn deploy(
        &self,
        run_id: RunId,
        expected: Option<Stored>,
        action: Action,
    ) -> Result<Option<DeploymentEvent>, WriteError> {
        self.request(|reply| Command::Deploy {
            run_id,
            expected,
            action,
            reply,
        })
        .await
    }

    /// The agent's slot in the run, given now if it has none.
    pub async fn agent_slot(&self, run_id: RunId, agent: AgentName) -> Result<u32, WriteError> {
        let key = AgentKey { run: run_id, agent };
        self.try_request(|r| Command::AgentSlot(key, r)).await
    }

    /// Records that an agent was seen (its hello, an assignment query), giving it a slot if it
    /// has none; answers its slot, the run's deployment and the assignment asked for.
    pub async fn agent_seen(&self, sighting: Sighting) -> Result<Seen, WriteError> {
        self.try_request(|r| Command::AgentSeen(sighting, r)).await
    }

    /// Replaces a run's agent-token digest; false if the run does not exist.
    pub async fn set_token(&self, run_id: RunId, digest: [u8; 32]) -> Result<bool, WriteError> {
        self.try_request(|reply| Command::SetToken {
            run_id,
            digest,
            reply,
        })
        .await
    }
}
