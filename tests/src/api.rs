//! A small client of the server's API for the end-to-end tests, and how to compare an
//! uploaded episode with the stored one.

use std::collections::{BTreeMap, BTreeSet};
use std::net::SocketAddr;

use serde_json::{Value, json};

use crate::server::ADMIN;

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

    /// A GET that must answer 200; its JSON body.
    pub async fn get_json(&self, path: &str) -> Value {
        let a = self.get(path).await;
        assert_eq!(a.status, 200, "GET {path}: {}", a.body);
        a.body
    }

    /// The run's summary (`GET /api/runs/{run}`).
    pub async fn run(&self, run: &str) -> Value {
        self.get_json(&format!("/api/runs/{run}")).await
    }

    /// A policy document's bytes exactly as served (its content hash covers them).
    pub async fn policy(&self, run: &str, version: u64) -> Vec<u8> {
        let path = format!("/api/runs/{run}/policies/{version}");
        let r = self
            .http
            .get(format!("{}{path}", self.base))
            .send()
            .await
            .unwrap_or_else(|e| panic!("GET {path}: {e}"));
        assert!(r.status().is_success(), "GET {path}: {}", r.status());
        r.bytes().await.expect("a body").to_vec()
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

/// The value with every number rounded to f32, so JSON written from f64 compares equal.
pub fn as_f32(v: &Value) -> Value {
    match v {
        Value::Number(n) => json!(n.as_f64().map(|x| x as f32)),
        Value::Array(a) => Value::Array(a.iter().map(as_f32).collect()),
        other => other.clone(),
    }
}
