//! One WebSocket session with the server: send the outbox's episodes step by step, delete each
//! once it is acknowledged, pass policy announcements and the run's deployment on.
//!
//! The session is generic over a `Sink` and a `Stream` of WebSocket messages so it is tested
//! with in-memory channels. Episodes are sent oldest first, several in flight at once; each
//! is `begin`, its steps from the server's committed step count (from `welcome`, read from the
//! server's database, so a resume after a reconnect or a server restart is exact), then `end`.
//! The server acknowledges cumulatively by sequence number after it committed; an episode is
//! deleted from the outbox when its `end` is acknowledged, unless one of its messages was
//! refused as invalid (then it moves to `rejected/`, at that ack or when its `end` is
//! refused). A transient refusal (overload, full disk) ends the session, and the uplink
//! reconnects after a backoff.

use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::Arc;
use std::time::Duration;

use futures::{Sink, SinkExt, Stream, StreamExt};
use tokio::sync::{mpsc, watch};
use tokio_tungstenite::tungstenite::Message;
use tokio_util::sync::CancellationToken;
use uuid::Uuid;

use super::deployment::KnownDeployment;
use super::outbox::{Entry, Outbox};
use super::stats::AgentStats;
use qbatch_core::wire::{AgentMessage, PolicyRef, ServerMessage, WS_PROTOCOL, is_transient};

/// How long the server may take to answer `hello`.
pub const WELCOME_TIMEOUT: Duration = Duration::from_secs(10);

