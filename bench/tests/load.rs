//! The load generator and the server-side bench subcommands, run for a few seconds each against
//! an in-process server on loopback: every figure has its fields, acknowledged counts above zero
//! and no errors.

use std::sync::Arc;
use std::time::Duration;

use clap::Parser;
use qbatch_bench::harness::{ADMIN_TOKEN, LocalServer, ServerOptions, client_runtime};
use qbatch_bench::load::http::{self, UploadLoad};
use qbatch_bench::load::ws::{self, StreamLoad};
use qbatch_bench::load::{EpisodeBank, Shape};
use qbatch_bench::{Cli, Command};
use serde_json::{Value, json};

fn figures(args: &[&str]) -> Vec<Value> {
    let cli = Cli::parse_from(std::iter::once("qbatch-bench").chain(args.iter().copied()));
    match cli.command {
        Command::Ingest(a) => qbatch_bench::ingest::run(&a),
        Command::Stream(a) => qbatch_bench::stream::run(&a),
        other => panic!("not a server workload: {other:?}"),
    }
    .expect("the workload runs")
}

fn only<'a>(figures: &'a [Value], bench: &str) -> Vec<&'a Value> {
    figures.iter().filter(|f| f["bench"] == bench).collect()
}

#[test]
fn uploads_and_streams_are_acknowledged_without_errors() {
    let server = LocalServer::start(ServerOptions::default()).unwrap();
    let client = client_runtime(1).unwrap();
    let target = server.target().clone();
    let access = client
        .block_on(target.create_run(ADMIN_TOKEN, "dribble", json!({})))
        .unwrap();
    let bank = Arc::new(EpisodeBank::new(Shape::DRIBBLE, 4, 9));

    let upload = UploadLoad {
        clients: 3,
        episodes_per_request: 2,
        rate: Some(60.0),
        duration: Duration::from_millis(800),
        max_requests: 30,
    };
    let (tally, _) = client
        .block_on(http::run(&target, &access, bank.clone(), &upload))
        .unwrap();
    assert_eq!(tally.error_count(), 0, "{:?}", tally.errors);
    assert!(
        tally.acked > 0 && tally.acked <= 30,
        "acked {}",
        tally.acked
    );
    assert_eq!(tally.acked_transitions, tally.acked * 200);
    assert_eq!(tally.latencies_ms.len() as u64, tally.acked);
    let (episodes, transitions) = client.block_on(target.run_counts(&access.run_id)).unwrap();
    assert_eq!(
        (episodes * 100, transitions),
        (tally.acked * 200, tally.acked_transitions)
    );

    let stream = StreamLoad {
        agents: 4,
        steps_per_second: 150.0,
        duration: Duration::from_millis(1000),
        ack_timeout: Duration::from_secs(10),
        stop: None,
    };
    let (tally, seconds) = client
        .block_on(ws::run(&target, &access, bank, &stream))
        .unwrap();
    assert_eq!(tally.error_count(), 0, "{:?}", tally.errors);
    // 4 agents x 150 steps/s x 1 s, give or take the last period; one episode of 100 steps
    // ends per agent, so some begins and ends are acknowledged beside the steps.
    assert!(
        (560..=604).contains(&tally.acked_transitions),
        "{}",
        tally.acked_transitions
    );
    assert!(tally.acked > tally.acked_transitions);
    assert_eq!(tally.acked, tally.sent);
    assert!(seconds > 0.9 && seconds < 1.1, "{seconds}");
    let (after, _) = client.block_on(target.run_counts(&access.run_id)).unwrap();
    assert!(
        after >= episodes + 4,
        "every agent ended at least one streamed episode"
    );
    server.stop().unwrap();
}

#[test]
fn the_ingest_subcommand_reports_throughput_raw_sqlite_and_the_breakdown() {
    let f = figures(&[
        "ingest",
        "--clients",
        "2",
        "--episodes-per-request",
        "5",
        "--seconds",
        "0.5",
        "--repeats",
        "2",
        "--raw-rows",
        "40",
        "--raw-rows-per-commit",
        "4",
        "--breakdown-repeats",
        "3",
        "--client-threads",
        "1",
    ]);
    let ingest = only(&f, "ingest");
    assert_eq!(ingest.len(), 1);
    let i = ingest[0];
    assert!(
        i["transitions_per_s"]["median"].as_f64().unwrap() > 0.0,
        "{i}"
    );
    assert_eq!(i["transitions_per_s"]["n"], 2);
    assert!(i["acked_requests"].as_u64().unwrap() > 0);
    assert_eq!(i["errors"], 0, "{i}");
    assert!(i["ack_latency_ms"]["p99"].as_f64().unwrap() > 0.0);
    let raw = only(&f, "ingest_raw_sqlite");
    assert!(
        raw.iter()
            .any(|r| r["rows_per_commit"] == 4 && r["rows"] == 40),
        "{raw:?}"
    );
    assert!(
        raw.iter()
            .all(|r| r["transitions_per_s"].as_f64().unwrap() > 0.0)
    );
    let b = only(&f, "ingest_breakdown");
    assert_eq!(b.len(), 1);
    for stage in ["json_parse", "validate_with_digest", "blob_pack"] {
        assert!(
            b[0]["us_per_transition"][stage].as_f64().unwrap() > 0.0,
            "{stage}: {}",
            b[0]
        );
    }
    assert!(b[0]["digest_us_per_transition"].as_f64().unwrap() > 0.0);
}

#[test]
fn the_stream_subcommand_reports_the_load_the_sweep_and_training() {
    let f = figures(&[
        "stream",
        "--agents",
        "5",
        "--steps-per-second",
        "20",
        "--seconds",
        "1",
        "--sweep-seconds",
        "0.6",
        "--sweep-steps",
        "2",
        "--sweep-factor",
        "2",
        "--training-transitions",
        "1000",
        "--client-threads",
        "1",
    ]);
    let s = only(&f, "stream");
    assert_eq!(s.len(), 1);
    assert!(s[0]["acked_transitions"].as_u64().unwrap() > 0, "{}", s[0]);
    assert_eq!(s[0]["errors"], 0, "{}", s[0]);
    assert!(s[0]["ack_latency_ms"]["p50"].as_f64().unwrap() > 0.0);
    let sweep = only(&f, "stream_sweep");
    assert!(!sweep.is_empty());
    assert!(
        sweep
            .iter()
            .all(|s| s["acked_transitions"].as_u64().unwrap() > 0)
    );
    assert_eq!(only(&f, "stream_sweep_result").len(), 1);
    let t = only(&f, "stream_while_training");
    assert_eq!(t.len(), 1, "{f:?}");
    let t = t[0];
    assert!(t["phase_idle_s"].as_f64().unwrap() > 0.0, "{t}");
    assert!(t["phase_loaded_s"].as_f64().unwrap() > 0.0);
    assert!(t["acked_transitions"].as_u64().unwrap() > 0);
    assert_eq!(t["errors"], 0, "{t}");
    assert_eq!(t["stored_transitions"], 1000);
}
