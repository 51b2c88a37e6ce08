//! `/api/runs/{id}/ws`: agents stream episodes step by step (protocol in `docs/protocol.md`).
//!
//! The session loop is generic over a `Sink` and a `Stream` of messages so it is tested with
//! in-memory channels. Commands are submitted to the writer in arrival order and acknowledged
//! in that order once committed, while later frames keep arriving (the writer commits them in
//! groups). The resume point a reconnecting agent gets in `welcome` is read from the database.
//!
//! A refused `step` leaves its episode incomplete on this connection: the connection keeps a
//! [`Ledger`] per episode since its last `begin`, and an `end` first waits for that episode's
//! outstanding steps, then is refused (`episode_incomplete`) if any of them was refused, so no
//! episode with a missing step is ever assembled. A new `begin` starts a fresh ledger, for an
//! agent that resends the steps from the committed count.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::Router;
use axum::extract::State;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{Message, WebSocketUpgrade};
use axum::http::{HeaderMap, header};
use axum::response::Response;
use axum::routing::get;
use futures::future::BoxFuture;
use futures::stream::FuturesOrdered;
use futures::{FutureExt, Sink, SinkExt, Stream, StreamExt};
use qbatch_core::TaskSpec;
use sqlx::SqlitePool;
use tokio::sync::{Notify, broadcast};
use tokio_util::sync::CancellationToken;
use uuid::Uuid;

use super::deployment::slot_and_deployment;
use crate::db;
use crate::db::episodes::Begun;
use crate::error::{ApiError, ApiPath, ErrorBody};
use crate::hub::ServerEvent;
use crate::ingest::{check_state, check_step, valid_agent_name};
use crate::state::AppState;
use crate::wire::{AgentMessage, PolicyRef, ServerMessage, WS_PROTOCOL};
use crate::writer::{Change, Command, EndWrite, StepWrite, WriteError, Writer};

/// Commands a connection may have waiting for their commit before it stops reading.
const MAX_IN_FLIGHT: usize = 1024;
/// How long a closing session waits for its last commits to be acknowledged.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(5);

/// The routes of this module.
pub fn router() -> Router<AppState> {
    Router::new().route("/runs/{id}/ws", get(upgrade))
}

/// Whether the `Origin` header, if any, names this server (`Host`). Agents send none;
/// a browser page of another site is refused.
pub fn origin_allowed(headers: &HeaderMap) -> bool {
    let Some(origin) = headers.get(header::ORIGIN) else {
        return true;
    };
    let (Ok(origin), Some(Ok(host))) = (
        origin.to_str(),
        headers.get(header::HOST).map(|h| h.to_str()),
    ) else {
        return false;
    };
    let authority = origin
        .strip_prefix("http://")
        .or_else(|| origin.strip_prefix("https://"));
    authority.is_some_and(|a| a.eq_ignore_ascii_case(host))
}

