use serde_json::json;

use crate::helpers::{TestApp, assert_error, episode, f32_rows, f32s, json_of, tiny_run};

#[tokio::test]
async fn uploaded_episodes_are_stored_counted_and_readable() {
    let app = TestApp::spawn().await;
    let run = app
        .new_run(&json!({"task": "rotate", "episodes_per_phase": 100}))
        .await;
    let mut first = episode(5, 1);
    first["trace"] = json!(vec![vec![0.5f32; 6]; 6]);
    let second = episode(3, 2);
    let v = json_of(
        app.upload(&run.id, &run.token, &[first.clone(), second.clone()])
            .await,
        200,
    )
    .await;
    assert_eq!(v["stored"], 2);
    assert_eq!(v["duplicates"], 0);
    assert_eq!(v["episodes"][0]["status"], "stored");
    assert_eq!(v["episodes"][1]["index"], 1);

    let summary = app.run(&run.id).await;
    assert_eq!(summary["episodes"], 2);
    assert_eq!(summary["transitions"], 8);

    let list = json_of(app.episodes(&run.id, "").await, 200).await;
    let listed = list["episodes"].as_array().unwrap();
    assert_eq!(listed.len(), 2);
    assert_eq!(listed[0]["id"], second["id"], "newest first");
    assert_eq!(listed[1]["steps"], 5);
    let page = json_of(app.episodes(&run.id, "?limit=1&before=1").await, 200).await;
    assert_eq!(page["episodes"].as_array().unwrap().len(), 1);
    assert_eq!(page["episodes"][0]["index"], 0);

    let full = json_of(
        app.episode(&run.id, first["id"].as_str().unwrap()).await,
        200,
    )
    .await;
    assert_eq!(f32_rows(&full["states"]), f32_rows(&first["states"]));
    assert_eq!(full["actions"], first["actions"]);
    assert_eq!(f32s(&full["costs"]), f32s(&first["costs"]));
    assert_eq!(f32_rows(&full["trace"]), f32_rows(&first["trace"]));
    assert_eq!(full["success"], first["success"]);
    let none = json_of(
        app.episode(&run.id, second["id"].as_str().unwrap()).await,
        200,
    )
    .await;
    assert_eq!(none["trace"], serde_json::Value::Null);
}

#[tokio::test]
async fn a_retried_upload_is_stored_once() {
    let app = TestApp::spawn().await;
    let run = app
        .new_run(&json!({"task": "rotate", "episodes_per_phase": 100}))
        .await;
    let e = episode(4, 3);
    json_of(
        app.upload(&run.id, &run.token, std::slice::from_ref(&e))
            .await,
        200,
    )
    .await;
    let again = json_of(
        app.upload(&run.id, &run.token, &[e.clone(), episode(2, 4)])
            .await,
        200,
    )
    .await;
    assert_eq!(again["episodes"][0]["status"], "duplicate");
    assert_eq!(again["episodes"][0]["index"], 0);
    assert_eq!(again["stored"], 1);
    assert_eq!(app.run(&run.id).await["episodes"], 2);
}

#[tokio::test]
async fn the_same_id_with_other_content_is_a_conflict_and_stores_nothing() {
    let app = TestApp::spawn().await;
    let run = app
        .new_run(&json!({"task": "rotate", "episodes_per_phase": 100}))
        .await;
    let e = episode(4, 3);
    json_of(
        app.upload(&run.id, &run.token, std::slice::from_ref(&e))
            .await,
        200,
    )
    .await;
    let mut changed = e.clone();
    changed["costs"][0] = json!(0.5);
    let fresh = episode(2, 9);
    let v = assert_error(
        app.upload(&run.id, &run.token, &[fresh.clone(), changed])
            .await,
        409,
        "conflict",
    )
    .await;
    assert_eq!(v["field"], "episodes[1].id");
    assert_eq!(
        app.run(&run.id).await["episodes"],
        1,
        "the whole request is refused"
    );
    assert_error(
        app.episode(&run.id, fresh["id"].as_str().unwrap()).await,
        404,
        "not_found",
    )
    .await;
}

#[tokio::test]
async fn an_episode_id_of_another_run_is_a_conflict() {
    let app = TestApp::spawn().await;
    let a = app.new_run(&tiny_run()).await;
    let b = app.new_run(&tiny_run()).await;
    let e = episode(3, 1);
    json_of(
        app.upload(&a.id, &a.token, std::slice::from_ref(&e)).await,
        200,
    )
    .await;
    assert_error(app.upload(&b.id, &b.token, &[e]).await, 409, "conflict").await;
}