/// What a session shares with the rest of the agent.
#[derive(Clone)]
pub struct SessionContext {
    /// The outbox to send from.
    pub outbox: Arc<Outbox>,
    /// This agent's stable name.
    pub agent: String,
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

struct InFlight {
    entry: Entry,
    first_seq: u64,
    end_seq: u64,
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

/// Runs one session until cancelled (`Ok`) or the connection ends or fails (`Err`).
pub async fn run_session<S, R, E>(
    mut sink: S,
    mut stream: R,
    ctx: &SessionContext,
    cancel: &CancellationToken,
) -> Result<(), SessionError>
where
    S: Sink<Message> + Unpin,
    S::Error: std::fmt::Display,
    R: Stream<Item = Result<Message, E>> + Unpin,
    E: std::fmt::Display,
{
    let disconnected = |e: S::Error| SessionError::Disconnected(e.to_string());
    sink.send(encode(&AgentMessage::Hello {
        protocol: WS_PROTOCOL,
        agent: ctx.agent.clone(),
    }))
    .await
    .map_err(disconnected)?;
    let welcome = tokio::time::timeout(WELCOME_TIMEOUT, next_server_message(&mut stream))
        .await
        .map_err(|_| SessionError::Unavailable("no welcome in time".into()))??;
    let mut committed: HashMap<Uuid, u32> = match welcome {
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
            open_episodes
                .into_iter()
                .filter_map(|o| Some((Uuid::parse_str(&o.episode).ok()?, o.committed_steps)))
                .collect()
        }
        ServerMessage::Error { error, detail, .. } => {
            return Err(SessionError::Refused(format!("{error}: {detail}")));
        }
        other => {
            return Err(SessionError::Refused(format!(
                "expected welcome, got {other:?}"
            )));
        }
    };
    ctx.stats.ws_session();
    let mut recorded = ctx.recorded.clone();
    let mut seq = 0u64;
    let mut in_flight: VecDeque<InFlight> = VecDeque::new();
    let mut sent: HashSet<Uuid> = HashSet::new();
    let mut more = true;
    loop {
        // Fill the window with the oldest episodes not yet sent on this connection.
        if more && in_flight.len() < ctx.window {
            let pending: Vec<Entry> = ctx
                .outbox
                .pending()?
                .into_iter()
                .filter(|e| !sent.contains(&e.id))
                .collect();
            let mut added = false;
            for entry in pending {
                if in_flight.len() >= ctx.window {
                    break;
                }
                let episode = ctx.outbox.load(&entry)?;
                let first_seq = seq + 1;
                let from = committed.remove(&episode.id).unwrap_or(0) as usize;
                seq += 1;
                sink.feed(encode(&AgentMessage::Begin {
                    seq,
                    episode: episode.id,
                    policy_version: episode.policy_version,
                    purpose: episode.purpose,
                }))
                .await
                .map_err(disconnected)?;
                for index in from.min(episode.steps())..episode.steps() {
                    seq += 1;
                    sink.feed(encode(&AgentMessage::Step {
                        seq,
                        episode: episode.id,
                        index: index as u32,
                        state: episode.states.row(index).to_vec(),
                        action: episode.actions[index],
                        cost: episode.costs[index],
                    }))
                    .await
                    .map_err(disconnected)?;
                }
                seq += 1;
                sink.feed(encode(&AgentMessage::End {
                    seq,
                    episode: episode.id,
                    final_state: episode
                        .states
                        .last()
                        .map(<[f32]>::to_vec)
                        .unwrap_or_default(),
                    terminal: episode.terminal,
                    success: episode.success,
                    trace: episode.trace.clone(),
                }))
                .await
                .map_err(disconnected)?;
                sent.insert(entry.id);
                in_flight.push_back(InFlight {
                    entry,
                    first_seq,
                    end_seq: seq,
                    refused: None,
                });
                added = true;
            }
            if added {
                sink.flush().await.map_err(disconnected)?;
            }
            more = false;
        }
        tokio::select! {
            _ = cancel.cancelled() => {
                let _ = sink.send(Message::Close(None)).await;
                return Ok(());
            }
            changed = recorded.changed() => {
                if changed.is_err() {
                    // The recorder stopped; only the backlog remains.
                    recorded = watch::channel(0).1;
                }
                more = true;
            }
            msg = next_server_message(&mut stream) => match msg? {
                ServerMessage::Ack { seq: acked } => {
                    while in_flight.front().is_some_and(|f| f.end_seq <= acked) {
                        let done = in_flight.pop_front().expect("checked non-empty");
                        sent.remove(&done.entry.id);
                        match done.refused {
                            None => {
                                ctx.outbox.remove(&done.entry)?;
                                ctx.stats.acknowledged(1);
                            }
                            Some(reason) => {
                                tracing::error!(episode = %done.entry.id, %reason, "the server refused an episode; kept in rejected/");
                                ctx.outbox.reject(&done.entry, &reason)?;
                                ctx.stats.rejected();
                            }
                        }
                        more = true;
                    }
                }
                ServerMessage::Error { seq: Some(s), error, detail, field } => {
                    if is_transient(&error) {
                        return Err(SessionError::Unavailable(format!("{error}: {detail}")));
                    }
                    match in_flight.iter().position(|f| f.first_seq <= s && s <= f.end_seq) {
                        Some(i) => {
                            let f = &mut in_flight[i];
                            f.refused.get_or_insert_with(|| format!("{error} ({}): {detail}", field.unwrap_or_default()));
                            // A refused end is the episode's last answer: no ack of its seq follows.
                            if s == f.end_seq {
                                let done = in_flight.remove(i).expect("found above");
                                sent.remove(&done.entry.id);
                                let reason = done.refused.unwrap_or_default();
                                tracing::error!(episode = %done.entry.id, %reason, "the server refused an episode; kept in rejected/");
                                ctx.outbox.reject(&done.entry, &reason)?;
                                ctx.stats.rejected();
                                more = true;
                            }
                        }
                        None => tracing::warn!(seq = s, %error, %detail, "refusal of an unknown message"),
                    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use futures::channel::mpsc as fmpsc;
    use qbatch_core::wire::{EpisodeUpload, OpenEpisode};

    struct Harness {
        ctx: SessionContext,
        _dir: tempfile::TempDir,
        announced: mpsc::Receiver<PolicyRef>,
        deployments: mpsc::Receiver<KnownDeployment>,
        _recorded: watch::Sender<u64>,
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
                outbox: Arc::new(outbox),
                agent: "robot-1".into(),
                stats: Arc::new(AgentStats::default()),
                announcements: tx,
                deployments: deployment_tx,
                recorded: rec_rx,
                window,
            },
            _dir: dir,
            announced,
            deployments,
            _recorded: rec_tx,
        }
    }

    fn episode(steps: usize) -> EpisodeUpload {
        EpisodeUpload {
            id: Uuid::new_v4(),
            states: (0..=steps).map(|i| vec![i as f32, 0.0]).collect(),
            actions: vec![2; steps],
            costs: vec![0.01; steps],
            terminal: false,
            policy_version: Some(1),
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
        let (to_server, from_agent) = fmpsc::unbounded::<Message>();
        let (to_agent, from_server) = fmpsc::unbounded::<Result<Message, String>>();
        let task =
            tokio::spawn(async move { run_session(to_server, from_server, &ctx, &cancel).await });
        ((from_agent, to_agent), task)
    }

    #[tokio::test]
    async fn an_episode_is_streamed_and_deleted_once_its_end_is_acknowledged() {
        let mut h = harness(4);
        let e = episode(3);
        h.ctx.outbox.put(&e).unwrap();
        let cancel = CancellationToken::new();
        let policy = PolicyRef {
            version: 2,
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
                policy_version: Some(1),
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
    async fn a_resumed_episode_starts_at_the_committed_step() {
        let h = harness(4);
        let e = episode(6);
        h.ctx.outbox.put(&e).unwrap();
        let cancel = CancellationToken::new();
        let ((mut from_agent, to_agent), task) = spawn_session(h.ctx.clone(), cancel.clone());
        from_agent.next().await.unwrap();
        let open = OpenEpisode {
            episode: e.id.to_string(),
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
            newest: Some(1),
            config: DeploymentConfig::default(),
        };
        let promoted = Deployment {
            revision: 0,
            champion: Some(1),
            newest: Some(2),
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
