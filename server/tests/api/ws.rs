use std::time::Duration;

use futures::{SinkExt, StreamExt};
use qbatch_core::wire::RunId;
use serde_json::{Value, json};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream, connect_async};

use crate::helpers::{TestApp, episode, f32_rows, f32s, json_of, tiny_run};

pub type Socket = WebSocketStream<MaybeTlsStream<TcpStream>>;

pub async fn connect(
    app: &TestApp,
    run: &RunId,
    token: Option<&str>,
    origin: Option<&str>,
) -> Result<Socket, u16> {
    let mut req = app.ws_url(run).into_client_request().unwrap();
    if let Some(t) = token {
        req.headers_mut()
            .insert("authorization", format!("Bearer {t}").parse().unwrap());
    }
    if let Some(o) = origin {
        req.headers_mut().insert("origin", o.parse().unwrap());
    }
    match connect_async(req).await {
        Ok((socket, _)) => Ok(socket),
        Err(tokio_tungstenite::tungstenite::Error::Http(r)) => Err(r.status().as_u16()),
        Err(e) => panic!("unexpected handshake failure: {e}"),
    }
}

pub async fn send(s: &mut Socket, v: Value) {
    s.send(Message::text(v.to_string()))
        .await
        .expect("the frame is sent");
}

/// The next JSON message from the server other than a `deployment` push (failing after 30 s).
pub async fn recv(s: &mut Socket) -> Value {
    loop {
        let m = recv_any(s).await;
        if m["type"] != "deployment" {
            return m;
        }
    }
}

/// The next JSON message from the server (failing after 30 s).
pub async fn recv_any(s: &mut Socket) -> Value {
    loop {
        let frame = tokio::time::timeout(Duration::from_secs(30), s.next())
            .await
            .expect("a message within 30 s")
            .expect("the connection is open")
            .expect("a valid frame");
        if let Message::Text(t) = frame {
            return serde_json::from_str(t.as_str()).unwrap();
        }
    }
}

/// Reads until an ack of at least `seq`, failing on an error message.
pub async fn wait_ack(s: &mut Socket, seq: u64) {
    loop {
        let m = recv(s).await;
        match m["type"].as_str() {
            Some("ack") if m["seq"].as_u64() >= Some(seq) => return,
            Some("ack") | Some("policy") => {}
            _ => panic!("expected an ack of {seq}, got {m}"),
        }
    }
}

pub async fn hello(s: &mut Socket, agent: &str) -> Value {
    send(s, json!({"type": "hello", "protocol": 1, "agent": agent})).await;
    let w = recv(s).await;
    assert_eq!(w["type"], "welcome", "{w}");
    w
}

pub fn step(seq: u64, episode: &str, index: usize, e: &Value) -> Value {
    json!({"type": "step", "seq": seq, "episode": episode, "index": index,
           "state": e["states"][index], "action": e["actions"][index], "cost": e["costs"][index]})
}