#[tokio::test]
async fn a_large_upload_is_stored_in_order_and_a_repeated_id_in_it_is_a_duplicate() {
    let app = TestApp::spawn().await;
    let run = app
        .new_run(&json!({"task": "rotate", "episodes_per_phase": 1000}))
        .await;
    // More episodes than one insert statement takes, with episode 7 sent again at the end.
    let mut eps: Vec<_> = (0..150).map(|k| episode(2 + k % 4, k as u32)).collect();
    eps.push(eps[7].clone());
    let v = json_of(app.upload(&run.id, &run.token, &eps).await, 200).await;
    assert_eq!(v["stored"], 150);
    assert_eq!(v["duplicates"], 1);
    assert_eq!(v["episodes"][150]["status"], "duplicate");
    assert_eq!(v["episodes"][150]["index"], 7);
    let summary = app.run(&run.id).await;
    assert_eq!(summary["episodes"], 150);
    let steps: usize = (0..150).map(|k| 2 + k % 4).sum();
    assert_eq!(summary["transitions"], steps);
    for k in [0, 63, 64, 127, 128, 149] {
        let id = eps[k]["id"].as_str().unwrap();
        let full = json_of(app.episode(&run.id, id).await, 200).await;
        assert_eq!(full["index"], k, "episode {k}");
        assert_eq!(f32_rows(&full["states"]), f32_rows(&eps[k]["states"]));
    }

    // The same id twice with different content in one upload is refused whole.
    let fresh = episode(3, 500);
    let mut changed = fresh.clone();
    changed["costs"][0] = json!(0.5);
    let v = assert_error(
        app.upload(&run.id, &run.token, &[fresh, changed]).await,
        409,
        "conflict",
    )
    .await;
    assert_eq!(v["field"], "episodes[1].id");
    assert_eq!(app.run(&run.id).await["episodes"], 150);
}

/// A rotation episode of `steps` cycles whose actions hold each decision for `cycles` cycles.
fn held_episode(steps: usize, cycles: usize, salt: u32) -> serde_json::Value {
    let mut e = episode(steps, salt);
    let actions: Vec<u32> = (0..steps).map(|j| (j / cycles) as u32 % 3).collect();
    e["actions"] = json!(actions);
    e
}

#[tokio::test]
async fn a_run_with_held_decisions_stores_every_cycle_and_refuses_a_decision_that_is_not_held() {
    let app = TestApp::spawn().await;
    let run = app
        .new_run(&json!({"task": "rotate", "episodes_per_phase": 100, "decision_cycles": 3}))
        .await;
    assert_eq!(app.run(&run.id).await["spec"]["decision_cycles"], 3);
    // 8 cycles: two whole decisions and a truncated third, stored as recorded.
    let held = held_episode(8, 3, 1);
    let v = json_of(
        app.upload(&run.id, &run.token, std::slice::from_ref(&held))
            .await,
        200,
    )
    .await;
    assert_eq!(v["stored"], 1);
    assert_eq!(app.run(&run.id).await["transitions"], 8);
    let stored = json_of(
        app.episode(&run.id, held["id"].as_str().unwrap()).await,
        200,
    )
    .await;
    assert_eq!(stored["actions"], held["actions"]);

    // Cycle 4 changes the action the decision at cycle 3 chose.
    let mut broken = held_episode(8, 3, 2);
    broken["actions"][4] = json!(2);
    let body = assert_error(
        app.upload(&run.id, &run.token, &[broken]).await,
        400,
        "invalid_episode",
    )
    .await;
    assert_eq!(body["field"], "episodes[0].actions[4]", "{body}");
    // Truncated before its first decision ends: nothing the learner could use.
    let body = assert_error(
        app.upload(&run.id, &run.token, &[held_episode(2, 3, 3)])
            .await,
        400,
        "invalid_episode",
    )
    .await;
    assert_eq!(body["field"], "episodes[0].actions", "{body}");
    assert_eq!(app.run(&run.id).await["episodes"], 1, "nothing else stored");
}

