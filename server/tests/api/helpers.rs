//! `TestApp`: one server per test, with one method per endpoint.

use std::path::PathBuf;
use std::sync::Once;
use std::time::{Duration, Instant};

use qbatch_core::wire::RunId;
use reqwest::{Client, Method, Response, StatusCode};
use serde_json::{Value, json};
use server::db::{Engine, Target};
use server::{Application, Settings};
use tempfile::TempDir;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

pub const ADMIN: &str = "test_admin_token_0123456789";

static LOG: Once = Once::new();

fn init_log() {
    LOG.call_once(|| {
        if std::env::var_os("TEST_LOG").is_some() {
            let _ = tracing_subscriber::fmt()
                .with_env_filter("info,server=debug,sqlx=warn")
                .with_test_writer()
                .try_init();
        }
    });
}

/// A running server over a temporary database: an SQLite file in `dir`, or a fresh database
/// of the test process's PostgreSQL cluster, as the test binary's [`crate::ENGINE`] says.
pub struct TestApp {
    pub base: String,
    pub client: Client,
    pub dir: TempDir,
    /// The database, kept across restarts.
    pub target: Target,
    /// The trainer, to drive step by step when the settings disable its jobs.
    pub trainer: server::trainer::Trainer,
    stop: Option<oneshot::Sender<()>>,
    task: Option<JoinHandle<anyhow::Result<()>>>,
    configure: fn(&mut Settings),
}

/// A created run.
pub struct Run {
    pub id: RunId,
    pub token: String,
}

fn no_changes(_: &mut Settings) {}

/// A rotation run small enough to train in a blink: 2 episodes per phase, 2 loops of 20 epochs.
pub fn tiny_run() -> Value {
    json!({"task": "rotate", "rule": "q-batch", "episodes_per_phase": 2, "loops": 2, "epochs": 20, "seed": 7})
}

/// A valid rotation episode of `steps` transitions, varied by `salt`.
pub fn episode(steps: usize, salt: u32) -> Value {
    let states: Vec<Vec<f32>> = (0..=steps)
        .map(|j| {
            let x = ((j as u32 * 7919 + salt * 104_729) % 1000) as f32 / 1000.0;
            vec![3.0 * x, 4.0 * x - 2.0]
        })
        .collect();
    let actions: Vec<u32> = (0..steps).map(|j| (j as u32 + salt) % 3).collect();
    let costs: Vec<f32> = (0..steps).map(|j| 0.01 * ((j % 5) as f32 / 5.0)).collect();
    json!({
        "id": uuid::Uuid::new_v4().to_string(),
        "states": states,
        "actions": actions,
        "costs": costs,
        "terminal": false,
        "policy_version": null,
        "success": salt.is_multiple_of(2),
    })
}

impl TestApp {
    /// A server with default settings.
    pub async fn spawn() -> Self {
        Self::spawn_with(no_changes).await
    }

    /// A server whose settings `configure` adjusts (kept across restarts).
    pub async fn spawn_with(configure: fn(&mut Settings)) -> Self {
        init_log();
        let dir = tempfile::tempdir().expect("a temporary directory");
        let target = match crate::ENGINE {
            Engine::Sqlite => Target::Sqlite(Self::database(&dir)),
            Engine::Postgres => Target::Postgres(
                qbatch_pgtest::shared()
                    .and_then(|cluster| cluster.fresh_database())
                    .expect("a PostgreSQL database"),
            ),
        };
        Self::start(dir, target, configure).await
    }

    /// A second server instance over the same database as `other` (on PostgreSQL).
    #[allow(dead_code)] // used by the PostgreSQL binary only
    pub async fn spawn_beside(other: &TestApp, configure: fn(&mut Settings)) -> Self {
        Self::spawn_on(other.target.clone(), configure).await
    }

    /// A server over the database `target`.
    #[allow(dead_code)] // used by the PostgreSQL binary only
    pub async fn spawn_on(target: Target, configure: fn(&mut Settings)) -> Self {
        init_log();
        let dir = tempfile::tempdir().expect("a temporary directory");
        Self::start(dir, target, configure).await
    }