#[tokio::test]
async fn a_stream_survives_a_dropped_connection_with_no_loss_or_duplicate() {
    let app = TestApp::spawn().await;
    let run = app
        .new_run(&json!({"task": "rotate", "episodes_per_phase": 100}))
        .await;
    let e = episode(10, 5);
    let id = e["id"].as_str().unwrap().to_string();

    let mut s = connect(&app, &run.id, Some(&run.token), None)
        .await
        .unwrap();
    let w = hello(&mut s, "robot-1").await;
    assert_eq!(w["open_episodes"], json!([]));
    send(&mut s, json!({"type": "begin", "seq": 1, "episode": id})).await;
    for j in 0..5 {
        send(&mut s, step(2 + j as u64, &id, j, &e)).await;
    }
    wait_ack(&mut s, 6).await;
    // Two more steps, then the connection drops before their acks are read.
    send(&mut s, step(7, &id, 5, &e)).await;
    send(&mut s, step(8, &id, 6, &e)).await;
    drop(s);

    let mut s = connect(&app, &run.id, Some(&run.token), None)
        .await
        .unwrap();
    let w = hello(&mut s, "robot-1").await;
    let open = &w["open_episodes"][0];
    assert_eq!(open["episode"], id);
    let committed = open["committed_steps"].as_u64().unwrap() as usize;
    assert!((5..=7).contains(&committed), "resume point {committed}");
    // Resend one committed step (a harmless duplicate), then the rest from the resume point.
    let mut seq = 1;
    send(&mut s, step(seq, &id, committed - 1, &e)).await;
    for j in committed..10 {
        seq += 1;
        send(&mut s, step(seq, &id, j, &e)).await;
    }
    seq += 1;
    send(
        &mut s,
        json!({"type": "end", "seq": seq, "episode": id, "final_state": e["states"][10],
                        "terminal": false, "success": e["success"]}),
    )
    .await;
    wait_ack(&mut s, seq).await;
    // A repeated end is answered as already stored.
    send(
        &mut s,
        json!({"type": "end", "seq": seq + 1, "episode": id, "final_state": e["states"][10],
                        "terminal": false, "success": e["success"]}),
    )
    .await;
    wait_ack(&mut s, seq + 1).await;

    let stored = json_of(app.episode(&run.id, &id).await, 200).await;
    assert_eq!(f32_rows(&stored["states"]), f32_rows(&e["states"]));
    assert_eq!(stored["actions"], e["actions"]);
    assert_eq!(f32s(&stored["costs"]), f32s(&e["costs"]));
    assert_eq!(app.run(&run.id).await["episodes"], 1, "stored exactly once");
    let w = {
        let mut s = connect(&app, &run.id, Some(&run.token), None)
            .await
            .unwrap();
        hello(&mut s, "robot-1").await
    };
    assert_eq!(w["open_episodes"], json!([]), "nothing left open");
    // The same episode uploaded over HTTP is a duplicate: the digests agree.
    let v = json_of(app.upload(&run.id, &run.token, &[e]).await, 200).await;
    assert_eq!(v["episodes"][0]["status"], "duplicate");
}

#[tokio::test]
async fn bad_messages_get_an_error_naming_the_field_and_the_session_goes_on() {
    let app = TestApp::spawn().await;
    let run = app
        .new_run(&json!({"task": "rotate", "episodes_per_phase": 100}))
        .await;
    let mut s = connect(&app, &run.id, Some(&run.token), None)
        .await
        .unwrap();
    let id = uuid::Uuid::new_v4().to_string();
    send(&mut s, json!({"type": "begin", "seq": 1, "episode": id})).await;
    assert_eq!(
        recv(&mut s).await["error"],
        "invalid_message",
        "hello comes first"
    );
    hello(&mut s, "robot-2").await;
    send(&mut s, json!({"type": "begin", "seq": 1, "episode": id})).await;
    wait_ack(&mut s, 1).await;
    for (msg, field) in [
        (
            json!({"type": "step", "seq": 2, "episode": id, "index": 0, "state": [1.0], "action": 0, "cost": 0.0}),
            "state",
        ),
        (
            json!({"type": "step", "seq": 3, "episode": id, "index": 0, "state": [1.0, 0.0], "action": 3, "cost": 0.0}),
            "action",
        ),
        (
            json!({"type": "step", "seq": 4, "episode": id, "index": 0, "state": [1.0, 0.0], "action": 0, "cost": 1e39}),
            "cost",
        ),
        (
            json!({"type": "step", "seq": 5, "episode": id, "index": 2, "state": [1.0, 0.0], "action": 0, "cost": 0.0}),
            "index",
        ),
        (
            json!({"type": "step", "seq": 5, "episode": id, "index": 0, "state": [1.0, 0.0], "action": 0, "cost": 0.0}),
            "seq",
        ),
    ] {
        send(&mut s, msg.clone()).await;
        let m = recv(&mut s).await;
        assert_eq!(m["type"], "error", "{msg} -> {m}");
        assert_eq!(m["field"], field, "{msg} -> {m}");
    }
    send(&mut s, json!({"type": "teleport", "seq": 9})).await;
    assert_eq!(recv(&mut s).await["error"], "invalid_message");
    s.send(Message::text("{not json")).await.unwrap();
    assert_eq!(recv(&mut s).await["error"], "invalid_message");
    send(&mut s, json!({"type": "step", "seq": 10, "episode": id, "index": 0, "state": [1.0, 0.0], "action": 0, "cost": 0.0})).await;
    wait_ack(&mut s, 10).await;
    json_of(app.health().await, 200).await;
}

