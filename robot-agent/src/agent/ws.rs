//! One WebSocket session with the server: stream the running episode's steps as they are
//! recorded, send the outbox's episodes, delete each once it is acknowledged, pass policy
//! announcements and the run's deployment on.
//!
//! The session is generic over a `Sink` and a `Stream` of WebSocket messages so it is tested
//! with in-memory channels. While an episode runs, the control loop's [`LiveEvent`]s become its
//! `begin` and its steps, sent as they arrive. Episodes are sent from the outbox oldest first,
//! several in flight at once; each is `begin`, its steps from the server's committed step
//! count (from `welcome`, read from the server's database, so a resume after a reconnect or a
//! server restart is exact), then `end`; an episode already streamed live on this connection
//! sends only the steps the stream did not carry, then `end`. The live events are taken before
//! each look at the outbox, so an episode's live `begin` never follows its outbox entry. Steps
//! of an episode begun before this connection (or one the server already has open) are not
//! streamed: the outbox resumes it from the committed count once it is finished.
//!
//! The server acknowledges cumulatively by sequence number after it committed; an episode is
//! deleted from the outbox when its `end` is acknowledged, unless one of its messages was
//! refused as invalid (then it moves to `rejected/`, at that ack or when its `end` is
//! refused). A transient refusal (overload, full disk) ends the session, and the uplink
//! reconnects after a backoff.

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use futures::{Sink, SinkExt, Stream, StreamExt};
use tokio::sync::{mpsc, watch};
use tokio_tungstenite::tungstenite::Message;
use tokio_util::sync::CancellationToken;
use uuid::Uuid;

use super::deployment::KnownDeployment;
use super::live::{LiveEvent, LiveReceiver};
use super::outbox::{Entry, Outbox};
use super::stats::AgentStats;
use qbatch_core::wire::{
    AgentMessage, AgentName, PolicyRef, ServerMessage, WS_PROTOCOL, is_transient,
};

/// How long the server may take to answer `hello`.
pub const WELCOME_TIMEOUT: Duration = Duration::from_secs(10);

/// What a session shares with the rest of the agent.
#[derive(Clone)]
pub struct SessionContext {
    /// The outbox to send from.
    pub outbox: Arc<Outbox>,
    /// This agent's stable name.
    pub agent: String,
    /// Whether its robot has a baseline controller (said in `hello`).
    pub has_baseline: bool,
    /// Counters.
    pub stats: Arc<AgentStats>,
    /// Where announced policy versions go.
    pub announcements: mpsc::Sender<PolicyRef>,
    /// Where the pushed deployment (with the agent's slot) goes.
    pub deployments: mpsc::Sender<KnownDeployment>,
    /// Changes whenever an episode is added to the outbox.
    pub recorded: watch::Receiver<u64>,
    /// Most episodes sent and not yet acknowledged.
    pub window: usize,
    /// Episodes this process began streaming live, until their end is answered: open on the
    /// server, they are not abandoned although their outbox entry may not exist yet.
    pub begun_live: Arc<Mutex<HashSet<Uuid>>>,
}

/// Why a session ended.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    /// The connection closed or failed.
    #[error("the connection closed: {0}")]
    Disconnected(String),
    /// The server asked to retry later (load, storage) or did not answer in time.
    #[error("the server is unavailable: {0}")]
    Unavailable(String),
    /// The server does not speak this protocol or refused the session.
    #[error("the server refused the session: {0}")]
    Refused(String),
    /// The outbox could not be read or changed.
    #[error("outbox: {0}")]
    Outbox(#[from] std::io::Error),
}

/// An outbox episode whose `end` was sent and not yet answered.
struct InFlight {
    entry: Entry,
    end_seq: u64,
    refused: Option<String>,
}

/// An episode streamed live on this connection whose outbox entry is not sent yet.
#[derive(Default)]
struct Live {
    /// Steps sent: the next index.
    steps: u32,
    /// The first refusal of one of its messages.
    refused: Option<String>,
}

fn encode(msg: &AgentMessage) -> Message {
    Message::Text(
        serde_json::to_string(msg)
            .expect("agent messages serialise")
            .into(),
    )
}

async fn next_server_message<R, E>(stream: &mut R) -> Result<ServerMessage, SessionError>
where
    R: Stream<Item = Result<Message, E>> + Unpin,
    E: std::fmt::Display,
{
    loop {
        match stream.next().await {
            None => return Err(SessionError::Disconnected("end of stream".into())),
            Some(Err(e)) => return Err(SessionError::Disconnected(e.to_string())),
            Some(Ok(Message::Text(t))) => {
                return serde_json::from_str(t.as_str()).map_err(|e| {
                    SessionError::Refused(format!("an undecodable server message: {e}"))
                });
            }
            Some(Ok(Message::Close(frame))) => {
                return Err(SessionError::Disconnected(format!(
                    "closed by the server {frame:?}"
                )));
            }
            Some(Ok(_)) => {}
        }
    }
}

/// The next live event; never, once the channel is closed (taken away) or absent.
async fn next_live(live: &mut Option<&mut LiveReceiver>) -> Option<LiveEvent> {
    match live {
        Some(rx) => rx.recv().await,
        None => std::future::pending().await,
    }
}

