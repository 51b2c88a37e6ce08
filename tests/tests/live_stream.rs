//! Live streaming from a real `robot-agent run --realtime` to the real server binary.
//!
//! - `the_server_holds_a_running_episodes_first_steps_before_the_agent_finishes_it`: while the
//!   agent runs an episode (70 cycles of 33 ms), the server already lists it as open with
//!   committed steps (the `welcome` of a WebSocket session under the agent's name), and the
//!   agent has not written it to its `recorded.log` yet; every episode is stored whole.
//! - `a_link_dropped_mid_episode_loses_nothing`: the agent reaches the server through a proxy
//!   that resets every connection 1.2 to 1.5 s after it opened, so the WebSocket drops in the
//!   middle of live-streamed episodes; once the faults stop, the server stores exactly the
//!   episodes the agent recorded, each once and whole.
//!
//! Quiet unless `TEST_LOG=1`; the logs are in the temporary directory printed on failure.

use std::collections::BTreeSet;
use std::time::{Duration, Instant};

use futures::{SinkExt, StreamExt};
use qbatch_core::wire::{AgentMessage, ServerMessage, WS_PROTOCOL};
use qbatch_e2e::fault_proxy::{FaultConfig, FaultProxy};
use qbatch_e2e::{AgentProcess, Api, Server, ServerOptions};
use serde_json::json;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

/// Cycles of a rotation episode.
const ROTATE_STEPS: usize = 70;

/// A server on a fresh database, a client of its API and a run to stream into.
struct Setup {
    server: Server,
    api: Api,
    run: String,
    token: String,
}

impl Setup {
    async fn start() -> Self {
        let server = Server::start(ServerOptions::default());
        let api = server.api();
        // No phase within the test: the trainer stays out of the way of the timing.
        let (run, token) = api
            .create_run(json!({"task": "rotate", "seed": 4, "episodes_per_phase": 50}))
            .await;
        Self {
            server,
            api,
            run,
            token,
        }
    }

    /// Where the logs are, for failure messages.
    fn logs(&self) -> String {
        self.server.dir.path().display().to_string()
    }

    /// A real-time agent named `agent-1` streaming `episodes` episodes live through `base`.
    fn agent(&self, base: &str, episodes: u32) -> AgentProcess {
        let episodes = episodes.to_string();
        let mut agent = AgentProcess::new(
            self.server.dir.path(),
            "agent-1",
            base,
            &self.run,
            &self.token,
            &[
                "--seed",
                "1",
                "--realtime",
                "--stream",
                "live",
                "--episodes",
                &episodes,
                "--episodes-per-version",
                "0",
            ],
        );
        agent.start(&[]);
        agent
    }

    /// The agent's episodes the server holds open, with their committed steps: the
    /// `welcome` of a session under the agent's name, straight to the server.
    async fn open_episodes(&self) -> Vec<(String, u32)> {
        let url = format!("ws://{}/api/runs/{}/ws", self.server.addr, self.run);
        let mut request = url.into_client_request().expect("a WebSocket request");
        request.headers_mut().insert(
            "authorization",
            format!("Bearer {}", self.token).parse().expect("a header"),
        );
        let (mut socket, _) = tokio_tungstenite::connect_async(request)
            .await
            .expect("a WebSocket to the server");
        let hello = AgentMessage::Hello {
            protocol: WS_PROTOCOL,
            agent: "agent-1".into(),
            baseline: Some(true),
        };
        socket
            .send(Message::Text(serde_json::to_string(&hello).unwrap().into()))
            .await
            .expect("hello sent");
        let welcome = loop {
            match socket.next().await.expect("an answer").expect("a frame") {
                Message::Text(t) => break serde_json::from_str::<ServerMessage>(t.as_str()),
                _ => continue,
            }
        };
        let _ = socket.close(None).await;
        match welcome {
            Ok(ServerMessage::Welcome { open_episodes, .. }) => open_episodes
                .into_iter()
                .map(|o| (o.episode.to_string(), o.committed_steps))
                .collect(),
            other => panic!("expected welcome, got {other:?}"),
        }
    }

