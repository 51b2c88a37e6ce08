//! Step streaming over the WebSocket: N agents, each sending R steps per second, open-loop.
//!
//! Every agent has its own connection. Its sender sends step j of the run at its intended time
//! `start + offset + j / R` (episodes of `steps` steps, each opened with `begin` just before its
//! first step and closed with `end` right after its last) whatever the acknowledgements are
//! doing; its receiver matches each `ack` (they come in `seq` order) to the intended send time of
//! that message, so a stall in the server shows as latency rather than as a slower sender.
//! After the sending time, the receiver waits up to `ack_timeout` for what is outstanding; what
//! never comes is counted as `unacknowledged`.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use futures::{SinkExt, StreamExt};
use serde_json::Value;
use tokio::sync::mpsc;
use tokio::time::Instant;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::protocol::WebSocketConfig;
use tokio_util::sync::CancellationToken;

use super::episodes::EpisodeBank;
use super::tally::Tally;
use super::target::{RunAccess, Target};

/// A streaming workload.
#[derive(Debug, Clone)]
pub struct StreamLoad {
    /// Agents (connections).
    pub agents: usize,
    /// Steps per second each agent sends.
    pub steps_per_second: f64,
    /// How long steps are sent.
    pub duration: Duration,
    /// How long to wait for outstanding acknowledgements after the sending time.
    pub ack_timeout: Duration,
    /// Ends the sending early when cancelled (e.g. when a training phase finishes).
    pub stop: Option<CancellationToken>,
}

#[derive(Debug, Clone, Copy)]
struct Sent {
    seq: u64,
    due: Instant,
    step: bool,
}

/// Runs the workload; returns what was acknowledged and the seconds of sending.
pub async fn run(
    target: &Target,
    access: &RunAccess,
    bank: Arc<EpisodeBank>,
    load: &StreamLoad,
) -> anyhow::Result<(Tally, f64)> {
    run_spread(std::slice::from_ref(target), access, bank, load).await
}

/// [`run`] with the agents spread round-robin over `targets` (servers that share the run's
/// database): agent i connects to `targets[i % targets.len()]`.
pub async fn run_spread(
    targets: &[Target],
    access: &RunAccess,
    bank: Arc<EpisodeBank>,
    load: &StreamLoad,
) -> anyhow::Result<(Tally, f64)> {
    anyhow::ensure!(!targets.is_empty(), "at least one server is needed");
    anyhow::ensure!(load.agents >= 1, "at least one agent is needed");
    anyhow::ensure!(
        load.steps_per_second > 0.0 && load.steps_per_second.is_finite(),
        "steps per second must be positive, got {}",
        load.steps_per_second
    );
    // Connect everyone first, so connection set-up is not part of the timed load.
    let mut sockets = Vec::with_capacity(load.agents);
    for i in 0..load.agents {
        sockets.push(connect(&targets[i % targets.len()], access, i).await?);
    }
    let start = Instant::now() + Duration::from_millis(50);
    let end = start + load.duration;
    let period = Duration::from_secs_f64(1.0 / load.steps_per_second);
    let mut tasks = Vec::with_capacity(load.agents);
    for (i, socket) in sockets.into_iter().enumerate() {
        let offset = period.mul_f64(i as f64 / load.agents as f64);
        let bank = bank.clone();
        let ack_timeout = load.ack_timeout;
        let stop = load.stop.clone().unwrap_or_default();
        tasks.push(tokio::spawn(async move {
            agent(
                socket,
                bank,
                i,
                start + offset,
                end,
                period,
                ack_timeout,
                stop,
            )
            .await
        }));
    }
    let mut total = Tally::default();
    for t in tasks {
        total.merge(t.await.context("an agent task panicked")?);
    }
    let sending = total.last_due.map_or(0.0, |last| {
        last.saturating_duration_since(start).as_secs_f64()
    });
    Ok((total, sending.max(period.as_secs_f64())))
}

