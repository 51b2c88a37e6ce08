//! What every reliability test shares: the seed, the real server process, a small API client,
//! a WebSocket client, random episodes and a read-only look into the SQLite file.

use std::collections::{BTreeMap, BTreeSet};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::Duration;

use futures::{SinkExt, StreamExt};
use qbatch_e2e::{ChildGuard, build_binaries, free_port, repo_root, wait_healthy};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode};
use sqlx::{ConnectOptions, Connection, SqliteConnection};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

/// The admin token every test server runs with.
pub const ADMIN: &str = "qbatch_admin_reliability_0f3c9a7d";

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

/// The profile directory holding the normal server and `robot-agent` binaries (built once
/// per test binary). Always the same package set: building `server` alone would unify its
/// dependencies' features differently and rebuild it each time the set changes.
pub fn profile() -> &'static Path {
    static PROFILE: OnceLock<PathBuf> = OnceLock::new();
    PROFILE.get_or_init(|| build_binaries(&["server", "robot-agent"]))
}

/// The server binary built with `--features failpoints`, in its own target directory below the
/// test's, so the normal binary is never replaced by a faulty one.
pub fn failpoint_binary() -> &'static Path {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| {
        let profile = profile();
        let target = profile
            .parent()
            .expect("a profile dir has a parent")
            .join("failpoints");
        let status = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()))
            .args(["build", "-p", "server", "--bin", "qbatch-server"])
            .args(["--features", "failpoints", "--target-dir"])
            .arg(&target)
            .current_dir(repo_root())
            .status()
            .expect("cargo can be started");
        assert!(status.success(), "building the failpoints server failed");
        target.join("debug").join("qbatch-server")
    })
}

/// How to start a server.
#[derive(Clone, Debug, Default)]
pub struct ServerOptions {
    /// The failpoint build with `QBATCH_FAILPOINT` set to this value.
    pub failpoint: Option<String>,
    /// Extra command-line arguments.
    pub args: Vec<String>,
}

/// The real `qbatch-server` on a fixed loopback address and database, restartable.
pub struct Server {
    bin: PathBuf,
    options: ServerOptions,
    /// The database file.
    pub db: PathBuf,
    /// The listening address.
    pub addr: SocketAddr,
    /// Where the database and the logs live (removed on drop).
    pub dir: tempfile::TempDir,
    starts: u32,
    child: Option<ChildGuard>,
}

impl Server {
    /// Starts a server on a fresh temporary database.
    pub fn start(options: ServerOptions) -> Self {
        Self::start_at(options, None)
    }

    /// Starts a server on the database file `db` (its logs still go to a temporary directory).
    pub fn start_with_db(options: ServerOptions, db: PathBuf) -> Self {
        Self::start_at(options, Some(db))
    }

    fn start_at(options: ServerOptions, db: Option<PathBuf>) -> Self {
        let bin = match &options.failpoint {
            Some(_) => failpoint_binary().to_path_buf(),
            None => profile().join("qbatch-server"),
        };
        let dir = tempfile::tempdir().expect("a temporary directory");
        let mut s = Self {
            bin,
            options,
            db: db.unwrap_or_else(|| dir.path().join("server.sqlite")),
            addr: SocketAddr::from(([127, 0, 0, 1], free_port())),
            dir,
            starts: 0,
            child: None,
        };
        s.restart();
        s
    }

    /// Starts the process again on the same address and database.
    pub fn restart(&mut self) {
        self.starts += 1;
        let log = self.dir.path().join(format!("server-{}.log", self.starts));
        let mut cmd = Command::new(&self.bin);
        cmd.arg("--db")
            .arg(&self.db)
            .arg("--bind")
            .arg(self.addr.to_string())
            .arg("--admin-token")
            .arg(ADMIN)
            .args(&self.options.args)
            .env("RUST_LOG", "info");
        match &self.options.failpoint {
            Some(f) => cmd.env("QBATCH_FAILPOINT", f),
            None => cmd.env_remove("QBATCH_FAILPOINT"),
        };
        self.child = Some(ChildGuard::spawn("qbatch-server", &mut cmd, Some(&log)));
        wait_healthy(self.addr, Duration::from_secs(60));
    }

    /// SIGKILL, and reap.
    pub fn sigkill(&mut self) {
        if let Some(mut c) = self.child.take() {
            c.kill();
        }
    }

