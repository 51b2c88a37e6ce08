//! One agent connection: hello, then begin / step / end, each acknowledged after its commit.
//!
//! The session loop is generic over a `Sink` and a `Stream` of messages so it is tested with
//! in-memory channels. Commands are queued at the writer in arrival order and acknowledged in
//! that order once committed, while later frames keep arriving (the writer commits them in
//! groups). The resume point a reconnecting agent gets in `welcome` is read from the database.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::ws::Message;
use futures::future::BoxFuture;
use futures::stream::FuturesOrdered;
use futures::{FutureExt, Sink, SinkExt, Stream, StreamExt};
use qbatch_core::{FieldError, TaskSpec};
use sqlx::AnyPool;
use tokio::sync::broadcast;
use tokio_util::sync::CancellationToken;
use uuid::Uuid;

use super::ledger::{Connection, incomplete};
use crate::api::deployment::slot_and_deployment;
use crate::db;
use crate::db::episodes::Begun;
use crate::hub::ServerEvent;
use crate::telemetry::{Route, Telemetry};
use crate::validation::{check_state, check_step, valid_agent_name};
use crate::writer::{AgentKey, EndWrite, Sighting, StepOutcome, StepWrite, WriteError, Writer};
use qbatch_core::wire::{
    AgentMessage, AgentName, EpisodeStatus, ErrorCode, PolicyRef, RunId, ServerMessage, StoredAs,
    WS_PROTOCOL,
};

/// Commands a connection may have waiting for their commit before it stops reading.
const MAX_IN_FLIGHT: usize = 1024;
/// How long a closing session waits for its last commits to be acknowledged.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(5);

/// One agent connection.
pub struct Session {
    /// The writer.
    pub writer: Writer,
    /// Readers, for the resume point.
    pub readers: AnyPool,
    /// Subscribed before `welcome`, so no policy push is missed.
    pub events: broadcast::Receiver<ServerEvent>,
    /// The run.
    pub run_id: RunId,
    /// Its spec.
    pub spec: Arc<TaskSpec>,
    /// Ends the session at shutdown.
    pub cancel: CancellationToken,
    /// Counts what the stream stores.
    pub telemetry: Telemetry,
}

/// A queued command's acknowledgement to come: its `seq` and its commit's outcome.
type Acked = BoxFuture<'static, (u64, Result<(), WriteError>)>;

/// A message's fate: queued at the writer (its ack comes later), or an immediate reply.
type Queued = Result<Acked, Box<ServerMessage>>;

/// The acknowledgement of the command `seq` once `answer` comes.
fn acked<T>(
    seq: u64,
    answer: impl Future<Output = Result<T, WriteError>> + Send + 'static,
) -> Acked {
    answer.map(move |r| (seq, r.map(drop))).boxed()
}

fn text(msg: &ServerMessage) -> Message {
    Message::Text(serde_json::to_string(msg).unwrap_or_default().into())
}

fn error_message(
    seq: Option<u64>,
    code: ErrorCode,
    detail: impl Into<String>,
    field: Option<String>,
) -> ServerMessage {
    ServerMessage::Error {
        seq,
        error: code.as_str().into(),
        detail: detail.into(),
        field,
    }
}

/// An `invalid_message` error that blames one field of the message.
fn invalid_field(seq: Option<u64>, error: FieldError) -> ServerMessage {
    error_message(
        seq,
        ErrorCode::InvalidMessage,
        error.to_string(),
        Some(error.field),
    )
}

fn write_error(seq: u64, e: WriteError) -> ServerMessage {
    let api = e.into_api(Duration::from_secs(1));
    let body = api.body();
    error_message(Some(seq), api.code(), body.detail, body.field)
}

/// `answer`, counting the episode when it is newly stored.
async fn counted(
    telemetry: Telemetry,
    answer: impl Future<Output = Result<EpisodeStatus, WriteError>>,
) -> Result<EpisodeStatus, WriteError> {
    let status = answer.await;
    if status.as_ref().is_ok_and(|s| s.status == StoredAs::Stored) {
        telemetry.stored(Route::WebSocket, 1, 0);
    }
    status
}

/// The answer to a committed (or refused) command.
fn ack_message((seq, result): (u64, Result<(), WriteError>)) -> ServerMessage {
    match result {
        Ok(()) => ServerMessage::Ack { seq },
        Err(e) => write_error(seq, e),
    }
}

