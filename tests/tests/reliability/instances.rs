//! Two `qbatch-server` processes on one PostgreSQL database (a throwaway cluster of
//! `qbatch-pgtest`):
//! - 50 concurrent uploaders spread over both while each instance in turn is SIGKILLed and
//!   restarted: every acknowledged episode is stored once with its content (an uploader whose
//!   instance is down retries the same episodes on the other);
//! - the instance holding a run's trainer lease SIGKILLed during a phase: the other instance
//!   takes the run over once the lease expires and publishes, versions gapless.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use qbatch_pgtest::PgCluster;
use serde_json::{Value, json};
use tokio::sync::watch;

use crate::support::{self, Api, Server, ServerOptions, same_content};

fn on(url: &str, instance: &str) -> ServerOptions {
    ServerOptions {
        database: Some(url.to_string()),
        args: ["--rate-limit", "1000000", "--rate-burst", "1000000"]
            .into_iter()
            .map(String::from)
            .chain(["--instance".into(), instance.into()])
            .chain(["--lease-seconds".into(), "2".into()])
            .collect(),
        ..ServerOptions::default()
    }
}

type Acked = Arc<Mutex<BTreeMap<String, Value>>>;

/// Uploads `batches` in order, each until acknowledged, starting on `apis[first]` and
/// switching instance after any failure.
async fn uploader(
    apis: [Api; 2],
    first: usize,
    run: String,
    token: String,
    batches: Vec<Vec<Value>>,
    acked: Acked,
    stop: watch::Receiver<bool>,
) {
    let mut at = first;
    for batch in batches {
        loop {
            if *stop.borrow() {
                return;
            }
            match apis[at].upload(&run, &token, &batch).await {
                Ok(a) if a.status == 200 => {
                    let mut m = acked.lock().unwrap();
                    for e in &batch {
                        m.insert(e["id"].as_str().unwrap().to_string(), e.clone());
                    }
                    break;
                }
                Ok(a) => assert!(
                    a.status == 503 || a.status == 429,
                    "an upload answered {}: {}",
                    a.status,
                    a.body
                ),
                Err(_) => {} // the instance is down
            }
            at = 1 - at;
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigkill_of_either_instance_under_50_uploaders_loses_nothing_acknowledged() {
    let seed = support::seed("sigkill_of_either_instance");
    let mut rng = support::rng(seed);
    let cluster = PgCluster::start().expect("a PostgreSQL cluster");
    let url = cluster.create_database("two_instances").unwrap();
    let mut servers = [Server::start(on(&url, "a")), Server::start(on(&url, "b"))];
    let apis = [servers[0].api(), servers[1].api()];
    let (run, token) = apis[0]
        .create_run(json!({"task": "rotate", "episodes_per_phase": 10000}))
        .await;
    let acked: Acked = Arc::default();
    let (stop_tx, stop) = watch::channel(false);
    let mut tasks = Vec::new();
    for i in 0..50 {
        let batches: Vec<Vec<Value>> = (0..40)
            .map(|_| (0..2).map(|_| support::episode(&mut rng, 30)).collect())
            .collect();
        tasks.push(tokio::spawn(uploader(
            apis.clone(),
            i % 2,
            run.clone(),
            token.clone(),
            batches,
            acked.clone(),
            stop.clone(),
        )));
    }
    for victim in [0, 1] {
        tokio::time::sleep(Duration::from_millis(1500)).await;
        servers[victim].sigkill();
        tokio::time::sleep(Duration::from_millis(800)).await;
        servers[victim].restart();
    }
    tokio::time::sleep(Duration::from_millis(1500)).await;
    stop_tx.send(true).unwrap();
    for t in tasks {
        t.await.expect("an uploader does not panic");
    }

    let acked = acked.lock().unwrap().clone();
    assert!(acked.len() > 200, "only {} acknowledged", acked.len());
    let mut lost = 0;
    for (i, (id, uploaded)) in acked.iter().enumerate() {
        let stored = apis[i % 2]
            .get(&format!("/api/runs/{run}/episodes/{id}"))
            .await;
        if stored.status != 200 || !same_content(uploaded, &stored.body) {
            lost += 1;
        }
    }
    assert_eq!(
        lost, 0,
        "acknowledged episodes lost or changed (seed {seed})"
    );
    let stored = apis[0].run(&run).await["episodes"].as_u64().unwrap() as usize;
    assert!(
        stored >= acked.len(),
        "{stored} stored for {} acknowledged",
        acked.len()
    );
    // Every stored episode, page by page: each id once.
    let mut ids = Vec::new();
    let mut before = String::new();
    loop {
        let page = apis[1]
            .get_json(&format!("/api/runs/{run}/episodes?limit=1000{before}"))
            .await;
        let page = page["episodes"].as_array().unwrap().clone();
        let Some(last) = page.last() else { break };
        before = format!("&before={}", last["index"]);
        ids.extend(page.iter().map(|e| e["id"].as_str().unwrap().to_string()));
    }
    assert_eq!(ids.len(), stored, "the listing and the count agree");
    let distinct: std::collections::BTreeSet<&String> = ids.iter().collect();
    assert_eq!(distinct.len(), ids.len(), "an episode stored twice");
}

async fn lease_holder(url: &str, run: &str) -> Option<String> {
    let pool = sqlx::PgPool::connect(url).await.unwrap();
    let holder = sqlx::query_scalar(
        "SELECT holder FROM trainer_leases WHERE run_id = $1 AND expires_at > \
         CAST(EXTRACT(EPOCH FROM clock_timestamp()) * 1000 AS BIGINT)",
    )
    .bind(run)
    .fetch_optional(&pool)
    .await
    .unwrap();
    pool.close().await;
    holder
}

fn versions(api_policies: &Value) -> Vec<u64> {
    api_policies["policies"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["version"].as_u64().unwrap())
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigkill_of_the_lease_holder_mid_phase_moves_the_run_with_gapless_versions() {
    let seed = support::seed("sigkill_of_the_lease_holder");
    let mut rng = support::rng(seed);
    let cluster = PgCluster::start().expect("a PostgreSQL cluster");
    let url = cluster.create_database("lease_takeover").unwrap();
    let mut servers = [Server::start(on(&url, "a")), Server::start(on(&url, "b"))];
    let apis = [servers[0].api(), servers[1].api()];
    // A phase long enough to be killed in: 40 episodes, 10 loops of 1,000 epochs.
    let (run, token) = apis[0]
        .create_run(
            json!({"task": "rotate", "episodes_per_phase": 40, "loops": 10,
                           "epochs": 1000, "seed": 3}),
        )
        .await;
    let episodes: Vec<Value> = (0..40).map(|_| support::episode(&mut rng, 60)).collect();
    let a = apis[1].upload(&run, &token, &episodes).await.unwrap();
    assert_eq!(a.status, 200, "{}", a.body);

    // Wait for the phase to start on whichever instance claims the run, then kill that one.
    let began = Instant::now();
    let holder = loop {
        let training = apis[0].run(&run).await["trainer"]["state"] == "training";
        if let (true, Some(h)) = (training, lease_holder(&url, &run).await) {
            break h;
        }
        assert!(
            began.elapsed() < Duration::from_secs(60),
            "no phase started"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    let (victim, survivor) = if holder == "a" { (0, 1) } else { (1, 0) };
    assert_eq!(
        apis[survivor].run(&run).await["policy_version"],
        Value::Null,
        "killed before the first publication"
    );
    servers[victim].sigkill();

    let began = Instant::now();
    loop {
        let summary = apis[survivor].run(&run).await;
        if summary["policy_version"] == 1 {
            break;
        }
        assert!(
            began.elapsed() < Duration::from_secs(120),
            "the survivor did not take the run over: {summary}"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let survivor_name = if survivor == 0 { "a" } else { "b" };
    assert_eq!(
        lease_holder(&url, &run).await.as_deref(),
        Some(survivor_name)
    );
    servers[victim].restart();
    let policies = apis[victim]
        .get_json(&format!("/api/runs/{run}/policies"))
        .await;
    assert_eq!(versions(&policies), [1], "gapless: {policies}");
    let served = [apis[0].policy(&run, 1).await, apis[1].policy(&run, 1).await];
    assert_eq!(
        served[0], served[1],
        "the same version 1 from both instances"
    );
}
