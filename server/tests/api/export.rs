//! `GET /api/runs/{id}/export` and `qbatch-server export`: every stored episode once, in
//! storage order, as each is shown on its own; resumable; gzip on request; the same offline.

use std::io::Read;

use reqwest::StatusCode;
use serde_json::Value;

use crate::helpers::{TestApp, assert_error, json_of, store_mixed_episodes, tiny_run};
use qbatch_core::wire::RunId;
use server::db::Target;

/// More than two pages of the export.
const EPISODES: usize = 150;

/// Stores [`EPISODES`] episodes of every purpose.
async fn store_episodes(app: &TestApp, run: &crate::helpers::Run) {
    store_mixed_episodes(app, run, EPISODES as u32).await;
}

/// The export from `query` on, read whole, one JSON value per line.
async fn export(app: &TestApp, run: &RunId, query: &str) -> Vec<Value> {
    let r = app
        .client
        .get(format!("{}/api/runs/{run}/export{query}", app.base))
        .send()
        .await
        .expect("the server answers");
    assert_eq!(r.status(), StatusCode::OK);
    assert_eq!(r.headers()["content-type"], "application/x-ndjson");
    lines(&r.text().await.expect("a body"))
}

fn lines(text: &str) -> Vec<Value> {
    assert!(
        text.is_empty() || text.ends_with('\n'),
        "lines end the export"
    );
    text.lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("a JSON line ({e}): {l}")))
        .collect()
}

#[tokio::test]
async fn an_export_is_every_stored_episode_in_order_as_each_is_shown() {
    let app = TestApp::spawn_with(|s| s.trainer_enabled = false).await;
    let run = app.new_run(&tiny_run()).await;
    assert!(export(&app, &run.id, "").await.is_empty(), "nothing stored");
    store_episodes(&app, &run).await;
    let all = export(&app, &run.id, "").await;
    assert_eq!(all.len(), EPISODES);
    for (i, line) in all.iter().enumerate() {
        assert_eq!(line["index"], i, "storage order");
        let id = line["id"].as_str().expect("an id");
        assert_eq!(line, &json_of(app.episode(&run.id, id).await, 200).await);
    }
    let purposes: Vec<&str> = all.iter().filter_map(|l| l["purpose"].as_str()).collect();
    for purpose in ["explore", "evaluate", "baseline"] {
        assert!(purposes.contains(&purpose), "{purpose} is exported");
    }
    assert!(all.iter().any(|l| l["trace"].is_array()));
}

#[tokio::test]
async fn an_export_cut_short_and_resumed_after_its_last_index_has_every_episode_once() {
    let app = TestApp::spawn_with(|s| s.trainer_enabled = false).await;
    let run = app.new_run(&tiny_run()).await;
    store_episodes(&app, &run).await;
    // Read until a few whole lines arrived, then drop the connection.
    let mut r = app
        .client
        .get(format!("{}/api/runs/{}/export", app.base, run.id))
        .send()
        .await
        .expect("the server answers");
    let mut received = Vec::new();
    while received.iter().filter(|&&b| b == b'\n').count() < 10 {
        let chunk = r.chunk().await.expect("a chunk").expect("more body");
        received.extend_from_slice(&chunk);
    }
    drop(r);
    let text = String::from_utf8(received).expect("UTF-8");
    let whole = &text[..=text.rfind('\n').expect("a line")];
    let mut got = lines(whole);
    assert!(got.len() < EPISODES, "cut short");
    let last = got.last().expect("a line")["index"]
        .as_u64()
        .expect("an index");
    got.extend(export(&app, &run.id, &format!("?after={last}")).await);
    let indices: Vec<u64> = got.iter().map(|l| l["index"].as_u64().unwrap()).collect();
    assert_eq!(indices, (0..EPISODES as u64).collect::<Vec<_>>());
}

#[tokio::test]
async fn an_export_is_gzipped_when_asked_and_bad_requests_are_refused() {
    let app = TestApp::spawn_with(|s| s.trainer_enabled = false).await;
    let run = app.new_run(&tiny_run()).await;
    store_episodes(&app, &run).await;
    let r = app
        .client
        .get(format!("{}/api/runs/{}/export", app.base, run.id))
        .header("accept-encoding", "gzip")
        .send()
        .await
        .expect("the server answers");
    assert_eq!(r.headers()["content-encoding"], "gzip");
    let packed = r.bytes().await.expect("a body");
    let mut text = String::new();
    flate2::read::GzDecoder::new(&packed[..])
        .read_to_string(&mut text)
        .expect("gzip");
    assert!(packed.len() < text.len() / 2, "compressed");
    assert_eq!(lines(&text), export(&app, &run.id, "").await);

    let get = |path: String| app.client.get(format!("{}{path}", app.base)).send();
    let unknown = get("/api/runs/no-such-run/export".into()).await.unwrap();
    assert_error(unknown, 404, "not_found").await;
    let bad = get(format!("/api/runs/{}/export?after=last", run.id))
        .await
        .unwrap();
    let v = assert_error(bad, 400, "invalid_request").await;
    assert!(v["detail"].as_str().unwrap().contains("after"), "{v}");
}

#[tokio::test]
async fn the_offline_export_writes_what_the_server_serves() {
    let app = TestApp::spawn_with(|s| s.trainer_enabled = false).await;
    let run = app.new_run(&tiny_run()).await;
    store_episodes(&app, &run).await;
    let served = export(&app, &run.id, "?after=99").await;
    assert_eq!(served.len(), EPISODES - 100);
    let db = match &app.target {
        Target::Sqlite(path) => path.display().to_string(),
        Target::Postgres(url) => url.clone(),
    };
    let out = app.dir.path().join("export.ndjson");
    let cli = |args: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_qbatch-server"))
            .arg("export")
            .args(args)
            .env_remove("RUST_BACKTRACE")
            .output()
            .expect("qbatch-server runs")
    };
    let done = cli(&[
        "--db",
        &db,
        "--run",
        run.id.as_str(),
        "--after",
        "99",
        "--out",
        out.to_str().unwrap(),
    ]);
    let said = String::from_utf8_lossy(&done.stderr);
    assert!(done.status.success(), "{said}");
    assert!(
        said.contains(&format!("exported {} episodes", EPISODES - 100)),
        "{said}"
    );
    let written = std::fs::read_to_string(&out).expect("the file");
    assert_eq!(lines(&written), served);

    let unknown = cli(&["--db", &db, "--run", "no-such-run"]);
    let said = String::from_utf8_lossy(&unknown.stderr);
    assert!(!unknown.status.success());
    assert!(
        said.contains("no run no-such-run") && said.lines().count() == 1,
        "{said}"
    );
    let missing = app.dir.path().join("missing.sqlite");
    let none = cli(&["--db", missing.to_str().unwrap(), "--run", run.id.as_str()]);
    assert!(String::from_utf8_lossy(&none.stderr).contains("no database at"));
    assert!(!missing.exists(), "an export creates no database");
}
