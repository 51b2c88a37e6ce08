//! PostgreSQL itself restarting under uploads: clients are told `503` (and retry), nothing
//! acknowledged is lost, nothing is stored twice, and the server serves again afterwards.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use qbatch_pgtest::PgCluster;
use server::db::Target;

use crate::helpers::{TestApp, episode};

#[tokio::test]
async fn uploads_through_a_database_restart_lose_nothing_acknowledged() {
    let cluster = Arc::new(PgCluster::start().expect("a PostgreSQL cluster"));
    let url = cluster.create_database("restarted").unwrap();
    let app = Arc::new(
        TestApp::spawn_on(Target::Postgres(url), |s| {
            s.limits.requests_per_second = 1e6;
            s.limits.request_burst = 1e6;
        })
        .await,
    );
    let run = app
        .new_run(&serde_json::json!({"task": "rotate", "episodes_per_phase": 10000}))
        .await;
    let acknowledged = Arc::new(Mutex::new(Vec::<String>::new()));
    let refused = Arc::new(Mutex::new(Vec::<u16>::new()));
    let until = Instant::now() + Duration::from_secs(4);
    let mut uploaders = Vec::new();
    for client in 0..8u32 {
        let (app, run_id, token) = (app.clone(), run.id.clone(), run.token.clone());
        let (acknowledged, refused) = (acknowledged.clone(), refused.clone());
        uploaders.push(tokio::spawn(async move {
            let mut salt = client * 4_000;
            while Instant::now() < until {
                salt += 1;
                let e = episode(20, salt);
                // Each episode is retried until acknowledged (the same id: idempotent).
                loop {
                    let answer = app.upload(&run_id, &token, std::slice::from_ref(&e)).await;
                    match answer.status().as_u16() {
                        200 => {
                            let id = e["id"].as_str().unwrap().to_string();
                            acknowledged.lock().unwrap().push(id);
                            break;
                        }
                        503 => {
                            refused.lock().unwrap().push(503);
                            tokio::time::sleep(Duration::from_millis(50)).await;
                        }
                        other => panic!(
                            "an upload answered {other}: {}",
                            answer.text().await.unwrap_or_default()
                        ),
                    }
                }
            }
        }));
    }
    tokio::time::sleep(Duration::from_millis(800)).await;
    let restarting = cluster.clone();
    tokio::task::spawn_blocking(move || {
        restarting.kill_immediate().and_then(|()| {
            std::thread::sleep(Duration::from_millis(500));
            restarting.start_again()
        })
    })
    .await
    .unwrap()
    .expect("PostgreSQL starts again");
    for u in uploaders {
        u.await.expect("an uploader does not panic");
    }

    let acknowledged = acknowledged.lock().unwrap().clone();
    assert!(
        !refused.lock().unwrap().is_empty(),
        "the restart was seen by the clients as 503"
    );
    assert!(
        acknowledged.len() > 16,
        "{} acknowledged",
        acknowledged.len()
    );
    let summary = app.run(&run.id).await;
    assert_eq!(
        summary["episodes"].as_u64().unwrap() as usize,
        acknowledged.len(),
        "every acknowledged episode stored once, nothing else"
    );
    for id in acknowledged.iter().step_by(7) {
        assert_eq!(app.episode(&run.id, id).await.status(), 200, "{id}");
    }
}
