//! The auth matrix, generated from the served `/api/openapi.json`: every route × {no token,
//! malformed, unknown, admin, this run's agent, another run's agent} gets its expected status.
//! A route in the document without an expectation here fails the test. Afterwards no issued
//! token appears in the database files or the server's logs.

use std::time::{Duration, Instant};

use rand::Rng;
use serde_json::json;

use crate::support::{self, ADMIN, Api, Server, ServerOptions, WsClient, WsRefusal};

/// The identities of the matrix, in column order.
const IDENTITIES: [&str; 6] = [
    "no token",
    "malformed",
    "unknown",
    "admin",
    "this run's agent",
    "another run's agent",
];

/// The expected status per identity for a route, or `None` for a route the matrix does not know.
fn expected(method: &str, path: &str) -> Option<[u16; 6]> {
    const OPEN: [u16; 6] = [200; 6];
    const ADMIN_ONLY_CREATE: [u16; 6] = [401, 401, 401, 201, 403, 403];
    const ADMIN_ONLY: [u16; 6] = [401, 401, 401, 200, 403, 403];
    const AGENT_ONLY: [u16; 6] = [401, 401, 401, 403, 200, 403];
    const AGENT_WS: [u16; 6] = [401, 401, 401, 403, 101, 403];
    Some(match (method, path) {
        ("get", "/healthz" | "/readyz" | "/api/openapi.json" | "/api/events") => OPEN,
        // Open like every read; under --private-reads it needs the admin token.
        ("get", "/metrics") => OPEN,
        ("get", "/api/runs" | "/api/runs/{id}") => OPEN,
        (
            "get",
            "/api/runs/{id}/episodes"
            | "/api/runs/{id}/episodes/{episode_id}"
            | "/api/runs/{id}/export",
        ) => OPEN,
        (
            "get",
            "/api/runs/{id}/policy"
            | "/api/runs/{id}/policies"
            | "/api/runs/{id}/policies/{version}",
        ) => OPEN,
        ("get", "/api/runs/{id}/metrics" | "/api/runs/{id}/versions") => OPEN,
        ("get", "/api/runs/{id}/deployment/events") => OPEN,
        ("get", "/api/runs/{id}/assignment") => AGENT_ONLY,
        ("post", "/api/runs/{id}/deployment/pin" | "/api/runs/{id}/deployment/unpin") => ADMIN_ONLY,
        // Run in path order after the pin: the fixture's run has no previous champion.
        ("post", "/api/runs/{id}/deployment/rollback") => [401, 401, 401, 409, 403, 403],
        ("post", "/api/runs") => ADMIN_ONLY_CREATE,
        ("post", "/api/runs/{id}/token") => ADMIN_ONLY,
        ("post", "/api/runs/{id}/episodes") => AGENT_ONLY,
        ("post", "/api/runs/{id}/import") => ADMIN_ONLY,
        ("get", "/api/runs/{id}/ws") => AGENT_WS,
        _ => return None,
    })
}

struct Fixture {
    api: Api,
    run: String,
    agent: String,
    other: String,
    episode: String,
    tokens: Vec<String>,
}

