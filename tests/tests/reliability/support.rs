//! What every reliability test shares: the seed, random episodes, a WebSocket client and a
//! read-only look into the SQLite file; the server and agent processes and the API client are
//! the end-to-end harness's ([`qbatch_e2e`]).

use std::net::SocketAddr;
use std::path::Path;
use std::time::Duration;

use futures::{SinkExt, StreamExt};
pub use qbatch_e2e::{
    ADMIN, AgentProcess, Api, Reconciliation, Server, ServerOptions, same_content,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode};
use sqlx::{ConnectOptions, Connection, SqliteConnection};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

/// The test's random seed: `QBATCH_TEST_SEED` when set (to replay a run), else fresh. Printed
/// so a failure can be replayed.
pub fn seed(test: &str) -> u64 {
    let seed = std::env::var("QBATCH_TEST_SEED")
        .ok()
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or_else(|| rand::rng().random());
    println!("{test}: seed {seed} (replay with QBATCH_TEST_SEED={seed})");
    seed
}

/// A seeded RNG.
pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// A rotation-task episode with `steps` transitions (state size 2, 3 actions).
pub fn episode(rng: &mut impl Rng, steps: usize) -> Value {
    let states: Vec<Vec<f32>> = (0..=steps)
        .map(|_| {
            vec![
                rng.random_range(0.0..3.0f32),
                rng.random_range(-6.0..6.0f32),
            ]
        })
        .collect();
    let actions: Vec<u32> = (0..steps).map(|_| rng.random_range(0..3u32)).collect();
    let costs: Vec<f32> = (0..steps).map(|_| rng.random_range(0.0..0.05f32)).collect();
    json!({
        "id": uuid::Builder::from_random_bytes(rng.random()).into_uuid().to_string(),
        "states": states,
        "actions": actions,
        "costs": costs,
        "terminal": rng.random_bool(0.5),
        "policy_version": null,
        "success": rng.random_bool(0.5),
    })
}

/// Row counts of the tables that hold uploaded data, read from the file itself.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rows {
    /// `runs`.
    pub runs: i64,
    /// `episodes`.
    pub episodes: i64,
    /// `open_episodes`.
    pub open_episodes: i64,
    /// `open_steps`.
    pub open_steps: i64,
}

/// Opens the database read-only (the server may be running: WAL lets readers in).
pub async fn open_read_only(db: &Path) -> SqliteConnection {
    SqliteConnectOptions::new()
        .filename(db)
        .read_only(true)
        .journal_mode(SqliteJournalMode::Wal)
        .connect()
        .await
        .unwrap_or_else(|e| panic!("opening {} read-only: {e}", db.display()))
}

/// The row counts of the data tables.
pub async fn rows(db: &Path) -> Rows {
    let mut c = open_read_only(db).await;
    let mut count = async |table: &str| -> i64 {
        sqlx::query_scalar(&format!("SELECT COUNT(*) FROM {table}"))
            .fetch_one(&mut c)
            .await
            .unwrap_or_else(|e| panic!("counting {table}: {e}"))
    };
    let r = Rows {
        runs: count("runs").await,
        episodes: count("episodes").await,
        open_episodes: count("open_episodes").await,
        open_steps: count("open_steps").await,
    };
    let _ = c.close().await;
    r
}

/// `PRAGMA integrity_check` of the file.
pub async fn integrity_check(db: &Path) -> String {
    let mut c = open_read_only(db).await;
    let rows: Vec<String> = sqlx::query_scalar("PRAGMA integrity_check")
        .fetch_all(&mut c)
        .await
        .expect("PRAGMA integrity_check");
    let _ = c.close().await;
    rows.join("; ")
}

/// A WebSocket connection to a run's stream.
pub struct WsClient {
    stream: tokio_tungstenite::WebSocketStream<
        tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>,
    >,
}

/// Why a WebSocket connection could not be opened: the HTTP status, or a transport failure.
#[derive(Debug)]
pub enum WsRefusal {
    /// The server answered the upgrade with this status.
    Status(u16),
    /// Something else failed (connection refused, reset, ...).
    Transport(String),
}

