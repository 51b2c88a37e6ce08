//! The real server binary with several real `robot-agent run` processes over loopback.
//!
//! - `agents_learn_a_good_rotation_controller_through_the_server`: three agents on the rotation
//!   task; every new policy version is downloaded and evaluated in the test on a fixed set of
//!   50 starts, until one succeeds on at least 90 % of them. To stay within a few minutes on 2
//!   cores the run uses fewer policy-evaluation loops and epochs than the paper
//!   (`loops = 5`, `epochs = 150`, instead of 10 and 300) and at most 30 iterations.
//! - `agents_follow_the_deployment_and_a_pin_reaches_them_between_episodes`: two agents follow
//!   the server's assignments (exploration, evaluation, the baseline controller) until the first
//!   version's trial is decided; after an admin pins version 1, every episode an agent starts
//!   after the one it was running runs version 1 greedily.
//! - `a_server_killed_mid_run_loses_and_duplicates_no_recorded_episode`: agents pace their
//!   cycles in real time while the server is SIGKILLed and restarted on the same port; after
//!   they stopped, the set of episode ids the agents wrote to their outboxes equals the set the
//!   server stores, each once, and every agent ran a policy published after the restart.
//!
//! Quiet unless `TEST_LOG=1`; the agents' and servers' logs are in the temporary directory
//! printed on failure.

use std::collections::BTreeSet;
use std::time::{Duration, Instant};

use qbatch_core::{GreedyPolicy, PolicyDocument};
use qbatch_e2e::{ADMIN, AgentProcess, Api, Server, ServerOptions};
use serde_json::json;

/// What every test starts from: a server (one fit at a time, so the agents keep a core) in
/// a temporary directory that also holds the agents' data and logs, and a client of its API.
struct Setup {
    server: Server,
    api: Api,
}

impl Setup {
    fn start() -> Self {
        let server = Server::start(ServerOptions {
            args: vec!["--max-concurrent-fits".into(), "1".into()],
            ..ServerOptions::default()
        });
        let api = server.api();
        Self { server, api }
    }

    /// Where the logs are, for failure messages.
    fn logs(&self) -> String {
        self.server.dir.path().display().to_string()
    }

    /// Starts `agent-k` of the run with `--seed k` and `extra` arguments.
    fn agent(&self, run: &str, token: &str, k: u32, extra: &[&str]) -> AgentProcess {
        let seed = k.to_string();
        let args: Vec<&str> = ["--seed", seed.as_str()]
            .into_iter()
            .chain(extra.iter().copied())
            .collect();
        let mut agent = AgentProcess::new(
            self.server.dir.path(),
            &format!("agent-{k}"),
            &self.server.base(),
            run,
            token,
            &args,
        );
        agent.start(&[]);
        agent
    }
}

fn stop_agents(agents: &mut [AgentProcess], limit: Duration) {
    for a in agents.iter() {
        a.terminate();
    }
    for a in agents.iter_mut() {
        let stopped = a.wait_exit(limit);
        assert_eq!(
            stopped,
            Some(true),
            "agent {} did not stop cleanly within {limit:?}",
            a.data_dir.display()
        );
    }
}

