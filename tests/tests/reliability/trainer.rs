//! Trainer faults: a fit that produces a non-finite weight (the `trainer-nan-weight`
//! failpoint) never publishes, the divergence shows in the run's state and metrics, and the
//! same database under a healthy build trains on; SIGKILL during fits leaves policy versions
//! strictly increasing from 1 without gaps, every stored digest matching its content, and
//! training resumed after each restart.
//!
//! Within one process: `trainer-nan-weight@2`, `trainer-nan-loss@2` and
//! `trainer-inf-gradient@2` make only the second fit diverge (a NaN weight in the fitted
//! network; a NaN discount, so NaN targets and a NaN loss that the fit's own loss check
//! catches; an infinite output weight in the warm-started network, so a non-finite gradient
//! that the fit's gradient check catches). Version 1 is published before, nothing for the
//! diverged iteration (which shows in the metrics and the trainer state), and version 2 after
//! it, trained from version 1. `trainer-publish-delay-ms` holds a finished fit just before its
//! publish commit, where the test SIGKILLs the server.

use std::path::Path;
use std::time::{Duration, Instant};

use qbatch_core::PolicyDocument;
use rand::Rng;
use serde_json::json;

use crate::support::{self, Api, Server, ServerOptions};

/// A run that trains after every episode, with a short fit.
async fn eager_run(api: &Api, epochs: u32) -> (String, String) {
    api.create_run(json!({"task": "rotate", "episodes_per_phase": 1, "loops": 1, "epochs": epochs}))
        .await
}

