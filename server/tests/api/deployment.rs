//! Deployments: the referee's trials, promotions and retirements on evaluation episodes, the
//! admin controls, assignments over HTTP and the WebSocket, and what survives a restart.

use std::time::{Duration, Instant};

use qbatch_core::wire::RunId;
use reqwest::Method;
use serde_json::{Value, json};

use crate::helpers::{ADMIN, Run, TestApp, assert_error, json_of, measured};
use crate::ws::{connect, hello, recv_any};

const LIMIT: Duration = Duration::from_secs(30);

/// A rotation run of 10 episodes per phase whose trials need only 5 episodes a side.
fn run_body() -> Value {
    json!({"task": "rotate", "rule": "q-batch", "episodes_per_phase": 10, "loops": 2,
        "epochs": 20, "seed": 7,
        "deployment": {"min_episodes": 5, "retire_episodes": 5, "max_episodes": 30}})
}

pub async fn upload(app: &TestApp, run: &Run, episodes: Vec<Value>) {
    json_of(app.upload(&run.id, &run.token, &episodes).await, 200).await;
}

pub async fn events(app: &TestApp, run: &RunId) -> Vec<Value> {
    let r = app
        .request(
            Method::GET,
            &format!("/api/runs/{run}/deployment/events"),
            None,
            None,
        )
        .await;
    json_of(r, 200).await["events"].as_array().unwrap().clone()
}

