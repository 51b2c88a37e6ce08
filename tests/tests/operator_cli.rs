//! The operator's command line, `qbatch-server runs ...`, against a real server: a run created
//! with `--set` (dotted keys included), trained to two versions by uploaded episodes, promoted
//! twice by the referee, then pinned, unpinned, rolled back, listed, shown and given a new agent
//! token; and its failures, each one line on stderr with a failure exit code: the server's
//! refusal with its code and message, a missing admin token, a server that is not running.

use std::process::Output;
use std::time::{Duration, Instant};

use qbatch_e2e::{ADMIN, Api, Server, ServerOptions, assert_one_line, free_port, operator};
use serde_json::{Value, json};

/// The stdout of a command that succeeded.
fn ok(what: &str, out: &Output) -> String {
    assert!(
        out.status.success(),
        "{what}: {}\nstderr: {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout.clone()).expect("UTF-8 output")
}

/// The stdout of a command that succeeded, parsed as one JSON document.
fn ok_json(what: &str, out: &Output) -> Value {
    let text = ok(what, out);
    serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("{what}: not one JSON document ({e}):\n{text}"))
}

/// Asserts a failure: exit status 1 and one line on stderr holding every needle.
fn one_line_failure(what: &str, out: &Output, needles: &[&str]) {
    assert_one_line(
        what,
        out.status,
        &String::from_utf8_lossy(&out.stderr),
        needles,
    );
}

/// A three-step rotation episode run with `version` for `purpose`, costing `cost` per cycle.
fn episode(version: Option<u64>, purpose: &str, cost: f32) -> Value {
    json!({
        "id": uuid::Uuid::new_v4().to_string(),
        "states": [[1.0, 0.5], [0.9, 0.4], [0.8, 0.3], [0.7, 0.2]],
        "actions": [0, 1, 2],
        "costs": [cost, cost, cost],
        "terminal": false,
        "policy_version": version,
        "purpose": purpose,
    })
}

async fn upload(api: &Api, run: &str, token: &str, episodes: &[Value]) {
    let answer = api.upload(run, token, episodes).await.expect("an upload");
    assert_eq!(answer.status, 200, "upload: {}", answer.body);
}