    /// SIGTERM and wait for a clean exit (SIGKILL after 20 s).
    pub fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            c.terminate();
            if c.wait_timeout(Duration::from_secs(20)).is_none() {
                c.kill();
            }
        }
    }

    /// Whether the process is still alive.
    pub fn is_running(&mut self) -> bool {
        self.child.as_mut().is_some_and(ChildGuard::is_running)
    }

    /// `http://<addr>`.
    pub fn base(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Every log the server wrote so far, concatenated.
    pub fn logs(&self) -> String {
        (1..=self.starts)
            .map(|i| {
                std::fs::read_to_string(self.dir.path().join(format!("server-{i}.log")))
                    .unwrap_or_default()
            })
            .collect()
    }

    /// An API client for this server.
    pub fn api(&self) -> Api {
        Api {
            http: reqwest::Client::builder()
                .timeout(Duration::from_secs(30))
                // A refused oversized body closes its connection: never reuse one.
                .pool_max_idle_per_host(0)
                .build()
                .expect("an HTTP client"),
            base: self.base(),
            addr: self.addr,
        }
    }
}

/// A plain answer: status, `Retry-After`, and the body as JSON (`Null` if it is not JSON).
#[derive(Debug)]
pub struct Answer {
    /// The status code.
    pub status: u16,
    /// The `Retry-After` header, if any.
    pub retry_after: Option<String>,
    /// The body.
    pub body: Value,
}

impl Answer {
    /// Asserts the JSON error envelope: `error` and `detail` strings, `field` when expected.
    pub fn assert_envelope(&self, case: &str, field: Option<&str>) {
        assert!(
            self.body["error"].is_string() && self.body["detail"].is_string(),
            "{case}: not the error envelope: {} {}",
            self.status,
            self.body
        );
        if let Some(f) = field {
            assert_eq!(
                self.body["field"].as_str(),
                Some(f),
                "{case}: the envelope names the wrong field: {}",
                self.body
            );
        }
    }
}

/// What [`Api::reconcile`] found.
pub struct Reconciliation {
    /// The distinct stored episode ids.
    pub stored: BTreeSet<String>,
    /// Stored rows beyond one per id.
    pub duplicated: usize,
    /// Written but not stored.
    pub lost: Vec<String>,
    /// Stored but never written.
    pub unknown: Vec<String>,
    /// Seen uploads whose stored content differs (or cannot be read).
    pub mismatches: Vec<String>,
}

/// A small API client.
#[derive(Clone)]
pub struct Api {
    /// The HTTP client.
    pub http: reqwest::Client,
    /// `http://<addr>`.
    pub base: String,
    /// The server's address.
    pub addr: SocketAddr,
}

impl Api {
    /// Sends a request with an optional bearer token, optional raw body and content type.
    pub async fn send(
        &self,
        method: &str,
        path: &str,
        token: Option<&str>,
        body: Option<(Vec<u8>, &str)>,
    ) -> reqwest::Result<Answer> {
        let method = reqwest::Method::from_bytes(method.as_bytes()).expect("a method");
        let mut req = self.http.request(method, format!("{}{path}", self.base));
        if let Some(t) = token {
            req = req.header("Authorization", format!("Bearer {t}"));
        }
        if let Some((bytes, content_type)) = body {
            if !content_type.is_empty() {
                req = req.header("Content-Type", content_type);
            }
            req = req.body(bytes);
        }
        let r = req.send().await?;
        let status = r.status().as_u16();
        let retry_after = r
            .headers()
            .get("retry-after")
            .and_then(|v| v.to_str().ok())
            .map(str::to_string);
        let bytes = r.bytes().await?;
        Ok(Answer {
            status,
            retry_after,
            body: serde_json::from_slice(&bytes).unwrap_or(Value::Null),
        })
    }

    /// A JSON request that must reach the server.
    pub async fn json(
        &self,
        method: &str,
        path: &str,
        token: Option<&str>,
        body: &Value,
    ) -> Answer {
        self.send(
            method,
            path,
            token,
            Some((body.to_string().into_bytes(), "application/json")),
        )
        .await
        .unwrap_or_else(|e| panic!("{method} {path}: {e}"))
    }

    /// A GET that must reach the server.
    pub async fn get(&self, path: &str) -> Answer {
        self.send("GET", path, None, None)
            .await
            .unwrap_or_else(|e| panic!("GET {path}: {e}"))
    }

    /// Creates a run; returns its id and agent token.
    pub async fn create_run(&self, body: Value) -> (String, String) {
        let a = self.json("POST", "/api/runs", Some(ADMIN), &body).await;
        assert_eq!(a.status, 201, "creating a run: {}", a.body);
        (
            a.body["id"].as_str().expect("an id").into(),
            a.body["agent_token"].as_str().expect("a token").into(),
        )
    }

