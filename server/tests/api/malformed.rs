//! Each malformed input is refused with the envelope, stores nothing, and leaves the server healthy.

use serde_json::{Value, json};

use crate::helpers::{TestApp, assert_error, episode, json_of};

fn with(mut e: Value, key: &str, value: Value) -> Value {
    e[key] = value;
    e
}

#[tokio::test]
async fn malformed_episodes_are_refused_naming_the_field() {
    let app = TestApp::spawn().await;
    let run = app
        .new_run(&json!({"task": "rotate", "episodes_per_phase": 100}))
        .await;
    let ok = episode(3, 1);
    let cases: Vec<(&str, Value, &str, &str)> = vec![
        (
            "f32 overflow",
            with(ok.clone(), "costs", json!([0.01, 1e39, 0.0])),
            "invalid_episode",
            "episodes[0].costs[1]",
        ),
        (
            "overflowing state",
            with(
                ok.clone(),
                "states",
                json!([[1.0, 0.0], [1.0, -1e39], [1.0, 0.0], [1.0, 0.0]]),
            ),
            "invalid_episode",
            "episodes[0].states[1][1]",
        ),
        (
            "short state",
            with(
                ok.clone(),
                "states",
                json!([[1.0, 0.0], [1.0], [1.0, 0.0], [1.0, 0.0]]),
            ),
            "invalid_episode",
            "episodes[0].states[1]",
        ),
        (
            "long state",
            with(
                ok.clone(),
                "states",
                json!([[1.0, 0.0], [1.0, 0.0, 2.0], [1.0, 0.0], [1.0, 0.0]]),
            ),
            "invalid_episode",
            "episodes[0].states[1]",
        ),
        (
            "action out of range",
            with(ok.clone(), "actions", json!([0, 3, 1])),
            "invalid_episode",
            "episodes[0].actions[1]",
        ),
        (
            "negative action",
            with(ok.clone(), "actions", json!([0, -1, 1])),
            "invalid_json",
            "episodes[0].actions[1]",
        ),
        (
            "fractional action",
            with(ok.clone(), "actions", json!([0, 1.5, 1])),
            "invalid_json",
            "episodes[0].actions[1]",
        ),
        (
            "costs too short",
            with(ok.clone(), "costs", json!([0.01, 0.01])),
            "invalid_episode",
            "episodes[0].costs",
        ),
        (
            "states too long",
            with(ok.clone(), "states", json!(vec![vec![1.0f32, 0.0]; 6])),
            "invalid_episode",
            "episodes[0].states",
        ),
        (
            "empty episode",
            with(
                with(
                    with(ok.clone(), "states", json!([[1.0, 0.0]])),
                    "actions",
                    json!([]),
                ),
                "costs",
                json!([]),
            ),
            "invalid_episode",
            "episodes[0].actions",
        ),
        (
            "not a uuid",
            with(ok.clone(), "id", json!("episode-1")),
            "invalid_json",
            "episodes[0].id",
        ),
        (
            "string cost",
            with(ok.clone(), "costs", json!(["0.01", 0.01, 0.01])),
            "invalid_json",
            "episodes[0].costs[0]",
        ),
        (
            "trace rows",
            with(ok.clone(), "trace", json!(vec![vec![0.0f32; 6]; 2])),
            "invalid_episode",
            "episodes[0].trace",
        ),
        (
            "unknown policy version",
            with(ok.clone(), "policy_version", json!(4)),
            "invalid_episode",
            "episodes[0].policy_version",
        ),
    ];
    for (name, ep, code, field) in cases {
        let r = app.upload(&run.id, &run.token, &[ep]).await;
        let v = assert_error(r, 400, code).await;
        assert_eq!(v["field"], field, "{name}: {v}");
    }
    let r = app.upload(&run.id, &run.token, &[]).await;
    assert_error(r, 400, "invalid_request").await;
    assert_eq!(app.run(&run.id).await["episodes"], 0, "nothing was stored");
    json_of(app.health().await, 200).await;
}