    /// Polls until the server holds committed steps of an episode the agent has not finished
    /// (checked in that order, so the steps were there before the episode was recorded);
    /// returns that episode's id and committed steps.
    async fn running_episode_on_the_server(&self, agent: &mut AgentProcess) -> (String, u32) {
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let open = self.open_episodes().await;
            let recorded = agent.recorded_ids();
            if let Some((id, steps)) = open
                .into_iter()
                .find(|(id, steps)| *steps > 0 && !recorded.contains(id))
            {
                return (id, steps);
            }
            assert!(
                Instant::now() < deadline && agent.is_running(),
                "the server never held steps of a running episode (logs in {})",
                self.logs()
            );
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }

    async fn stored_steps(&self, id: &str) -> usize {
        let e = self
            .api
            .get_json(&format!("/api/runs/{}/episodes/{id}", self.run))
            .await;
        e["actions"].as_array().map_or(0, Vec::len)
    }

    /// Waits for the agent to finish, then checks that the server stores exactly what it
    /// recorded, each episode once and whole.
    async fn finishes_and_everything_is_stored(&self, agent: &mut AgentProcess, episodes: usize) {
        let status = agent.wait_exit(Duration::from_secs(60));
        assert_eq!(
            status,
            Some(true),
            "the agent did not finish (logs in {})",
            self.logs()
        );
        let recorded = agent.recorded_ids();
        assert_eq!(recorded.len(), episodes, "{recorded:?}");
        let stored = self.api.episode_ids(&self.run).await;
        let stored_set: BTreeSet<&String> = stored.iter().collect();
        assert_eq!(stored.len(), stored_set.len(), "no episode is stored twice");
        assert_eq!(
            stored_set,
            recorded.iter().collect::<BTreeSet<_>>(),
            "the server holds exactly what the agent recorded"
        );
        for id in &recorded {
            assert_eq!(self.stored_steps(id).await, ROTATE_STEPS, "episode {id}");
        }
        let s = agent.read_stats();
        assert_eq!(s["outbox_pending"], 0, "{s}");
        assert_eq!(s["episodes_rejected"], 0, "{s}");
        assert!(s["live_steps"].as_u64().unwrap_or(0) > 0, "{s}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_server_holds_a_running_episodes_first_steps_before_the_agent_finishes_it() {
    let setup = Setup::start().await;
    let mut agent = setup.agent(&setup.server.base(), 2);
    let (id, steps) = setup.running_episode_on_the_server(&mut agent).await;
    assert!(
        (steps as usize) < ROTATE_STEPS,
        "{id}: {steps} steps open while it runs"
    );
    setup.finishes_and_everything_is_stored(&mut agent, 2).await;
    assert!(
        agent.recorded_ids().contains(&id),
        "{id} was recorded after"
    );
    assert!(
        setup.open_episodes().await.is_empty(),
        "no episode is left open"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_link_dropped_mid_episode_loses_nothing() {
    let setup = Setup::start().await;
    let proxy = FaultProxy::start(
        setup.server.addr,
        FaultConfig {
            reset_probability: 1.0,
            reset_after_ms: 1200..1500,
            cut_probability: 0.0,
            fragment_probability: 0.0,
            pause_probability: 0.0,
            ..FaultConfig::new(19)
        },
    )
    .await
    .expect("a proxy");
    let mut agent = setup.agent(&proxy.base(), 3);
    // Live steps reach the server through the proxy, then the connections drop.
    setup.running_episode_on_the_server(&mut agent).await;
    let deadline = Instant::now() + Duration::from_secs(20);
    while proxy.counts().resets < 2 {
        assert!(
            Instant::now() < deadline,
            "the proxy reset no connection: {:?}",
            proxy.counts()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    proxy.set_faults(false);
    setup.finishes_and_everything_is_stored(&mut agent, 3).await;
    let s = agent.read_stats();
    assert!(
        s["ws_sessions"].as_u64().unwrap_or(0) >= 2,
        "reconnected: {s}"
    );
    assert!(
        setup.open_episodes().await.is_empty(),
        "no episode is left open"
    );
}