    /// A rotation run whose trainer never starts a phase (it waits for 10,000 episodes).
    pub async fn quiet_run(&self) -> (String, String) {
        self.create_run(json!({"task": "rotate", "episodes_per_phase": 10_000}))
            .await
    }

    /// Uploads episodes with the agent token.
    pub async fn upload(
        &self,
        run: &str,
        token: &str,
        episodes: &[Value],
    ) -> reqwest::Result<Answer> {
        let body = json!({ "episodes": episodes });
        self.send(
            "POST",
            &format!("/api/runs/{run}/episodes"),
            Some(token),
            Some((body.to_string().into_bytes(), "application/json")),
        )
        .await
    }

    /// `GET /healthz` answers 200.
    pub async fn assert_healthy(&self, context: &str) {
        let a = self.get("/healthz").await;
        assert_eq!(a.status, 200, "{context}: /healthz answered {}", a.status);
    }

    /// The run's stored episode count as the API reports it.
    pub async fn episode_count(&self, run: &str) -> u64 {
        let a = self.get(&format!("/api/runs/{run}")).await;
        assert_eq!(a.status, 200, "GET run: {}", a.body);
        a.body["episodes"].as_u64().expect("an episode count")
    }

    /// The run's stored episodes against what agents `written` (ids) and the outbox contents
    /// `uploaded` (id → JSON bytes) that were seen: lost, duplicated, unknown and mismatched.
    pub async fn reconcile(
        &self,
        run: &str,
        written: &BTreeSet<String>,
        uploaded: &BTreeMap<String, Vec<u8>>,
    ) -> Reconciliation {
        let stored_list = self.episode_ids(run).await;
        let stored: BTreeSet<String> = stored_list.iter().cloned().collect();
        let duplicated = stored_list.len() - stored.len();
        let lost = written.difference(&stored).cloned().collect();
        let unknown = stored.difference(written).cloned().collect();
        let mut mismatches = Vec::new();
        for (id, bytes) in uploaded {
            let sent: Value = serde_json::from_slice(bytes).expect("an outbox file is JSON");
            let a = self.get(&format!("/api/runs/{run}/episodes/{id}")).await;
            if a.status != 200 || !same_content(&sent, &a.body) {
                mismatches.push(id.clone());
            }
        }
        Reconciliation {
            stored,
            duplicated,
            lost,
            unknown,
            mismatches,
        }
    }

    /// Every stored episode id of the run (pages through the listing).
    pub async fn episode_ids(&self, run: &str) -> Vec<String> {
        let mut ids = Vec::new();
        let mut before: Option<u64> = None;
        loop {
            let mut path = format!("/api/runs/{run}/episodes?limit=1000");
            if let Some(b) = before {
                path.push_str(&format!("&before={b}"));
            }
            let a = self.get(&path).await;
            assert_eq!(a.status, 200, "listing episodes: {}", a.body);
            let page = a.body["episodes"].as_array().expect("episodes").clone();
            if page.is_empty() {
                return ids;
            }
            for e in &page {
                ids.push(e["id"].as_str().expect("an id").to_string());
            }
            before = page.last().and_then(|e| e["index"].as_u64());
            if before == Some(0) {
                return ids;
            }
        }
    }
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

/// Whether a stored episode (`GET .../episodes/{id}`) has the uploaded content (numbers
/// compared as the f32 the server stores) and purpose (`explore` when the upload has none).
pub fn same_content(uploaded: &Value, stored: &Value) -> bool {
    let purpose = uploaded.get("purpose").unwrap_or(&json!("explore")).clone();
    stored["purpose"] == purpose
        && [
            "states",
            "actions",
            "costs",
            "terminal",
            "policy_version",
            "success",
        ]
        .iter()
        .all(|k| as_f32(&uploaded[*k]) == as_f32(&stored[*k]))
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

/// The value with every number rounded to f32, so JSON written from f64 compares equal.
pub fn as_f32(v: &Value) -> Value {
    match v {
        Value::Number(n) => json!(n.as_f64().map(|x| x as f32)),
        Value::Array(a) => Value::Array(a.iter().map(as_f32).collect()),
        other => other.clone(),
    }
}

/// The profile directory holding the `robot-agent` binary (the same as [`profile`]).
pub fn agent_profile() -> &'static Path {
    profile()
}

/// A real `robot-agent run` process with its own data directory, restartable on the same
/// outbox. Its logs go to `<dir>/agent-<n>.log`, one per start.
pub struct AgentProcess {
    /// The agent's data directory (outbox, `recorded.log`).
    pub data_dir: PathBuf,
    /// Where `--stats` writes.
    pub stats: PathBuf,
    args: Vec<String>,
    token: String,
    starts: u32,
    child: Option<ChildGuard>,
}

impl AgentProcess {
    /// An agent of `run` at `base` (not started), living in `dir`, with extra arguments.
    pub fn new(dir: &Path, name: &str, base: &str, run: &str, token: &str, extra: &[&str]) -> Self {
        let data_dir = dir.join(name);
        let stats = dir.join(format!("{name}-stats.json"));
        let mut args: Vec<String> = ["run", "--server", base, "--run", run, "--name", name]
            .iter()
            .map(|s| s.to_string())
            .collect();
        args.push("--data-dir".into());
        args.push(data_dir.display().to_string());
        args.push("--stats".into());
        args.push(stats.display().to_string());
        args.extend(extra.iter().map(|s| s.to_string()));
        Self {
            data_dir,
            stats,
            args,
            token: token.into(),
            starts: 0,
            child: None,
        }
    }