impl Session {
    /// Serves the connection until the agent leaves or the server shuts down.
    pub async fn run<S, R, E>(mut self, mut sink: S, mut stream: R)
    where
        S: Sink<Message> + Unpin,
        R: Stream<Item = Result<Message, E>> + Unpin,
    {
        let mut conn = Connection::default();
        let mut pending: FuturesOrdered<Acked> = FuturesOrdered::new();
        let cancel = self.cancel.clone();
        loop {
            tokio::select! {
                _ = cancel.cancelled() => break,
                Some(done) = pending.next(), if !pending.is_empty() => {
                    if sink.send(text(&ack_message(done))).await.is_err() {
                        return;
                    }
                }
                event = self.events.recv() => {
                    if !self.push_event(&mut sink, &conn, event).await {
                        return;
                    }
                }
                frame = stream.next(), if pending.len() < MAX_IN_FLIGHT => {
                    let reply = match frame {
                        Some(Ok(Message::Text(t))) => self.handle(t.as_str(), &mut conn, &mut pending).await,
                        Some(Ok(Message::Binary(_))) => Some(error_message(None, ErrorCode::InvalidMessage, "binary frames are not part of the protocol", None)),
                        Some(Ok(Message::Ping(_) | Message::Pong(_))) => None,
                        Some(Ok(Message::Close(_)) | Err(_)) | None => return,
                    };
                    let welcomed = matches!(reply, Some(ServerMessage::Welcome { .. }));
                    if let Some(reply) = reply
                        && sink.send(text(&reply)).await.is_err()
                    {
                        return;
                    }
                    if welcomed && !self.send_deployment(&mut sink, &conn).await {
                        return;
                    }
                }
            }
        }
        // Shutting down: acknowledge what commits, then close.
        let drain = async {
            while let Some(done) = pending.next().await {
                if sink.send(text(&ack_message(done))).await.is_err() {
                    return;
                }
            }
        };
        let _ = tokio::time::timeout(DRAIN_TIMEOUT, drain).await;
        let _ = sink.send(Message::Close(None)).await;
    }

    /// Handles one text frame: queues its command (the ack comes later, in order) or returns
    /// the immediate reply.
    async fn handle(
        &mut self,
        text: &str,
        conn: &mut Connection,
        pending: &mut FuturesOrdered<Acked>,
    ) -> Option<ServerMessage> {
        let msg: AgentMessage = match serde_json::from_str(text) {
            Ok(m) => m,
            Err(e) => return Some(undecodable(text, &e, conn)),
        };
        let queued = match msg {
            AgentMessage::Hello {
                protocol,
                agent,
                baseline,
            } => {
                return Some(self.hello(protocol, agent, baseline, &mut conn.agent).await);
            }
            _ if conn.agent.is_none() => {
                return Some(error_message(
                    None,
                    ErrorCode::InvalidMessage,
                    "send hello first",
                    None,
                ));
            }
            AgentMessage::Begin {
                seq,
                episode,
                policy_version,
                purpose,
            } => {
                let begun = Begun {
                    policy_version,
                    purpose,
                };
                self.begin(conn, seq, episode, begun).await
            }
            AgentMessage::Step {
                seq,
                episode,
                index,
                state,
                action,
                cost,
            } => {
                let step = StepWrite {
                    run_id: self.run_id.clone(),
                    episode_id: episode.into(),
                    index,
                    state,
                    action,
                    cost,
                };
                self.step(conn, seq, episode, step).await
            }
            AgentMessage::End {
                seq,
                episode,
                final_state,
                terminal,
                success,
                trace,
            } => {
                let end = EndWrite {
                    run_id: self.run_id.clone(),
                    spec: self.spec.clone(),
                    episode_id: episode.into(),
                    final_state,
                    terminal,
                    success,
                    trace,
                };
                self.end(conn, seq, episode, end).await
            }
            AgentMessage::Abandon { seq, episode } => self.abandon(conn, seq, episode).await,
        };
        match queued {
            Ok(ack) => {
                pending.push_back(ack);
                None
            }
            Err(reply) => Some(*reply),
        }
    }