/// Waits (at most 60 s) until the run's summary satisfies `done`; returns it.
async fn wait_for(api: &Api, run: &str, what: &str, done: impl Fn(&Value) -> bool) -> Value {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let summary = api.run(run).await;
        if done(&summary) {
            return summary;
        }
        assert!(
            Instant::now() < deadline,
            "{what}: not within 60 s; the run: {summary}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

fn deployment(summary: &Value, key: &str) -> Option<u64> {
    summary["deployment"]["deployment"][key].as_u64()
}

/// Waits for `version` to go on trial, uploads two evaluation episodes of it at `costs`, and
/// waits for the referee to promote it.
async fn promote_on_trial(api: &Api, run: &str, token: &str, version: u64, costs: [f32; 2]) {
    wait_for(api, run, &format!("version {version} on trial"), |s| {
        deployment(s, "challenger") == Some(version)
    })
    .await;
    let evaluations = costs.map(|cost| episode(Some(version), "evaluate", cost));
    upload(api, run, token, &evaluations).await;
    wait_for(api, run, &format!("version {version} promoted"), |s| {
        deployment(s, "champion") == Some(version)
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_is_created_pinned_rolled_back_listed_and_given_a_new_token() {
    let server = Server::start(ServerOptions::default());
    let (base, api) = (server.base(), server.api());
    let admin = Some(ADMIN);

    // Created with settings, a nested one by a dotted key: a phase every 3 episodes, promotion
    // after 2 evaluation episodes a side, no baseline episodes.
    let created = ok_json(
        "runs create",
        &operator(
            &base,
            admin,
            &[
                "--json",
                "create",
                "--task",
                "rotate",
                "--seed",
                "5",
                "--set",
                "episodes_per_phase=3",
                "--set",
                "loops=1",
                "--set",
                "epochs=5",
                "--set",
                "deployment.baseline_share=0",
                "--set",
                "deployment.min_episodes=2",
                "--set",
                "deployment.retire_episodes=2",
            ],
        )
        .await,
    );
    let run = created["id"].as_str().expect("an id").to_string();
    let token = created["agent_token"]
        .as_str()
        .expect("an agent token")
        .to_string();
    assert_eq!(created["run"]["seed"], 5);
    assert_eq!(created["run"]["spec"]["episodes_per_phase"], 3);
    assert_eq!(
        created["run"]["deployment"]["deployment"]["config"]["baseline_share"],
        0.0
    );

    // Version 1 from three exploring episodes, promoted alone on two evaluations; version 2
    // from three more, promoted over it on two much cheaper evaluations.
    upload(
        &api,
        &run,
        &token,
        &[
            episode(None, "explore", 0.5),
            episode(None, "explore", 0.5),
            episode(None, "explore", 0.5),
        ],
    )
    .await;
    promote_on_trial(&api, &run, &token, 1, [0.50, 0.52]).await;
    upload(&api, &run, &token, &[episode(Some(1), "explore", 0.5)]).await;
    promote_on_trial(&api, &run, &token, 2, [0.010, 0.012]).await;

    let pinned = ok_json(
        "runs pin",
        &operator(&base, admin, &["--json", "pin", &run, "1"]).await,
    );
    assert_eq!(
        (pinned["kind"].as_str(), pinned["version"].as_u64()),
        (Some("pin"), Some(1))
    );
    let shown = ok("runs show", &operator(&base, None, &["show", &run]).await);
    let fields: Vec<String> = shown
        .lines()
        .map(|l| l.split_whitespace().collect::<Vec<_>>().join(" "))
        .collect();
    for field in [
        format!("id: {run}"),
        "deployed: v1".into(),
        "pinned: v1".into(),
        "champion: v2".into(),
    ] {
        assert!(fields.contains(&field), "{field:?} in runs show:\n{shown}");
    }
    let unpinned = ok(
        "runs unpin",
        &operator(&base, admin, &["unpin", &run]).await,
    );
    assert!(
        unpinned.starts_with("unpin: ") && unpinned.trim().ends_with("champion 2"),
        "{unpinned}"
    );
    let rolled = ok_json(
        "runs rollback",
        &operator(&base, admin, &["rollback", &run, "--json"]).await,
    );
    assert_eq!(
        (rolled["kind"].as_str(), rolled["champion"].as_u64()),
        (Some("rollback"), Some(1))
    );
    assert_eq!(deployment(&api.run(&run).await, "champion"), Some(1));
    one_line_failure(
        "a second rollback",
        &operator(&base, admin, &["rollback", &run]).await,
        &["qbatch-server: runs rollback: the server refused the request (409 conflict): "],
    );

    let listed = ok_json(
        "runs list",
        &operator(&base, None, &["--json", "list"]).await,
    );
    let ids: Vec<&str> = listed["runs"]
        .as_array()
        .expect("a run list")
        .iter()
        .filter_map(|r| r["id"].as_str())
        .collect();
    assert_eq!(ids, [run.as_str()]);
    let table = ok("runs list", &operator(&base, None, &["list"]).await);
    let lines: Vec<&str> = table.lines().collect();
    assert!(
        lines[0].starts_with("ID ") && lines[0].contains("DEPLOYED"),
        "{table}"
    );
    assert!(lines[1].starts_with(&format!("{run}  rotate")), "{table}");

    let rotated = ok(
        "runs token",
        &operator(&base, admin, &["token", &run]).await,
    );
    let new_token = rotated
        .trim()
        .strip_prefix("agent token (shown once): ")
        .expect(&rotated);
    let old = api
        .upload(&run, &token, &[episode(None, "explore", 0.5)])
        .await
        .unwrap();
    assert_eq!(old.status, 401, "the old token is refused: {}", old.body);
    upload(&api, &run, new_token, &[episode(None, "explore", 0.5)]).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_refusal_is_one_line_with_the_servers_code_and_message() {
    let server = Server::start(ServerOptions::default());
    let base = server.base();

    one_line_failure(
        "a wrong admin token",
        &operator(
            &base,
            Some("qbatch_admin_wrong"),
            &["create", "--task", "rotate"],
        )
        .await,
        &[
            "qbatch-server: runs create: the server refused the request (401 unauthorized): ",
            "QBATCH_ADMIN_TOKEN",
        ],
    );
    one_line_failure(
        "no admin token",
        &operator(&base, None, &["create", "--task", "rotate"]).await,
        &["qbatch-server: runs create: ", "QBATCH_ADMIN_TOKEN"],
    );
    one_line_failure(
        "an unknown setting",
        &operator(
            &base,
            Some(ADMIN),
            &["create", "--task", "rotate", "--set", "loopz=3"],
        )
        .await,
        &[
            "qbatch-server: runs create: the server refused the request (400 invalid_spec): ",
            "loopz",
        ],
    );
    one_line_failure(
        "an unknown deployment setting",
        &operator(
            &base,
            Some(ADMIN),
            &["create", "--task", "rotate", "--set", "deployment.share=1"],
        )
        .await,
        &[
            "qbatch-server: runs create: the server refused the request (400 ",
            "share",
        ],
    );
    let missing = "00000000-0000-0000-0000-000000000000";
    one_line_failure(
        "an unknown run",
        &operator(&base, None, &["show", missing]).await,
        &["qbatch-server: runs show: the server refused the request (404 not_found): "],
    );

    // With --json a script reads the refusal's envelope on stdout too.
    let out = operator(
        &base,
        Some(ADMIN),
        &["--json", "create", "--task", "juggle"],
    )
    .await;
    one_line_failure("an unknown task", &out, &["(400 invalid_spec)", "juggle"]);
    let envelope: Value = serde_json::from_slice(&out.stdout).expect("the envelope on stdout");
    assert_eq!(
        (envelope["error"].as_str(), envelope["status"].as_u64()),
        (Some("invalid_spec"), Some(400))
    );
    assert_eq!(
        ok_json(
            "runs list",
            &operator(&base, None, &["list", "--json"]).await
        )["runs"],
        json!([]),
        "nothing refused was created"
    );
}

#[tokio::test]
async fn a_server_that_is_not_running_is_named_with_the_flag_that_chooses_it() {
    let base = format!("http://127.0.0.1:{}", free_port());
    one_line_failure(
        "no server",
        &operator(&base, None, &["list"]).await,
        &[
            &format!("qbatch-server: runs list: cannot reach the server at {base}/: "),
            "--server",
            "QBATCH_SERVER",
        ],
    );
    one_line_failure(
        "a server that is not a URL",
        &operator("127.0.0.1:8080", Some(ADMIN), &["token", "abc"]).await,
        &[
            "qbatch-server: runs token: --server (or QBATCH_SERVER) must be an http:// or https:// URL",
        ],
    );
}