/// Waits until the run has `n` deployment events and returns them.
pub async fn wait_events(app: &TestApp, run: &RunId, n: usize) -> Vec<Value> {
    let start = Instant::now();
    loop {
        let e = events(app, run).await;
        if e.len() >= n {
            return e;
        }
        assert!(
            start.elapsed() < LIMIT,
            "expected {n} events within {LIMIT:?}, got {e:?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn kinds(events: &[Value]) -> Vec<(String, u64)> {
    events
        .iter()
        .map(|e| {
            (
                e["kind"].as_str().unwrap().to_string(),
                e["version"].as_u64().unwrap(),
            )
        })
        .collect()
}

async fn admin(app: &TestApp, run: &RunId, what: &str, body: Option<&Value>) -> reqwest::Response {
    let path = format!("/api/runs/{run}/deployment/{what}");
    app.request(Method::POST, &path, Some(ADMIN), body).await
}

async fn assignment(app: &TestApp, run: &Run, agent: &str, episode: u64) -> Value {
    assignment_with(app, run, agent, episode, "").await
}

/// `GET .../assignment?agent=NAME&episode=K` with the further query `more` (`&baseline=false`).
pub async fn assignment_with(
    app: &TestApp,
    run: &Run,
    agent: &str,
    episode: u64,
    more: &str,
) -> Value {
    let path = format!(
        "/api/runs/{}/assignment?agent={agent}&episode={episode}{more}",
        run.id
    );
    json_of(
        app.request(Method::GET, &path, Some(&run.token), None)
            .await,
        200,
    )
    .await
}

/// Brings a run to: v1 promoted over the baseline, v2 retired, v3 promoted over v1.
async fn promoted_twice(app: &TestApp) -> Run {
    let run = app.new_run(&run_body()).await;
    upload(
        app,
        &run,
        (0..10)
            .map(|i| measured(i, None, "explore", 0.01, false))
            .collect(),
    )
    .await;
    app.wait_for_version(&run.id, 1, LIMIT).await;
    assert_eq!(
        kinds(&wait_events(app, &run.id, 1).await),
        [("trial".into(), 1)]
    );

    // v1 beats the baseline: cheaper and successful.
    let mut eps: Vec<Value> = (10..15)
        .map(|i| measured(i, None, "baseline", 0.02, false))
        .collect();
    eps.extend((15..20).map(|i| measured(i, Some(1), "evaluate", 0.005, true)));
    upload(app, &run, eps).await;
    let e = wait_events(app, &run.id, 2).await;
    assert_eq!(e[1]["kind"], "promote", "{e:?}");
    assert_eq!(e[1]["actor"], "referee");
    let figures = &e[1]["figures"];
    assert_eq!(figures["verdict"], "promote");
    assert_eq!(figures["challenger"]["episodes"], 5);
    assert_eq!(
        figures["incumbent"]["episodes"], 5,
        "judged against the baseline"
    );
    assert_eq!(figures["reason"], "better", "{figures}");
    let cost = &figures["cost"];
    assert!(
        cost["high"].as_f64().unwrap() < 0.0,
        "the cost difference is below zero: {figures}"
    );

    // Those 10 episodes made a phase: v2 goes on trial, and is worse than v1.
    app.wait_for_version(&run.id, 2, LIMIT).await;
    wait_events(app, &run.id, 3).await;
    upload(
        app,
        &run,
        (20..25)
            .map(|i| measured(i, Some(2), "evaluate", 0.03, false))
            .collect(),
    )
    .await;
    let e = wait_events(app, &run.id, 4).await;
    assert_eq!(
        kinds(&e),
        [
            ("trial".into(), 1),
            ("promote".into(), 1),
            ("trial".into(), 2),
            ("retire".into(), 2)
        ]
    );
    assert_eq!(e[3]["champion"], 1);

    // Five more make the next phase: v3 is cheaper than v1 and is promoted.
    upload(
        app,
        &run,
        (25..30)
            .map(|i| measured(i, None, "explore", 0.01, false))
            .collect(),
    )
    .await;
    app.wait_for_version(&run.id, 3, LIMIT).await;
    wait_events(app, &run.id, 5).await;
    upload(
        app,
        &run,
        (30..35)
            .map(|i| measured(i, Some(3), "evaluate", 0.001, true))
            .collect(),
    )
    .await;
    let e = wait_events(app, &run.id, 6).await;
    assert_eq!(kinds(&e)[4..], [("trial".into(), 3), ("promote".into(), 3)]);
    assert_eq!(
        (
            e[5]["previous_champion"].as_u64(),
            e[5]["champion"].as_u64()
        ),
        (Some(1), Some(3))
    );
    run
}

#[tokio::test]
async fn the_referee_promotes_better_versions_and_retires_worse_ones() {
    let app = TestApp::spawn().await;
    let run = promoted_twice(&app).await;
    let summary = app.run(&run.id).await;
    assert_eq!(summary["deployed_version"], 3);
    let d = &summary["deployment"];
    assert_eq!(d["deployment"]["champion"], 3);
    assert_eq!(d["deployment"]["challenger"], Value::Null);
    let vs = &d["champion_vs_baseline"];
    assert_eq!(vs["verdict"], "better", "{vs}");
    assert_eq!(
        (
            vs["champion_episodes"].as_u64(),
            vs["baseline_episodes"].as_u64()
        ),
        (Some(5), Some(5))
    );
    assert!(vs["cost_advantage"]["low"].as_f64().unwrap() > 0.0, "{vs}");

    // Every stored episode says its purpose and version.
    let list = json_of(app.episodes(&run.id, "?limit=1000").await, 200).await;
    let evaluated_v3 = list["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["purpose"] == "evaluate" && e["policy_version"] == 3)
        .count();
    assert_eq!(evaluated_v3, 5);
}

#[tokio::test]
async fn admins_pin_unpin_and_roll_back_and_the_state_survives_a_restart() {
    let app = TestApp::spawn().await;
    let run = promoted_twice(&app).await;

    // Refusals: an unknown version, a malformed body, nothing to unpin, an agent token.
    let bad = assert_error(
        admin(&app, &run.id, "pin", Some(&json!({"version": 9}))).await,
        400,
        "invalid_request",
    )
    .await;
    assert_eq!(bad["field"], "version", "{bad}");
    assert_error(
        admin(&app, &run.id, "pin", Some(&json!({"v": 1}))).await,
        400,
        "invalid_json",
    )
    .await;
    assert_error(admin(&app, &run.id, "unpin", None).await, 409, "conflict").await;
    let path = format!("/api/runs/{}/deployment/pin", run.id);
    let as_agent = app
        .request(
            Method::POST,
            &path,
            Some(&run.token),
            Some(&json!({"version": 1})),
        )
        .await;
    assert_eq!(as_agent.status(), 403);

    // A pin deploys its version to every agent and pauses the referee.
    let pinned = json_of(
        admin(&app, &run.id, "pin", Some(&json!({"version": 2}))).await,
        200,
    )
    .await;
    assert_eq!(
        (pinned["kind"].as_str(), pinned["actor"].as_str()),
        (Some("pin"), Some("admin"))
    );
    assert_eq!(app.run(&run.id).await["deployed_version"], 2);
    for k in 0..10 {
        let a = assignment(&app, &run, "robot-a", k).await;
        assert_eq!(
            a["assignment"],
            json!({"version": 2, "purpose": "evaluate", "role": "pinned"})
        );
    }
    json_of(admin(&app, &run.id, "unpin", None).await, 200).await;
    assert_eq!(app.run(&run.id).await["deployed_version"], 3);

    // Rollback restores v1; a second one has nothing before it.
    let back = json_of(admin(&app, &run.id, "rollback", None).await, 200).await;
    assert_eq!(
        (
            back["previous_champion"].as_u64(),
            back["champion"].as_u64()
        ),
        (Some(3), Some(1))
    );
    assert_error(
        admin(&app, &run.id, "rollback", None).await,
        409,
        "conflict",
    )
    .await;

    let before: Vec<Value> =
        futures::future::join_all((0..12).map(|k| assignment(&app, &run, "robot-b", k))).await;
    let slot = before[0]["slot"].as_u64().unwrap();
    assert_eq!(
        assignment(&app, &run, "robot-a", 0).await["slot"],
        0,
        "slots are given once"
    );
    assert_eq!(slot, 1);
    let app = app.restart().await;
    assert_eq!(app.run(&run.id).await["deployed_version"], 1);
    for (k, b) in before.iter().enumerate() {
        let after = assignment(&app, &run, "robot-b", k as u64).await;
        assert_eq!(after, *b, "episode {k}'s assignment after the restart");
    }
    let e = events(&app, &run.id).await;
    assert_eq!(
        e.iter()
            .map(|e| e["kind"].as_str().unwrap())
            .collect::<Vec<_>>()[6..],
        ["pin", "unpin", "rollback"]
    );
    // v3 was trialled already: the referee does not bring it back.
    tokio::time::sleep(Duration::from_millis(600)).await;
    assert_eq!(events(&app, &run.id).await.len(), 9);
}

#[tokio::test]
async fn bad_deployment_settings_and_assignment_queries_are_refused() {
    let app = TestApp::spawn().await;
    let body = json!({"task": "rotate", "deployment": {"explore_share": 1.5}});
    let e = assert_error(app.create_run(&body).await, 400, "invalid_request").await;
    assert_eq!(e["field"], "deployment.explore_share", "{e}");
    let body = json!({"task": "rotate", "deployment": {"shares": 1}});
    let e = assert_error(app.create_run(&body).await, 400, "invalid_json").await;
    assert_eq!(e["field"], "deployment.shares", "{e}");

    let run = app
        .new_run(&json!({"task": "rotate", "deployment": {"serving": "newest"}}))
        .await;
    let summary = app.run(&run.id).await;
    assert_eq!(
        summary["deployment"]["deployment"]["config"]["serving"],
        "newest"
    );
    let path = format!("/api/runs/{}/assignment?agent=", run.id);
    let e = assert_error(
        app.request(Method::GET, &path, Some(&run.token), None)
            .await,
        400,
        "invalid_request",
    )
    .await;
    assert_eq!(e["field"], "agent");
    let path = format!("/api/runs/{}/assignment?agent=a&episode=-1", run.id);
    assert_error(
        app.request(Method::GET, &path, Some(&run.token), None)
            .await,
        400,
        "invalid_request",
    )
    .await;
    let path = format!("/api/runs/{}/assignment?agent=a", run.id);
    assert_eq!(
        app.request(Method::GET, &path, None, None).await.status(),
        401
    );
    let a = assignment(&app, &run, "a", 4).await;
    assert_eq!(
        a["assignment"],
        json!({"version": null, "purpose": "explore", "role": "explore"})
    );
}

#[tokio::test]
async fn the_websocket_pushes_the_deployment_after_welcome_and_on_every_change() {
    let app = TestApp::spawn().await;
    let run = promoted_twice(&app).await;
    let mut s = connect(&app, &run.id, Some(&run.token), None)
        .await
        .unwrap();
    hello(&mut s, "robot-c").await;
    let first = recv_any(&mut s).await;
    assert_eq!(first["type"], "deployment", "{first}");
    assert_eq!(first["slot"], 0);
    assert_eq!(first["deployment"]["champion"], 3);
    assert_eq!(first["deployment"]["newest"], 3);
    // Its slot is the HTTP one.
    assert_eq!(assignment(&app, &run, "robot-c", 0).await["slot"], 0);
    // A reconnect gets the same slot and deployment.
    drop(s);
    let mut s = connect(&app, &run.id, Some(&run.token), None)
        .await
        .unwrap();
    hello(&mut s, "robot-c").await;
    let again = recv_any(&mut s).await;
    assert_eq!(again, first, "after a reconnect");

    json_of(
        admin(&app, &run.id, "pin", Some(&json!({"version": 1}))).await,
        200,
    )
    .await;
    let pushed = loop {
        let m = recv_any(&mut s).await;
        if m["type"] == "deployment" {
            break m;
        }
    };
    assert_eq!(pushed["deployment"]["pinned"], 1, "{pushed}");
    assert!(
        pushed["deployment"]["revision"].as_u64() > first["deployment"]["revision"].as_u64(),
        "each event raises the revision: {first} then {pushed}"
    );
}
