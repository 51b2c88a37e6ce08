//! The write queue bound and the per-token rate limit, at and past their limits.
//!
//! - Queue: `--write-queue 1` and the `writer-stall-ms` failpoint (the writer holds each group
//!   before its transaction), then a burst of concurrent uploads: the ones that do not fit get
//!   `503` with `Retry-After` and the JSON envelope; every `200` is stored, no `503` is.
//! - Rate: `--rate-burst N` with a refill so slow it does not matter within the test: per
//!   token, N uploads are accepted and the (N+1)-th gets `429` with `Retry-After` and the
//!   envelope; a second run's token has its own N, untouched by the first.

use futures::future::join_all;
use rand::Rng;

use crate::support::{self, Server, ServerOptions};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_write_queue_refuses_with_503_and_acknowledges_only_what_it_stored() {
    let seed = support::seed("write queue bound");
    let mut rng = support::rng(seed);
    let server = Server::start(ServerOptions {
        failpoint: Some("writer-stall-ms=1500".into()),
        args: vec!["--write-queue".into(), "1".into()],
        ..ServerOptions::default()
    });
    let api = server.api();
    let (run, token) = api.quiet_run().await;
    let burst = 8 + rng.random_range(0..5);
    let episodes: Vec<_> = (0..burst)
        .map(|_| {
            let steps = rng.random_range(1..30);
            support::episode(&mut rng, steps)
        })
        .collect();
    let answers = join_all(
        episodes
            .iter()
            .map(|e| api.upload(&run, &token, std::slice::from_ref(e))),
    )
    .await;
    let (mut accepted, mut refused) = (Vec::new(), Vec::new());
    for (e, a) in episodes.iter().zip(answers) {
        let a = a.expect("every upload gets an answer");
        match a.status {
            200 => accepted.push(e["id"].as_str().unwrap().to_string()),
            503 => {
                assert!(a.retry_after.is_some(), "a 503 without Retry-After");
                a.assert_envelope("full write queue", None);
                refused.push(e["id"].as_str().unwrap().to_string());
            }
            s => panic!("unexpected status {s}: {}", a.body),
        }
    }
    let stored = api.episode_ids(&run).await;
    println!(
        "write queue bound: queue 1, writer stalled 1.5 s per group, burst of {burst}: {} acknowledged, {} refused with 503 + Retry-After, {} stored",
        accepted.len(),
        refused.len(),
        stored.len()
    );
    assert!(
        !refused.is_empty(),
        "nothing was refused: the queue is not bounded"
    );
    assert!(!accepted.is_empty(), "nothing was accepted");
    let mut stored_sorted = stored.clone();
    stored_sorted.sort();
    accepted.sort();
    assert_eq!(stored_sorted, accepted, "stored = acknowledged, exactly");
    api.assert_healthy("after the burst").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_burst_of_exactly_n_is_accepted_and_one_more_is_refused_with_429_per_token() {
    let seed = support::seed("rate limit burst");
    let mut rng = support::rng(seed);
    let burst = rng.random_range(3..8u32);
    let server = Server::start(ServerOptions {
        failpoint: None,
        // About one request per 17 minutes: the bucket does not refill during the test.
        args: vec![
            "--rate-limit".into(),
            "0.001".into(),
            "--rate-burst".into(),
            burst.to_string(),
        ],
        ..ServerOptions::default()
    });
    let api = server.api();
    let (run_a, token_a) = api.quiet_run().await;
    let (run_b, token_b) = api.quiet_run().await;
    let mut figures = Vec::new();
    for (run, token) in [(&run_a, &token_a), (&run_b, &token_b)] {
        let mut ids = Vec::new();
        for i in 0..burst {
            let e = support::episode(&mut rng, 5);
            let a = api
                .upload(run, token, std::slice::from_ref(&e))
                .await
                .expect("upload");
            assert_eq!(
                a.status,
                200,
                "request {} of a burst of {burst}: {}",
                i + 1,
                a.body
            );
            ids.push(e["id"].as_str().unwrap().to_string());
        }
        let a = api
            .upload(run, token, &[support::episode(&mut rng, 5)])
            .await
            .expect("upload");
        assert_eq!(
            a.status,
            429,
            "request {} of a burst of {burst}: {}",
            burst + 1,
            a.body
        );
        assert!(a.retry_after.is_some(), "a 429 without Retry-After");
        a.assert_envelope("rate limited", None);
        let mut stored = api.episode_ids(run).await;
        stored.sort();
        ids.sort();
        assert_eq!(stored, ids, "exactly the accepted uploads are stored");
        figures.push(format!(
            "{} accepted, request {} refused with 429 (Retry-After {})",
            burst,
            burst + 1,
            a.retry_after.unwrap_or_default()
        ));
    }
    println!(
        "rate limit: burst {burst}; token A: {}; token B (independent): {}",
        figures[0], figures[1]
    );
}
