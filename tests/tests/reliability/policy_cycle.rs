//! The 33 ms cycle under bad policies: a real `robot-agent run --realtime` talks to a small
//! loopback HTTP stub that serves the run (as the real server described it) and one valid
//! policy, version 1, and after that answers every policy poll (20 a second) with a freshly
//! mutated document (the mutations of [`crate::policy_verifier`]). Uploads get `503`, so the
//! recorded episodes stay in the outbox where the test reads their policy tags.
//!
//! The agent must refuse every bad document, keep running version 1 (every episode that
//! started after the swap is tagged 1, no other swap happens), and keep its clock: the tick
//! lateness it reports (`tick_lateness` in `--stats`; a cycle's period is 33 ms plus its
//! lateness minus the previous one's) stays at p99 < 17 ms and max < 167 ms, i.e. no cycle
//! period above about 50 ms at p99 or 200 ms at worst, on a loaded 2-core machine.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use qbatch_core::PolicyDocument;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde_json::Value;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

use crate::policy_verifier::{self, KINDS, Mutator};
use crate::support::{self, AgentProcess, Server, ServerOptions};

struct Stub {
    run_json: Vec<u8>,
    good: Vec<u8>,
    good_hash: String,
    mutator: Mutator,
    original: Value,
    rng: ChaCha8Rng,
    served_good: u64,
    served_bad: [u64; KINDS],
    uploads_refused: u64,
}

impl Stub {
    /// A mutation that really changes the content (a flip can leave it as it was).
    fn bad_document(&mut self) -> Vec<u8> {
        loop {
            let kind = self.rng.random_range(0..KINDS);
            let bytes = self.mutator.mutation(kind, &mut self.rng);
            let same = serde_json::from_slice::<PolicyDocument>(&bytes)
                .is_ok_and(|d| serde_json::to_value(&d).is_ok_and(|v| v == self.original));
            if !same {
                self.served_bad[kind] += 1;
                return bytes;
            }
        }
    }

    /// The answer to one request: status, extra headers, body.
    fn answer(
        &mut self,
        method: &str,
        path: &str,
        if_none_match: Option<&str>,
    ) -> (u16, String, Vec<u8>) {
        let path = path.split('?').next().unwrap_or_default();
        let policy_route = path.ends_with("/policy") || path.contains("/policies/");
        match method {
            "GET" if policy_route => {
                let has_good = if_none_match.is_some_and(|h| h.contains(&self.good_hash));
                if has_good {
                    (200, String::new(), self.bad_document())
                } else {
                    self.served_good += 1;
                    (
                        200,
                        format!("ETag: \"{}\"\r\n", self.good_hash),
                        self.good.clone(),
                    )
                }
            }
            "GET" if path.starts_with("/api/runs/") => (200, String::new(), self.run_json.clone()),
            "POST" => {
                self.uploads_refused += 1;
                (
                    503,
                    "Retry-After: 1\r\n".into(),
                    br#"{"error":"overloaded","detail":"the test stub stores nothing"}"#.to_vec(),
                )
            }
            _ => (
                404,
                String::new(),
                br#"{"error":"not_found","detail":"no such route"}"#.to_vec(),
            ),
        }
    }
}