    /// `begin`: a fresh ledger for the episode, then the writer opens it.
    async fn begin(&self, conn: &mut Connection, seq: u64, episode: Uuid, begun: Begun) -> Queued {
        accept_seq(conn, seq)?;
        conn.restart(episode);
        let agent = conn.agent.clone().unwrap_or_else(|| AgentName::from(""));
        let answer = self
            .writer
            .begin(self.run_id.clone(), agent, episode.into(), begun)
            .await
            .map_err(|e| Box::new(write_error(seq, e)))?;
        Ok(acked(seq, answer))
    }

    /// `step`: checked against the spec, then queued; its ledger learns its fate.
    async fn step(
        &self,
        conn: &mut Connection,
        seq: u64,
        episode: Uuid,
        step: StepWrite,
    ) -> Queued {
        let ledger = conn.ledger(episode);
        let index = step.index;
        if let Err(e) = check_step(&self.spec, index, &step.state, step.action, step.cost) {
            ledger.refuse(format!("step {index}: {e}"));
            return Err(Box::new(invalid_field(Some(seq), e)));
        }
        if let Err(reply) = accept_seq(conn, seq) {
            ledger.refuse(format!("step {index}: seq did not increase"));
            return Err(reply);
        }
        match self.writer.step(step).await {
            Ok(answer) => {
                ledger.submitted();
                let telemetry = self.telemetry.clone();
                Ok(acked(
                    seq,
                    answer.map(move |r| {
                        if matches!(r, Ok(StepOutcome::Stored)) {
                            telemetry.step_stored();
                        }
                        let result = r.map(drop);
                        ledger.answered(index, &result);
                        result
                    }),
                ))
            }
            Err(e) => {
                ledger.refuse(format!("step {index}: {e}"));
                Err(Box::new(write_error(seq, e)))
            }
        }
    }

    /// `end`: waits for the episode's outstanding steps on this connection, and is refused
    /// if one of them was; then the writer assembles and stores the episode.
    async fn end(&self, conn: &mut Connection, seq: u64, episode: Uuid, end: EndWrite) -> Queued {
        if let Err(e) = check_state(&self.spec, &end.final_state, "final_state") {
            return Err(Box::new(invalid_field(Some(seq), e)));
        }
        accept_seq(conn, seq)?;
        // The ledger stays after the end: a repeated end is refused like the first until a
        // new begin, and does not assemble the committed prefix of an episode that misses a
        // step.
        let Some(ledger) = conn.ledger_for_end(episode) else {
            // Nothing of this episode was sent on this connection (a resume after all its
            // steps were committed): nothing to wait for.
            let answer = self
                .writer
                .end(end)
                .await
                .map_err(|e| Box::new(write_error(seq, e)))?;
            return Ok(acked(seq, counted(self.telemetry.clone(), answer)));
        };
        let writer = self.writer.clone();
        let telemetry = self.telemetry.clone();
        Ok(acked(seq, async move {
            if let Some(reason) = ledger.settle().await {
                return Err(incomplete(episode, &reason));
            }
            counted(telemetry, writer.end(end).await?).await
        }))
    }

    /// `abandon`: the writer drops the open episode and its steps.
    async fn abandon(&self, conn: &mut Connection, seq: u64, episode: Uuid) -> Queued {
        accept_seq(conn, seq)?;
        let answer = self
            .writer
            .abandon(self.run_id.clone(), episode.into())
            .await
            .map_err(|e| Box::new(write_error(seq, e)))?;
        Ok(acked(seq, answer))
    }

    /// Pushes a policy or deployment change of this run to a welcomed agent; false if the
    /// socket is gone.
    async fn push_event<S: Sink<Message> + Unpin>(
        &self,
        sink: &mut S,
        conn: &Connection,
        event: Result<ServerEvent, broadcast::error::RecvError>,
    ) -> bool {
        if conn.agent.is_none() {
            return true;
        }
        match event {
            Ok(ServerEvent::Policy(p)) if p.run_id == self.run_id => {
                let push = ServerMessage::Policy {
                    version: p.version,
                    content_hash: p.content_hash,
                };
                // The newest version is part of the deployment.
                sink.send(text(&push)).await.is_ok() && self.send_deployment(sink, conn).await
            }
            Ok(ServerEvent::Deployment(d)) if d.run_id == self.run_id => {
                self.send_deployment(sink, conn).await
            }
            Ok(_) | Err(_) => true,
        }
    }