type Socket =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn connect(target: &Target, access: &RunAccess, i: usize) -> anyhow::Result<Socket> {
    let mut request = target
        .ws_url(&access.run_id)
        .into_client_request()
        .context("the WebSocket URL")?;
    request.headers_mut().insert(
        "authorization",
        format!("Bearer {}", access.agent_token)
            .parse()
            .context("the token header")?,
    );
    let (mut socket, _) = tokio_tungstenite::connect_async_with_config(
        request,
        // A robot's small read buffer, not tungstenite's default.
        Some(WebSocketConfig::default().read_buffer_size(qbatch_core::wire::WS_READ_BUFFER_BYTES)),
        true,
    )
    .await
    .with_context(|| format!("agent {i}: connecting the WebSocket"))?;
    let hello = format!(r#"{{"type":"hello","protocol":1,"agent":"load-{i}"}}"#);
    socket.send(Message::text(hello)).await?;
    let welcome = tokio::time::timeout(Duration::from_secs(10), socket.next())
        .await
        .with_context(|| format!("agent {i}: no welcome within 10 s"))?;
    match welcome {
        Some(Ok(Message::Text(t))) if t.contains("\"welcome\"") => Ok(socket),
        other => anyhow::bail!("agent {i}: expected welcome, got {other:?}"),
    }
}

#[allow(clippy::too_many_arguments)]
async fn agent(
    socket: Socket,
    bank: Arc<EpisodeBank>,
    i: usize,
    first: Instant,
    end: Instant,
    period: Duration,
    ack_timeout: Duration,
    stop: CancellationToken,
) -> Tally {
    let (mut sink, mut stream) = socket.split();
    let (sent_tx, mut sent_rx) = mpsc::unbounded_channel::<Sent>();
    let steps = bank.shape.steps;
    let stop_receiving = stop.clone();
    let sender = async move {
        let mut tally = Tally::default();
        let mut seq = 0u64;
        let mut j = 0u64;
        let mut episode = 0usize;
        'episodes: loop {
            let t = bank.template(i * 31 + episode);
            let id = uuid::Uuid::new_v4();
            for index in 0..steps {
                let mut due = first + period.mul_f64(j as f64);
                if stop.is_cancelled() {
                    due = due.max(end);
                }
                if due >= end && index == 0 {
                    break 'episodes;
                }
                if index == 0 {
                    seq += 1;
                    let begin = format!(
                        r#"{{"type":"begin","seq":{seq},"episode":"{id}","policy_version":null}}"#
                    );
                    tokio::time::sleep_until(due).await;
                    if !send(
                        &mut sink,
                        &sent_tx,
                        begin,
                        Sent {
                            seq,
                            due,
                            step: false,
                        },
                    )
                    .await
                    {
                        break 'episodes;
                    }
                    tally.sent += 1;
                }
                if due >= end {
                    break;
                }
                seq += 1;
                let step = format!(
                    r#"{{"type":"step","seq":{seq},"episode":"{id}","index":{index},"state":{},"action":{},"cost":{}}}"#,
                    t.state_json[index], t.actions[index], t.cost_json[index]
                );
                tokio::time::sleep_until(due).await;
                if !send(
                    &mut sink,
                    &sent_tx,
                    step,
                    Sent {
                        seq,
                        due,
                        step: true,
                    },
                )
                .await
                {
                    break 'episodes;
                }
                tally.sent += 1;
                tally.last_due = Some(due);
                j += 1;
            }
            // Close the episode (after its last step, or cut short at the end of the load).
            let last = t.state_json.get(steps).map_or("[]", String::as_str);
            seq += 1;
            let close = format!(
                r#"{{"type":"end","seq":{seq},"episode":"{id}","final_state":{last},"terminal":false}}"#
            );
            let due = Instant::now();
            if !send(
                &mut sink,
                &sent_tx,
                close,
                Sent {
                    seq,
                    due,
                    step: false,
                },
            )
            .await
            {
                break;
            }
            tally.sent += 1;
            episode += 1;
            if Instant::now() >= end || stop.is_cancelled() {
                break;
            }
        }
        drop(sent_tx);
        (tally, sink)
    };
    let receiver = async move {
        let mut tally = Tally::default();
        let mut outstanding: VecDeque<Sent> = VecDeque::new();
        let mut sending = true;
        let mut deadline = end + ack_timeout;
        let mut cut = false;
        loop {
            if !sending && outstanding.is_empty() {
                break;
            }
            if !cut && stop_receiving.is_cancelled() {
                deadline = deadline.min(Instant::now() + ack_timeout);
                cut = true;
            }
            let frame = tokio::select! {
                s = sent_rx.recv(), if sending => {
                    match s {
                        Some(s) => outstanding.push_back(s),
                        None => sending = false,
                    }
                    continue;
                }
                f = tokio::time::timeout_at(deadline, stream.next()) => f,
            };
            let text = match frame {
                Ok(Some(Ok(Message::Text(t)))) => t,
                Ok(Some(Ok(_))) => continue,
                Ok(Some(Err(_)) | None) => {
                    tally.error("connection-closed");
                    break;
                }
                Err(_) => break,
            };
            let Ok(v) = serde_json::from_str::<Value>(text.as_str()) else {
                tally.error("unreadable-reply");
                continue;
            };
            let Some(seq) = v["seq"].as_u64() else {
                if v["type"] == "error" {
                    tally.error(v["error"].as_str().unwrap_or("error").to_string());
                }
                continue;
            };
            // The sender's record of `seq` may still be in the channel.
            while outstanding.back().is_none_or(|s| s.seq < seq) {
                match sent_rx.recv().await {
                    Some(s) => outstanding.push_back(s),
                    None => break,
                }
            }
            while let Some(s) = outstanding.front().copied() {
                if s.seq > seq {
                    break;
                }
                outstanding.pop_front();
                if s.seq < seq {
                    tally.error("unacknowledged");
                    continue;
                }
                match v["type"].as_str() {
                    Some("ack") => {
                        tally.acked += 1;
                        if s.step {
                            tally.acked_transitions += 1;
                            tally.latencies_ms.push(s.due.elapsed().as_secs_f64() * 1e3);
                        }
                    }
                    _ => tally.error(v["error"].as_str().unwrap_or("error").to_string()),
                }
            }
        }
        while sent_rx.try_recv().is_ok() {
            tally.error("unacknowledged");
        }
        for _ in outstanding {
            tally.error("unacknowledged");
        }
        (tally, stream)
    };
    let ((mut sent, sink), (acked, stream)) = tokio::join!(sender, receiver);
    if let Ok(mut socket) = sink.reunite(stream) {
        let _ = tokio::time::timeout(Duration::from_secs(2), socket.close(None)).await;
    }
    sent.merge(acked);
    sent
}

async fn send<S>(sink: &mut S, sent_tx: &mpsc::UnboundedSender<Sent>, text: String, s: Sent) -> bool
where
    S: futures::Sink<Message> + Unpin,
{
    let _ = sent_tx.send(s);
    sink.send(Message::text(text)).await.is_ok()
}