#[tokio::test]
async fn the_upgrade_needs_the_token_and_refuses_a_foreign_origin() {
    let app = TestApp::spawn().await;
    let a = app.new_run(&tiny_run()).await;
    let b = app.new_run(&tiny_run()).await;
    assert_eq!(connect(&app, &a.id, None, None).await.err(), Some(401));
    assert_eq!(
        connect(&app, &a.id, Some("qbatch_agent_nope"), None)
            .await
            .err(),
        Some(401)
    );
    assert_eq!(
        connect(&app, &a.id, Some(&b.token), None).await.err(),
        Some(403)
    );
    assert_eq!(
        connect(&app, &a.id, Some(&a.token), Some("http://evil.example"))
            .await
            .err(),
        Some(403)
    );
    let host = app.base.clone();
    assert!(
        connect(&app, &a.id, Some(&a.token), Some(&host))
            .await
            .is_ok(),
        "same origin is fine"
    );
}

#[tokio::test]
async fn a_new_policy_is_pushed_to_connected_agents() {
    let app = TestApp::spawn().await;
    let run = app.new_run(&tiny_run()).await;
    let mut s = connect(&app, &run.id, Some(&run.token), None)
        .await
        .unwrap();
    let w = hello(&mut s, "robot-3").await;
    assert_eq!(w["policy"], Value::Null);
    json_of(
        app.upload(&run.id, &run.token, &[episode(6, 1), episode(6, 2)])
            .await,
        200,
    )
    .await;
    let m = recv(&mut s).await;
    assert_eq!(m["type"], "policy", "{m}");
    assert_eq!(m["version"], 1);
    let doc: Value = app.policy(&run.id, "", None).await.json().await.unwrap();
    assert_eq!(m["content_hash"], doc["content_hash"]);
}

/// Reads until the answer to `seq` (an ack of at least `seq`, or an error naming `seq`),
/// returning every error seen on the way, the answer's included.
async fn errors_until(s: &mut Socket, seq: u64) -> Vec<Value> {
    let mut errors = Vec::new();
    loop {
        let m = recv(s).await;
        match m["type"].as_str() {
            Some("ack") if m["seq"].as_u64() >= Some(seq) => return errors,
            Some("error") => {
                let answered = m["seq"].as_u64() == Some(seq);
                errors.push(m);
                if answered {
                    return errors;
                }
            }
            Some("ack") | Some("policy") => {}
            _ => panic!("expected an ack or an error, got {m}"),
        }
    }
}

fn end(seq: u64, episode: &str, e: &Value, steps: usize) -> Value {
    json!({"type": "end", "seq": seq, "episode": episode, "final_state": e["states"][steps],
           "terminal": false, "success": e["success"]})
}