    /// Starts the process (with `more` arguments for this start only).
    pub fn start(&mut self, more: &[&str]) {
        self.starts += 1;
        let log = self
            .data_dir
            .with_file_name(format!("{}-{}.log", self.name(), self.starts));
        let mut cmd = Command::new(agent_profile().join("robot-agent"));
        cmd.args(&self.args)
            .args(more)
            .env("QBATCH_AGENT_TOKEN", &self.token)
            .env("RUST_LOG", "info");
        self.child = Some(ChildGuard::spawn("robot-agent", &mut cmd, Some(&log)));
    }

    fn name(&self) -> String {
        self.data_dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
    }

    /// SIGKILL, and reap.
    pub fn sigkill(&mut self) {
        if let Some(mut c) = self.child.take() {
            c.kill();
        }
    }

    /// Waits up to `limit` for the process to exit by itself; whether it exited successfully.
    pub fn wait_exit(&mut self, limit: Duration) -> Option<bool> {
        let mut c = self.child.take()?;
        let status = c.wait_timeout(limit);
        if status.is_none() {
            self.child = Some(c);
        }
        status.map(|s| s.success())
    }

    /// SIGTERM, then wait up to `limit` for a clean exit; whether it exited successfully.
    pub fn stop(&mut self, limit: Duration) -> Option<bool> {
        if let Some(c) = &self.child {
            c.terminate();
        }
        self.wait_exit(limit)
    }

    /// Every log the agent wrote so far, concatenated.
    pub fn logs(&self) -> String {
        (1..=self.starts)
            .map(|i| {
                std::fs::read_to_string(
                    self.data_dir
                        .with_file_name(format!("{}-{i}.log", self.name())),
                )
                .unwrap_or_default()
            })
            .collect()
    }

    /// The episode ids of `recorded.log` (appended after each episode reached the outbox).
    pub fn recorded_ids(&self) -> Vec<String> {
        std::fs::read_to_string(self.data_dir.join("recorded.log"))
            .unwrap_or_default()
            .lines()
            .filter(|l| !l.trim().is_empty())
            .map(str::to_string)
            .collect()
    }

    /// The complete episode files in the outbox now: `(episode id, file content)`; also how
    /// many half-written `.tmp-` files there are.
    pub fn outbox_files(&self) -> (Vec<(String, Vec<u8>)>, usize) {
        let mut files = Vec::new();
        let mut partial = 0;
        let Ok(dir) = std::fs::read_dir(self.data_dir.join("outbox")) else {
            return (files, 0);
        };
        for item in dir.flatten() {
            let name = item.file_name().to_string_lossy().into_owned();
            if name.starts_with(".tmp-") {
                partial += 1;
                continue;
            }
            let Some(stem) = name.strip_suffix(".json") else {
                continue;
            };
            let Some((_, id)) = stem.split_once('-') else {
                continue;
            };
            // A file may be deleted (acknowledged) between the listing and the read.
            if let Ok(bytes) = std::fs::read(item.path()) {
                files.push((id.to_string(), bytes));
            }
        }
        (files, partial)
    }

    /// The last statistics the agent wrote (`Null` if none yet).
    pub fn read_stats(&self) -> Value {
        std::fs::read_to_string(&self.stats)
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or(Value::Null)
    }
}
