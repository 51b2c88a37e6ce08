//! A full disk: refused with 507 and `Retry-After`, never acknowledged falsely, server healthy.

use serde_json::{Value, json};

use crate::helpers::{TestApp, assert_error, episode, json_of};

fn small_disk(s: &mut server::Settings) {
    s.max_db_pages = Some(40);
}

#[tokio::test]
async fn a_full_store_answers_507_and_keeps_what_it_acknowledged() {
    let app = TestApp::spawn_with(small_disk).await;
    let run = app
        .new_run(&json!({"task": "rotate", "episodes_per_phase": 10000}))
        .await;
    let mut acknowledged: Vec<Value> = Vec::new();
    let mut refused = None;
    for i in 0..200 {
        let e = episode(200, i);
        let r = app
            .upload(&run.id, &run.token, std::slice::from_ref(&e))
            .await;
        if r.status() == 200 {
            acknowledged.push(e);
        } else {
            refused = Some(r);
            break;
        }
    }
    let r = refused.expect("the page limit is reached within 200 uploads");
    assert!(r.headers().contains_key("retry-after"));
    assert_error(r, 507, "storage_full").await;
    assert!(!acknowledged.is_empty());
    for e in &acknowledged {
        json_of(app.episode(&run.id, e["id"].as_str().unwrap()).await, 200).await;
    }
    assert_eq!(app.run(&run.id).await["episodes"], acknowledged.len());
    json_of(app.health().await, 200).await;
}

#[tokio::test]
async fn concurrent_uploads_batched_into_a_full_store_lose_nothing_they_acknowledged() {
    let app = TestApp::spawn_with(small_disk).await;
    let run = app
        .new_run(&json!({"task": "rotate", "episodes_per_phase": 10000}))
        .await;
    // Waves of 16 uploads at once, so the writer batches them, until the store is full.
    let mut acknowledged: Vec<Value> = Vec::new();
    let mut refused = 0;
    for wave in 0..30u32 {
        let eps: Vec<Value> = (0..16).map(|k| episode(120, wave * 16 + k)).collect();
        let answers = futures::future::join_all(
            eps.iter()
                .map(|e| app.upload(&run.id, &run.token, std::slice::from_ref(e))),
        )
        .await;
        for (e, r) in eps.iter().zip(answers) {
            match r.status().as_u16() {
                200 => acknowledged.push(e.clone()),
                507 => refused += 1,
                other => panic!("unexpected status {other}: {}", r.text().await.unwrap()),
            }
        }
        if refused > 0 {
            break;
        }
    }
    assert!(refused > 0, "the page limit is reached within 30 waves");
    assert!(!acknowledged.is_empty());
    for e in &acknowledged {
        json_of(app.episode(&run.id, e["id"].as_str().unwrap()).await, 200).await;
    }
    assert_eq!(app.run(&run.id).await["episodes"], acknowledged.len());
    json_of(app.health().await, 200).await;
}