async fn serve(mut s: TcpStream, stub: Arc<Mutex<Stub>>) {
    let mut buf = Vec::new();
    let mut chunk = [0u8; 8192];
    let head_end = loop {
        if let Some(p) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            break p;
        }
        match s.read(&mut chunk).await {
            Ok(0) | Err(_) => return,
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
        }
        if buf.len() > 1 << 20 {
            return;
        }
    };
    let head = String::from_utf8_lossy(&buf[..head_end]).into_owned();
    let mut lines = head.split("\r\n");
    let mut request = lines.next().unwrap_or_default().split(' ');
    let (method, path) = (
        request.next().unwrap_or_default().to_string(),
        request.next().unwrap_or_default().to_string(),
    );
    let header = |name: &str| {
        head.split("\r\n").skip(1).find_map(|l| {
            let (k, v) = l.split_once(':')?;
            k.trim()
                .eq_ignore_ascii_case(name)
                .then(|| v.trim().to_string())
        })
    };
    let length: usize = header("content-length")
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    let mut have = buf.len() - head_end - 4;
    while have < length {
        match s.read(&mut chunk).await {
            Ok(0) | Err(_) => return,
            Ok(n) => have += n,
        }
    }
    let if_none_match = header("if-none-match");
    let (status, extra, body) = stub.lock().unwrap_or_else(|p| p.into_inner()).answer(
        &method,
        &path,
        if_none_match.as_deref(),
    );
    let reason = match status {
        200 => "OK",
        503 => "Service Unavailable",
        _ => "Not Found",
    };
    let mut out = format!(
        "HTTP/1.1 {status} {reason}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n{extra}\r\n",
        body.len()
    )
    .into_bytes();
    out.extend_from_slice(&body);
    let _ = s.write_all(&out).await;
    let _ = s.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_agent_refuses_a_stream_of_bad_policies_and_keeps_its_33_ms_cycle_on_the_old_one() {
    let seed = support::seed("policy cycle");
    let mut rng = support::rng(seed);
    // The run, as the real server describes it.
    let server = Server::start(ServerOptions::default());
    let api = server.api();
    let (run, token) = api.quiet_run().await;
    let run_json = api
        .http
        .get(format!("{}/api/runs/{run}", api.base))
        .send()
        .await
        .expect("GET run")
        .bytes()
        .await
        .expect("a body")
        .to_vec();
    // The documents are for the run's own spec (the default preset's ensemble).
    let summary: serde_json::Value = serde_json::from_slice(&run_json).expect("a run summary");
    let spec: qbatch_core::TaskSpec =
        serde_json::from_value(summary["spec"].clone()).expect("the run's spec");
    let v1 = policy_verifier::document(&spec, 1, &mut rng);
    let good = policy_verifier::encode(&v1);
    let mutator = Mutator::new(&spec, v1.clone(), &mut rng);
    let original = serde_json::to_value(&mutator.next).expect("a document value");
    let stub = Arc::new(Mutex::new(Stub {
        run_json,
        good,
        good_hash: v1.content_hash.clone(),
        mutator,
        original,
        rng: support::rng(rng.random()),
        served_good: 0,
        served_bad: [0; KINDS],
        uploads_refused: 0,
    }));
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("a stub port");
    let stub_addr = listener.local_addr().expect("an address");
    let accept = {
        let stub = stub.clone();
        tokio::spawn(async move {
            while let Ok((s, _)) = listener.accept().await {
                tokio::spawn(serve(s, stub.clone()));
            }
        })
    };

    let tmp = tempfile::tempdir().expect("a temporary directory");
    let agent_seed = rng.random::<u32>().to_string();
    let mut agent = AgentProcess::new(
        tmp.path(),
        "cycle-agent",
        &format!("http://{stub_addr}"),
        &run,
        &token,
        &[
            "--realtime",
            "--transport",
            "http",
            "--poll-interval",
            "0.05",
            "--episodes-per-version",
            "0",
            "--drain-timeout",
            "0",
            "--seed",
            &agent_seed,
        ],
    );
    agent.start(&[]);
    let run_for = Duration::from_secs(14);
    let started = Instant::now();
    while started.elapsed() < run_for {
        tokio::time::sleep(Duration::from_millis(200)).await;
        assert!(
            agent.wait_exit(Duration::ZERO).is_none(),
            "the agent exited early; logs:\n{}",
            agent.logs()
        );
    }
    let exited = agent.stop(Duration::from_secs(20));
    accept.abort();
    assert_eq!(
        exited,
        Some(true),
        "the agent did not stop cleanly:\n{}",
        agent.logs()
    );

    let stats = agent.read_stats();
    let logs = agent.logs();
    let refusals_logged = logs.matches("policy refused").count();
    let (served_good, served_bad) = {
        let s = stub.lock().unwrap_or_else(|p| p.into_inner());
        (s.served_good, s.served_bad)
    };
    let bad_total: u64 = served_bad.iter().sum();
    // Every episode in the outbox (none was acknowledged), in recording order.
    let mut files: Vec<(String, Value)> = std::fs::read_dir(agent.data_dir.join("outbox"))
        .expect("the outbox")
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let bytes = std::fs::read(e.path()).ok()?;
            Some((name, serde_json::from_slice(&bytes).ok()?))
        })
        .collect();
    files.sort_by(|a, b| a.0.cmp(&b.0));
    let tags: Vec<Option<u64>> = files
        .iter()
        .map(|(_, e)| e["policy_version"].as_u64())
        .collect();
    let lateness = &stats["tick_lateness"];
    let p99_ms = lateness["p99_us"].as_f64().unwrap_or(f64::MAX) / 1000.0;
    let max_ms = lateness["max_us"].as_f64().unwrap_or(f64::MAX) / 1000.0;
    let swaps: Vec<u64> = stats["policy_swaps"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|s| s["version"].as_u64())
        .collect();
    println!(
        "policy cycle: {:.1} s realtime, {} cycles, {} episodes (tags {tags:?}); version 1 served {served_good} times, \
         {bad_total} bad documents served (by kind {served_bad:?}), {refusals_logged} refusals logged; \
         policy swaps {swaps:?}; tick lateness median {:.2} ms, p99 {p99_ms:.2} ms, max {max_ms:.2} ms, {} missed ticks",
        started.elapsed().as_secs_f64(),
        stats["cycles"],
        files.len(),
        lateness["median_us"].as_f64().unwrap_or(0.0) / 1000.0,
        stats["missed_ticks"],
    );
    assert_eq!(
        swaps,
        vec![1],
        "the agent swapped to a policy other than version 1"
    );
    assert_eq!(stats["policy_version"], 1);
    assert!(
        bad_total >= 100,
        "too few bad documents reached the agent: {bad_total}"
    );
    assert!(
        refusals_logged as u64 + 2 >= bad_total,
        "{bad_total} bad documents served, only {refusals_logged} refusals logged"
    );
    assert!(
        files.len() >= 3,
        "too few episodes recorded: {}",
        files.len()
    );
    // The first episode may start before version 1 arrived; after that, all run version 1.
    let first_v1 = tags.iter().position(|t| *t == Some(1));
    let first_v1 = first_v1.expect("an episode ran version 1");
    assert!(first_v1 <= 1, "version 1 was taken late: {tags:?}");
    assert!(
        tags[first_v1..].iter().all(|t| *t == Some(1)),
        "an episode after the swap ran another policy: {tags:?}"
    );
    assert!(
        p99_ms < 17.0,
        "tick lateness p99 {p99_ms:.2} ms: a cycle period over 50 ms at p99"
    );
    assert!(
        max_ms < 167.0,
        "tick lateness max {max_ms:.2} ms: a cycle over 200 ms"
    );
}