    /// Sends the run's deployment and the agent's slot; false if the socket is gone. A failure
    /// to read them is logged and skipped (the agent also polls them over HTTP).
    async fn send_deployment<S: Sink<Message> + Unpin>(
        &self,
        sink: &mut S,
        conn: &Connection,
    ) -> bool {
        let Some(agent) = &conn.agent else {
            return true;
        };
        let retry = Duration::from_secs(1);
        match slot_and_deployment(&self.readers, &self.writer, &self.run_id, agent, retry).await {
            Ok((slot, stored)) => {
                let message = ServerMessage::Deployment {
                    slot,
                    deployment: stored.deployment,
                };
                sink.send(text(&message)).await.is_ok()
            }
            Err(e) => {
                tracing::warn!(error = ?e, run = %self.run_id, "reading the deployment for an agent");
                true
            }
        }
    }

    async fn hello(
        &self,
        protocol: u32,
        name: AgentName,
        has_baseline: Option<bool>,
        agent: &mut Option<AgentName>,
    ) -> ServerMessage {
        if agent.is_some() {
            return error_message(
                None,
                ErrorCode::InvalidMessage,
                "hello was already sent",
                None,
            );
        }
        if protocol != WS_PROTOCOL {
            return error_message(
                None,
                ErrorCode::UnsupportedProtocol,
                format!("protocol: this server speaks {WS_PROTOCOL}, got {protocol}"),
                Some("protocol".into()),
            );
        }
        if !valid_agent_name(name.as_str()) {
            return invalid_field(
                None,
                FieldError::new("agent", "must be 1 to 64 printable characters"),
            );
        }
        self.seen(&name, has_baseline).await;
        let open = match db::episodes::open_for_agent(&self.readers, &self.run_id, &name).await {
            // Another instance may have added steps while the agent streamed there: read them
            // again, and the resume point after that.
            Ok(open) if !open.is_empty() => {
                let ids = open.iter().map(|o| o.episode.clone()).collect();
                match self.writer.forget(ids).await {
                    Ok(()) => {
                        db::episodes::open_for_agent(&self.readers, &self.run_id, &name).await
                    }
                    Err(e) => Err(anyhow::anyhow!("{e}")),
                }
            }
            other => other,
        };
        let policy = db::policies::get(&self.readers, &self.run_id, None).await;
        match (open, policy) {
            (Ok(open_episodes), Ok(policy)) => {
                *agent = Some(name);
                ServerMessage::Welcome {
                    protocol: WS_PROTOCOL,
                    run_id: self.run_id.clone(),
                    policy: policy.map(|p| PolicyRef {
                        version: p.version,
                        content_hash: p.content_hash,
                    }),
                    open_episodes,
                }
            }
            (Err(e), _) | (_, Err(e)) => {
                tracing::error!(error = ?e, "reading the resume point");
                error_message(None, ErrorCode::Internal, "internal server error", None)
            }
        }
    }

    /// Records the agent as seen, with what it said of its baseline. A failure is logged and
    /// skipped: the agent's assignment polls say the same.
    async fn seen(&self, agent: &AgentName, has_baseline: Option<bool>) {
        let sighting = Sighting {
            key: AgentKey {
                run: self.run_id.clone(),
                agent: agent.clone(),
            },
            has_baseline,
            episode: None,
        };
        if let Err(e) = self.writer.agent_seen(sighting).await {
            tracing::warn!(error = %e, run = %self.run_id, "recording an agent's hello");
        }
    }
}

/// Takes `seq` as the connection's newest, refusing one that does not increase.
fn accept_seq(conn: &mut Connection, seq: u64) -> Result<(), Box<ServerMessage>> {
    if seq <= conn.last_seq {
        return Err(Box::new(invalid_field(
            Some(seq),
            FieldError::new(
                "seq",
                format!("must increase; {seq} after {}", conn.last_seq),
            ),
        )));
    }
    conn.last_seq = seq;
    Ok(())
}

/// The reply to a frame that is not a valid agent message. If it may be a step, the episode
/// it may belong to (any open one, when that cannot be read) is missing a step.
fn undecodable(text: &str, e: &serde_json::Error, conn: &mut Connection) -> ServerMessage {
    let read = Undecodable::read(text);
    let reason = format!("an undecodable step: {e}");
    match read.episode {
        Some(Some(episode)) => conn.ledger(episode).refuse(reason),
        Some(None) => conn.refuse_all(&reason),
        None => {}
    }
    error_message(read.seq, ErrorCode::InvalidMessage, e.to_string(), None)
}