#[tokio::test]
async fn an_end_after_a_refused_step_is_refused_and_a_resend_completes_the_episode() {
    let app = TestApp::spawn().await;
    let run = app
        .new_run(&json!({"task": "rotate", "episodes_per_phase": 100}))
        .await;
    let e = episode(4, 3);
    let id = e["id"].as_str().unwrap().to_string();
    let mut s = connect(&app, &run.id, Some(&run.token), None)
        .await
        .unwrap();
    hello(&mut s, "robot-4").await;

    // Step 1 has a cost that is not finite as an f32; the agent streams on without waiting.
    let mut bad = step(3, &id, 1, &e);
    bad["cost"] = json!(1e39);
    send(&mut s, json!({"type": "begin", "seq": 1, "episode": id})).await;
    send(&mut s, step(2, &id, 0, &e)).await;
    send(&mut s, bad).await;
    send(&mut s, step(4, &id, 2, &e)).await;
    send(&mut s, step(5, &id, 3, &e)).await;
    send(&mut s, end(6, &id, &e, 4)).await;
    let errors = errors_until(&mut s, 6).await;

    let fields: Vec<(u64, &str)> = errors
        .iter()
        .map(|m| {
            (
                m["seq"].as_u64().unwrap(),
                m["field"].as_str().unwrap_or(""),
            )
        })
        .collect();
    assert!(fields.contains(&(3, "cost")), "{errors:?}");
    let refused_end = errors.last().unwrap();
    assert_eq!(refused_end["seq"], 6, "{errors:?}");
    assert_eq!(refused_end["error"], "episode_incomplete", "{refused_end}");
    let detail = refused_end["detail"].as_str().unwrap();
    assert!(
        detail.contains(&id) && detail.contains("step 1"),
        "the refusal names the episode and the step: {detail}"
    );
    assert_eq!(app.episode(&run.id, &id).await.status(), 404);
    assert_eq!(app.run(&run.id).await["episodes"], 0, "nothing stored");

    // Repeating the end does not assemble the committed prefix either.
    send(&mut s, end(7, &id, &e, 4)).await;
    let again = errors_until(&mut s, 7).await;
    assert_eq!(again.len(), 1, "{again:?}");
    assert_eq!(again[0]["error"], "episode_incomplete", "{again:?}");
    assert_eq!(app.run(&run.id).await["episodes"], 0, "nothing stored");

    // Resending from the committed step count after a new begin completes it.
    send(&mut s, json!({"type": "begin", "seq": 8, "episode": id})).await;
    for (k, j) in (1..4).enumerate() {
        send(&mut s, step(9 + k as u64, &id, j, &e)).await;
    }
    send(&mut s, end(12, &id, &e, 4)).await;
    wait_ack(&mut s, 12).await;
    let stored = json_of(app.episode(&run.id, &id).await, 200).await;
    assert_eq!(f32_rows(&stored["states"]), f32_rows(&e["states"]));
    assert_eq!(f32s(&stored["costs"]), f32s(&e["costs"]));
    assert_eq!(app.run(&run.id).await["episodes"], 1);
}

#[tokio::test]
async fn an_end_waits_for_its_steps_and_is_refused_if_the_store_refused_one() {
    let app = TestApp::spawn().await;
    let run = app
        .new_run(&json!({"task": "rotate", "episodes_per_phase": 100}))
        .await;
    let e = episode(3, 5);
    let id = e["id"].as_str().unwrap().to_string();
    let mut s = connect(&app, &run.id, Some(&run.token), None)
        .await
        .unwrap();
    hello(&mut s, "robot-5").await;
    send(&mut s, json!({"type": "begin", "seq": 1, "episode": id})).await;
    send(&mut s, step(2, &id, 0, &e)).await;
    wait_ack(&mut s, 2).await;

    // A valid-looking step 0 with other content: only the store can refuse it (a conflict),
    // and the end sent right behind it must not be assembled from the committed steps.
    let mut other = step(3, &id, 0, &e);
    other["action"] = json!((e["actions"][0].as_u64().unwrap() + 1) % 3);
    send(&mut s, other).await;
    send(&mut s, step(4, &id, 1, &e)).await;
    send(&mut s, step(5, &id, 2, &e)).await;
    send(&mut s, end(6, &id, &e, 3)).await;
    let errors = errors_until(&mut s, 6).await;
    assert_eq!(errors.len(), 2, "the conflict and the end: {errors:?}");
    assert_eq!(
        (errors[0]["seq"].as_u64(), errors[0]["error"].as_str()),
        (Some(3), Some("conflict"))
    );
    assert_eq!(errors[1]["error"], "episode_incomplete", "{errors:?}");
    assert_eq!(app.episode(&run.id, &id).await.status(), 404);

    // An undecodable step of the episode also leaves it incomplete.
    send(&mut s, json!({"type": "begin", "seq": 7, "episode": id})).await;
    send(&mut s, json!({"type": "step", "seq": 8, "episode": id, "index": 3, "state": [1.0, 0.0], "action": 0, "cost": null})).await;
    send(&mut s, end(9, &id, &e, 3)).await;
    let errors = errors_until(&mut s, 9).await;
    assert_eq!(
        errors[0]["seq"], 8,
        "the refusal carries the frame's seq: {errors:?}"
    );
    assert_eq!(
        errors.last().unwrap()["error"],
        "episode_incomplete",
        "{errors:?}"
    );
    assert_eq!(app.episode(&run.id, &id).await.status(), 404);
}

