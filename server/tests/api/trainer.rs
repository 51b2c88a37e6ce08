use qbatch_core::wire::Version;
use qbatch_core::{PolicyDocument, presets};
use serde_json::json;
use server::trainer::PhaseAttempt;

use crate::helpers::{TestApp, episode, json_of, tiny_run};

#[tokio::test]
async fn the_trainer_publishes_after_a_phase_and_the_metrics_grow() {
    let app = TestApp::spawn_with(|s| s.trainer_enabled = false).await;
    let run = app.new_run(&tiny_run()).await;
    json_of(
        app.upload(&run.id, &run.token, &[episode(20, 1)]).await,
        200,
    )
    .await;
    assert_eq!(
        app.trainer.run_once(&run.id).await.unwrap(),
        PhaseAttempt::Waiting {
            pending: 1,
            needed: 2
        },
        "one episode is not a phase"
    );
    assert_eq!(
        app.run(&run.id).await["policy_version"],
        serde_json::Value::Null
    );

    json_of(
        app.upload(&run.id, &run.token, &[episode(20, 2)]).await,
        200,
    )
    .await;
    assert_eq!(
        app.trainer.run_once(&run.id).await.unwrap(),
        PhaseAttempt::Published {
            iteration: 1,
            version: Version::new(1)
        }
    );
    let summary = app.run(&run.id).await;
    assert_eq!(summary["policy_version"], 1);
    assert_eq!(summary["iterations"], 1);
    let m = app.metrics(&run.id).await;
    let first = &m["metrics"][0];
    assert_eq!(first["iteration"], 1);
    assert_eq!(first["policy_version"], 1);
    assert_eq!(first["episodes"], 2);
    assert_eq!(first["transitions"], 40);
    assert_eq!(first["diverged"], false);
    assert!(first["fit_loss"].as_f64().unwrap().is_finite());
    assert!(first["mean_cost_per_cycle"].as_f64().is_some(), "{first}");
    assert_eq!(first["success_rate"], 0.5);

    // The document verifies against the task under the default (ensemble) regime, and
    // episodes collected with it are measured.
    let doc = app.policy(&run.id, "", None).await.bytes().await.unwrap();
    let doc = PolicyDocument::decode(&doc).expect("a valid policy document");
    let mut spec = presets::by_name("rotate").unwrap();
    spec.episodes_per_phase = 2;
    doc.verify(&spec, None).unwrap();
    assert_eq!(doc.version, 1);
    assert_eq!(doc.ensemble.len() + 1, presets::ENSEMBLE_MEMBERS as usize);

    let mut a = episode(10, 3);
    let mut b = episode(10, 4);
    a["policy_version"] = json!(1);
    b["policy_version"] = json!(1);
    json_of(app.upload(&run.id, &run.token, &[a, b]).await, 200).await;
    assert_eq!(
        app.trainer.run_once(&run.id).await.unwrap(),
        PhaseAttempt::Published {
            iteration: 2,
            version: Version::new(2)
        }
    );
    let m = app.metrics(&run.id).await;
    assert_eq!(m["metrics"].as_array().unwrap().len(), 2);
    assert_eq!(m["metrics"][1]["episodes"], 4);
    assert_eq!(m["metrics"][1]["transitions"], 60);
    let p = app.policies(&run.id).await;
    assert_eq!(p["policies"][0]["episodes"], 2);
    assert!(p["policies"][0]["mean_cost_per_cycle"].as_f64().is_some());
    // Nothing evaluated greedily and no champion: the best is the newest.
    let best = &app.run(&run.id).await["best"];
    assert_eq!(
        (best["version"].as_u64(), &best["basis"]),
        (Some(2), &json!("newest"))
    );
}

#[tokio::test]
async fn run_once_waits_for_a_full_phase() {
    let app = TestApp::spawn_with(|s| s.trainer_enabled = false).await;
    let run = app.new_run(&tiny_run()).await;
    let trainer = app.trainer.clone();
    let step = trainer.run_once(&run.id).await.unwrap();
    assert_eq!(
        step,
        PhaseAttempt::Waiting {
            pending: 0,
            needed: 2
        }
    );
    json_of(
        app.upload(&run.id, &run.token, &[episode(8, 1), episode(8, 2)])
            .await,
        200,
    )
    .await;
    let step = trainer.run_once(&run.id).await.unwrap();
    assert_eq!(
        step,
        PhaseAttempt::Published {
            iteration: 1,
            version: Version::new(1)
        }
    );
    let step = trainer.run_once(&run.id).await.unwrap();
    assert_eq!(
        step,
        PhaseAttempt::Waiting {
            pending: 0,
            needed: 2
        }
    );
}

#[tokio::test]
async fn a_run_trains_in_the_preset_it_names_and_an_agent_runs_the_document() {
    let app = TestApp::spawn_with(|s| s.trainer_enabled = false).await;
    for (preset, members) in [
        ("paper", 1),
        ("ensemble", presets::ENSEMBLE_MEMBERS as usize),
        ("nfq2", 1),
    ] {
        let mut body = tiny_run();
        body["preset"] = json!(preset);
        let run = app.new_run(&body).await;
        let spec = &app.run(&run.id).await["spec"];
        assert_eq!(
            spec["network"]["ensemble"].as_u64().unwrap_or(1),
            members as u64,
            "{preset}"
        );
        if preset == "nfq2" {
            assert_eq!(spec["network"]["hidden"], json!(presets::NFQ2_HIDDEN));
            assert_eq!(spec["optimizer"]["kind"], "adam");
            assert_eq!(spec["fit_start"], "warm");
        } else {
            assert!(spec.get("optimizer").is_none(), "{preset}: {spec}");
        }
        json_of(
            app.upload(&run.id, &run.token, &[episode(8, 1), episode(8, 2)])
                .await,
            200,
        )
        .await;
        let step = app.trainer.clone().run_once(&run.id).await.unwrap();
        assert!(
            matches!(step, PhaseAttempt::Published { version, .. } if version == Version::new(1)),
            "{preset}: {step:?}"
        );
        let bytes = app.policy(&run.id, "", None).await.bytes().await.unwrap();
        let doc = PolicyDocument::decode(&bytes).unwrap();
        assert_eq!(doc.ensemble.len() + 1, members, "{preset}");
        // What an agent does with it: decide on the members' mean.
        let mut policy = qbatch_core::GreedyPolicy::from_document(&doc).unwrap();
        assert_eq!(policy.network().len(), members);
        assert!(policy.decide(&[1.0, 0.5]) < 3);
    }
    let mut unknown = tiny_run();
    unknown["preset"] = json!("fastest");
    let body =
        crate::helpers::assert_error(app.create_run(&unknown).await, 400, "invalid_spec").await;
    assert!(body.to_string().contains("preset"), "{body}");
    let full = json!({"spec": presets::rotate(), "preset": "paper"});
    crate::helpers::assert_error(app.create_run(&full).await, 400, "invalid_spec").await;
}