    pub fn database(dir: &TempDir) -> PathBuf {
        dir.path().join("qbatch.sqlite")
    }

    async fn start(dir: TempDir, target: Target, configure: fn(&mut Settings)) -> Self {
        let mut settings = Settings::for_database(&target);
        settings.admin_token = ADMIN.into();
        settings.web_dir = Some(dir.path().join("web"));
        configure(&mut settings);
        let app = Application::build(settings)
            .await
            .expect("the server builds");
        let base = format!("http://{}", app.local_addr());
        let trainer = app.trainer();
        let (stop, stopped) = oneshot::channel::<()>();
        let task = tokio::spawn(app.run_until(async move {
            let _ = stopped.await;
        }));
        Self {
            base,
            client: Client::builder()
                .timeout(Duration::from_secs(30))
                .build()
                .expect("an HTTP client"),
            dir,
            target,
            trainer,
            stop: Some(stop),
            task: Some(task),
            configure,
        }
    }

    /// Shuts the server down gracefully and waits for it.
    pub async fn stop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(task) = self.task.take() {
            tokio::time::timeout(Duration::from_secs(20), task)
                .await
                .expect("the server stops within 20 s")
                .expect("the server task does not panic")
                .expect("the server stops cleanly");
        }
    }

    /// Stops the server and starts a new one over the same database.
    pub async fn restart(mut self) -> Self {
        self.stop().await;
        let dir = std::mem::replace(&mut self.dir, tempfile::tempdir().unwrap());
        Self::start(dir, self.target.clone(), self.configure).await
    }

    pub fn ws_url(&self, run: &RunId) -> String {
        format!("{}/api/runs/{run}/ws", self.base.replacen("http", "ws", 1))
    }

    /// Any request, with an optional bearer token and JSON body.
    pub async fn request(
        &self,
        method: Method,
        path: &str,
        token: Option<&str>,
        body: Option<&Value>,
    ) -> Response {
        let mut r = self.client.request(method, format!("{}{path}", self.base));
        if let Some(t) = token {
            r = r.bearer_auth(t);
        }
        if let Some(b) = body {
            r = r.json(b);
        }
        r.send().await.expect("the server answers")
    }

    /// A request with a raw body and content type.
    pub async fn raw(
        &self,
        path: &str,
        token: Option<&str>,
        content_type: &str,
        body: Vec<u8>,
    ) -> Response {
        let mut r = self
            .client
            .post(format!("{}{path}", self.base))
            .header("content-type", content_type)
            .body(body);
        if let Some(t) = token {
            r = r.bearer_auth(t);
        }
        r.send().await.expect("the server answers")
    }

    pub async fn health(&self) -> Response {
        self.request(Method::GET, "/healthz", None, None).await
    }

    #[allow(dead_code)] // used by the SQLite binary's operations tests only
    pub async fn ready(&self) -> Response {
        self.request(Method::GET, "/readyz", None, None).await
    }

    /// `GET /metrics`, expecting 200 with the Prometheus text format.
    #[allow(dead_code)] // used by the SQLite binary's operations tests only
    pub async fn scrape(&self) -> Scrape {
        let r = self.request(Method::GET, "/metrics", None, None).await;
        assert_eq!(r.status(), 200, "GET /metrics");
        let content_type = r.headers()["content-type"].to_str().unwrap().to_string();
        assert!(content_type.starts_with("text/plain"), "{content_type}");
        Scrape::parse(&r.text().await.unwrap())
    }

    pub async fn create_run(&self, body: &Value) -> Response {
        self.request(Method::POST, "/api/runs", Some(ADMIN), Some(body))
            .await
    }

    /// Creates a run and returns its id and agent token.
    pub async fn new_run(&self, body: &Value) -> Run {
        let r = self.create_run(body).await;
        assert_eq!(r.status(), StatusCode::CREATED, "creating a run");
        let v: Value = r.json().await.unwrap();
        Run {
            id: v["id"].as_str().unwrap().into(),
            token: v["agent_token"].as_str().unwrap().into(),
        }
    }

    pub async fn list_runs(&self) -> Value {
        json_of(
            self.request(Method::GET, "/api/runs", None, None).await,
            200,
        )
        .await
    }

    pub async fn get_run(&self, run: &RunId) -> Response {
        self.request(Method::GET, &format!("/api/runs/{run}"), None, None)
            .await
    }

    pub async fn run(&self, run: &RunId) -> Value {
        json_of(self.get_run(run).await, 200).await
    }

    pub async fn rotate_token(&self, run: &RunId) -> Response {
        self.request(
            Method::POST,
            &format!("/api/runs/{run}/token"),
            Some(ADMIN),
            None,
        )
        .await
    }

    pub async fn upload(&self, run: &RunId, token: &str, episodes: &[Value]) -> Response {
        self.request(
            Method::POST,
            &format!("/api/runs/{run}/episodes"),
            Some(token),
            Some(&json!({ "episodes": episodes })),
        )
        .await
    }

    /// `POST /api/runs/{id}/import` of an NDJSON body.
    pub async fn import(&self, run: &RunId, token: &str, body: Vec<u8>) -> Response {
        let path = format!("/api/runs/{run}/import");
        self.raw(&path, Some(token), "application/x-ndjson", body)
            .await
    }

    /// The run's export, read whole, one JSON value per line.
    pub async fn export(&self, run: &RunId) -> Vec<Value> {
        let r = self
            .client
            .get(format!("{}/api/runs/{run}/export", self.base))
            .send()
            .await
            .expect("the server answers");
        assert_eq!(r.status(), StatusCode::OK, "the export answers");
        let text = r.text().await.expect("a body");
        text.lines()
            .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("a JSON line ({e}): {l}")))
            .collect()
    }

    pub async fn episodes(&self, run: &RunId, query: &str) -> Response {
        self.request(
            Method::GET,
            &format!("/api/runs/{run}/episodes{query}"),
            None,
            None,
        )
        .await
    }

    pub async fn episode(&self, run: &RunId, id: &str) -> Response {
        self.request(
            Method::GET,
            &format!("/api/runs/{run}/episodes/{id}"),
            None,
            None,
        )
        .await
    }

    pub async fn metrics(&self, run: &RunId) -> Value {
        json_of(
            self.request(Method::GET, &format!("/api/runs/{run}/metrics"), None, None)
                .await,
            200,
        )
        .await
    }

    /// `GET /api/runs/{run}/versions`, expecting 200.
    pub async fn versions(&self, run: &RunId) -> Value {
        let path = format!("/api/runs/{run}/versions");
        json_of(self.request(Method::GET, &path, None, None).await, 200).await
    }

    pub async fn policies(&self, run: &RunId) -> Value {
        json_of(
            self.request(
                Method::GET,
                &format!("/api/runs/{run}/policies"),
                None,
                None,
            )
            .await,
            200,
        )
        .await
    }

    /// `GET /policy` (`query` e.g. `?best=true`) with an optional `If-None-Match`.
    pub async fn policy(&self, run: &RunId, query: &str, if_none_match: Option<&str>) -> Response {
        let mut r = self
            .client
            .get(format!("{}/api/runs/{run}/policy{query}", self.base));
        if let Some(tag) = if_none_match {
            r = r.header("if-none-match", tag);
        }
        r.send().await.expect("the server answers")
    }

    pub async fn policy_version(&self, run: &RunId, version: u64) -> Response {
        self.request(
            Method::GET,
            &format!("/api/runs/{run}/policies/{version}"),
            None,
            None,
        )
        .await
    }

    /// Waits until the run has published `version`, or fails after `limit`.
    pub async fn wait_for_version(&self, run: &RunId, version: u64, limit: Duration) -> Value {
        let began = Instant::now();
        loop {
            let r = self.run(run).await;
            if r["policy_version"].as_u64() >= Some(version) {
                return r;
            }
            assert!(
                began.elapsed() < limit,
                "expected policy version {version} within {limit:?}; run is {r}"
            );
            tokio::time::sleep(Duration::from_millis(25)).await;
        }
    }
}

