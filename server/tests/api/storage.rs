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
