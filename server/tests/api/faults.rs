//! Injected faults (in builds that honour them: `server::settings::FAILPOINTS_HONOURED`).

use std::time::{Duration, Instant};

use crate::helpers::{TestApp, assert_error, episode, json_of, tiny_run};

#[tokio::test]
async fn a_non_finite_network_is_never_published_and_the_divergence_is_recorded() {
    let app = TestApp::spawn_with(|s| s.failpoints.trainer_nan_weight = true).await;
    let run = app.new_run(&tiny_run()).await;
    json_of(
        app.upload(&run.id, &run.token, &[episode(6, 1), episode(6, 2)])
            .await,
        200,
    )
    .await;
    let began = Instant::now();
    let metrics = loop {
        let m = app.metrics(&run.id).await;
        if !m["metrics"].as_array().unwrap().is_empty() {
            break m;
        }
        assert!(
            began.elapsed() < Duration::from_secs(30),
            "an iteration is recorded"
        );
        tokio::time::sleep(Duration::from_millis(25)).await;
    };
    let entry = &metrics["metrics"][0];
    assert_eq!(entry["diverged"], true);
    assert_eq!(entry["policy_version"], serde_json::Value::Null);
    let summary = app.run(&run.id).await;
    assert_eq!(summary["trainer"]["state"], "error");
    assert!(
        summary["trainer"]["detail"]
            .as_str()
            .unwrap()
            .contains("diverged")
    );
    assert_eq!(summary["policy_version"], serde_json::Value::Null);
    assert_error(app.policy(&run.id, "", None).await, 404, "not_found").await;
}
