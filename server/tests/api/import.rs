//! `POST /api/runs/{id}/import`: an export loaded into another run, idempotent by episode id,
//! a bad line refused by number with the lines before it stored, admin only, and what the
//! trainer and the referee make of imported episodes.

use std::time::Duration;

use reqwest::Method;
use serde_json::{Value, json};

use crate::deployment::wait_events;
use crate::helpers::{
    ADMIN, TestApp, assert_error, episode, json_of, measured, store_mixed_episodes, tiny_run,
};

const LIMIT: Duration = Duration::from_secs(30);

/// More than two of the import's batches.
const EPISODES: u32 = 150;

/// Stores [`EPISODES`] episodes of every purpose, some with a trace, and answers the export.
async fn exported_run(app: &TestApp) -> Vec<Value> {
    let run = app.new_run(&tiny_run()).await;
    store_mixed_episodes(app, &run, EPISODES).await;
    app.export(&run.id).await
}

fn ndjson(lines: &[Value]) -> Vec<u8> {
    lines
        .iter()
        .map(|l| format!("{l}\n"))
        .collect::<String>()
        .into_bytes()
}

fn transitions(lines: &[Value]) -> u64 {
    lines
        .iter()
        .map(|l| l["actions"].as_array().unwrap().len() as u64)
        .sum()
}

fn ids(lines: &[Value]) -> Vec<&str> {
    lines.iter().map(|l| l["id"].as_str().unwrap()).collect()
}

fn no_trainer(s: &mut server::Settings) {
    s.trainer_enabled = false;
}

/// No trainer, and bodies other than an import's limited to 32 KiB: an import is longer.
fn small_bodies(s: &mut server::Settings) {
    s.trainer_enabled = false;
    s.limits.max_body_bytes = 32 * 1024;
}

#[tokio::test]
async fn an_export_imported_into_a_fresh_run_gives_the_same_episodes() {
    let source = TestApp::spawn_with(no_trainer).await;
    let mut lines = exported_run(&source).await;
    // A version of the source run means nothing in the destination.
    lines[0]["policy_version"] = json!(4);
    let dest = TestApp::spawn_with(no_trainer).await;
    let run = dest.new_run(&tiny_run()).await;

    let answer = json_of(dest.import(&run.id, ADMIN, ndjson(&lines)).await, 200).await;

    let expected = json!({"imported": EPISODES, "already_stored": 0,
        "transitions": transitions(&lines)});
    assert_eq!(answer, expected);
    let summary = dest.run(&run.id).await;
    assert_eq!(summary["episodes"], EPISODES);
    assert_eq!(summary["transitions"], transitions(&lines));
    let imported = dest.export(&run.id).await;
    assert_eq!(imported.len(), lines.len());
    for (i, (got, sent)) in imported.iter().zip(&lines).enumerate() {
        assert_eq!(got["index"], i, "storage order");
        for key in [
            "id", "states", "actions", "costs", "terminal", "success", "trace",
        ] {
            assert_eq!(got[key], sent[key], "line {}: {key}", i + 1);
        }
        let purpose = match sent["purpose"].as_str().unwrap() {
            "evaluate" => "explore",
            other => other,
        };
        assert_eq!(got["purpose"], purpose, "line {}", i + 1);
        assert_eq!(got["policy_version"], Value::Null, "line {}", i + 1);
    }
}

#[tokio::test]
async fn an_import_sent_twice_or_cut_and_sent_again_stores_each_episode_once() {
    let app = TestApp::spawn_with(small_bodies).await;
    let source = TestApp::spawn_with(no_trainer).await;
    let lines = exported_run(&source).await;
    let body = ndjson(&lines);
    assert!(body.len() > 32 * 1024, "longer than any other body");
    let run = app.new_run(&tiny_run()).await;

    // A sender killed in the middle of line 100: the server sees the body end there.
    let line_100 = body
        .iter()
        .enumerate()
        .filter(|&(_, &b)| b == b'\n')
        .nth(98)
        .map(|(at, _)| at + 1)
        .unwrap();
    let cut = body[..line_100 + 40].to_vec();
    let v = assert_error(app.import(&run.id, ADMIN, cut).await, 400, "invalid_json").await;
    assert_eq!(v["field"], "line 100", "{v}");
    assert_eq!(
        app.run(&run.id).await["episodes"],
        99,
        "the lines before it"
    );

    let again = json_of(app.import(&run.id, ADMIN, body.clone()).await, 200).await;
    assert_eq!(again["imported"], EPISODES - 99);
    assert_eq!(again["already_stored"], 99);
    let twice = json_of(app.import(&run.id, ADMIN, body).await, 200).await;
    assert_eq!(
        twice,
        json!({"imported": 0, "already_stored": EPISODES, "transitions": 0})
    );
    let stored = app.export(&run.id).await;
    assert_eq!(ids(&stored), ids(&lines), "each episode once, in order");
    assert_eq!(app.run(&run.id).await["transitions"], transitions(&lines));
}

