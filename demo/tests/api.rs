//! The demo's reading of the server's API, against the real server in-process: runs created
//! with the serving mode and seed, every page of the episodes, and the deployment measurement,
//! the robots' deployed version and the champion against the quantised baseline on a promoted champion.

use std::time::{Duration, Instant};

use qbatch_core::presets::TaskName;
use qbatch_core::wire::{EventKind, Purpose, Serving};
use qbatch_demo::admin::{self, CreatedRun, RunRequest};
use qbatch_demo::deployment_report::{self, RunRecord};
use qbatch_demo::learned::{self, Robots};
use qbatch_demo::{DemoArgs, baseline};
use serde_json::{Value, json};
use server::{Application, Settings};
use tokio_util::sync::CancellationToken;

const ADMIN: &str = "qbatch_admin_demo_api_test";
const LIMIT: Duration = Duration::from_secs(60);

struct Server {
    base: String,
    stop: CancellationToken,
    task: tokio::task::JoinHandle<anyhow::Result<()>>,
    _dir: tempfile::TempDir,
}

async fn start() -> Server {
    let dir = tempfile::tempdir().unwrap();
    let mut settings = Settings::for_database(dir.path().join("q.sqlite"));
    settings.bind = "127.0.0.1:0".parse().unwrap();
    settings.admin_token = ADMIN.into();
    let app = Application::build(settings).await.unwrap();
    let base = format!("http://{}", app.local_addr());
    let stop = CancellationToken::new();
    let task = tokio::spawn(app.run_until(stop.clone().cancelled_owned()));
    Server {
        base,
        stop,
        task,
        _dir: dir,
    }
}

impl Server {
    async fn shutdown(self) {
        self.stop.cancel();
        tokio::time::timeout(Duration::from_secs(20), self.task)
            .await
            .expect("the server stops within 20 s")
            .unwrap()
            .unwrap();
    }
}

/// A rotation episode of 10 transitions, number `n`, for `purpose` by `version`.
fn episode(n: u32, version: Option<u64>, purpose: Purpose, cost: f32, success: bool) -> Value {
    let states: Vec<Vec<f32>> = (0..=10u32)
        .map(|j| {
            let x = ((j * 7919 + n * 104_729) % 1000) as f32 / 1000.0;
            vec![3.0 * x, 4.0 * x - 2.0]
        })
        .collect();
    json!({
        "id": format!("00000000-0000-4000-8000-{n:012x}"),
        "states": states,
        "actions": (0..10u32).map(|j| (j + n) % 3).collect::<Vec<_>>(),
        "costs": vec![cost + 0.0001 * (n % 3) as f32; 10],
        "terminal": false,
        "policy_version": version,
        "purpose": purpose,
        "success": success,
    })
}

async fn upload(http: &reqwest::Client, base: &str, run: &CreatedRun, episodes: Vec<Value>) {
    for chunk in episodes.chunks(200) {
        let r = http
            .post(format!("{base}/api/runs/{}/episodes", run.id))
            .bearer_auth(&run.agent_token)
            .json(&json!({ "episodes": chunk }))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    }
}

fn args(extra: &[&str]) -> DemoArgs {
    use clap::Parser;
    DemoArgs::try_parse_from(std::iter::once("qbatch-demo").chain(extra.iter().copied())).unwrap()
}

async fn create(
    http: &reqwest::Client,
    base: &str,
    args: &DemoArgs,
    overrides: Value,
) -> CreatedRun {
    let overrides = overrides.as_object().unwrap().clone();
    let request = RunRequest {
        overrides: &overrides,
        deployment: args.deployment(),
        seed: args.run_seed(0),
    };
    admin::create_run(http, base, ADMIN, TaskName::Rotate, &request)
        .await
        .unwrap()
}

#[tokio::test]
async fn runs_get_the_serving_mode_and_seed_and_every_episode_page_is_read() {
    let server = start().await;
    let http = reqwest::Client::new();
    let args = args(&["--serving", "newest", "--seed", "11"]);
    // No phase within the test: nothing trains.
    let run = create(
        &http,
        &server.base,
        &args,
        json!({"episodes_per_phase": 5000}),
    )
    .await;
    let summary = admin::summary(&http, &server.base, &run.id).await.unwrap();
    let status = summary.deployment.clone().expect("a deployment");
    assert_eq!(status.deployment.config, args.deployment());
    let full: Value = http
        .get(format!("{}/api/runs/{}", server.base, run.id))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(full["seed"].as_u64(), args.run_seed(0));

    // 1005 episodes: two pages of `GET /episodes`, read oldest first.
    let purposes = [Purpose::Explore, Purpose::Evaluate, Purpose::Baseline];
    upload(
        &http,
        &server.base,
        &run,
        (0..1005)
            .map(|n| episode(n, None, purposes[n as usize % 3], 0.01, n % 2 == 0))
            .collect(),
    )
    .await;
    let episodes = admin::episodes(&http, &server.base, &run.id).await.unwrap();
    assert_eq!(episodes.len(), 1005);
    assert!(
        episodes
            .iter()
            .enumerate()
            .all(|(i, e)| e.index == i as u64)
    );
    assert!(
        episodes
            .iter()
            .all(|e| e.purpose == purposes[e.index as usize % 3])
    );
    let versions = admin::versions(&http, &server.base, &run.id).await.unwrap();
    let metrics = admin::metrics(&http, &server.base, &run.id).await.unwrap();
    let events = admin::deployment_events(&http, &server.base, &run.id)
        .await
        .unwrap();
    assert!(metrics.is_empty() && events.is_empty());
    let m = deployment_report::measure(
        "rotate",
        Serving::Newest,
        0.95,
        RunRecord {
            episodes: &episodes,
            versions: &versions,
            metrics: &metrics,
            events: &events,
        },
    );
    assert_eq!((m.episodes, m.reached), (1005, None));
    server.shutdown().await;
}

