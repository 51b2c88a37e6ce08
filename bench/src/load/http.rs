//! Whole-episode uploads over HTTP from concurrent clients, open-loop.
//!
//! Each client owns one keep-alive connection and sends one request at a time. With a rate,
//! request k of client i is due at `start + (k + i / clients) / rate_per_client`; a client that
//! falls behind sends the late request at once, and its latency still counts from when it was
//! due, so a stall shows in the tail instead of silently lowering the offered load. Without a
//! rate every client sends its next request as soon as the last one is answered (the most the
//! server can take at that concurrency), and latency counts from the send.

use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use tokio::time::Instant;

use super::episodes::EpisodeBank;
use super::tally::Tally;
use super::target::{RunAccess, Target};

/// How long one request may take before it counts as a `timeout`.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(30);

/// An upload workload.
#[derive(Debug, Clone)]
pub struct UploadLoad {
    /// Concurrent clients (connections).
    pub clients: usize,
    /// Episodes in each request.
    pub episodes_per_request: usize,
    /// Requests per second over all clients; `None`: each client sends back to back.
    pub rate: Option<f64>,
    /// How long requests are sent.
    pub duration: Duration,
    /// Most requests over all clients (a bound besides the duration).
    pub max_requests: u64,
}

/// Runs the workload against the run and returns what was acknowledged.
pub async fn run(
    target: &Target,
    access: &RunAccess,
    bank: Arc<EpisodeBank>,
    load: &UploadLoad,
) -> anyhow::Result<(Tally, f64)> {
    run_spread(std::slice::from_ref(target), access, bank, load).await
}

/// [`run`] with the clients spread round-robin over `targets` (servers that share the run's
/// database): client i sends to `targets[i % targets.len()]`.
pub async fn run_spread(
    targets: &[Target],
    access: &RunAccess,
    bank: Arc<EpisodeBank>,
    load: &UploadLoad,
) -> anyhow::Result<(Tally, f64)> {
    anyhow::ensure!(!targets.is_empty(), "at least one server is needed");
    anyhow::ensure!(load.clients >= 1, "at least one client is needed");
    anyhow::ensure!(
        load.episodes_per_request >= 1,
        "at least one episode per request is needed"
    );
    let urls: Vec<Arc<str>> = targets
        .iter()
        .map(|t| format!("{}/api/runs/{}/episodes", t.base_url(), access.run_id).into())
        .collect();
    let auth: Arc<str> = format!("Bearer {}", access.agent_token).into();
    let per_client_max = load.max_requests.div_ceil(load.clients as u64);
    let start = Instant::now() + Duration::from_millis(20);
    let end = start + load.duration;
    let mut tasks = Vec::with_capacity(load.clients);
    for i in 0..load.clients {
        let client = reqwest::Client::builder()
            .pool_max_idle_per_host(1)
            .tcp_nodelay(true)
            .timeout(REQUEST_TIMEOUT)
            .build()
            .context("building an HTTP client")?;
        let period = load
            .rate
            .map(|r| Duration::from_secs_f64(load.clients as f64 / r.max(1e-9)));
        let offset = period.map(|p| p.mul_f64(i as f64 / load.clients as f64));
        let url = urls[i % urls.len()].clone();
        let (auth, bank) = (auth.clone(), bank.clone());
        let n = load.episodes_per_request;
        tasks.push(tokio::spawn(async move {
            let mut tally = Tally::default();
            let steps = bank.shape.steps as u64;
            let expect = format!("{{\"stored\":{n},");
            for k in 0..per_client_max {
                let due = match (period, offset) {
                    (Some(p), Some(o)) => start + o + p.mul_f64(k as f64),
                    _ => Instant::now().max(start),
                };
                if due >= end {
                    break;
                }
                let body = bank.upload_body((i * 7919 + k as usize) * n, n);
                tokio::time::sleep_until(due).await;
                tally.sent += 1;
                let sent = client
                    .post(&*url)
                    .header("authorization", &*auth)
                    .header("content-type", "application/json")
                    .body(body)
                    .send()
                    .await;
                match sent {
                    Ok(answer) => {
                        let status = answer.status().as_u16();
                        match answer.text().await {
                            Ok(text) if status == 200 && text.starts_with(&expect) => {
                                tally.latencies_ms.push(due.elapsed().as_secs_f64() * 1e3);
                                tally.acked += 1;
                                tally.acked_transitions += n as u64 * steps;
                            }
                            Ok(_) if status == 200 => tally.error("200-not-all-stored"),
                            Ok(_) => tally.error(status.to_string()),
                            Err(_) => tally.error("body"),
                        }
                    }
                    Err(e) if e.is_timeout() => tally.error("timeout"),
                    Err(e) if e.is_connect() => tally.error("connect"),
                    Err(_) => tally.error("transport"),
                }
            }
            tally
        }));
    }
    let mut total = Tally::default();
    for t in tasks {
        total.merge(t.await.context("an upload client panicked")?);
    }
    let seconds = start.elapsed().as_secs_f64();
    Ok((total, seconds))
}
