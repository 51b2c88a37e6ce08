use std::time::Duration;

use crate::helpers::{TestApp, episode, json_of, tiny_run};

#[tokio::test]
async fn a_restarted_server_has_all_its_data_and_keeps_training() {
    let app = TestApp::spawn().await;
    let run = app.new_run(&tiny_run()).await;
    json_of(
        app.upload(&run.id, &run.token, &[episode(6, 1), episode(6, 2)])
            .await,
        200,
    )
    .await;
    app.wait_for_version(&run.id, 1, Duration::from_secs(30))
        .await;
    json_of(app.upload(&run.id, &run.token, &[episode(6, 3)]).await, 200).await;
    let before = app.run(&run.id).await;
    let policy_before = app.policy(&run.id, "", None).await.text().await.unwrap();

    let app = app.restart().await;
    let after = app.run(&run.id).await;
    assert_eq!(after["episodes"], 3);
    assert_eq!(after["transitions"], before["transitions"]);
    assert_eq!(after["policy_version"], 1);
    assert_eq!(after["iterations"], 1);
    assert_eq!(
        app.policy(&run.id, "", None).await.text().await.unwrap(),
        policy_before
    );

    // The token still works and the pending episode counts toward the next phase.
    json_of(app.upload(&run.id, &run.token, &[episode(6, 4)]).await, 200).await;
    let trained = app
        .wait_for_version(&run.id, 2, Duration::from_secs(30))
        .await;
    assert_eq!(trained["iterations"], 2);
    assert_eq!(app.metrics(&run.id).await["metrics"][1]["episodes"], 4);
}