/// Polls the run's deployment events until one is of `kind`.
async fn wait_event(http: &reqwest::Client, base: &str, run: &str, kind: EventKind) {
    let start = Instant::now();
    loop {
        let events = admin::deployment_events(http, base, run).await.unwrap();
        if events.iter().any(|e| e.kind == kind) {
            return;
        }
        assert!(start.elapsed() < LIMIT, "no {kind:?} event: {events:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test]
async fn a_promoted_champion_is_what_the_report_shows_and_measures() {
    let server = start().await;
    let (http, base) = (reqwest::Client::new(), server.base.clone());
    let args = args(&["--seed", "5"]);
    let run = create(
        &http,
        &base,
        &args,
        json!({"episodes_per_phase": 10, "loops": 2, "epochs": 20}),
    )
    .await;
    let summary = admin::summary(&http, &base, &run.id).await.unwrap();
    assert_eq!(
        learned::robots(&summary, Serving::Champion),
        Robots::Nothing("no version deployed yet (the quantised baseline runs)")
    );
    // A phase publishes v1 and puts it on trial; 20 baseline episodes and 20 successful,
    // cheaper evaluations of v1 get it promoted over the baseline.
    upload(
        &http,
        &base,
        &run,
        (0..10)
            .map(|n| episode(n, None, Purpose::Explore, 0.01, false))
            .collect(),
    )
    .await;
    wait_event(&http, &base, &run.id, EventKind::Trial).await;
    let mut trial: Vec<Value> = (10..30)
        .map(|n| episode(n, None, Purpose::Baseline, 0.02, false))
        .collect();
    trial.extend((30..50).map(|n| episode(n, Some(1), Purpose::Evaluate, 0.005, true)));
    upload(&http, &base, &run, trial).await;
    wait_event(&http, &base, &run.id, EventKind::Promote).await;
    // The champion keeps running after its promotion.
    upload(
        &http,
        &base,
        &run,
        (50..60)
            .map(|n| episode(n, Some(1), Purpose::Evaluate, 0.005, true))
            .collect(),
    )
    .await;

    let summary = admin::summary(&http, &base, &run.id).await.unwrap();
    assert_eq!(summary.deployed_version, Some(1));
    assert_eq!(
        learned::robots(&summary, Serving::Champion),
        Robots::Run(1, "champion")
    );
    let mut evaluator = learned::Evaluator::default();
    let learned = evaluator
        .learned(
            &http,
            &base,
            (&summary, Serving::Champion),
            TaskName::Rotate,
            4,
        )
        .await
        .unwrap()
        .expect("the champion is evaluated");
    let mut fresh = summary.clone();
    fresh.deployed_version = None;
    assert_eq!(
        evaluator
            .learned(
                &http,
                &base,
                (&fresh, Serving::Champion),
                TaskName::Rotate,
                4
            )
            .await
            .unwrap()
            .unwrap_err(),
        "no version deployed yet (the quantised baseline runs)"
    );
    assert_eq!((learned.deployed.version, learned.role), (1, "champion"));
    let lines = baseline::lines(&summary).join("\n");
    assert!(
        lines.contains("champion v1 against the quantised baseline"),
        "{lines}"
    );
    assert!(lines.contains("verdict: better"), "{lines}");

    let episodes = admin::episodes(&http, &base, &run.id).await.unwrap();
    let versions = admin::versions(&http, &base, &run.id).await.unwrap();
    let metrics = admin::metrics(&http, &base, &run.id).await.unwrap();
    let events = admin::deployment_events(&http, &base, &run.id)
        .await
        .unwrap();
    let m = deployment_report::measure(
        "rotate",
        Serving::Champion,
        0.95,
        RunRecord {
            episodes: &episodes,
            versions: &versions,
            metrics: &metrics,
            events: &events,
        },
    );
    let promote = events
        .iter()
        .find(|e| e.kind == EventKind::Promote)
        .unwrap();
    let reached = m.reached.clone().expect("v1 succeeds every time");
    assert_eq!(
        (reached.episode, reached.version.get()),
        (promote.episodes, 1)
    );
    assert_eq!(
        reached.iterations,
        metrics
            .iter()
            .filter(|x| x.episodes <= promote.episodes)
            .count() as u64
    );
    // The evaluations stored after the promotion, all of the champion.
    let after = episodes
        .iter()
        .filter(|e| e.index >= promote.episodes && e.purpose == Purpose::Evaluate)
        .count() as u64;
    assert!(after >= 10, "{after}");
    assert_eq!((m.bad.episodes, m.bad.bad), (after, 0));
    assert_eq!(m.stability, Some(1.0));
    server.shutdown().await;
}