fn evaluate(bytes: &[u8], seeds: &[u64]) -> f64 {
    let doc = PolicyDocument::decode(bytes).expect("the server serves valid documents");
    let mut task = qbatch_sim::tasks::by_name("rotate").expect("the rotate task");
    // The run trains in the default regime: its documents hold the ensemble's networks.
    let spec = qbatch_core::presets::by_name("rotate").expect("the rotate preset");
    doc.verify(&spec, None).expect("a rotate policy");
    let mut policy = GreedyPolicy::from_document(&doc).expect("a policy");
    qbatch_lab::evaluation::evaluate_policy(task.as_mut(), &mut policy, seeds).success_rate
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn agents_learn_a_good_rotation_controller_through_the_server() {
    let setup = Setup::start();
    let api = setup.api.clone();
    let (run, token) = api
        .create_run(json!({"task": "rotate", "seed": 1, "loops": 5, "epochs": 150}))
        .await;
    let mut agents: Vec<AgentProcess> = (1..=3)
        .map(|k| setup.agent(&run, &token, k, &["--episodes-per-version", "4"]))
        .collect();

    let seeds = qbatch_lab::evaluation::start_seeds(1000, 50);
    let deadline = Instant::now() + Duration::from_secs(200);
    let mut evaluated = 0u64;
    let mut best = (0u64, 0.0f64);
    let mut iterations = 0;
    while best.1 < 0.9 {
        assert!(
            Instant::now() < deadline && iterations <= 30,
            "no policy reached 90 % success within the bound: best v{} at {:.0} %, {iterations} iterations (logs in {})",
            best.0,
            best.1 * 100.0,
            setup.logs()
        );
        for a in agents.iter_mut() {
            assert!(
                a.is_running(),
                "an agent exited early; see {}",
                setup.logs()
            );
        }
        tokio::time::sleep(Duration::from_millis(500)).await;
        let summary = api.run(&run).await;
        iterations = summary["iterations"].as_u64().unwrap_or(0);
        let newest = summary["policy_version"].as_u64().unwrap_or(0);
        for v in evaluated + 1..=newest {
            let rate = evaluate(&api.policy(&run, v).await, &seeds);
            if rate > best.1 {
                best = (v, rate);
            }
        }
        evaluated = newest;
    }
    println!(
        "policy v{} succeeds on {:.0} % of 50 fixed starts after {iterations} iterations",
        best.0,
        best.1 * 100.0
    );

    stop_agents(&mut agents, Duration::from_secs(40));
    let mut recorded = 0;
    for a in &agents {
        let s = a.read_stats();
        assert_eq!(s["outbox_pending"], 0, "{s}");
        recorded += s["episodes_recorded"].as_u64().unwrap();
        // Its last episode may be a baseline one, which runs no version: a swap records the
        // start of the first episode with each learned version.
        assert!(
            !s["policy_swaps"].as_array().unwrap().is_empty(),
            "the agent ran learned policies: {s}"
        );
        assert!(s["decision_time"]["count"].as_u64().unwrap() > 0);
    }
    let stored = api.run(&run).await["episodes"].as_u64().unwrap();
    assert_eq!(stored, recorded, "every recorded episode is stored, once");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_killed_mid_run_loses_and_duplicates_no_recorded_episode() {
    let mut setup = Setup::start();
    let api = setup.api.clone();
    let (run, token) = api
        .create_run(
            // Newest serving: every agent runs each new version, which the test follows.
            json!({"task": "rotate", "seed": 2, "loops": 2, "epochs": 40, "episodes_per_phase": 4,
                   "deployment": {"serving": "newest"}}),
        )
        .await;
    // Real-time pacing: a rotation episode takes 70 cycles of 33 ms (2.3 s), so the agents are
    // mid-episode and mid-upload when the server dies.
    let episodes = 12;
    let mut agents: Vec<AgentProcess> = (1..=3)
        .map(|k| {
            setup.agent(
                &run,
                &token,
                k,
                &[
                    "--realtime",
                    "--episodes",
                    &episodes.to_string(),
                    "--episodes-per-version",
                    "0",
                ],
            )
        })
        .collect();

    tokio::time::sleep(Duration::from_secs(7)).await;
    let before_kill = api.run(&run).await["policy_version"].as_u64().unwrap_or(0);
    setup.server.sigkill();
    // Down long enough for every agent to record into its outbox with nowhere to send.
    tokio::time::sleep(Duration::from_secs(4)).await;
    setup.server.restart();

    for a in agents.iter_mut() {
        let status = a.wait_exit(Duration::from_secs(90));
        assert!(
            status == Some(true),
            "agent {} did not finish: {status:?} (logs in {})",
            a.data_dir.display(),
            setup.logs()
        );
    }

    let mut recorded: Vec<String> = Vec::new();
    let mut last_versions = Vec::new();
    for a in &agents {
        let s = a.read_stats();
        assert_eq!(s["episodes_recorded"], episodes, "{s}");
        assert_eq!(s["outbox_pending"], 0, "the backlog was sent: {s}");
        assert_eq!(s["episodes_rejected"], 0, "{s}");
        assert!(s["tick_lateness"]["count"].as_u64().unwrap() > 0, "{s}");
        last_versions.push(s["policy_version"].as_u64().unwrap_or(0));
        let ids = a.recorded_ids();
        assert_eq!(ids.len() as u64, episodes, "one log line per outbox write");
        recorded.extend(ids);
    }
    let stored = api.episode_ids(&run).await;
    let stored_set: BTreeSet<&String> = stored.iter().collect();
    let recorded_set: BTreeSet<&String> = recorded.iter().collect();
    assert_eq!(stored.len(), stored_set.len(), "no episode is stored twice");
    assert_eq!(recorded.len(), recorded_set.len(), "episode ids are unique");
    assert_eq!(
        stored_set, recorded_set,
        "the server holds exactly what the agents recorded"
    );
    let summary = api.run(&run).await;
    assert_eq!(summary["episodes"].as_u64().unwrap(), recorded.len() as u64);

    // The trainer kept publishing after the restart, and every agent moved on to such a version.
    let newest = summary["policy_version"].as_u64().unwrap_or(0);
    assert!(
        newest > before_kill,
        "a policy was published after the restart ({before_kill} -> {newest})"
    );
    for (i, v) in last_versions.iter().enumerate() {
        assert!(
            *v > before_kill,
            "agent {} still ran v{v}, the restart came after v{before_kill} (newest v{newest})",
            i + 1
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_agent_holds_its_decisions_in_a_run_that_asks_for_it_and_the_trainer_learns_from_them() {
    let setup = Setup::start();
    let api = setup.api.clone();
    let (run, token) = api
        .create_run(json!({"task": "rotate", "seed": 2, "decision_cycles": 3,
                           "episodes_per_phase": 4, "loops": 2, "epochs": 30,
                           "deployment": {"serving": "newest"}}))
        .await;
    let mut agents = vec![setup.agent(&run, &token, 1, &["--episodes-per-version", "4"])];
    let deadline = Instant::now() + Duration::from_secs(90);
    while api.run(&run).await["policy_version"].as_u64().unwrap_or(0) < 2 {
        assert!(
            Instant::now() < deadline && agents[0].is_running(),
            "no second policy version within the bound (logs in {})",
            setup.logs()
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    stop_agents(&mut agents, Duration::from_secs(40));

    // The trainer learned in steps of 3 cycles: its documents carry the hold.
    let doc = PolicyDocument::decode(&api.policy(&run, 2).await).expect("a valid document");
    assert_eq!(doc.decision_cycles, 3);
    // Episodes are stored cycle by cycle, each decision held for 3 of them, also those the
    // learned versions chose.
    let ids = api.episode_ids(&run).await;
    assert_eq!(
        ids.len() as u64,
        agents[0].read_stats()["episodes_recorded"]
            .as_u64()
            .unwrap()
    );
    let mut learned = 0;
    for id in &ids {
        let e = api
            .get_json(&format!("/api/runs/{run}/episodes/{id}"))
            .await;
        let actions: Vec<u64> = e["actions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|a| a.as_u64().unwrap())
            .collect();
        assert_eq!(actions.len(), 70, "rotate runs 70 cycles");
        for decision in actions.chunks(3) {
            assert!(decision.iter().all(|&a| a == decision[0]), "{actions:?}");
        }
        learned += usize::from(e["policy_version"].as_u64().is_some());
    }
    assert!(learned >= 4, "episodes of learned versions: {learned}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_agent_pinned_to_a_version_runs_only_it_greedily_as_evaluation() {
    let setup = Setup::start();
    let api = setup.api.clone();
    let (run, token) = api
        .create_run(
            json!({"task": "rotate", "seed": 3, "episodes_per_phase": 4, "loops": 2,
                           "epochs": 30, "deployment": {"serving": "newest"}}),
        )
        .await;
    let mut explorer = vec![setup.agent(&run, &token, 1, &["--episodes-per-version", "4"])];
    let deadline = Instant::now() + Duration::from_secs(90);
    while api.run(&run).await["policy_version"].as_u64().unwrap_or(0) < 2 {
        assert!(
            Instant::now() < deadline && explorer[0].is_running(),
            "no second policy version within the bound (logs in {})",
            setup.logs()
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    stop_agents(&mut explorer, Duration::from_secs(40));

    // Pinned to version 1 although version 2 (or newer) is published.
    let mut pinned = vec![setup.agent(&run, &token, 2, &["--version", "1", "--episodes", "3"])];
    let status = pinned[0].wait_exit(Duration::from_secs(60));
    assert!(
        status == Some(true),
        "the pinned agent did not finish its 3 episodes: {status:?} (logs in {})",
        setup.logs()
    );
    let ids = pinned[0].recorded_ids();
    assert_eq!(ids.len(), 3, "{ids:?}");
    for id in &ids {
        let e = api
            .get_json(&format!("/api/runs/{run}/episodes/{id}"))
            .await;
        assert_eq!(e["policy_version"], 1, "{id}");
        assert_eq!(e["purpose"], "evaluate", "{id}");
    }
    // Everything the unpinned agent recorded explored.
    for id in explorer[0].recorded_ids() {
        let e = api
            .get_json(&format!("/api/runs/{run}/episodes/{id}"))
            .await;
        assert_eq!(e["purpose"], "explore", "{id}");
    }
    pinned.clear();
}

/// An episode's (purpose, version) as stored.
async fn purpose_and_version(api: &Api, run: &str, id: &str) -> (String, Option<u64>) {
    let e = api
        .get_json(&format!("/api/runs/{run}/episodes/{id}"))
        .await;
    (
        e["purpose"].as_str().expect("a purpose").to_string(),
        e["policy_version"].as_u64(),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn agents_follow_the_deployment_and_a_pin_reaches_them_between_episodes() {
    let setup = Setup::start();
    let api = setup.api.clone();
    let (run, token) = api
        .create_run(json!({"task": "rotate", "seed": 3, "episodes_per_phase": 6, "loops": 2,
            "epochs": 30, "deployment": {"min_episodes": 3, "retire_episodes": 3, "max_episodes": 12}}))
        .await;
    let mut agents: Vec<AgentProcess> = (1..=2)
        .map(|k| {
            setup.agent(
                &run,
                &token,
                k,
                &["--episodes-per-version", "6", "--realtime"],
            )
        })
        .collect();
    // The first version is trialled against the baseline's episodes and decided on.
    let deadline = Instant::now() + Duration::from_secs(180);
    loop {
        let events = api
            .get_json(&format!("/api/runs/{run}/deployment/events"))
            .await;
        let decided = events["events"]
            .as_array()
            .expect("an event list")
            .iter()
            .any(|e| e["kind"] == "promote" || e["kind"] == "retire");
        if decided {
            break;
        }
        assert!(
            Instant::now() < deadline && agents.iter_mut().all(|a| a.is_running()),
            "no trial was decided within the bound (logs in {})",
            setup.logs()
        );
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    let pin = reqwest::Client::new()
        .post(format!(
            "{}/api/runs/{run}/deployment/pin",
            setup.server.base()
        ))
        .bearer_auth(ADMIN)
        .json(&json!({"version": 1}))
        .send()
        .await
        .expect("POST pin");
    assert!(pin.status().is_success(), "pin: {}", pin.status());
    // Each agent runs a few episodes under the pin (real-time episodes last seconds, so the
    // pushed change reaches an agent during the episode it is running).
    let recorded_at_pin: Vec<usize> = agents.iter().map(|a| a.recorded_ids().len()).collect();
    let deadline = Instant::now() + Duration::from_secs(90);
    while agents
        .iter()
        .zip(&recorded_at_pin)
        .any(|(a, n)| a.recorded_ids().len() < n + 3)
    {
        assert!(
            Instant::now() < deadline,
            "the agents did not record 4 episodes each after the pin (logs in {})",
            setup.logs()
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    stop_agents(&mut agents, Duration::from_secs(40));

    let mut purposes = BTreeSet::new();
    for (a, &at_pin) in agents.iter().zip(&recorded_at_pin) {
        for (i, id) in a.recorded_ids().iter().enumerate() {
            let (purpose, version) = purpose_and_version(&api, &run, id).await;
            purposes.insert(purpose.clone());
            if purpose == "baseline" {
                assert_eq!(version, None, "a baseline episode runs no version: {id}");
            }
            // Episode `at_pin` was running when the pin was made and keeps its assignment; every
            // episode started after it runs the pinned version greedily.
            if i > at_pin {
                assert_eq!(
                    (purpose.as_str(), version),
                    ("evaluate", Some(1)),
                    "{}: episode {i}, started after the pin",
                    a.data_dir.display()
                );
            }
        }
    }
    for p in ["explore", "evaluate", "baseline"] {
        assert!(purposes.contains(p), "no {p} episode in {purposes:?}");
    }
    let summary = api.run(&run).await;
    assert_eq!(summary["deployed_version"], 1, "{summary}");
}
