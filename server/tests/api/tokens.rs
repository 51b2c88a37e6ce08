use reqwest::Method;
use serde_json::json;

use crate::helpers::{ADMIN, TestApp, assert_error, episode, json_of, tiny_run};

#[tokio::test]
async fn creating_a_run_needs_the_admin_token() {
    let app = TestApp::spawn().await;
    let body = tiny_run();
    for token in [None, Some("wrong_token"), Some("not a token!")] {
        let r = app
            .request(Method::POST, "/api/runs", token, Some(&body))
            .await;
        assert_error(r, 401, "unauthorized").await;
    }
    let run = app.new_run(&body).await;
    // A known agent token has no right here: 403, not 401.
    let r = app
        .request(Method::POST, "/api/runs", Some(&run.token), Some(&body))
        .await;
    assert_error(r, 403, "forbidden").await;
    let path = format!("/api/runs/{}/token", run.id);
    let r = app
        .request(Method::POST, &path, Some(&run.token), None)
        .await;
    assert_error(r, 403, "forbidden").await;
    assert_eq!(app.list_runs().await["runs"].as_array().unwrap().len(), 1);
}

fn private_reads(s: &mut server::Settings) {
    s.open_reads = false;
}

#[tokio::test]
async fn under_private_reads_a_runs_agent_token_reads_its_policies_and_nothing_else() {
    let app = TestApp::spawn_with(private_reads).await;
    let a = app.new_run(&tiny_run()).await;
    let b = app.new_run(&tiny_run()).await;
    json_of(
        app.upload(&a.id, &a.token, &[episode(6, 1), episode(6, 2)])
            .await,
        200,
    )
    .await;
    let began = std::time::Instant::now();
    let run = format!("/api/runs/{}", a.id);
    loop {
        let v = json_of(app.request(Method::GET, &run, Some(ADMIN), None).await, 200).await;
        if v["policy_version"].as_u64() >= Some(1) {
            break;
        }
        assert!(
            began.elapsed() < std::time::Duration::from_secs(60),
            "expected policy version 1 within 60 s; run is {v}"
        );
        tokio::time::sleep(std::time::Duration::from_millis(25)).await;
    }

    let unknown = format!("qbatch_agent_{}", "0".repeat(64));
    for path in [
        run.clone(),
        format!("{run}/policy"),
        format!("{run}/policies"),
        format!("{run}/policies/1"),
    ] {
        for (token, who, expected) in [
            (None, "no token", 401),
            (Some(unknown.as_str()), "an unknown token", 401),
            (Some(ADMIN), "the admin token", 200),
            (Some(a.token.as_str()), "this run's agent", 200),
            (Some(b.token.as_str()), "another run's agent", 403),
        ] {
            let r = app.request(Method::GET, &path, token, None).await;
            assert_eq!(r.status().as_u16(), expected, "{path}, {who}");
        }
    }
    // The agent's conditional fetch of the newest policy, as robot-agent sends it.
    let doc = json_of(
        app.request(Method::GET, &format!("{run}/policy"), Some(&a.token), None)
            .await,
        200,
    )
    .await;
    let tag = format!("\"{}\"", doc["content_hash"].as_str().unwrap());
    let r = app
        .client
        .get(format!("{}{run}/policy", app.base))
        .bearer_auth(&a.token)
        .header("if-none-match", &tag)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 304);
    // The dashboard's reads stay the admin's: an agent token is known but has no right there.
    for path in [
        "/api/runs".to_string(),
        format!("{run}/metrics"),
        format!("{run}/episodes"),
        format!("{run}/export"),
    ] {
        let r = app.request(Method::GET, &path, Some(&a.token), None).await;
        assert_error(r, 403, "forbidden").await;
        let r = app.request(Method::GET, &path, Some(ADMIN), None).await;
        assert_eq!(r.status().as_u16(), 200, "{path}, admin token");
    }
}

#[tokio::test]
async fn uploads_need_this_runs_agent_token() {
    let app = TestApp::spawn().await;
    let a = app.new_run(&tiny_run()).await;
    let b = app.new_run(&tiny_run()).await;
    let e = [episode(2, 1)];
    let path = format!("/api/runs/{}/episodes", a.id);
    let body = json!({"episodes": e});
    assert_error(
        app.request(Method::POST, &path, None, Some(&body)).await,
        401,
        "unauthorized",
    )
    .await;
    assert_error(
        app.request(
            Method::POST,
            &path,
            Some("qbatch_agent_unknown"),
            Some(&body),
        )
        .await,
        401,
        "unauthorized",
    )
    .await;
    assert_error(app.upload(&a.id, &b.token, &e).await, 403, "forbidden").await;
    assert_error(app.upload(&a.id, ADMIN, &e).await, 403, "forbidden").await;
    let unknown = "3f0c6d5e-0000-4000-8000-000000000000".into();
    assert_error(app.upload(&unknown, &a.token, &e).await, 404, "not_found").await;
    assert_eq!(app.run(&a.id).await["episodes"], 0);
    json_of(app.upload(&a.id, &a.token, &e).await, 200).await;
}

#[tokio::test]
async fn a_rotated_token_revokes_the_old_one() {
    let app = TestApp::spawn().await;
    let run = app.new_run(&tiny_run()).await;
    let v = json_of(app.rotate_token(&run.id).await, 200).await;
    let new = v["agent_token"].as_str().unwrap();
    assert_error(
        app.upload(&run.id, &run.token, &[episode(2, 1)]).await,
        401,
        "unauthorized",
    )
    .await;
    json_of(app.upload(&run.id, new, &[episode(2, 1)]).await, 200).await;
}

fn strict_rate(s: &mut server::Settings) {
    s.limits.requests_per_second = 1.0;
    s.limits.request_burst = 3.0;
}

#[tokio::test]
async fn each_token_has_its_own_rate_limit() {
    let app = TestApp::spawn_with(strict_rate).await;
    let a = app.new_run(&tiny_run()).await;
    let b = app.new_run(&tiny_run()).await;
    for i in 0..3 {
        json_of(app.upload(&a.id, &a.token, &[episode(2, i)]).await, 200).await;
    }
    let r = app.upload(&a.id, &a.token, &[episode(2, 9)]).await;
    assert!(r.headers().contains_key("retry-after"));
    assert_error(r, 429, "rate_limited").await;
    json_of(app.upload(&b.id, &b.token, &[episode(2, 9)]).await, 200).await;
}

#[tokio::test]
async fn no_token_is_stored_in_the_database_file() {
    let mut app = TestApp::spawn().await;
    let run = app.new_run(&tiny_run()).await;
    json_of(app.upload(&run.id, &run.token, &[episode(2, 1)]).await, 200).await;
    app.stop().await;
    for entry in std::fs::read_dir(app.dir.path()).unwrap() {
        let bytes = std::fs::read(entry.unwrap().path()).unwrap_or_default();
        for secret in [run.token.as_bytes(), ADMIN.as_bytes()] {
            assert!(
                !bytes.windows(secret.len()).any(|w| w == secret),
                "a token is in the database files"
            );
        }
    }
}