#[tokio::test]
async fn a_bad_line_is_refused_by_number_with_every_line_before_it_stored() {
    let app = TestApp::spawn_with(small_bodies).await;
    let run = app.new_run(&tiny_run()).await;
    let mut lines: Vec<Value> = (0..100).map(|i| episode(4, i)).collect();
    lines[80]["states"][2] = json!([1.0]);
    let r = app.import(&run.id, ADMIN, ndjson(&lines)).await;
    let v = assert_error(r, 400, "invalid_episode").await;
    assert_eq!(v["field"], "line 81.states[2]", "{v}");
    assert!(v["detail"].as_str().unwrap().starts_with("line 81"), "{v}");
    let stored = app.export(&run.id).await;
    assert_eq!(ids(&stored), ids(&lines[..80]));

    // An id stored with other content, in the same batch as lines that are new.
    let mut next: Vec<Value> = (100..110).map(|i| episode(4, i)).collect();
    next[6] = episode(5, 1);
    next[6]["id"] = lines[3]["id"].clone();
    let v = assert_error(
        app.import(&run.id, ADMIN, ndjson(&next)).await,
        409,
        "conflict",
    )
    .await;
    assert_eq!(v["field"], "line 7.id", "{v}");
    assert_eq!(
        app.run(&run.id).await["episodes"],
        86,
        "lines 1 to 6 stored"
    );

    // An id stored in another run.
    let other = app.new_run(&tiny_run()).await;
    let body = ndjson(&[episode(3, 1000), lines[0].clone()]);
    let v = assert_error(app.import(&other.id, ADMIN, body).await, 409, "conflict").await;
    assert_eq!(v["field"], "line 2.id", "{v}");

    // Not JSON, a line over the limit, not NDJSON, an unknown run.
    let v = assert_error(
        app.import(&other.id, ADMIN, b"\n{\"id\": 3}\n".to_vec())
            .await,
        400,
        "invalid_json",
    )
    .await;
    assert_eq!(v["field"], "line 2.id", "{v}");
    let long = format!("{}\n", " ".repeat(40 * 1024)).into_bytes();
    assert_error(
        app.import(&other.id, ADMIN, long).await,
        413,
        "payload_too_large",
    )
    .await;
    let path = format!("/api/runs/{}/import", other.id);
    let r = app
        .raw(
            &path,
            Some(ADMIN),
            "application/json",
            ndjson(&[episode(2, 1)]),
        )
        .await;
    assert_error(r, 415, "unsupported_media_type").await;
    let unknown = "3f0c6d5e-0000-4000-8000-000000000000".into();
    assert_error(
        app.import(&unknown, ADMIN, Vec::new()).await,
        404,
        "not_found",
    )
    .await;
    assert_eq!(app.run(&other.id).await["episodes"], 1);
}

#[tokio::test]
async fn an_import_needs_the_admin_token() {
    let app = TestApp::spawn_with(no_trainer).await;
    let a = app.new_run(&tiny_run()).await;
    let b = app.new_run(&tiny_run()).await;
    let body = ndjson(&[episode(3, 1)]);
    let path = format!("/api/runs/{}/import", a.id);
    let r = app.request(Method::POST, &path, None, None).await;
    assert_error(r, 401, "unauthorized").await;
    for token in [&a.token, &b.token] {
        assert_error(
            app.import(&a.id, token, body.clone()).await,
            403,
            "forbidden",
        )
        .await;
    }
    assert_eq!(app.run(&a.id).await["episodes"], 0);
    json_of(app.import(&a.id, ADMIN, body).await, 200).await;
    assert_eq!(app.run(&a.id).await["episodes"], 1);
}