impl WsClient {
    /// Opens `/api/runs/{run}/ws` with the token (if any) and extra headers.
    pub async fn connect(
        addr: SocketAddr,
        run: &str,
        token: Option<&str>,
        headers: &[(&str, &str)],
    ) -> Result<Self, WsRefusal> {
        let mut req = format!("ws://{addr}/api/runs/{run}/ws")
            .into_client_request()
            .map_err(|e| WsRefusal::Transport(e.to_string()))?;
        if let Some(t) = token {
            req.headers_mut().insert(
                "authorization",
                format!("Bearer {t}").parse().expect("a header value"),
            );
        }
        for (k, v) in headers {
            req.headers_mut().insert(
                tokio_tungstenite::tungstenite::http::HeaderName::from_bytes(k.as_bytes())
                    .expect("a header name"),
                v.parse().expect("a header value"),
            );
        }
        let config = tokio_tungstenite::tungstenite::protocol::WebSocketConfig::default()
            .max_message_size(Some(64 << 20))
            .max_frame_size(Some(64 << 20));
        match tokio::time::timeout(
            Duration::from_secs(10),
            tokio_tungstenite::connect_async_with_config(req, Some(config), false),
        )
        .await
        {
            Ok(Ok((stream, _))) => Ok(Self { stream }),
            Ok(Err(tokio_tungstenite::tungstenite::Error::Http(r))) => {
                Err(WsRefusal::Status(r.status().as_u16()))
            }
            Ok(Err(e)) => Err(WsRefusal::Transport(e.to_string())),
            Err(_) => Err(WsRefusal::Transport("timed out".into())),
        }
    }

    /// Sends one text frame.
    pub async fn send_text(&mut self, text: String) -> Result<(), String> {
        self.stream
            .send(Message::Text(text.into()))
            .await
            .map_err(|e| e.to_string())
    }

    /// Sends one JSON message.
    pub async fn send(&mut self, msg: &Value) -> Result<(), String> {
        self.send_text(msg.to_string()).await
    }

    /// Sends a raw frame.
    pub async fn send_frame(&mut self, msg: Message) -> Result<(), String> {
        self.stream.send(msg).await.map_err(|e| e.to_string())
    }

    /// The next JSON message from the server (skipping `policy` and `deployment` pushes), or `None` when the
    /// connection ends or nothing comes within `limit`.
    pub async fn recv(&mut self, limit: Duration) -> Option<Value> {
        loop {
            let next = tokio::time::timeout(limit, self.stream.next())
                .await
                .ok()??;
            match next {
                Ok(Message::Text(t)) => {
                    let v: Value = serde_json::from_str(t.as_str()).ok()?;
                    if v["type"] != "policy" && v["type"] != "deployment" {
                        return Some(v);
                    }
                }
                Ok(Message::Close(_)) | Err(_) => return None,
                Ok(_) => {}
            }
        }
    }

    /// Sends `hello` and returns `welcome`.
    pub async fn hello(&mut self, agent: &str) -> Result<Value, String> {
        self.send(&json!({"type": "hello", "protocol": 1, "agent": agent}))
            .await?;
        match self.recv(Duration::from_secs(10)).await {
            Some(v) if v["type"] == "welcome" => Ok(v),
            other => Err(format!("expected welcome, got {other:?}")),
        }
    }

    /// Closes the connection.
    pub async fn close(mut self) {
        let _ = self.stream.close(None).await;
    }
}

/// The WebSocket messages that stream `episode` (an upload-shaped value) from step `from`,
/// with `seq` numbers from `seq`: `begin`, the steps, `end`.
pub fn ws_messages(episode: &Value, from: usize, seq: &mut u64) -> Vec<Value> {
    let id = episode["id"].as_str().expect("an id");
    let states = episode["states"].as_array().expect("states");
    let actions = episode["actions"].as_array().expect("actions");
    let costs = episode["costs"].as_array().expect("costs");
    let mut out = Vec::new();
    let mut next = || {
        *seq += 1;
        *seq
    };
    let mut begin = json!({"type": "begin", "seq": next(), "episode": id, "policy_version": episode["policy_version"]});
    if let Some(purpose) = episode.get("purpose") {
        begin["purpose"] = purpose.clone();
    }
    out.push(begin);
    for j in from..actions.len() {
        out.push(
            json!({"type": "step", "seq": next(), "episode": id, "index": j,
            "state": states[j], "action": actions[j], "cost": costs[j]}),
        );
    }
    out.push(json!({"type": "end", "seq": next(), "episode": id,
        "final_state": states[actions.len()], "terminal": episode["terminal"], "success": episode["success"]}));
    out
}

/// Gives the episode a random purpose: absent (`explore`), `explore`, `evaluate` or `baseline`.
pub fn with_purpose(rng: &mut impl Rng, mut episode: Value) -> Value {
    match rng.random_range(0..4) {
        0 => {}
        1 => episode["purpose"] = json!("explore"),
        2 => episode["purpose"] = json!("evaluate"),
        _ => episode["purpose"] = json!("baseline"),
    }
    episode
}