/// What can be read of a frame that is not a valid agent message.
struct Undecodable {
    /// Its `seq`, if it has a readable one.
    seq: Option<u64>,
    /// `None` if it is surely not a step; `Some(None)` if it may be a step of any episode;
    /// `Some(Some(id))` if it is a step of that episode.
    episode: Option<Option<Uuid>>,
}

impl Undecodable {
    fn read(text: &str) -> Self {
        let Ok(serde_json::Value::Object(v)) = serde_json::from_str::<serde_json::Value>(text)
        else {
            return Self {
                seq: None,
                episode: Some(None),
            };
        };
        let seq = v.get("seq").and_then(serde_json::Value::as_u64);
        let episode = match v.get("type").and_then(serde_json::Value::as_str) {
            Some("step") | None => Some(
                v.get("episode")
                    .and_then(serde_json::Value::as_str)
                    .and_then(|e| Uuid::parse_str(e).ok()),
            ),
            Some(_) => None,
        };
        Self { seq, episode }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::db::runs::{NewRun, insert};
    use crate::hub::Hub;
    use futures::channel::mpsc;

    fn frame(v: serde_json::Value) -> Result<Message, std::convert::Infallible> {
        Ok(Message::Text(v.to_string().into()))
    }

    async fn next_json(rx: &mut mpsc::UnboundedReceiver<Message>) -> serde_json::Value {
        let m = tokio::time::timeout(Duration::from_secs(10), rx.next())
            .await
            .expect("a reply within 10 s")
            .expect("the session is open");
        match m {
            Message::Text(t) => serde_json::from_str(t.as_str()).unwrap(),
            other => panic!("expected text, got {other:?}"),
        }
    }

    #[tokio::test]
    async fn a_session_over_channels_acknowledges_in_order_and_stores_the_episode() {
        let dir = tempfile::tempdir().unwrap();
        let mut store = db::open(&dir.path().join("t.sqlite"), None).await.unwrap();
        let spec = qbatch_core::presets::rotate();
        let run = NewRun {
            id: "r1".into(),
            name: "r".into(),
            spec: spec.clone(),
            seed: 1,
            token_digest: [1; 32],
            deployment: Default::default(),
        };
        insert(&mut store.writer.conn, &run).await.unwrap();
        let hub = Hub::new();
        let stop = CancellationToken::new();
        let (writer, task) = Writer::start(store.writer, 16, hub.clone(), stop.clone(), false);
        let session = Session {
            writer,
            readers: store.readers.clone(),
            events: hub.subscribe(),
            run_id: "r1".into(),
            spec: Arc::new(spec),
            cancel: CancellationToken::new(),
            telemetry: Telemetry::new("test"),
        };
        let (to_agent, mut from_server) = mpsc::unbounded::<Message>();
        let (to_server, incoming) = mpsc::unbounded();
        let served = tokio::spawn(session.run(to_agent, incoming));

        let id = uuid::Uuid::new_v4();
        to_server
            .unbounded_send(frame(
                serde_json::json!({"type": "hello", "protocol": 1, "agent": "a"}),
            ))
            .unwrap();
        assert_eq!(next_json(&mut from_server).await["type"], "welcome");
        let msgs = [
            serde_json::json!({"type": "begin", "seq": 1, "episode": id}),
            serde_json::json!({"type": "step", "seq": 2, "episode": id, "index": 0, "state": [1.0, 0.0], "action": 1, "cost": 0.01}),
            serde_json::json!({"type": "step", "seq": 3, "episode": id, "index": 1, "state": [0.9, 0.5], "action": 2, "cost": 0.01}),
            serde_json::json!({"type": "end", "seq": 4, "episode": id, "final_state": [0.8, 0.5], "terminal": true}),
        ];
        for m in msgs {
            to_server.unbounded_send(frame(m)).unwrap();
        }
        for seq in 1..=4 {
            let ack = next_json(&mut from_server).await;
            assert_eq!(ack, serde_json::json!({"type": "ack", "seq": seq}));
        }
        drop(to_server);
        served.await.unwrap();
        let stored = db::episodes::detail(&store.readers, &"r1".into(), &id.into())
            .await
            .unwrap()
            .unwrap();
        assert_eq!(stored.actions, vec![1, 2]);
        assert!(stored.terminal);
        stop.cancel();
        task.await.unwrap();
    }
}
