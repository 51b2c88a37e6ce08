use std::time::Duration;

use crate::helpers::{TestApp, assert_error, episode, json_of, tiny_run};

#[tokio::test]
async fn policies_carry_their_hash_as_etag_and_answer_304() {
    let app = TestApp::spawn().await;
    let run = app.new_run(&tiny_run()).await;
    assert_error(app.policy(&run.id, "", None).await, 404, "not_found").await;
    json_of(
        app.upload(&run.id, &run.token, &[episode(6, 1), episode(6, 2)])
            .await,
        200,
    )
    .await;
    app.wait_for_version(&run.id, 1, Duration::from_secs(30))
        .await;

    let r = app.policy(&run.id, "", None).await;
    assert_eq!(r.status(), 200);
    let etag = r.headers()["etag"].to_str().unwrap().to_string();
    let doc: serde_json::Value = r.json().await.unwrap();
    assert_eq!(
        etag,
        format!("\"{}\"", doc["content_hash"].as_str().unwrap())
    );
    assert!(doc["content_hash"].as_str().unwrap().starts_with("sha256:"));

    let r = app.policy(&run.id, "", Some(&etag)).await;
    assert_eq!(r.status(), 304);
    assert_eq!(r.headers()["etag"].to_str().unwrap(), etag);
    let r = app.policy(&run.id, "", Some("\"sha256:0000\"")).await;
    assert_eq!(r.status(), 200);

    let r = app.policy_version(&run.id, 1).await;
    assert_eq!(r.headers()["etag"].to_str().unwrap(), etag);
    let best = app.policy(&run.id, "?best=true", None).await;
    assert_eq!(best.status(), 200);
    assert_error(app.policy_version(&run.id, 2).await, 404, "not_found").await;
    let r = app
        .client
        .get(format!("{}/api/runs/{}/policies/latest", app.base, run.id))
        .send()
        .await
        .unwrap();
    assert_error(r, 400, "invalid_request").await;
    let list = app.policies(&run.id).await;
    assert_eq!(list["policies"][0]["version"], 1);
    assert_eq!(list["policies"][0]["iteration"], 1);
}
