//! Crash during ingest: 50 concurrent uploaders (half over HTTP, half over the WebSocket) of
//! distinct episodes of mixed purposes (explore, evaluate, baseline, or none given) while the
//! server is SIGKILLed at random moments and restarted, 5 rounds.
//! Every uploader records what the server acknowledged; afterwards, per episode id: no
//! acknowledged episode is lost, none is stored twice, every stored one has the uploaded
//! content and purpose, the database passes `PRAGMA integrity_check`, and every open episode's committed
//! steps are contiguous from 0.
//!
//! The same harness against the failpoint build (`ack-before-commit`) must report a loss.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rand::Rng;
use serde_json::Value;
use tokio::sync::watch;

use crate::support::{self, Api, Server, ServerOptions, WsClient};

/// What the harness saw.
#[derive(Debug, Default)]
struct Report {
    rounds: u32,
    kills: u32,
    attempted: usize,
    acknowledged: usize,
    stored: usize,
    lost: usize,
    duplicated: usize,
    mismatched: usize,
    unknown_stored: usize,
    stored_unacknowledged: usize,
    counter_mismatch: bool,
}

/// Episodes acknowledged by the server, by id, with their uploaded content.
type Acked = Arc<Mutex<BTreeMap<String, Value>>>;

const UPLOADERS: usize = 50;
const ROUNDS: u32 = 5;

async fn http_uploader(
    api: Api,
    run: String,
    token: String,
    episodes: Vec<Vec<Value>>,
    acked: Acked,
    stop: watch::Receiver<bool>,
) {
    for batch in episodes {
        loop {
            if *stop.borrow() {
                return;
            }
            match api.upload(&run, &token, &batch).await {
                Ok(a) if a.status == 200 => {
                    let mut m = acked.lock().unwrap();
                    for e in &batch {
                        m.insert(e["id"].as_str().unwrap().to_string(), e.clone());
                    }
                    break;
                }
                Ok(a) if matches!(a.status, 503 | 507 | 429) => {}
                Ok(a) => panic!("an upload was refused: {} {}", a.status, a.body),
                Err(_) => {}
            }
            tokio::time::sleep(Duration::from_millis(30)).await;
        }
    }
}

/// Streams one episode on a fresh connection, resuming from the committed step count the
/// server reports; `true` once `end` is acknowledged.
async fn stream_once(
    addr: std::net::SocketAddr,
    run: &str,
    token: &str,
    agent: &str,
    ep: &Value,
) -> bool {
    let Ok(mut c) = WsClient::connect(addr, run, Some(token), &[]).await else {
        return false;
    };
    let Ok(welcome) = c.hello(agent).await else {
        return false;
    };
    let from = welcome["open_episodes"]
        .as_array()
        .and_then(|o| o.iter().find(|o| o["episode"] == ep["id"]))
        .and_then(|o| o["committed_steps"].as_u64())
        .unwrap_or(0) as usize;
    let mut seq = 0;
    let msgs = support::ws_messages(ep, from, &mut seq);
    for m in &msgs {
        if c.send(m).await.is_err() {
            return false;
        }
    }
    let last = seq;
    while let Some(m) = c.recv(Duration::from_secs(10)).await {
        match m["type"].as_str() {
            Some("ack") if m["seq"].as_u64() == Some(last) => {
                c.close().await;
                return true;
            }
            Some("ack") => {}
            Some("error") if matches!(m["error"].as_str(), Some("overloaded" | "storage_full")) => {
                return false;
            }
            _ => panic!("the stream of {} was refused: {m}", ep["id"]),
        }
    }
    false
}

async fn ws_uploader(
    api: Api,
    run: String,
    token: String,
    agent: String,
    episodes: Vec<Value>,
    acked: Acked,
    stop: watch::Receiver<bool>,
) {
    for ep in episodes {
        loop {
            if *stop.borrow() {
                return;
            }
            if stream_once(api.addr, &run, &token, &agent, &ep).await {
                acked
                    .lock()
                    .unwrap()
                    .insert(ep["id"].as_str().unwrap().to_string(), ep.clone());
                break;
            }
            tokio::time::sleep(Duration::from_millis(30)).await;
        }
    }
}