/// Sends `hello` and reads `welcome`: this agent's open episodes and their committed steps.
async fn greet<S, R, E>(
    sink: &mut S,
    stream: &mut R,
    ctx: &SessionContext,
) -> Result<HashMap<Uuid, u32>, SessionError>
where
    S: Sink<Message> + Unpin,
    S::Error: std::fmt::Display,
    R: Stream<Item = Result<Message, E>> + Unpin,
    E: std::fmt::Display,
{
    sink.send(encode(&AgentMessage::Hello {
        protocol: WS_PROTOCOL,
        agent: AgentName::from(ctx.agent.as_str()),
        baseline: Some(ctx.has_baseline),
    }))
    .await
    .map_err(|e| SessionError::Disconnected(e.to_string()))?;
    let welcome = tokio::time::timeout(WELCOME_TIMEOUT, next_server_message(stream))
        .await
        .map_err(|_| SessionError::Unavailable("no welcome in time".into()))??;
    match welcome {
        ServerMessage::Welcome {
            protocol,
            policy,
            open_episodes,
            ..
        } => {
            if protocol != WS_PROTOCOL {
                return Err(SessionError::Refused(format!(
                    "the server speaks protocol {protocol}, this agent {WS_PROTOCOL}"
                )));
            }
            if let Some(p) = policy {
                let _ = ctx.announcements.try_send(p);
            }
            Ok(open_episodes
                .into_iter()
                .filter_map(|o| {
                    Some((Uuid::parse_str(o.episode.as_str()).ok()?, o.committed_steps))
                })
                .collect())
        }
        ServerMessage::Error { error, detail, .. } => {
            Err(SessionError::Refused(format!("{error}: {detail}")))
        }
        other => Err(SessionError::Refused(format!(
            "expected welcome, got {other:?}"
        ))),
    }
}

/// Runs one session until cancelled (`Ok`) or the connection ends or fails (`Err`), streaming
/// the events of `live`, if given, as they arrive.
pub async fn run_session<S, R, E>(
    mut sink: S,
    mut stream: R,
    ctx: &SessionContext,
    mut live: Option<&mut LiveReceiver>,
    cancel: &CancellationToken,
) -> Result<(), SessionError>
where
    S: Sink<Message> + Unpin,
    S::Error: std::fmt::Display,
    R: Stream<Item = Result<Message, E>> + Unpin,
    E: std::fmt::Display,
{
    let committed = greet(&mut sink, &mut stream, ctx).await?;
    ctx.stats.ws_session();
    let mut out = Outgoing::new(sink, ctx, committed);
    out.abandon_orphans().await?;
    let mut recorded = ctx.recorded.clone();
    let mut more = true;
    loop {
        if more && out.has_room() {
            // Live events first: an episode's live begin never follows its outbox entry.
            out.take_live(&mut live).await?;
            out.fill().await?;
            more = false;
        }
        tokio::select! {
            _ = cancel.cancelled() => {
                let _ = out.sink.send(Message::Close(None)).await;
                return Ok(());
            }
            changed = recorded.changed() => {
                if changed.is_err() {
                    // The recorder stopped; only the backlog remains.
                    recorded = watch::channel(0).1;
                }
                more = true;
            }
            event = next_live(&mut live) => match event {
                Some(event) => {
                    out.live(event).await?;
                    out.take_live(&mut live).await?;
                }
                None => live = None,
            },
            msg = next_server_message(&mut stream) => match msg? {
                ServerMessage::Ack { seq } => more |= out.acknowledged(seq)?,
                ServerMessage::Error { seq: Some(s), error, detail, field } => {
                    if is_transient(&error) {
                        return Err(SessionError::Unavailable(format!("{error}: {detail}")));
                    }
                    let reason = format!("{error} ({}): {detail}", field.unwrap_or_default());
                    more |= out.refused(s, reason)?;
                }
                ServerMessage::Error { seq: None, error, detail, .. } => {
                    return Err(if is_transient(&error) {
                        SessionError::Unavailable(format!("{error}: {detail}"))
                    } else {
                        SessionError::Refused(format!("{error}: {detail}"))
                    });
                }
                ServerMessage::Policy { version, content_hash } => {
                    let _ = ctx.announcements.try_send(PolicyRef { version, content_hash });
                }
                ServerMessage::Welcome { .. } => {
                    return Err(SessionError::Refused("a second welcome".into()));
                }
                ServerMessage::Deployment { slot, deployment } => {
                    let _ = ctx.deployments.try_send(KnownDeployment { slot, deployment });
                }
            },
        }
    }
}

/// What one connection has sent and waits for.
struct Outgoing<'a, S> {
    sink: S,
    ctx: &'a SessionContext,
    /// The last sequence number sent.
    seq: u64,
    /// This agent's open episodes and their committed steps, from `welcome`.
    committed: HashMap<Uuid, u32>,
    /// Outbox episodes whose `end` was sent, in `seq` order.
    in_flight: VecDeque<InFlight>,
    /// The ids in `in_flight`.
    sent: HashSet<Uuid>,
    /// Episodes streamed live, until their outbox entry is sent.
    live: HashMap<Uuid, Live>,
    /// The first `seq` of each run of consecutive messages about one episode, so a refusal
    /// names its episode although live steps interleave with the outbox's episodes.
    owners: BTreeMap<u64, Uuid>,
}