impl Drop for TestApp {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
    }
}

/// The samples of a Prometheus text exposition, by series (`name{labels}` as printed).
#[allow(dead_code)] // used by the SQLite binary's operations tests only
pub struct Scrape(std::collections::HashMap<String, f64>);

#[allow(dead_code)]
impl Scrape {
    pub fn parse(text: &str) -> Self {
        let samples = text
            .lines()
            .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
            .map(|l| {
                let (series, value) = l
                    .rsplit_once(' ')
                    .unwrap_or_else(|| panic!("a sample: {l}"));
                let value = value
                    .parse()
                    .unwrap_or_else(|e| panic!("a number ({e}): {l}"));
                (series.to_string(), value)
            })
            .collect();
        Self(samples)
    }

    /// The sample of `series`, 0 when absent (a series not yet registered).
    pub fn value(&self, series: &str) -> f64 {
        self.0.get(series).copied().unwrap_or(0.0)
    }

    /// The series whose name is `name`, with their samples.
    pub fn named(&self, name: &str) -> Vec<(&str, f64)> {
        self.0
            .iter()
            .filter(|(k, _)| k.split('{').next() == Some(name))
            .map(|(k, v)| (k.as_str(), *v))
            .collect()
    }
}

/// An episode run for `purpose` by `version`, costing about `cost` per cycle.
pub fn measured(salt: u32, version: Option<u64>, purpose: &str, cost: f32, success: bool) -> Value {
    let mut e = episode(10, salt);
    let c = cost + 0.0001 * (salt % 3) as f32;
    e["costs"] = json!(vec![c; 10]);
    e["policy_version"] = json!(version);
    e["purpose"] = json!(purpose);
    e["success"] = json!(success);
    e
}