#[tokio::test]
async fn the_trainer_learns_a_first_version_from_imported_episodes_alone() {
    let app = TestApp::spawn().await;
    let run = app.new_run(&tiny_run()).await;
    let lines: Vec<Value> = (0..2).map(|i| episode(20, i)).collect();
    json_of(app.import(&run.id, ADMIN, ndjson(&lines)).await, 200).await;
    let summary = app.wait_for_version(&run.id, 1, LIMIT).await;
    assert_eq!(summary["episodes"], 2);
    let metrics = app.metrics(&run.id).await;
    assert_eq!(metrics["metrics"][0]["episodes"], 2, "{metrics}");
}

#[tokio::test]
async fn imported_baseline_episodes_are_what_a_first_version_is_judged_against() {
    let app = TestApp::spawn().await;
    let body = json!({"task": "rotate", "rule": "q-batch", "episodes_per_phase": 10, "loops": 2,
        "epochs": 20, "seed": 7,
        "deployment": {"min_episodes": 5, "retire_episodes": 5, "max_episodes": 30}});
    let run = app.new_run(&body).await;
    // A robot's logs of its own controller, and of it exploring: a first version before any
    // episode is uploaded.
    let mut logs: Vec<Value> = (0..5)
        .map(|i| measured(i, None, "baseline", 0.02, false))
        .collect();
    logs.extend((5..10).map(|i| measured(i, None, "explore", 0.01, false)));
    json_of(app.import(&run.id, ADMIN, ndjson(&logs)).await, 200).await;
    app.wait_for_version(&run.id, 1, LIMIT).await;

    let evaluated: Vec<Value> = (10..15)
        .map(|i| measured(i, Some(1), "evaluate", 0.005, true))
        .collect();
    json_of(app.upload(&run.id, &run.token, &evaluated).await, 200).await;
    let events = wait_events(&app, &run.id, 2).await;
    assert_eq!(events[1]["kind"], "promote", "{events:?}");
    let figures = &events[1]["figures"];
    assert_eq!(figures["incumbent"]["episodes"], 5, "the imported baseline");
    assert_eq!(figures["challenger"]["episodes"], 5);
}

#[tokio::test]
async fn a_sender_killed_mid_body_leaves_every_whole_line_it_sent_stored() {
    use tokio::io::AsyncWriteExt;

    let app = TestApp::spawn_with(no_trainer).await;
    let run = app.new_run(&tiny_run()).await;
    let lines: Vec<Value> = (0..100).map(|i| episode(4, i)).collect();
    let mut body = ndjson(&lines);
    body.extend_from_slice(br#"{"id": "cut"#);
    // By hand: a chunked body whose last chunk never comes, then the connection closes.
    let addr = app.base.trim_start_matches("http://").to_string();
    let mut socket = tokio::net::TcpStream::connect(&addr).await.unwrap();
    let head = format!(
        "POST /api/runs/{}/import HTTP/1.1\r\nhost: {addr}\r\nauthorization: Bearer {ADMIN}\r\n\
         content-type: application/x-ndjson\r\ntransfer-encoding: chunked\r\n\r\n{:x}\r\n",
        run.id,
        body.len()
    );
    socket.write_all(head.as_bytes()).await.unwrap();
    socket.write_all(&body).await.unwrap();
    socket.write_all(b"\r\n").await.unwrap();
    socket.flush().await.unwrap();
    drop(socket);

    let began = std::time::Instant::now();
    let stored = loop {
        let stored = app.export(&run.id).await;
        if stored.len() == lines.len() || began.elapsed() > Duration::from_secs(10) {
            break stored;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    // The lines after the first batch too: the import stores what it holds when the body breaks.
    assert_eq!(
        ids(&stored),
        ids(&lines),
        "every whole line, once, in order"
    );
    let again = json_of(app.import(&run.id, ADMIN, ndjson(&lines)).await, 200).await;
    assert_eq!(again["already_stored"], lines.len());
}