#[tokio::test]
async fn an_episode_keeps_its_purpose_and_an_unknown_one_is_refused() {
    let app = TestApp::spawn().await;
    let run = app
        .new_run(&json!({"task": "rotate", "episodes_per_phase": 100}))
        .await;
    let plain = episode(3, 1);
    let mut evaluate = episode(3, 2);
    evaluate["purpose"] = json!("evaluate");
    let mut baseline = episode(3, 3);
    baseline["purpose"] = json!("baseline");
    json_of(
        app.upload(&run.id, &run.token, &[plain, evaluate.clone(), baseline])
            .await,
        200,
    )
    .await;
    let list = json_of(app.episodes(&run.id, "").await, 200).await;
    let purposes: Vec<&str> = list["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["purpose"].as_str().unwrap())
        .collect();
    assert_eq!(
        purposes,
        ["baseline", "evaluate", "explore"],
        "newest first"
    );
    assert!(list["episodes"][0].get("policy_version").is_some());
    let full = json_of(
        app.episode(&run.id, evaluate["id"].as_str().unwrap()).await,
        200,
    )
    .await;
    assert_eq!(full["purpose"], "evaluate");

    // The same id with another purpose is another episode.
    let mut changed = evaluate.clone();
    changed["purpose"] = json!("explore");
    assert_error(
        app.upload(&run.id, &run.token, &[changed]).await,
        409,
        "conflict",
    )
    .await;
    let mut unknown = episode(3, 4);
    unknown["purpose"] = json!("greedy");
    let body = assert_error(
        app.upload(&run.id, &run.token, &[unknown]).await,
        400,
        "invalid_json",
    )
    .await;
    assert!(
        body["detail"].as_str().unwrap().contains("purpose"),
        "{body}"
    );
}

#[tokio::test]
async fn every_version_is_measured_per_purpose_over_all_its_episodes() {
    let app = TestApp::spawn().await;
    let run = app
        .new_run(&json!({"task": "rotate", "episodes_per_phase": 100}))
        .await;
    // No policy yet: two explore episodes (salts 1 and 2: failed, succeeded) and one
    // evaluate episode without a version, uploaded in two requests.
    let (a, b) = (episode(5, 1), episode(5, 2));
    let mut c = episode(5, 4);
    c["purpose"] = json!("evaluate");
    json_of(
        app.upload(&run.id, &run.token, std::slice::from_ref(&a))
            .await,
        200,
    )
    .await;
    json_of(
        app.upload(&run.id, &run.token, &[b.clone(), c.clone()])
            .await,
        200,
    )
    .await;

    let v = app.versions(&run.id).await;
    let versions = v["versions"].as_array().unwrap();
    assert_eq!(versions.len(), 1, "{v}");
    assert_eq!(versions[0]["version"], serde_json::Value::Null);
    let explore = &versions[0]["explore"];
    assert_eq!(explore["episodes"], 2);
    assert_eq!(explore["success_rate"], 0.5);
    let per_cycle = |e: &serde_json::Value| f32s(&e["costs"]).iter().sum::<f32>() as f64 / 5.0;
    let mean = (per_cycle(&a) + per_cycle(&b)) / 2.0;
    let got = explore["mean_cost_per_cycle"].as_f64().unwrap();
    assert!((got - mean).abs() < 1e-6, "{got} against {mean}");
    assert_eq!(versions[0]["evaluate"]["episodes"], 1);
    assert_eq!(versions[0]["evaluate"]["cost_sd"], serde_json::Value::Null);
    assert_eq!(versions[0]["baseline"]["episodes"], 0);
    assert_eq!(
        versions[0]["baseline"]["mean_cost_per_cycle"],
        serde_json::Value::Null
    );

    let missing = app
        .request(
            reqwest::Method::GET,
            "/api/runs/00000000-0000-0000-0000-000000000000/versions",
            None,
            None,
        )
        .await;
    assert_error(missing, 404, "not_found").await;
}

#[tokio::test]
async fn a_published_version_is_listed_and_measured_from_episodes_arriving_later() {
    let app = TestApp::spawn().await;
    let run = app.new_run(&tiny_run()).await;
    json_of(
        app.upload(&run.id, &run.token, &[episode(4, 1), episode(4, 3)])
            .await,
        200,
    )
    .await;
    app.wait_for_version(&run.id, 1, std::time::Duration::from_secs(30))
        .await;
    let v = app.versions(&run.id).await;
    let listed = v["versions"].as_array().unwrap();
    assert_eq!(listed.last().unwrap()["version"], 1, "{v}");
    assert_eq!(listed.last().unwrap()["iteration"], 1, "{v}");
    assert_eq!(listed.last().unwrap()["evaluate"]["episodes"], 0, "{v}");
    // Greedy episodes of version 1, in separate uploads, all count.
    for salt in [10, 12, 13] {
        let mut e = episode(4, salt);
        e["policy_version"] = json!(1);
        e["purpose"] = json!("evaluate");
        json_of(app.upload(&run.id, &run.token, &[e]).await, 200).await;
    }
    let v = app.versions(&run.id).await;
    let one = v["versions"]
        .as_array()
        .unwrap()
        .iter()
        .find(|x| x["version"] == 1)
        .unwrap()
        .clone();
    assert_eq!(one["evaluate"]["episodes"], 3, "{v}");
    assert!((one["evaluate"]["success_rate"].as_f64().unwrap() - 2.0 / 3.0).abs() < 1e-9);
    assert!(one["evaluate"]["cost_sd"].as_f64().is_some());
}