/// `count` episodes of every purpose in turn (explore, evaluate, baseline), of several lengths,
/// the baseline ones with a display trace, uploaded to `run` 50 at a time.
pub async fn store_mixed_episodes(app: &TestApp, run: &Run, count: u32) {
    let all: Vec<Value> = (0..count)
        .map(|i| match i % 3 {
            0 => episode(5 + (i as usize % 7), i),
            1 => measured(i, None, "evaluate", 0.01, i % 2 == 0),
            _ => {
                let mut e = measured(i, None, "baseline", 0.02, true);
                e["trace"] = json!(vec![vec![0.5_f32, -1.0]; 11]);
                e
            }
        })
        .collect();
    for batch in all.chunks(50) {
        json_of(app.upload(&run.id, &run.token, batch).await, 200).await;
    }
}

/// The JSON body of a response expected to have `status`.
pub async fn json_of(r: Response, status: u16) -> Value {
    let got = r.status().as_u16();
    let text = r.text().await.unwrap_or_default();
    assert_eq!(got, status, "expected status {status}, got {got}: {text}");
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("expected JSON ({e}): {text}"))
}

/// Asserts a refusal with the JSON error envelope; returns the envelope.
pub async fn assert_error(r: Response, status: u16, error: &str) -> Value {
    let v = json_of(r, status).await;
    assert_eq!(v["error"], error, "envelope {v}");
    assert!(
        v["detail"].as_str().is_some_and(|d| !d.is_empty()),
        "envelope {v} has a detail"
    );
    v
}

/// Rows of numbers as f32 (JSON of an f32 and of its f64 widening print differently).
pub fn f32_rows(v: &Value) -> Vec<Vec<f32>> {
    serde_json::from_value(v.clone()).unwrap_or_else(|e| panic!("rows of numbers ({e}): {v}"))
}

/// Numbers as f32.
pub fn f32s(v: &Value) -> Vec<f32> {
    serde_json::from_value(v.clone()).unwrap_or_else(|e| panic!("numbers ({e}): {v}"))
}