async fn fixture(server: &Server, rng: &mut impl Rng) -> Fixture {
    let api = server.api();
    let (run, agent) = api
        .create_run(json!({"task": "rotate", "episodes_per_phase": 1, "loops": 1, "epochs": 5}))
        .await;
    let (_, other) = api.quiet_run().await;
    let ep = support::episode(rng, 5);
    let a = api
        .upload(&run, &agent, std::slice::from_ref(&ep))
        .await
        .expect("upload");
    assert_eq!(a.status, 200, "{}", a.body);
    // Wait for the first policy so the policy routes have something to serve.
    let deadline = Instant::now() + Duration::from_secs(120);
    while api.get(&format!("/api/runs/{run}")).await.body["policy_version"].is_null() {
        assert!(
            Instant::now() < deadline,
            "no policy was published within 120 s"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    Fixture {
        api,
        tokens: vec![agent.clone(), other.clone()],
        run,
        agent,
        other,
        episode: ep["id"].as_str().unwrap().into(),
    }
}

impl Fixture {
    fn token(&self, identity: usize) -> Option<String> {
        match identity {
            0 => None,
            1 => Some(String::new()),
            2 => Some(format!("qbatch_agent_{}", "0".repeat(64))),
            3 => Some(ADMIN.into()),
            4 => Some(self.agent.clone()),
            5 => Some(self.other.clone()),
            _ => unreachable!("six identities"),
        }
    }

    fn path(&self, template: &str) -> String {
        let path = template
            .replace("{id}", &self.run)
            .replace("{episode_id}", &self.episode)
            .replace("{version}", "1");
        if template.ends_with("/assignment") {
            path + "?agent=matrix&episode=0"
        } else {
            path
        }
    }

    async fn status(
        &mut self,
        method: &str,
        template: &str,
        identity: usize,
        rng: &mut impl Rng,
    ) -> u16 {
        let token = self.token(identity);
        let path = self.path(template);
        if template.ends_with("/ws") {
            return match WsClient::connect(self.api.addr, &self.run, token.as_deref(), &[]).await {
                Ok(c) => {
                    c.close().await;
                    101
                }
                Err(WsRefusal::Status(s)) => s,
                Err(WsRefusal::Transport(e)) => panic!("WebSocket upgrade: {e}"),
            };
        }
        if template == "/api/events" {
            let mut req = self.api.http.get(format!("{}{path}", self.api.base));
            if let Some(t) = &token {
                req = req.header("Authorization", format!("Bearer {t}"));
            }
            return req.send().await.expect("GET /api/events").status().as_u16();
        }
        let body = match (method, template) {
            // An empty import: nothing to store, so every identity meets the same run.
            ("post", "/api/runs/{id}/import") => Some((Vec::new(), "application/x-ndjson")),
            (_, _) => Self::json_body(method, template, rng)
                .map(|b| (b.to_string().into_bytes(), "application/json")),
        };
        let a = self
            .api
            .send(&method.to_uppercase(), &path, token.as_deref(), body)
            .await
            .unwrap_or_else(|e| panic!("{method} {path}: {e}"));
        self.seen(template, &a.body);
        if a.status >= 400 {
            a.assert_envelope(
                &format!("{method} {template} as {}", IDENTITIES[identity]),
                None,
            );
        }
        a.status
    }

    /// The JSON body a route is sent, if any.
    fn json_body(method: &str, template: &str, rng: &mut impl Rng) -> Option<serde_json::Value> {
        match (method, template) {
            ("post", "/api/runs") => Some(json!({"task": "rotate", "episodes_per_phase": 10_000})),
            ("post", "/api/runs/{id}/episodes") => {
                Some(json!({"episodes": [support::episode(rng, 3)]}))
            }
            ("post", "/api/runs/{id}/deployment/pin") => Some(json!({"version": 1})),
            ("post", _) => Some(json!({})),
            _ => None,
        }
    }

    /// Keeps the tokens an answer issues.
    fn seen(&mut self, template: &str, body: &serde_json::Value) {
        for key in ["agent_token"] {
            if let Some(t) = body[key].as_str() {
                self.tokens.push(t.to_string());
                if template == "/api/runs/{id}/token" {
                    self.agent = t.to_string();
                }
            }
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_route_answers_every_identity_as_expected_and_no_token_leaks() {
    let seed = support::seed("auth matrix");
    let mut rng = support::rng(seed);
    let mut server = Server::start(ServerOptions::default());
    let mut f = fixture(&server, &mut rng).await;
    let doc = f.api.get("/api/openapi.json").await;
    assert_eq!(doc.status, 200);
    let paths = doc.body["paths"]
        .as_object()
        .expect("an OpenAPI paths object");
    let mut routes: Vec<(String, String)> = Vec::new();
    for (path, item) in paths {
        for method in ["get", "post", "put", "patch", "delete"] {
            if item.get(method).is_some() {
                routes.push((method.into(), path.clone()));
            }
        }
    }
    let unknown: Vec<&(String, String)> = routes
        .iter()
        .filter(|(m, p)| expected(m, p).is_none())
        .collect();
    assert!(
        unknown.is_empty(),
        "routes in the OpenAPI document without expectations: {unknown:?}"
    );
    // Rotating the token changes "this run's agent": do it last, with the admin last.
    routes.sort_by_key(|(m, p)| (p.ends_with("/token"), m.clone(), p.clone()));
    let mut cells = 0;
    let mut failures = Vec::new();
    for (method, path) in &routes {
        let want = expected(method, path).expect("checked above");
        let order: Vec<usize> = if path.ends_with("/token") {
            vec![0, 1, 2, 4, 5, 3]
        } else {
            (0..6).collect()
        };
        for i in order {
            let got = f.status(method, path, i, &mut rng).await;
            cells += 1;
            if got != want[i] {
                failures.push(format!(
                    "{} {path} as {}: {got}, expected {}",
                    method.to_uppercase(),
                    IDENTITIES[i],
                    want[i]
                ));
            }
        }
    }
    assert!(
        failures.is_empty(),
        "auth matrix mismatches:\n{}",
        failures.join("\n")
    );
    // The rotated token works, the old one does not.
    let old = f.tokens[0].clone();
    let a = f
        .api
        .upload(&f.run, &old, &[support::episode(&mut rng, 2)])
        .await
        .expect("upload");
    assert_eq!(a.status, 401, "the revoked token is refused: {}", a.body);
    let a = f
        .api
        .upload(&f.run, &f.agent, &[support::episode(&mut rng, 2)])
        .await
        .expect("upload");
    assert_eq!(a.status, 200, "the new token works: {}", a.body);
    println!(
        "auth matrix: {} routes x 6 identities = {cells} cells as expected",
        routes.len()
    );

    // No token in the database files or the logs.
    server.stop();
    let mut tokens = f.tokens.clone();
    tokens.push(ADMIN.into());
    let mut haystacks: Vec<(String, Vec<u8>)> = vec![("logs".into(), server.logs().into_bytes())];
    for entry in std::fs::read_dir(server.dir.path()).expect("the server's directory") {
        let p = entry.expect("an entry").path();
        if p.file_name()
            .is_some_and(|n| n.to_string_lossy().starts_with("server.sqlite"))
        {
            haystacks.push((
                p.display().to_string(),
                std::fs::read(&p).expect("a database file"),
            ));
        }
    }
    for t in &tokens {
        let secret = t.rsplit('_').next().unwrap_or(t);
        for (name, bytes) in &haystacks {
            assert!(
                !contains(bytes, t.as_bytes()) && !contains(bytes, secret.as_bytes()),
                "an issued token appears in {name}"
            );
        }
    }
    println!(
        "token leak check: {} tokens, {} files (database and logs): none found",
        tokens.len(),
        haystacks.len()
    );
}

fn contains(hay: &[u8], needle: &[u8]) -> bool {
    needle.len() <= hay.len() && hay.windows(needle.len()).any(|w| w == needle)
}
