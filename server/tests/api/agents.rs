//! What agents say of themselves and what they are doing: robots without a baseline get a
//! first champion on the default deployment settings, and the run summary's agent table shows
//! each agent's episode, streamed over the WebSocket or assigned over HTTP.

use std::time::Duration;

use serde_json::{Value, json};

use crate::deployment::{assignment_with, events, upload, wait_events};
use crate::helpers::{Run, TestApp, measured};
use crate::ws::{connect, recv, send};

const LIMIT: Duration = Duration::from_secs(30);

/// A rotation run of 10 episodes per phase on the default deployment settings.
fn default_run() -> Value {
    json!({"task": "rotate", "rule": "q-batch", "episodes_per_phase": 10, "loops": 2,
        "epochs": 20, "seed": 7})
}

/// `GET .../assignment?agent=NAME&episode=K&baseline=B`.
async fn assignment(app: &TestApp, run: &Run, agent: &str, episode: u64, baseline: bool) -> Value {
    assignment_with(app, run, agent, episode, &format!("&baseline={baseline}")).await
}

/// A run with v1 published and on trial (from 10 exploration episodes).
async fn first_version_on_trial(app: &TestApp) -> Run {
    let run = app.new_run(&default_run()).await;
    let explored = (0..10)
        .map(|i| measured(i, None, "explore", 0.01, false))
        .collect();
    upload(app, &run, explored).await;
    app.wait_for_version(&run.id, 1, LIMIT).await;
    let e = wait_events(app, &run.id, 1).await;
    assert_eq!(
        (&e[0]["kind"], &e[0]["version"]),
        (&json!("trial"), &json!(1))
    );
    run
}

#[tokio::test]
async fn robots_without_a_baseline_get_a_first_champion_after_min_episodes_on_the_defaults() {
    let app = TestApp::spawn().await;
    let run = first_version_on_trial(&app).await;
    let min_episodes = app.run(&run.id).await["deployment"]["deployment"]["config"]["min_episodes"]
        .as_u64()
        .unwrap();
    assert_eq!(min_episodes, 20, "the default");

    // Three robots follow their assignments, saying they have no baseline; v1 is good.
    let mut evaluated = 0;
    let mut salt = 100;
    'robots: for k in 0..200 {
        for robot in ["robot-0", "robot-1", "robot-2"] {
            let a = assignment(&app, &run, robot, k, false).await["assignment"].clone();
            assert_ne!(a["purpose"], "baseline", "{robot} episode {k}: {a}");
            let version = a["version"].as_u64();
            let episode = match a["purpose"].as_str().unwrap() {
                "evaluate" => {
                    assert_eq!((version, &a["role"]), (Some(1), &json!("challenger")));
                    evaluated += 1;
                    measured(salt, version, "evaluate", 0.005, true)
                }
                _ => measured(salt, version, "explore", 0.01, false),
            };
            salt += 1;
            upload(&app, &run, vec![episode]).await;
            if evaluated == min_episodes {
                break 'robots;
            }
        }
    }
    assert_eq!(evaluated, min_episodes, "v1 was assigned its evaluations");

    let e = wait_events(&app, &run.id, 2).await;
    assert_eq!(
        (&e[1]["kind"], &e[1]["version"]),
        (&json!("promote"), &json!(1))
    );
    let figures = &e[1]["figures"];
    assert_eq!(figures["challenger"]["episodes"], min_episodes, "{figures}");
    assert_eq!(figures["incumbent"], Value::Null, "judged alone: {figures}");
    assert_eq!(app.run(&run.id).await["deployed_version"], 1);
}

#[tokio::test]
async fn where_an_agent_declares_a_baseline_the_first_version_waits_for_its_episodes() {
    let app = TestApp::spawn().await;
    let run = first_version_on_trial(&app).await;
    assignment(&app, &run, "robot-b", 0, true).await;
    let good = (100..120)
        .map(|i| measured(i, Some(1), "evaluate", 0.005, true))
        .collect();
    upload(&app, &run, good).await;
    // Several reviews later, v1 is still on trial: the baseline has no episodes.
    tokio::time::sleep(Duration::from_millis(800)).await;
    assert_eq!(events(&app, &run.id).await.len(), 1, "still on trial");

    let baseline = (200..220)
        .map(|i| measured(i, None, "baseline", 0.02, false))
        .collect();
    upload(&app, &run, baseline).await;
    let e = wait_events(&app, &run.id, 2).await;
    assert_eq!(
        (&e[1]["kind"], &e[1]["version"]),
        (&json!("promote"), &json!(1))
    );
    assert_eq!(
        e[1]["figures"]["incumbent"]["episodes"], 20,
        "judged against the baseline: {}",
        e[1]["figures"]
    );
}

#[tokio::test]
async fn the_agent_table_shows_assigned_http_agents_and_streaming_websocket_ones() {
    let app = TestApp::spawn().await;
    let run = first_version_on_trial(&app).await;
    let k = 3;
    let asked = assignment(&app, &run, "http-robot", k, false).await;
    let assigned = &asked["assignment"];

    let mut s = connect(&app, &run.id, Some(&run.token), None)
        .await
        .unwrap();
    send(
        &mut s,
        json!({"type": "hello", "protocol": 1, "agent": "ws-robot", "baseline": true}),
    )
    .await;
    assert_eq!(recv(&mut s).await["type"], "welcome");
    let episode = uuid::Uuid::new_v4().to_string();
    send(
        &mut s,
        json!({"type": "begin", "seq": 1, "episode": episode, "policy_version": 1,
            "purpose": "evaluate"}),
    )
    .await;
    crate::ws::wait_ack(&mut s, 1).await;

    let agents = app.run(&run.id).await["deployment"]["agents"].clone();
    let by_name = |name: &str| {
        agents
            .as_array()
            .unwrap()
            .iter()
            .find(|a| a["agent"] == name)
            .unwrap_or_else(|| panic!("no {name} in {agents}"))
            .clone()
    };
    let http = by_name("http-robot");
    assert_eq!(http["state"], "assigned", "{http}");
    assert_eq!(
        (&http["version"], &http["purpose"], &http["role"]),
        (
            &assigned["version"],
            &assigned["purpose"],
            &assigned["role"]
        ),
        "{http}"
    );
    assert_eq!(
        (&http["episode"], &http["has_baseline"]),
        (&json!(k), &json!(false))
    );
    assert!(http["last_seen"].is_string(), "{http}");
    let ws = by_name("ws-robot");
    assert_eq!(ws["state"], "streaming", "{ws}");
    assert_eq!(
        (&ws["version"], &ws["purpose"]),
        (&json!(1), &json!("evaluate"))
    );
    assert_eq!(
        (&ws["has_baseline"], &ws["episode"]),
        (&json!(true), &Value::Null)
    );
    assert!(ws["last_seen"].is_string(), "{ws}");
}