#[tokio::test]
async fn malformed_bodies_get_the_envelope() {
    let app = TestApp::spawn().await;
    let run = app
        .new_run(&json!({"task": "rotate", "episodes_per_phase": 100}))
        .await;
    let path = format!("/api/runs/{}/episodes", run.id);
    let t = Some(run.token.as_str());
    let nan = br#"{"episodes":[{"id":"0b7e4c5e-8d6f-4c8e-9a57-1f2e3d4c5b6a","states":[[1,NaN],[1,2]],"actions":[0],"costs":[0],"terminal":false}]}"#;
    assert_error(
        app.raw(&path, t, "application/json", nan.to_vec()).await,
        400,
        "invalid_json",
    )
    .await;
    let inf = br#"{"episodes":[{"id":"0b7e4c5e-8d6f-4c8e-9a57-1f2e3d4c5b6a","states":[[1,Infinity],[1,2]],"actions":[0],"costs":[0],"terminal":false}]}"#;
    assert_error(
        app.raw(&path, t, "application/json", inf.to_vec()).await,
        400,
        "invalid_json",
    )
    .await;
    assert_error(
        app.raw(&path, t, "application/json", b"{\"episodes\": [".to_vec())
            .await,
        400,
        "invalid_json",
    )
    .await;
    assert_error(
        app.raw(&path, t, "application/json", vec![0xff, 0xfe, b'{', b'}'])
            .await,
        400,
        "invalid_json",
    )
    .await;
    let deep = format!("{}{}", "[".repeat(10_000), "]".repeat(10_000));
    assert_error(
        app.raw(&path, t, "application/json", deep.into_bytes())
            .await,
        400,
        "invalid_json",
    )
    .await;
    assert_error(
        app.raw(&path, t, "text/plain", b"{}".to_vec()).await,
        415,
        "unsupported_media_type",
    )
    .await;
    assert_error(
        app.raw(&path, t, "application/json", b"{}".to_vec()).await,
        400,
        "invalid_json",
    )
    .await;
    assert_eq!(app.run(&run.id).await["episodes"], 0);
    json_of(app.health().await, 200).await;
}

fn small_limits(s: &mut server::Settings) {
    s.limits.max_body_bytes = 64 * 1024;
    s.limits.max_episodes_per_upload = 3;
}

#[tokio::test]
async fn limits_accept_at_the_limit_and_refuse_one_past_it() {
    let app = TestApp::spawn_with(small_limits).await;
    let run = app
        .new_run(&json!({"task": "rotate", "episodes_per_phase": 100}))
        .await;
    let three: Vec<Value> = (0..3).map(|i| episode(2, i)).collect();
    json_of(app.upload(&run.id, &run.token, &three).await, 200).await;
    let four: Vec<Value> = (0..4).map(|i| episode(2, 10 + i)).collect();
    assert_error(
        app.upload(&run.id, &run.token, &four).await,
        413,
        "payload_too_large",
    )
    .await;

    // A body of exactly the limit is read (and then judged on its content); one byte more is not.
    let path = format!("/api/runs/{}/episodes", run.id);
    let body_of = |len: usize| {
        let mut b = br#"{"episodes": []"#.to_vec();
        b.resize(len - 1, b' ');
        b.push(b'}');
        b
    };
    let at = app
        .raw(
            &path,
            Some(&run.token),
            "application/json",
            body_of(64 * 1024),
        )
        .await;
    assert_error(at, 400, "invalid_request").await;
    let past = app
        .raw(
            &path,
            Some(&run.token),
            "application/json",
            body_of(64 * 1024 + 1),
        )
        .await;
    assert_error(past, 413, "payload_too_large").await;
    assert_eq!(app.run(&run.id).await["episodes"], 3);
    json_of(app.health().await, 200).await;
}

#[tokio::test]
async fn sql_looking_strings_are_stored_verbatim() {
    let app = TestApp::spawn().await;
    let name = "x'); DROP TABLE runs; --";
    let v = json_of(
        app.create_run(&json!({"task": "rotate", "name": name}))
            .await,
        201,
    )
    .await;
    assert_eq!(v["run"]["name"], name);
    assert_eq!(app.list_runs().await["runs"][0]["name"], name);
}