/// Sends a whole 4-step episode (begin, steps, end) from `seq`; returns the end's seq.
async fn send_episode(s: &mut Socket, e: &Value, seq: u64) -> u64 {
    let id = e["id"].as_str().unwrap();
    send(s, json!({"type": "begin", "seq": seq, "episode": id})).await;
    for j in 0..4 {
        send(s, step(seq + 1 + j as u64, id, j, e)).await;
    }
    send(s, end(seq + 5, id, e, 4)).await;
    seq + 5
}

#[tokio::test]
async fn a_streamed_episode_that_does_not_hold_its_decisions_is_refused_at_its_end() {
    let app = TestApp::spawn().await;
    let run = app
        .new_run(&json!({"task": "rotate", "episodes_per_phase": 100, "decision_cycles": 2}))
        .await;
    let mut s = connect(&app, &run.id, Some(&run.token), None)
        .await
        .unwrap();
    hello(&mut s, "robot-6").await;
    // Actions 0, 0, 1, 1: two decisions of two cycles, stored.
    let mut held = episode(4, 1);
    held["actions"] = json!([0, 0, 1, 1]);
    let last = send_episode(&mut s, &held, 1).await;
    wait_ack(&mut s, last).await;
    assert_eq!(app.run(&run.id).await["episodes"], 1);
    // Actions 0, 2, 1, 1: cycle 1 breaks the first decision.
    let mut broken = episode(4, 2);
    broken["actions"] = json!([0, 2, 1, 1]);
    let last = send_episode(&mut s, &broken, last + 1).await;
    let errors = errors_until(&mut s, last).await;
    assert_eq!(errors.len(), 1, "{errors:?}");
    assert_eq!(errors[0]["seq"], last, "{errors:?}");
    assert_eq!(errors[0]["error"], "invalid_episode", "{errors:?}");
    assert_eq!(errors[0]["field"], "actions[1]", "{errors:?}");
    assert_eq!(app.run(&run.id).await["episodes"], 1, "nothing else stored");
}

#[tokio::test]
async fn a_streamed_episode_keeps_the_purpose_given_at_begin() {
    let app = TestApp::spawn().await;
    let run = app
        .new_run(&json!({"task": "rotate", "episodes_per_phase": 100}))
        .await;
    let mut s = connect(&app, &run.id, Some(&run.token), None)
        .await
        .unwrap();
    hello(&mut s, "robot-7").await;
    let e = episode(4, 1);
    let id = e["id"].as_str().unwrap();
    send(
        &mut s,
        json!({"type": "begin", "seq": 1, "episode": id, "purpose": "baseline"}),
    )
    .await;
    send(&mut s, step(2, id, 0, &e)).await;
    wait_ack(&mut s, 2).await;
    // Begun again with another purpose: refused, the open episode keeps its own.
    send(
        &mut s,
        json!({"type": "begin", "seq": 3, "episode": id, "purpose": "evaluate"}),
    )
    .await;
    let errors = errors_until(&mut s, 3).await;
    assert_eq!(errors.len(), 1, "{errors:?}");
    assert_eq!(errors[0]["field"], "purpose", "{errors:?}");
    send(
        &mut s,
        json!({"type": "begin", "seq": 4, "episode": id, "purpose": "baseline"}),
    )
    .await;
    for j in 1..4 {
        send(&mut s, step(4 + j as u64, id, j, &e)).await;
    }
    send(&mut s, end(8, id, &e, 4)).await;
    wait_ack(&mut s, 8).await;
    let stored = json_of(app.episode(&run.id, id).await, 200).await;
    assert_eq!(stored["purpose"], "baseline");
}