/// Upgrade to the streaming protocol (the run's agent token, in the `Authorization` header).
#[utoipa::path(get, path = "/api/runs/{id}/ws", tag = "episodes",
    params(("id" = String, Path, description = "run id")), security(("agent" = [])),
    responses((status = 101, description = "switching to the WebSocket protocol"), (status = 400, body = ErrorBody),
        (status = 401, body = ErrorBody), (status = 403, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn upgrade(
    State(state): State<AppState>,
    headers: HeaderMap,
    ApiPath(id): ApiPath<String>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    if !origin_allowed(&headers) {
        return Err(ApiError::Forbidden(
            "WebSocket upgrade from a foreign Origin".into(),
        ));
    }
    let access = state.agent(&headers, &id).await?;
    let ws = ws.map_err(|r| ApiError::Invalid {
        code: "invalid_request",
        field: None,
        detail: format!("expected a WebSocket upgrade: {}", r.body_text()),
    })?;
    let session = Session {
        writer: state.writer.clone(),
        readers: state.readers.clone(),
        events: state.hub.subscribe(),
        run_id: access.run_id,
        spec: access.spec,
        cancel: state.cancel.clone(),
    };
    let limit = state.settings.limits.max_ws_message_bytes;
    let tracker = state.tracker.clone();
    Ok(ws
        .read_buffer_size(crate::wire::WS_READ_BUFFER_BYTES)
        .max_message_size(limit)
        .max_frame_size(limit)
        .on_upgrade(move |socket| {
            tracker.track_future(async move {
                let (sink, stream) = socket.split();
                session.run(sink, stream).await;
            })
        }))
}

/// One agent connection.
pub struct Session {
    /// The writer.
    pub writer: Writer,
    /// Readers, for the resume point.
    pub readers: SqlitePool,
    /// Subscribed before `welcome`, so no policy push is missed.
    pub events: broadcast::Receiver<ServerEvent>,
    /// The run.
    pub run_id: String,
    /// Its spec.
    pub spec: Arc<TaskSpec>,
    /// Ends the session at shutdown.
    pub cancel: CancellationToken,
}

type Outcome = (u64, Result<(), WriteError>);

/// What one connection knows of one episode since its last `begin`: how many of its steps
/// still wait for their commit, and the first refusal of one of them.
#[derive(Default)]
struct Ledger {
    /// A std mutex, not a Tokio one: it is never held across an `.await`.
    state: Mutex<LedgerState>,
    /// Woken whenever an outstanding step is answered.
    settled: Notify,
}

#[derive(Default)]
struct LedgerState {
    outstanding: usize,
    refused: Option<String>,
}

impl Ledger {
    fn lock(&self) -> std::sync::MutexGuard<'_, LedgerState> {
        // The state stays consistent even if a holder panicked: every update is one assignment.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Records a refused step (the first reason is kept).
    fn refuse(&self, reason: String) {
        self.lock().refused.get_or_insert(reason);
    }

    /// A step was submitted to the writer.
    fn submitted(&self) {
        self.lock().outstanding += 1;
    }

    /// A submitted step was answered.
    fn answered(&self, index: u32, result: &Result<(), WriteError>) {
        {
            let mut state = self.lock();
            state.outstanding -= 1;
            if let Err(e) = result {
                state
                    .refused
                    .get_or_insert_with(|| format!("step {index}: {e}"));
            }
        }
        self.settled.notify_waiters();
    }

    /// Waits until every submitted step is answered; the first refusal, if any.
    async fn settle(&self) -> Option<String> {
        loop {
            let answered = self.settled.notified();
            {
                let state = self.lock();
                if state.outstanding == 0 {
                    return state.refused.clone();
                }
            }
            answered.await;
        }
    }
}

/// The refusal of an `end` whose episode had a step refused on this connection.
fn incomplete(episode: Uuid, reason: &str) -> WriteError {
    WriteError::Invalid {
        code: "episode_incomplete",
        field: Some("episode".into()),
        detail: format!(
            "episode {episode}: not stored, a step was refused on this connection ({reason}); \
             send begin and the steps from the committed step count again"
        ),
    }
}

/// The per-connection state of a session.
#[derive(Default)]
struct Connection {
    /// The agent's name, once `hello` was accepted.
    agent: Option<String>,
    /// The highest sequence number accepted.
    last_seq: u64,
    /// The episodes with a `begin` or a `step` on this connection, since their last `begin`.
    ledgers: HashMap<Uuid, Arc<Ledger>>,
}

/// Ledgers kept before the ones that say nothing are dropped.
const QUIET_LEDGERS_KEPT: usize = 64;

impl Connection {
    fn ledger(&mut self, episode: Uuid) -> Arc<Ledger> {
        self.ledgers.entry(episode).or_default().clone()
    }

    /// The episode's ledger for an `end`, left in place. Once there are many, the ledgers with
    /// nothing outstanding and nothing refused are dropped: they say what no ledger says.
    fn ledger_for_end(&mut self, episode: Uuid) -> Option<Arc<Ledger>> {
        if self.ledgers.len() > QUIET_LEDGERS_KEPT {
            self.ledgers.retain(|id, l| {
                let state = l.lock();
                *id == episode || state.outstanding > 0 || state.refused.is_some()
            });
        }
        self.ledgers.get(&episode).cloned()
    }
}

fn text(msg: &ServerMessage) -> Message {
    Message::Text(serde_json::to_string(msg).unwrap_or_default().into())
}

fn error_message(
    seq: Option<u64>,
    error: &str,
    detail: impl Into<String>,
    field: Option<String>,
) -> ServerMessage {
    ServerMessage::Error {
        seq,
        error: error.into(),
        detail: detail.into(),
        field,
    }
}

fn write_error(seq: u64, e: WriteError) -> ServerMessage {
    let api = e.into_api(Duration::from_secs(1));
    let body = api.body();
    error_message(Some(seq), &body.error, body.detail, body.field)
}

impl Session {
    /// Serves the connection until the agent leaves or the server shuts down.
    pub async fn run<S, R, E>(mut self, mut sink: S, mut stream: R)
    where
        S: Sink<Message> + Unpin,
        R: Stream<Item = Result<Message, E>> + Unpin,
    {
        let mut conn = Connection::default();
        let mut pending: FuturesOrdered<BoxFuture<'static, Outcome>> = FuturesOrdered::new();
        let cancel = self.cancel.clone();
        loop {
            tokio::select! {
                _ = cancel.cancelled() => break,
                Some((seq, result)) = pending.next(), if !pending.is_empty() => {
                    let reply = match result {
                        Ok(()) => ServerMessage::Ack { seq },
                        Err(e) => write_error(seq, e),
                    };
                    if sink.send(text(&reply)).await.is_err() {
                        return;
                    }
                }
                event = self.events.recv() => match event {
                    Ok(ServerEvent::Policy(p)) if p.run_id == self.run_id && conn.agent.is_some() => {
                        let push = ServerMessage::Policy { version: p.version, content_hash: p.content_hash };
                        if sink.send(text(&push)).await.is_err() {
                            return;
                        }
                        // The newest version is part of the deployment.
                        if !self.send_deployment(&mut sink, &conn).await {
                            return;
                        }
                    }
                    Ok(ServerEvent::Deployment(d)) if d.run_id == self.run_id && conn.agent.is_some() => {
                        if !self.send_deployment(&mut sink, &conn).await {
                            return;
                        }
                    }
                    Ok(_) | Err(broadcast::error::RecvError::Lagged(_)) => {}
                    Err(broadcast::error::RecvError::Closed) => {}
                },
                frame = stream.next(), if pending.len() < MAX_IN_FLIGHT => {
                    let frame = match frame {
                        Some(Ok(f)) => f,
                        Some(Err(_)) | None => return,
                    };
                    let reply = match frame {
                        Message::Text(t) => self.handle(t.as_str(), &mut conn, &mut pending).await,
                        Message::Binary(_) => Some(error_message(None, "invalid_message", "binary frames are not part of the protocol", None)),
                        Message::Close(_) => return,
                        Message::Ping(_) | Message::Pong(_) => None,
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
            while let Some((seq, result)) = pending.next().await {
                let reply = match result {
                    Ok(()) => ServerMessage::Ack { seq },
                    Err(e) => write_error(seq, e),
                };
                if sink.send(text(&reply)).await.is_err() {
                    return;
                }
            }
        };
        let _ = tokio::time::timeout(DRAIN_TIMEOUT, drain).await;
        let _ = sink.send(Message::Close(None)).await;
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

    /// Handles one text frame; returns an immediate reply, if any (acks come later).
    async fn handle(
        &mut self,
        text: &str,
        conn: &mut Connection,
        pending: &mut FuturesOrdered<BoxFuture<'static, Outcome>>,
    ) -> Option<ServerMessage> {
        let msg: AgentMessage = match serde_json::from_str(text) {
            Ok(m) => m,
            Err(e) => {
                let undecodable = Undecodable::read(text);
                let reason = format!("an undecodable step: {e}");
                match undecodable.episode {
                    Some(Some(episode)) => conn.ledger(episode).refuse(reason),
                    // A step of an unknown episode: any open one may miss it.
                    Some(None) => conn.ledgers.values().for_each(|l| l.refuse(reason.clone())),
                    None => {}
                }
                return Some(error_message(
                    undecodable.seq,
                    "invalid_message",
                    e.to_string(),
                    None,
                ));
            }
        };
        let (seq, command) = match msg {
            AgentMessage::Hello {
                protocol,
                agent: name,
            } => {
                return Some(self.hello(protocol, name, &mut conn.agent).await);
            }
            _ if conn.agent.is_none() => {
                return Some(error_message(
                    None,
                    "invalid_message",
                    "send hello first",
                    None,
                ));
            }
            AgentMessage::Begin {
                seq,
                episode,
                policy_version,
                purpose,
            } => (
                seq,
                Msg::Begin(
                    episode,
                    Begun {
                        policy_version,
                        purpose,
                    },
                ),
            ),
            AgentMessage::Step {
                seq,
                episode,
                index,
                state,
                action,
                cost,
            } => {
                if let Err(m) = check_step(&self.spec, index, &state, action, cost) {
                    conn.ledger(episode)
                        .refuse(format!("step {index}: {}", m.1));
                    return Some(error_message(Some(seq), "invalid_message", m.1, Some(m.0)));
                }
                (
                    seq,
                    Msg::Step(
                        episode,
                        StepWrite {
                            run_id: self.run_id.clone(),
                            episode_id: episode.to_string(),
                            index,
                            state,
                            action,
                            cost,
                        },
                    ),
                )
            }
            AgentMessage::End {
                seq,
                episode,
                final_state,
                terminal,
                success,
                trace,
            } => {
                if let Err(m) = check_state(&self.spec, &final_state) {
                    return Some(error_message(
                        Some(seq),
                        "invalid_message",
                        format!("final_state{m}"),
                        Some("final_state".into()),
                    ));
                }
                (
                    seq,
                    Msg::End(
                        episode,
                        EndWrite {
                            run_id: self.run_id.clone(),
                            spec: self.spec.clone(),
                            episode_id: episode.to_string(),
                            final_state,
                            terminal,
                            success,
                            trace,
                        },
                    ),
                )
            }
        };
        if seq <= conn.last_seq {
            if let Msg::Step(episode, step) = &command {
                conn.ledger(*episode)
                    .refuse(format!("step {}: seq did not increase", step.index));
            }
            let last_seq = conn.last_seq;
            return Some(error_message(
                Some(seq),
                "invalid_message",
                format!("seq: must increase; {seq} after {last_seq}"),
                Some("seq".into()),
            ));
        }
        conn.last_seq = seq;
        let name = conn.agent.clone().unwrap_or_default();
        let submitted = match command {
            Msg::Begin(episode, begun) => {
                conn.ledgers.insert(episode, Arc::default());
                self.writer
                    .submit(|reply| {
                        Change::Begin {
                            run_id: self.run_id.clone(),
                            agent: name,
                            episode_id: episode.to_string(),
                            begun,
                            reply,
                        }
                        .into()
                    })
                    .await
                    .map(|rx| {
                        rx.map(|r| r.unwrap_or(Err(WriteError::Closed)).map(drop))
                            .boxed()
                    })
            }
            Msg::Step(episode, step) => {
                let ledger = conn.ledger(episode);
                let index = step.index;
                match self.writer.submit(|reply| Command::Step(step, reply)).await {
                    Ok(rx) => {
                        ledger.submitted();
                        Ok(rx
                            .map(move |r| {
                                let result = r.unwrap_or(Err(WriteError::Closed)).map(drop);
                                ledger.answered(index, &result);
                                result
                            })
                            .boxed())
                    }
                    Err(e) => {
                        ledger.refuse(format!("step {index}: {e}"));
                        Err(e)
                    }
                }
            }
            // The ledger stays after the end: a repeated end is refused like the first until
            // a new begin, and does not assemble the committed prefix of an episode that
            // misses a step.
            Msg::End(episode, end) => match conn.ledger_for_end(episode) {
                // Nothing of this episode was sent on this connection (a resume after all
                // its steps were committed): nothing to wait for.
                None => self
                    .writer
                    .submit(|reply| Change::End(end, reply).into())
                    .await
                    .map(|rx| {
                        rx.map(|r| r.unwrap_or(Err(WriteError::Closed)).map(drop))
                            .boxed()
                    }),
                Some(ledger) => {
                    let writer = self.writer.clone();
                    Ok(async move {
                        if let Some(reason) = ledger.settle().await {
                            return Err(incomplete(episode, &reason));
                        }
                        match writer.submit(|reply| Change::End(end, reply).into()).await {
                            Ok(rx) => rx.await.unwrap_or(Err(WriteError::Closed)).map(drop),
                            Err(e) => Err(e),
                        }
                    }
                    .boxed())
                }
            },
        };
        match submitted {
            Ok(answer) => {
                pending.push_back(answer.map(move |r| (seq, r)).boxed());
                None
            }
            Err(e) => Some(write_error(seq, e)),
        }
    }

    async fn hello(
        &self,
        protocol: u32,
        name: String,
        agent: &mut Option<String>,
    ) -> ServerMessage {
        if agent.is_some() {
            return error_message(None, "invalid_message", "hello was already sent", None);
        }
        if protocol != WS_PROTOCOL {
            return error_message(
                None,
                "unsupported_protocol",
                format!("protocol: this server speaks {WS_PROTOCOL}, got {protocol}"),
                Some("protocol".into()),
            );
        }
        if !valid_agent_name(&name) {
            return error_message(
                None,
                "invalid_message",
                "agent: must be 1 to 64 printable characters",
                Some("agent".into()),
            );
        }
        let open = db::episodes::open_for_agent(&self.readers, &self.run_id, &name).await;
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
                error_message(None, "internal", "internal server error", None)
            }
        }
    }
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

enum Msg {
    Begin(Uuid, Begun),
    Step(Uuid, StepWrite),
    End(Uuid, EndWrite),
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::db::runs::{NewRun, insert};
    use crate::hub::Hub;
    use futures::channel::mpsc;

    #[test]
    fn many_ledgers_keep_only_those_with_something_to_say() {
        let mut conn = Connection::default();
        let refused = Uuid::new_v4();
        let outstanding = Uuid::new_v4();
        conn.ledger(refused).refuse("step 3: a gap".into());
        conn.ledger(outstanding).submitted();
        for _ in 0..QUIET_LEDGERS_KEPT {
            conn.ledger(Uuid::new_v4());
        }
        let ending = Uuid::new_v4();
        conn.ledger(ending);
        assert!(conn.ledger_for_end(ending).is_some());
        assert_eq!(conn.ledgers.len(), 3, "the quiet ones are dropped");
        assert!(
            conn.ledger_for_end(refused)
                .is_some_and(|l| l.lock().refused.is_some())
        );
        assert!(conn.ledgers.contains_key(&outstanding));
    }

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
        insert(&mut store.writer, &run).await.unwrap();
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
        let stored = db::episodes::detail(&store.readers, "r1", &id.to_string())
            .await
            .unwrap()
            .unwrap();
        assert_eq!(stored.actions, vec![1, 2]);
        assert!(stored.terminal);
        stop.cancel();
        task.await.unwrap();
    }
}