/// Runs the whole harness against a server started with `options`.
async fn harness(seed: u64, options: ServerOptions) -> Report {
    let mut rng = support::rng(seed);
    // The run is created by a normal build: under `ack-before-commit` the creation's own
    // read-back races its commit.
    let mut setup = Server::start(ServerOptions::default());
    let (run, token) = setup.api().quiet_run().await;
    setup.stop();
    let mut server = Server::start_with_db(options, setup.db.clone());
    let api = server.api();
    let acked: Acked = Arc::default();
    let (stop_tx, stop_rx) = watch::channel(false);
    let mut attempted: BTreeMap<String, Value> = BTreeMap::new();
    let mut tasks = Vec::new();
    for u in 0..UPLOADERS {
        if u % 2 == 0 {
            let batches: Vec<Vec<Value>> = (0..40)
                .map(|_| {
                    let n = rng.random_range(1..=3);
                    (0..n)
                        .map(|_| {
                            let steps = rng.random_range(5..=60);
                            let e = support::episode(&mut rng, steps);
                            support::with_purpose(&mut rng, e)
                        })
                        .collect()
                })
                .collect();
            for b in &batches {
                attempted.extend(
                    b.iter()
                        .map(|e| (e["id"].as_str().unwrap().to_string(), e.clone())),
                );
            }
            tasks.push(tokio::spawn(http_uploader(
                api.clone(),
                run.clone(),
                token.clone(),
                batches,
                acked.clone(),
                stop_rx.clone(),
            )));
        } else {
            let eps: Vec<Value> = (0..40)
                .map(|_| {
                    let steps = rng.random_range(5..=40);
                    let e = support::episode(&mut rng, steps);
                    support::with_purpose(&mut rng, e)
                })
                .collect();
            attempted.extend(
                eps.iter()
                    .map(|e| (e["id"].as_str().unwrap().to_string(), e.clone())),
            );
            tasks.push(tokio::spawn(ws_uploader(
                api.clone(),
                run.clone(),
                token.clone(),
                format!("uploader-{u}"),
                eps,
                acked.clone(),
                stop_rx.clone(),
            )));
        }
    }
    let mut report = Report {
        attempted: attempted.len(),
        ..Default::default()
    };
    for _ in 0..ROUNDS {
        tokio::time::sleep(Duration::from_millis(rng.random_range(300..1500))).await;
        server.sigkill();
        report.kills += 1;
        report.rounds += 1;
        tokio::time::sleep(Duration::from_millis(rng.random_range(0..300))).await;
        tokio::task::block_in_place(|| server.restart());
    }
    // Let the uploaders go on briefly after the last restart, then stop them.
    tokio::time::sleep(Duration::from_millis(1000)).await;
    stop_tx.send(true).expect("the uploaders listen");
    let deadline = Instant::now() + Duration::from_secs(60);
    for t in tasks {
        let left = deadline.saturating_duration_since(Instant::now());
        tokio::time::timeout(left, t)
            .await
            .expect("the uploaders stop in time")
            .expect("an uploader panicked");
    }

    // ---- check, per episode id ----
    let acked = acked.lock().unwrap().clone();
    report.acknowledged = acked.len();
    let stored = api.episode_ids(&run).await;
    let unique: BTreeSet<&String> = stored.iter().collect();
    report.stored = stored.len();
    report.duplicated = stored.len() - unique.len();
    report.unknown_stored = unique
        .iter()
        .filter(|id| !attempted.contains_key(id.as_str()))
        .count();
    for id in &unique {
        if !acked.contains_key(*id) {
            report.stored_unacknowledged += 1;
        }
    }
    for id in acked.keys() {
        if !unique.contains(id) {
            report.lost += 1;
        }
    }
    // Every stored episode, acknowledged or not (a commit whose answer was lost), has exactly
    // the content that was uploaded under its id.
    for id in &unique {
        let Some(ep) = attempted.get(*id) else {
            continue;
        };
        let a = api.get(&format!("/api/runs/{run}/episodes/{id}")).await;
        if a.status != 200 || !support::same_content(ep, &a.body) {
            report.mismatched += 1;
        }
    }
    report.counter_mismatch = api.episode_count(&run).await as usize != stored.len();
    server.stop();
    assert_eq!(
        support::integrity_check(&server.db).await,
        "ok",
        "PRAGMA integrity_check"
    );
    check_contiguous_steps(&server.db).await;
    report
}

/// Every open episode's committed steps are 0..n without a gap, and every stored episode's
/// blobs have one more state than actions.
async fn check_contiguous_steps(db: &std::path::Path) {
    let mut c = support::open_read_only(db).await;
    let gaps: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM (SELECT episode_id, COUNT(*) AS n, MIN(step) AS lo, MAX(step) AS hi \
         FROM open_steps GROUP BY episode_id) WHERE lo != 0 OR hi != n - 1",
    )
    .fetch_one(&mut c)
    .await
    .expect("checking open steps");
    assert_eq!(gaps, 0, "open episodes with non-contiguous steps");
    let bad: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM episodes WHERE length(states) != (steps + 1) * state_dim * 4 \
         OR length(actions) != steps * 4 OR length(costs) != steps * 4",
    )
    .fetch_one(&mut c)
    .await
    .expect("checking stored episodes");
    assert_eq!(bad, 0, "stored episodes whose steps do not line up");
    let orphans: i64 =
        sqlx::query_scalar("SELECT COUNT(*) FROM open_episodes o JOIN episodes e ON e.id = o.id")
            .fetch_one(&mut c)
            .await
            .expect("checking open versus stored episodes");
    assert_eq!(orphans, 0, "an episode both stored and open");
}

fn print(label: &str, r: &Report) {
    println!(
        "{label}: rounds {} kills {} episodes attempted {} acknowledged {} stored {} lost {} duplicated {} mismatched {} stored-but-never-sent {} stored-unacknowledged {}",
        r.rounds,
        r.kills,
        r.attempted,
        r.acknowledged,
        r.stored,
        r.lost,
        r.duplicated,
        r.mismatched,
        r.unknown_stored,
        r.stored_unacknowledged
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigkill_during_ingest_loses_and_duplicates_nothing_acknowledged() {
    let seed = support::seed("crash during ingest");
    let r = harness(seed, ServerOptions::default()).await;
    print("crash during ingest", &r);
    assert!(
        r.acknowledged > UPLOADERS,
        "the uploaders got acknowledgements: {r:?}"
    );
    assert_eq!(
        (
            r.lost,
            r.duplicated,
            r.mismatched,
            r.unknown_stored,
            r.counter_mismatch
        ),
        (0, 0, 0, 0, false),
        "{r:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_harness_sees_the_loss_when_acknowledgements_precede_the_commit() {
    let seed = support::seed("crash harness teeth");
    let r = harness(
        seed,
        ServerOptions {
            failpoint: Some("ack-before-commit".into()),
            ..Default::default()
        },
    )
    .await;
    print("ack-before-commit", &r);
    assert!(
        r.lost > 0,
        "the harness must notice acknowledged episodes that were lost: {r:?}"
    );
}