#[tokio::test]
async fn an_abandoned_episode_is_dropped_with_its_steps_and_can_be_begun_afresh() {
    let app = TestApp::spawn().await;
    let run = app
        .new_run(&json!({"task": "rotate", "episodes_per_phase": 100}))
        .await;
    let other = app
        .new_run(&json!({"task": "rotate", "episodes_per_phase": 100}))
        .await;
    let e = episode(8, 8);
    let id = e["id"].as_str().unwrap().to_string();

    let mut s = connect(&app, &run.id, Some(&run.token), None)
        .await
        .unwrap();
    hello(&mut s, "robot-1").await;
    send(&mut s, json!({"type": "begin", "seq": 1, "episode": id})).await;
    for j in 0..3 {
        send(&mut s, step(2 + j as u64, &id, j, &e)).await;
    }
    wait_ack(&mut s, 4).await;
    drop(s);

    // The restarted agent finds the episode open and abandons it.
    let mut s = connect(&app, &run.id, Some(&run.token), None)
        .await
        .unwrap();
    let w = hello(&mut s, "robot-1").await;
    assert_eq!(w["open_episodes"][0]["committed_steps"], 3, "{w}");
    send(&mut s, json!({"type": "abandon", "seq": 1, "episode": id})).await;
    wait_ack(&mut s, 1).await;
    // Abandoning what is not open (any more, or ever) is acknowledged as it is.
    send(&mut s, json!({"type": "abandon", "seq": 2, "episode": id})).await;
    let unknown = "5b0f4a3e-0000-4000-8000-000000000001";
    send(
        &mut s,
        json!({"type": "abandon", "seq": 3, "episode": unknown}),
    )
    .await;
    wait_ack(&mut s, 3).await;
    drop(s);

    let mut s = connect(&app, &run.id, Some(&run.token), None)
        .await
        .unwrap();
    let w = hello(&mut s, "robot-1").await;
    assert_eq!(w["open_episodes"], json!([]), "nothing is left open: {w}");
    let summary = app.run(&run.id).await;
    assert_eq!(summary["episodes"], 0, "nothing was stored");
    // Begun again, the same id starts from step 0 and is stored whole.
    send(&mut s, json!({"type": "begin", "seq": 1, "episode": id})).await;
    for j in 0..8 {
        send(&mut s, step(2 + j as u64, &id, j, &e)).await;
    }
    send(
        &mut s,
        json!({"type": "end", "seq": 10, "episode": id, "final_state": e["states"][8],
               "terminal": e["terminal"]}),
    )
    .await;
    wait_ack(&mut s, 10).await;
    assert_eq!(app.run(&run.id).await["episodes"], 1);
    drop(s);

    // An episode open in another run is not this run's to abandon.
    let f = episode(4, 9);
    let fid = f["id"].as_str().unwrap().to_string();
    let mut t = connect(&app, &other.id, Some(&other.token), None)
        .await
        .unwrap();
    hello(&mut t, "robot-2").await;
    send(&mut t, json!({"type": "begin", "seq": 1, "episode": fid})).await;
    wait_ack(&mut t, 1).await;
    let mut s = connect(&app, &run.id, Some(&run.token), None)
        .await
        .unwrap();
    hello(&mut s, "robot-1").await;
    send(&mut s, json!({"type": "abandon", "seq": 1, "episode": fid})).await;
    let refused = recv(&mut s).await;
    assert_eq!(refused["type"], "error", "{refused}");
    assert_eq!(refused["error"], "conflict", "{refused}");
    assert_eq!(refused["seq"], 1, "{refused}");
    drop(t);
}