impl<'a, S> Outgoing<'a, S>
where
    S: Sink<Message> + Unpin,
    S::Error: std::fmt::Display,
{
    fn new(sink: S, ctx: &'a SessionContext, committed: HashMap<Uuid, u32>) -> Self {
        Self {
            sink,
            ctx,
            seq: 0,
            committed,
            in_flight: VecDeque::new(),
            sent: HashSet::new(),
            live: HashMap::new(),
            owners: BTreeMap::new(),
        }
    }

    fn has_room(&self) -> bool {
        self.in_flight.len() < self.ctx.window
    }

    /// Queues one message about `episode` (sent at the next flush), numbered.
    async fn feed(
        &mut self,
        episode: Uuid,
        message: impl FnOnce(u64) -> AgentMessage,
    ) -> Result<u64, SessionError> {
        self.seq += 1;
        if self.owners.last_key_value().map(|(_, id)| *id) != Some(episode) {
            self.owners.insert(self.seq, episode);
        }
        self.sink
            .feed(encode(&message(self.seq)))
            .await
            .map_err(|e| SessionError::Disconnected(e.to_string()))?;
        Ok(self.seq)
    }

    async fn flush(&mut self) -> Result<(), SessionError> {
        self.sink
            .flush()
            .await
            .map_err(|e| SessionError::Disconnected(e.to_string()))
    }

    /// Sends one live event: a `begin` opens the episode's live stream unless the episode is
    /// already known on this connection (open on the server, or sent from the outbox); a
    /// step goes out if it is the next one of a live episode.
    async fn live(&mut self, event: LiveEvent) -> Result<(), SessionError> {
        match event {
            LiveEvent::Begin {
                episode,
                policy_version,
                purpose,
            } => {
                let known = self.committed.contains_key(&episode)
                    || self.sent.contains(&episode)
                    || self.live.contains_key(&episode);
                if known {
                    return Ok(());
                }
                self.feed(episode, |seq| AgentMessage::Begin {
                    seq,
                    episode,
                    policy_version,
                    purpose,
                })
                .await?;
                self.live.insert(episode, Live::default());
                self.begun_live().insert(episode);
            }
            LiveEvent::Step {
                episode,
                index,
                state,
                action,
                cost,
            } => {
                if self.live.get(&episode).is_none_or(|l| l.steps != index) {
                    return Ok(());
                }
                self.feed(episode, |seq| AgentMessage::Step {
                    seq,
                    episode,
                    index,
                    state,
                    action,
                    cost,
                })
                .await?;
                if let Some(l) = self.live.get_mut(&episode) {
                    l.steps += 1;
                }
                self.ctx.stats.live_step();
            }
        }
        Ok(())
    }

    /// Sends every live event waiting, then flushes.
    async fn take_live(
        &mut self,
        live: &mut Option<&mut LiveReceiver>,
    ) -> Result<(), SessionError> {
        if let Some(rx) = live.as_deref_mut() {
            while let Ok(event) = rx.try_recv() {
                self.live(event).await?;
            }
        }
        self.flush().await
    }

    /// Fills the window with the oldest outbox episodes not yet sent on this connection.
    async fn fill(&mut self) -> Result<(), SessionError> {
        let pending = self.ctx.outbox.pending()?;
        let mut added = false;
        for entry in pending {
            if !self.has_room() {
                break;
            }
            if self.sent.contains(&entry.id) {
                continue;
            }
            self.send_episode(entry).await?;
            added = true;
        }
        if added {
            self.flush().await?;
        }
        Ok(())
    }

    /// Sends an outbox episode: what this connection has not sent of it, then its `end`.
    async fn send_episode(&mut self, entry: Entry) -> Result<(), SessionError> {
        let episode = self.ctx.outbox.load(&entry)?;
        let id = episode.id;
        let (from, refused) = match self.live.remove(&id) {
            Some(live) => (live.steps as usize, live.refused),
            None => {
                let from = self.committed.remove(&id).unwrap_or(0) as usize;
                self.feed(id, |seq| AgentMessage::Begin {
                    seq,
                    episode: id,
                    policy_version: episode.policy_version,
                    purpose: episode.purpose,
                })
                .await?;
                (from, None)
            }
        };
        for index in from.min(episode.steps())..episode.steps() {
            self.feed(id, |seq| AgentMessage::Step {
                seq,
                episode: id,
                index: index as u32,
                state: episode.states.row(index).to_vec(),
                action: episode.actions[index],
                cost: episode.costs[index],
            })
            .await?;
        }
        let end_seq = self
            .feed(id, |seq| AgentMessage::End {
                seq,
                episode: id,
                final_state: episode
                    .states
                    .last()
                    .map(<[f32]>::to_vec)
                    .unwrap_or_default(),
                terminal: episode.terminal,
                success: episode.success,
                trace: episode.trace.clone(),
            })
            .await?;
        self.sent.insert(id);
        self.in_flight.push_back(InFlight {
            entry,
            end_seq,
            refused,
        });
        Ok(())
    }

    /// The server committed everything up to `acked`: the episodes whose `end` that covers
    /// leave the outbox (or move to `rejected/`). Whether the window has room again.
    fn acknowledged(&mut self, acked: u64) -> Result<bool, SessionError> {
        let mut freed = false;
        while self.in_flight.front().is_some_and(|f| f.end_seq <= acked) {
            let done = self.in_flight.pop_front().expect("checked non-empty");
            match &done.refused {
                None => {
                    self.ctx.outbox.remove(&done.entry)?;
                    self.ctx.stats.acknowledged(1);
                }
                Some(reason) => self.reject(&done.entry, reason)?,
            }
            self.forget(done.entry.id);
            freed = true;
        }
        Ok(freed)
    }

    /// The server refused message `seq` as invalid: its episode is kept aside once answered
    /// (at once, if the refused message is its `end`). Whether the window has room again.
    fn refused(&mut self, seq: u64, reason: String) -> Result<bool, SessionError> {
        let owner = self.owners.range(..=seq).next_back().map(|(_, id)| *id);
        if let Some(i) = owner.and_then(|id| self.in_flight.iter().position(|f| f.entry.id == id)) {
            let f = &mut self.in_flight[i];
            f.refused.get_or_insert(reason);
            // A refused end is the episode's last answer: no ack of its seq follows.
            if seq == f.end_seq {
                let done = self.in_flight.remove(i).expect("found above");
                self.reject(&done.entry, done.refused.as_deref().unwrap_or_default())?;
                self.forget(done.entry.id);
                return Ok(true);
            }
        } else if let Some(live) = owner.and_then(|id| self.live.get_mut(&id)) {
            live.refused.get_or_insert(reason);
        } else {
            tracing::warn!(seq, %reason, "refusal of an unknown message");
        }
        Ok(false)
    }

    fn reject(&self, entry: &Entry, reason: &str) -> Result<(), SessionError> {
        tracing::error!(episode = %entry.id, %reason, "the server refused an episode; kept in rejected/");
        self.ctx.outbox.reject(entry, reason)?;
        self.ctx.stats.rejected();
        Ok(())
    }

    /// Drops what is kept about an answered episode.
    fn forget(&mut self, id: Uuid) {
        self.sent.remove(&id);
        self.owners.retain(|_, owner| *owner != id);
        self.begun_live().remove(&id);
    }

    fn begun_live(&self) -> std::sync::MutexGuard<'_, HashSet<Uuid>> {
        self.ctx
            .begun_live
            .lock()
            .unwrap_or_else(|p| p.into_inner())
    }

    /// Abandons this agent's open episodes that nothing here will finish: neither in the
    /// outbox nor begun live by this process. A recorder that stopped mid-episode (a crash, a
    /// power cut) left them; their steps are not kept anywhere else.
    async fn abandon_orphans(&mut self) -> Result<(), SessionError> {
        let kept: HashSet<Uuid> = self.ctx.outbox.pending()?.iter().map(|e| e.id).collect();
        let orphans: Vec<Uuid> = {
            let begun = self.begun_live();
            self.committed
                .keys()
                .filter(|id| !kept.contains(id) && !begun.contains(id))
                .copied()
                .collect()
        };
        for &episode in &orphans {
            tracing::warn!(%episode, "abandoning an open episode this agent cannot finish");
            self.committed.remove(&episode);
            self.feed(episode, |seq| AgentMessage::Abandon { seq, episode })
                .await?;
        }
        if !orphans.is_empty() {
            self.flush().await?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use qbatch_core::wire::Version;

    /// Version 1, for patterns.
    const V1: Version = Version::new(1);
    use futures::channel::mpsc as fmpsc;
    use qbatch_core::wire::{EpisodeUpload, OpenEpisode};

    struct Harness {
        ctx: SessionContext,
        _dir: tempfile::TempDir,
        announced: mpsc::Receiver<PolicyRef>,
        deployments: mpsc::Receiver<KnownDeployment>,
        recorded: watch::Sender<u64>,
    }

    impl Harness {
        /// Whether the outbox empties within half a second.
        async fn outbox_drains(&self) -> bool {
            for _ in 0..100 {
                if self.ctx.outbox.is_empty().unwrap() {
                    return true;
                }
                tokio::time::sleep(Duration::from_millis(5)).await;
            }
            self.ctx.outbox.is_empty().unwrap()
        }
    }

    fn harness(window: usize) -> Harness {
        let dir = tempfile::tempdir().unwrap();
        let (outbox, _) = Outbox::open(dir.path()).unwrap();
        let (tx, announced) = mpsc::channel(8);
        let (deployment_tx, deployments) = mpsc::channel(8);
        let (rec_tx, rec_rx) = watch::channel(0);
        Harness {
            ctx: SessionContext {
                begun_live: Arc::default(),
                outbox: Arc::new(outbox),
                agent: "robot-1".into(),
                has_baseline: true,
                stats: Arc::new(AgentStats::default()),
                announcements: tx,
                deployments: deployment_tx,
                recorded: rec_rx,
                window,
            },
            _dir: dir,
            announced,
            deployments,
            recorded: rec_tx,
        }
    }

    fn episode(steps: usize) -> EpisodeUpload {
        EpisodeUpload {
            id: Uuid::new_v4(),
            states: (0..=steps).map(|i| vec![i as f32, 0.0]).collect(),
            actions: vec![2; steps],
            costs: vec![0.01; steps],
            terminal: false,
            policy_version: Some(Version::new(1)),
            success: None,
            trace: None,
            purpose: Default::default(),
        }
    }

    fn server_text(msg: &ServerMessage) -> Result<Message, String> {
        Ok(Message::Text(serde_json::to_string(msg).unwrap().into()))
    }

    fn agent_msg(m: Message) -> AgentMessage {
        match m {
            Message::Text(t) => serde_json::from_str(t.as_str()).unwrap(),
            other => panic!("expected a text frame, got {other:?}"),
        }
    }

    fn welcome(open: Vec<OpenEpisode>, policy: Option<PolicyRef>) -> ServerMessage {
        ServerMessage::Welcome {
            protocol: WS_PROTOCOL,
            run_id: "run".into(),
            policy,
            open_episodes: open,
        }
    }

    type Channels = (
        fmpsc::UnboundedReceiver<Message>,
        fmpsc::UnboundedSender<Result<Message, String>>,
    );

    fn spawn_session(
        ctx: SessionContext,
        cancel: CancellationToken,
    ) -> (Channels, tokio::task::JoinHandle<Result<(), SessionError>>) {
        spawn_live_session(ctx, None, cancel)
    }

    fn spawn_live_session(
        ctx: SessionContext,
        mut live: Option<LiveReceiver>,
        cancel: CancellationToken,
    ) -> (Channels, tokio::task::JoinHandle<Result<(), SessionError>>) {
        let (to_server, from_agent) = fmpsc::unbounded::<Message>();
        let (to_agent, from_server) = fmpsc::unbounded::<Result<Message, String>>();
        let task = tokio::spawn(async move {
            run_session(to_server, from_server, &ctx, live.as_mut(), &cancel).await
        });
        ((from_agent, to_agent), task)
    }

    /// The next message the agent sends, within 5 s.
    async fn next_sent(from_agent: &mut fmpsc::UnboundedReceiver<Message>) -> AgentMessage {
        let m = tokio::time::timeout(Duration::from_secs(5), from_agent.next())
            .await
            .expect("the agent sends within 5 s")
            .expect("the session is open");
        agent_msg(m)
    }

    /// (seq, index) of a step, or a panic naming what was sent instead.
    fn step_of(m: &AgentMessage) -> (u64, u32) {
        match m {
            AgentMessage::Step { seq, index, .. } => (*seq, *index),
            other => panic!("expected a step, got {other:?}"),
        }
    }

    /// Streams `steps` cycles of `e` live (its begin first).
    fn stream_live(tx: &mut crate::agent::live::LiveSender, e: &EpisodeUpload, steps: usize) {
        tx.begin(e.id, e.policy_version, e.purpose);
        for j in 0..steps {
            tx.step(&e.states[j], e.actions[j], e.costs[j]);
        }
    }

    #[tokio::test]
    async fn a_live_episode_streams_its_steps_as_recorded_and_sends_only_the_rest_when_finished() {
        let h = harness(4);
        let e = episode(5);
        let (mut live, rx) = crate::agent::live::channel(64);
        let cancel = CancellationToken::new();
        let ((mut from_agent, to_agent), task) =
            spawn_live_session(h.ctx.clone(), Some(rx), cancel.clone());
        from_agent.next().await.unwrap();
        to_agent
            .unbounded_send(server_text(&welcome(vec![], None)))
            .unwrap();
        // Three cycles recorded, the episode still running: begin and three steps go out.
        stream_live(&mut live, &e, 3);
        assert!(matches!(
            next_sent(&mut from_agent).await,
            AgentMessage::Begin { seq: 1, episode, policy_version: Some(V1), .. } if episode == e.id
        ));
        for i in 0..3u32 {
            match next_sent(&mut from_agent).await {
                AgentMessage::Step {
                    seq,
                    episode,
                    index,
                    state,
                    ..
                } => {
                    assert_eq!((seq, index, episode), (u64::from(i) + 2, i, e.id));
                    assert_eq!(state, e.states[i as usize]);
                }
                other => panic!("expected a step, got {other:?}"),
            }
        }
        assert!(h.ctx.outbox.is_empty().unwrap(), "nothing finished yet");
        // The episode finishes (two more cycles, not streamed) and reaches the outbox.
        h.ctx.outbox.put(&e).unwrap();
        h.recorded.send_modify(|n| *n += 1);
        assert_eq!(step_of(&next_sent(&mut from_agent).await), (5, 3));
        assert_eq!(step_of(&next_sent(&mut from_agent).await), (6, 4));
        assert!(matches!(
            next_sent(&mut from_agent).await,
            AgentMessage::End { seq: 7, episode, .. } if episode == e.id
        ));
        to_agent
            .unbounded_send(server_text(&ServerMessage::Ack { seq: 7 }))
            .unwrap();
        assert!(h.outbox_drains().await);
        let report = h.ctx.stats.report("a", "r", false, 0);
        assert_eq!((report.episodes_acknowledged, report.live_steps), (1, 3));
        cancel.cancel();
        task.await.unwrap().unwrap();
    }

    #[tokio::test]
    async fn a_refused_live_step_is_charged_to_its_episode_not_to_the_backlog_around_it() {
        let h = harness(4);
        let backlog = episode(1);
        h.ctx.outbox.put(&backlog).unwrap();
        let running = episode(2);
        let (mut live, rx) = crate::agent::live::channel(64);
        let cancel = CancellationToken::new();
        let ((mut from_agent, to_agent), task) =
            spawn_live_session(h.ctx.clone(), Some(rx), cancel.clone());
        from_agent.next().await.unwrap();
        to_agent
            .unbounded_send(server_text(&welcome(vec![], None)))
            .unwrap();
        // The backlog episode: begin 1, step 2, end 3.
        for _ in 0..3 {
            next_sent(&mut from_agent).await;
        }
        // The running episode, live: begin 4, step 5, refused.
        stream_live(&mut live, &running, 1);
        assert!(matches!(
            next_sent(&mut from_agent).await,
            AgentMessage::Begin { seq: 4, .. }
        ));
        assert_eq!(step_of(&next_sent(&mut from_agent).await), (5, 0));
        to_agent
            .unbounded_send(server_text(&ServerMessage::Error {
                seq: Some(5),
                error: "invalid_message".into(),
                detail: "state[0]: must be a finite number".into(),
                field: Some("state".into()),
            }))
            .unwrap();
        to_agent
            .unbounded_send(server_text(&ServerMessage::Ack { seq: 3 }))
            .unwrap();
        // Finished: the step the stream carried is not sent again.
        h.ctx.outbox.put(&running).unwrap();
        h.recorded.send_modify(|n| *n += 1);
        assert_eq!(step_of(&next_sent(&mut from_agent).await), (6, 1));
        assert!(matches!(
            next_sent(&mut from_agent).await,
            AgentMessage::End { seq: 7, .. }
        ));
        to_agent
            .unbounded_send(server_text(&ServerMessage::Ack { seq: 7 }))
            .unwrap();
        assert!(h.outbox_drains().await);
        let report = h.ctx.stats.report("a", "r", false, 0);
        assert_eq!(
            (report.episodes_acknowledged, report.episodes_rejected),
            (1, 1),
            "the backlog episode is stored, the running one kept aside"
        );
        let rejected = std::fs::read_dir(h._dir.path().join("rejected"))
            .unwrap()
            .map(|f| f.unwrap().file_name().to_string_lossy().into_owned())
            .collect::<Vec<_>>();
        assert!(
            rejected.iter().any(|n| n.contains(&running.id.to_string())),
            "{rejected:?}"
        );
        cancel.cancel();
        task.await.unwrap().unwrap();
    }

    #[tokio::test]
    async fn an_episode_begun_before_the_connection_is_resumed_from_the_outbox_not_streamed() {
        let h = harness(4);
        let (mut live, mut rx) = crate::agent::live::channel(64);
        // An episode whose begin went out on an earlier connection...
        let earlier = episode(6);
        stream_live(&mut live, &earlier, 4);
        assert!(matches!(rx.try_recv(), Ok(LiveEvent::Begin { .. })));
        // ... and one the server already holds open.
        let reopened = episode(3);
        stream_live(&mut live, &reopened, 2);
        // Both were begun live by this process (on that earlier connection), so they are not
        // abandoned.
        h.ctx
            .begun_live
            .lock()
            .unwrap()
            .extend([earlier.id, reopened.id]);
        let cancel = CancellationToken::new();
        let ((mut from_agent, to_agent), task) =
            spawn_live_session(h.ctx.clone(), Some(rx), cancel.clone());
        from_agent.next().await.unwrap();
        let open = |e: &EpisodeUpload, committed_steps| OpenEpisode {
            episode: e.id.into(),
            committed_steps,
            policy_version: Some(Version::new(1)),
            purpose: Default::default(),
        };
        to_agent
            .unbounded_send(server_text(&welcome(
                vec![open(&earlier, 2), open(&reopened, 1)],
                None,
            )))
            .unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert!(from_agent.try_recv().is_err(), "nothing streamed");
        h.ctx.outbox.put(&earlier).unwrap();
        h.recorded.send_modify(|n| *n += 1);
        assert!(matches!(
            next_sent(&mut from_agent).await,
            AgentMessage::Begin { seq: 1, .. }
        ));
        let indices: Vec<u32> = [
            next_sent(&mut from_agent).await,
            next_sent(&mut from_agent).await,
            next_sent(&mut from_agent).await,
            next_sent(&mut from_agent).await,
        ]
        .iter()
        .map(|m| step_of(m).1)
        .collect();
        assert_eq!(indices, vec![2, 3, 4, 5], "from the committed count");
        assert!(matches!(
            next_sent(&mut from_agent).await,
            AgentMessage::End { seq: 6, .. }
        ));
        cancel.cancel();
        task.await.unwrap().unwrap();
    }

    #[tokio::test]
    async fn an_episode_is_streamed_and_deleted_once_its_end_is_acknowledged() {
        let mut h = harness(4);
        let e = episode(3);
        h.ctx.outbox.put(&e).unwrap();
        let cancel = CancellationToken::new();
        let policy = PolicyRef {
            version: Version::new(2),
            content_hash: "sha256:ab".into(),
        };
        let ((mut from_agent, to_agent), task) = spawn_session(h.ctx.clone(), cancel.clone());
        assert!(matches!(
            agent_msg(from_agent.next().await.unwrap()),
            AgentMessage::Hello { protocol: 1, .. }
        ));
        to_agent
            .unbounded_send(server_text(&welcome(vec![], Some(policy.clone()))))
            .unwrap();
        let mut msgs = Vec::new();
        for _ in 0..5 {
            msgs.push(agent_msg(from_agent.next().await.unwrap()));
        }
        assert!(matches!(
            msgs[0],
            AgentMessage::Begin {
                seq: 1,
                policy_version: Some(V1),
                ..
            }
        ));
        for (i, m) in msgs[1..4].iter().enumerate() {
            match m {
                AgentMessage::Step {
                    seq, index, state, ..
                } => {
                    assert_eq!((*seq, *index as usize), (i as u64 + 2, i));
                    assert_eq!(state, &e.states[i]);
                }
                other => panic!("expected a step, got {other:?}"),
            }
        }
        assert!(
            matches!(&msgs[4], AgentMessage::End { seq: 5, final_state, .. } if final_state == &e.states[3])
        );
        assert_eq!(h.announced.recv().await, Some(policy));
        // A partial ack keeps the episode.
        to_agent
            .unbounded_send(server_text(&ServerMessage::Ack { seq: 4 }))
            .unwrap();
        tokio::task::yield_now().await;
        to_agent
            .unbounded_send(server_text(&ServerMessage::Ack { seq: 5 }))
            .unwrap();
        assert!(h.outbox_drains().await);
        assert_eq!(h.ctx.stats.counts().1, 1);
        cancel.cancel();
        assert!(task.await.unwrap().is_ok());
    }

    #[tokio::test]
    async fn open_episodes_no_outbox_or_live_recording_will_finish_are_abandoned() {
        let h = harness(4);
        let kept = episode(3);
        h.ctx.outbox.put(&kept).unwrap();
        let orphan = Uuid::new_v4();
        let recording = Uuid::new_v4();
        h.ctx.begun_live.lock().unwrap().insert(recording);
        let open = |id: Uuid| OpenEpisode {
            episode: id.into(),
            committed_steps: 2,
            policy_version: None,
            purpose: Default::default(),
        };
        let cancel = CancellationToken::new();
        let ((mut from_agent, to_agent), task) = spawn_session(h.ctx.clone(), cancel.clone());
        from_agent.next().await.unwrap();
        to_agent
            .unbounded_send(server_text(&welcome(
                vec![open(kept.id), open(orphan), open(recording)],
                None,
            )))
            .unwrap();
        // Every abandon goes before anything else, so the begin at seq 2 shows the orphan was
        // the only one: the outbox episode resumes at its committed step, the episode being
        // recorded live is left alone.
        assert_eq!(
            next_sent(&mut from_agent).await,
            AgentMessage::Abandon {
                seq: 1,
                episode: orphan
            }
        );
        assert!(matches!(
            next_sent(&mut from_agent).await,
            AgentMessage::Begin { seq: 2, episode, .. } if episode == kept.id
        ));
        assert_eq!(step_of(&next_sent(&mut from_agent).await), (3, 2));
        assert!(matches!(
            next_sent(&mut from_agent).await,
            AgentMessage::End { seq: 4, episode, .. } if episode == kept.id
        ));
        to_agent
            .unbounded_send(server_text(&ServerMessage::Ack { seq: 4 }))
            .unwrap();
        assert!(h.outbox_drains().await);
        cancel.cancel();
        task.await.unwrap().unwrap();
    }

    #[tokio::test]
    async fn a_resumed_episode_starts_at_the_committed_step() {
        let h = harness(4);
        let e = episode(6);
        h.ctx.outbox.put(&e).unwrap();
        let cancel = CancellationToken::new();
        let ((mut from_agent, to_agent), task) = spawn_session(h.ctx.clone(), cancel.clone());
        from_agent.next().await.unwrap();
        let open = OpenEpisode {
            episode: e.id.into(),
            committed_steps: 4,
            policy_version: None,
            purpose: Default::default(),
        };
        to_agent
            .unbounded_send(server_text(&welcome(vec![open], None)))
            .unwrap();
        assert!(matches!(
            agent_msg(from_agent.next().await.unwrap()),
            AgentMessage::Begin { .. }
        ));
        let indices: Vec<u32> = [
            from_agent.next().await.unwrap(),
            from_agent.next().await.unwrap(),
        ]
        .into_iter()
        .map(|m| match agent_msg(m) {
            AgentMessage::Step { index, .. } => index,
            other => panic!("expected a step, got {other:?}"),
        })
        .collect();
        assert_eq!(indices, vec![4, 5]);
        assert!(matches!(
            agent_msg(from_agent.next().await.unwrap()),
            AgentMessage::End { seq: 4, .. }
        ));
        cancel.cancel();
        task.await.unwrap().unwrap();
        assert_eq!(
            h.ctx.outbox.len().unwrap(),
            1,
            "not acknowledged: still in the outbox"
        );
    }

    #[tokio::test]
    async fn a_refused_episode_moves_aside_and_the_next_one_is_kept_going() {
        let h = harness(4);
        let bad = episode(1);
        let good = episode(1);
        h.ctx.outbox.put(&bad).unwrap();
        h.ctx.outbox.put(&good).unwrap();
        let cancel = CancellationToken::new();
        let ((mut from_agent, to_agent), task) = spawn_session(h.ctx.clone(), cancel.clone());
        from_agent.next().await.unwrap();
        to_agent
            .unbounded_send(server_text(&welcome(vec![], None)))
            .unwrap();
        for _ in 0..6 {
            from_agent.next().await.unwrap();
        }
        to_agent
            .unbounded_send(server_text(&ServerMessage::Error {
                seq: Some(2),
                error: "conflict".into(),
                detail: "index: step 0 is committed with different content".into(),
                field: Some("index".into()),
            }))
            .unwrap();
        to_agent
            .unbounded_send(server_text(&ServerMessage::Ack { seq: 6 }))
            .unwrap();
        assert!(h.outbox_drains().await);
        let report = h.ctx.stats.report("a", "r", false, 0);
        assert_eq!(
            (report.episodes_acknowledged, report.episodes_rejected),
            (1, 1)
        );
        cancel.cancel();
        task.await.unwrap().unwrap();
    }

    #[tokio::test]
    async fn a_refused_end_moves_the_episode_aside_without_waiting_for_an_ack() {
        let h = harness(4);
        let bad = episode(1);
        h.ctx.outbox.put(&bad).unwrap();
        let cancel = CancellationToken::new();
        let ((mut from_agent, to_agent), task) = spawn_session(h.ctx.clone(), cancel.clone());
        from_agent.next().await.unwrap();
        to_agent
            .unbounded_send(server_text(&welcome(vec![], None)))
            .unwrap();
        for _ in 0..3 {
            from_agent.next().await.unwrap();
        }
        to_agent
            .unbounded_send(server_text(&ServerMessage::Error {
                seq: Some(3),
                error: "episode_incomplete".into(),
                detail: format!("episode {}: not stored, a step was refused", bad.id),
                field: Some("episode".into()),
            }))
            .unwrap();
        assert!(h.outbox_drains().await);
        let report = h.ctx.stats.report("a", "r", false, 0);
        assert_eq!(
            (report.episodes_acknowledged, report.episodes_rejected),
            (0, 1)
        );
        cancel.cancel();
        task.await.unwrap().unwrap();
    }

    #[tokio::test]
    async fn a_transient_refusal_ends_the_session_and_keeps_the_episode() {
        let h = harness(4);
        h.ctx.outbox.put(&episode(2)).unwrap();
        let cancel = CancellationToken::new();
        let ((mut from_agent, to_agent), task) = spawn_session(h.ctx.clone(), cancel.clone());
        from_agent.next().await.unwrap();
        to_agent
            .unbounded_send(server_text(&welcome(vec![], None)))
            .unwrap();
        to_agent
            .unbounded_send(server_text(&ServerMessage::Error {
                seq: Some(2),
                error: "storage_full".into(),
                detail: "the disk is full".into(),
                field: None,
            }))
            .unwrap();
        assert!(matches!(
            task.await.unwrap(),
            Err(SessionError::Unavailable(_))
        ));
        assert_eq!(h.ctx.outbox.len().unwrap(), 1);
    }

    #[tokio::test]
    async fn a_dropped_connection_is_reported_and_nothing_is_deleted() {
        let h = harness(4);
        h.ctx.outbox.put(&episode(2)).unwrap();
        let cancel = CancellationToken::new();
        let ((mut from_agent, to_agent), task) = spawn_session(h.ctx.clone(), cancel.clone());
        from_agent.next().await.unwrap();
        to_agent
            .unbounded_send(server_text(&welcome(vec![], None)))
            .unwrap();
        drop(to_agent);
        assert!(matches!(
            task.await.unwrap(),
            Err(SessionError::Disconnected(_))
        ));
        assert_eq!(h.ctx.outbox.len().unwrap(), 1);
    }

    #[tokio::test(start_paused = true)]
    async fn a_server_that_never_welcomes_times_out() {
        let h = harness(4);
        let cancel = CancellationToken::new();
        let ((_from_agent, _to_agent), task) = spawn_session(h.ctx.clone(), cancel.clone());
        assert!(matches!(
            task.await.unwrap(),
            Err(SessionError::Unavailable(_))
        ));
    }

    #[tokio::test]
    async fn pushed_deployments_reach_the_agent_in_order() {
        use qbatch_core::wire::{Deployment, DeploymentConfig};
        let mut h = harness(4);
        let cancel = CancellationToken::new();
        let ((mut from_agent, to_agent), task) = spawn_session(h.ctx.clone(), cancel.clone());
        from_agent.next().await.unwrap();
        let first = Deployment {
            revision: 0,
            champion: None,
            challenger: None,
            pinned: None,
            newest: Some(Version::new(1)),
            config: DeploymentConfig::default(),
        };
        let promoted = Deployment {
            revision: 0,
            champion: Some(Version::new(1)),
            newest: Some(Version::new(2)),
            ..first
        };
        for msg in [
            welcome(vec![], None),
            ServerMessage::Deployment {
                slot: 2,
                deployment: first,
            },
            ServerMessage::Deployment {
                slot: 2,
                deployment: promoted,
            },
        ] {
            to_agent.unbounded_send(server_text(&msg)).unwrap();
        }
        for want in [first, promoted] {
            let got = tokio::time::timeout(Duration::from_secs(5), h.deployments.recv())
                .await
                .expect("the deployment is passed on");
            assert_eq!(
                got,
                Some(KnownDeployment {
                    slot: 2,
                    deployment: want
                })
            );
        }
        cancel.cancel();
        task.await.unwrap().unwrap();
    }

    #[tokio::test]
    async fn the_window_limits_episodes_in_flight() {
        let h = harness(1);
        h.ctx.outbox.put(&episode(1)).unwrap();
        h.ctx.outbox.put(&episode(1)).unwrap();
        let cancel = CancellationToken::new();
        let ((mut from_agent, to_agent), task) = spawn_session(h.ctx.clone(), cancel.clone());
        from_agent.next().await.unwrap();
        to_agent
            .unbounded_send(server_text(&welcome(vec![], None)))
            .unwrap();
        for _ in 0..3 {
            from_agent.next().await.unwrap();
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert!(
            from_agent.try_recv().is_err(),
            "the second episode waits for the first ack"
        );
        to_agent
            .unbounded_send(server_text(&ServerMessage::Ack { seq: 3 }))
            .unwrap();
        assert!(matches!(
            agent_msg(from_agent.next().await.unwrap()),
            AgentMessage::Begin { seq: 4, .. }
        ));
        cancel.cancel();
        task.await.unwrap().unwrap();
    }
}