async fn wait_for(limit: Duration, what: &str, mut done: impl AsyncFnMut() -> bool) {
    let deadline = Instant::now() + limit;
    while !done().await {
        assert!(Instant::now() < deadline, "{what} within {limit:?}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// The stored policies of a run, checked: versions 1..=n in order, each document decodes
/// (which checks its hash and finiteness) and carries the stored hash and version.
async fn check_policies(db: &Path, run: &str) -> u64 {
    let mut c = support::open_read_only(db).await;
    let rows: Vec<(i64, String, String)> = sqlx::query_as(
        "SELECT version, content_hash, document FROM policies WHERE run_id = ? ORDER BY version",
    )
    .bind(run)
    .fetch_all(&mut c)
    .await
    .expect("reading policies");
    for (i, (version, hash, document)) in rows.iter().enumerate() {
        assert_eq!(
            *version,
            i as i64 + 1,
            "policy versions have a gap or do not start at 1"
        );
        let doc = PolicyDocument::decode(document.as_bytes())
            .unwrap_or_else(|e| panic!("stored version {version} does not decode: {e}"));
        assert_eq!(
            &doc.content_hash, hash,
            "version {version}: stored hash differs from the document's"
        );
        assert_eq!(
            doc.digest(),
            *hash,
            "version {version}: the digest does not match the content"
        );
        assert_eq!(
            doc.version, *version as u64,
            "version {version}: the document names another version"
        );
    }
    rows.len() as u64
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_non_finite_weight_is_never_published_and_training_goes_on() {
    let seed = support::seed("trainer nan weight");
    let mut rng = support::rng(seed);
    let mut server = Server::start(ServerOptions {
        failpoint: Some("trainer-nan-weight".into()),
        ..Default::default()
    });
    let api = server.api();
    let (run, token) = eager_run(&api, 5).await;
    for _ in 0..3 {
        let a = api
            .upload(&run, &token, &[support::episode(&mut rng, 20)])
            .await
            .expect("upload");
        assert_eq!(a.status, 200, "{}", a.body);
    }
    let metrics = format!("/api/runs/{run}/metrics");
    wait_for(
        Duration::from_secs(60),
        "a diverged iteration is recorded",
        async || {
            api.get(&metrics).await.body["metrics"]
                .as_array()
                .is_some_and(|m| m.iter().any(|e| e["diverged"] == true))
        },
    )
    .await;
    let m = api.get(&metrics).await.body;
    for e in m["metrics"].as_array().unwrap() {
        assert_eq!(e["diverged"], true, "every fit had a NaN weight: {e}");
        assert!(
            e["policy_version"].is_null(),
            "a diverged iteration published: {e}"
        );
    }
    // The summary that shows the error is the one checked: with a phase per episode the
    // trainer may start the next phase (state "training") right after.
    let mut summary = serde_json::Value::Null;
    wait_for(
        Duration::from_secs(60),
        "the trainer state shows the error",
        async || {
            summary = api.get(&format!("/api/runs/{run}")).await.body;
            summary["trainer"]["state"] == "error"
        },
    )
    .await;
    assert!(summary["trainer"]["detail"].is_string(), "{summary}");
    assert!(summary["policy_version"].is_null(), "{summary}");
    assert_eq!(
        api.get(&format!("/api/runs/{run}/policy")).await.status,
        404
    );
    assert_eq!(check_policies(&server.db, &run).await, 0);
    let diverged = m["metrics"].as_array().unwrap().len();

    // The same database under the healthy build: training goes on and publishes version 1.
    server.stop();
    let mut healthy = Server::start_with_db(ServerOptions::default(), server.db.clone());
    let api = healthy.api();
    let a = api
        .upload(&run, &token, &[support::episode(&mut rng, 20)])
        .await
        .expect("upload");
    assert_eq!(a.status, 200, "{}", a.body);
    wait_for(
        Duration::from_secs(60),
        "a policy is published after the fault",
        async || api.get(&format!("/api/runs/{run}")).await.body["policy_version"] == 1,
    )
    .await;
    let summary = api.get(&format!("/api/runs/{run}")).await.body;
    assert_ne!(summary["trainer"]["state"], "error", "{summary}");
    healthy.stop();
    assert_eq!(check_policies(&healthy.db, &run).await, 1);
    println!(
        "trainer nan weight: {diverged} diverged iterations published nothing; the healthy build then published version 1"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigkill_during_fits_leaves_versions_without_gaps_and_training_resumes() {
    let seed = support::seed("trainer kill -9");
    let mut rng = support::rng(seed);
    let mut server = Server::start(ServerOptions::default());
    let api = server.api();
    let (run, token) = eager_run(&api, 60).await;
    let kills = 4;
    let mut last_version = 0u64;
    for round in 0..=kills {
        let api = server.api();
        let a = api
            .upload(&run, &token, &[support::episode(&mut rng, 60)])
            .await
            .expect("upload");
        assert_eq!(a.status, 200, "{}", a.body);
        // Training resumed: a version newer than any before this round appears.
        let before = last_version;
        wait_for(
            Duration::from_secs(90),
            "training resumes after the restart",
            async || {
                let v = api.get(&format!("/api/runs/{run}")).await.body["policy_version"]
                    .as_u64()
                    .unwrap_or(0);
                last_version = last_version.max(v);
                v > before
            },
        )
        .await;
        if round == kills {
            break;
        }
        // Keep the trainer busy, then kill it at a random moment of a fit.
        for _ in 0..3 {
            let _ = api
                .upload(&run, &token, &[support::episode(&mut rng, 60)])
                .await;
        }
        tokio::time::sleep(Duration::from_millis(rng.random_range(50..600))).await;
        server.sigkill();
        let n = check_policies(&server.db, &run).await;
        assert!(
            n >= last_version,
            "a published version vanished: {n} < {last_version}"
        );
        last_version = n;
        server.restart();
    }
    server.stop();
    let n = check_policies(&server.db, &run).await;
    println!(
        "trainer kill -9: {kills} kills during fits, {n} versions 1..={n} without gaps, digests match, training resumed after every restart"
    );
}

/// Waits until the run has `n` recorded iterations; returns the metrics.
async fn wait_iterations(api: &Api, run: &str, n: usize) -> Vec<serde_json::Value> {
    let path = format!("/api/runs/{run}/metrics");
    wait_for(
        Duration::from_secs(60),
        &format!("iteration {n} is recorded"),
        async || {
            api.get(&path).await.body["metrics"]
                .as_array()
                .is_some_and(|m| m.len() >= n)
        },
    )
    .await;
    api.get(&path).await.body["metrics"]
        .as_array()
        .expect("metrics")
        .clone()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_divergence_in_one_fit_publishes_nothing_and_the_next_fit_goes_on_from_the_last_good_weights()
 {
    let seed = support::seed("trainer faults at the second fit");
    let mut rng = support::rng(seed);
    for fault in [
        "trainer-nan-weight@2",
        "trainer-nan-loss@2",
        "trainer-inf-gradient@2",
    ] {
        let mut server = Server::start(ServerOptions {
            failpoint: Some(fault.into()),
            ..Default::default()
        });
        let api = server.api();
        let (run, token) = api
            .create_run(
                json!({"task": "rotate", "episodes_per_phase": 1, "loops": 1,
                "epochs": 5, "fit_start": "warm"}),
            )
            .await;
        let mut states = Vec::new();
        for fit in 1..=3usize {
            let a = api
                .upload(&run, &token, &[support::episode(&mut rng, 20)])
                .await
                .expect("upload");
            assert_eq!(a.status, 200, "{fault}: {}", a.body);
            wait_iterations(&api, &run, fit).await;
            wait_for(Duration::from_secs(30), "the trainer settles", async || {
                let s = &api.get(&format!("/api/runs/{run}")).await.body["trainer"]["state"];
                s == "idle" || s == "error"
            })
            .await;
            let summary = api.get(&format!("/api/runs/{run}")).await.body;
            states.push((
                summary["trainer"]["state"]
                    .as_str()
                    .unwrap_or("?")
                    .to_string(),
                summary["policy_version"].as_u64(),
            ));
        }
        let metrics = wait_iterations(&api, &run, 3).await;
        let shape: Vec<(bool, Option<u64>)> = metrics
            .iter()
            .map(|m| (m["diverged"] == true, m["policy_version"].as_u64()))
            .collect();
        assert_eq!(
            shape,
            vec![(false, Some(1)), (true, Some(1)), (false, Some(2))],
            "{fault}: iteration 1 publishes v1, 2 diverges keeping v1, 3 publishes v2: {metrics:?}"
        );
        assert_eq!(
            states,
            vec![
                ("idle".to_string(), Some(1)),
                ("error".to_string(), Some(1)),
                ("idle".to_string(), Some(2))
            ],
            "{fault}: the trainer state after each fit"
        );
        assert!(
            server
                .logs()
                .contains("failpoint: injecting a trainer fault"),
            "{fault}: the failpoint fired"
        );
        server.stop();
        assert_eq!(check_policies(&server.db, &run).await, 2, "{fault}");
        println!(
            "trainer faults: {fault}: v1 published, iteration 2 diverged and published nothing (state error, v1 kept), iteration 3 published v2"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigkill_just_before_the_publish_commit_leaves_no_gap_and_training_resumes() {
    let seed = support::seed("trainer kill before publish");
    let mut rng = support::rng(seed);
    let mut server = Server::start(ServerOptions {
        failpoint: Some("trainer-publish-delay-ms=1500".into()),
        ..Default::default()
    });
    let (run, token) = eager_run(&server.api(), 5).await;
    const WINDOW: &str = "failpoint: waiting before the publish commit";
    let rounds = 3u64;
    for round in 1..=rounds {
        let api = server.api();
        let before = server.logs().matches(WINDOW).count();
        let a = api
            .upload(&run, &token, &[support::episode(&mut rng, 20)])
            .await
            .expect("upload");
        assert_eq!(a.status, 200, "{}", a.body);
        wait_for(
            Duration::from_secs(60),
            "the fit reaches the publish window",
            async || server.logs().matches(WINDOW).count() > before,
        )
        .await;
        server.sigkill();
        assert_eq!(
            check_policies(&server.db, &run).await,
            round - 1,
            "a publication killed before its commit is not stored"
        );
        // After the restart the same iteration runs again and, left alone, publishes.
        server.restart();
        let api = server.api();
        wait_for(
            Duration::from_secs(60),
            "training resumes and publishes",
            async || {
                api.get(&format!("/api/runs/{run}")).await.body["policy_version"].as_u64()
                    == Some(round)
            },
        )
        .await;
    }
    server.stop();
    let n = check_policies(&server.db, &run).await;
    assert_eq!(n, rounds);
    println!(
        "trainer kill before publish: {rounds} SIGKILLs in the window just before the publish commit; versions 1..={n} without gaps, digests match, each iteration published after the restart"
    );
}
