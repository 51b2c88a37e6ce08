//! The server under load: its address (loopback only) and the admin calls that set a run up.

use std::net::{IpAddr, SocketAddr, ToSocketAddrs};

use anyhow::{Context, bail, ensure};
use serde_json::{Value, json};

/// A server on this machine, reached over loopback.
#[derive(Debug, Clone)]
pub struct Target {
    /// The socket address (a loopback address).
    pub addr: SocketAddr,
}

/// Tries of [`Target::create_run`] while the server answers 503.
pub const CREATE_RUN_ATTEMPTS: u32 = 30;

impl Target {
    /// Parses `http://host:port` (or `host:port`) and refuses any address that is not loopback:
    /// the load generator never sends traffic off this machine.
    pub fn parse(url: &str) -> anyhow::Result<Self> {
        let rest = url
            .strip_prefix("http://")
            .unwrap_or(url)
            .trim_end_matches('/');
        ensure!(
            !rest.contains('/') && !url.starts_with("https://"),
            "expected http://host:port without a path, got {url:?}"
        );
        let addrs: Vec<SocketAddr> = rest
            .to_socket_addrs()
            .with_context(|| format!("resolving {rest:?} (give host:port)"))?
            .collect();
        let Some(first) = addrs.first().copied() else {
            bail!("{rest:?} resolves to no address");
        };
        if let Some(bad) = addrs.iter().find(|a| !is_loopback(a.ip())) {
            bail!(
                "refusing {url:?}: {bad} is not a loopback address (only 127.0.0.0/8 and ::1 are allowed)"
            );
        }
        Ok(Self { addr: first })
    }

    /// A target for an address already known to be loopback (an in-process server).
    pub fn loopback(addr: SocketAddr) -> anyhow::Result<Self> {
        ensure!(is_loopback(addr.ip()), "{addr} is not a loopback address");
        Ok(Self { addr })
    }

    /// `http://addr`.
    pub fn base_url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// `ws://addr/api/runs/{run}/ws`.
    pub fn ws_url(&self, run_id: &str) -> String {
        format!("ws://{}/api/runs/{run_id}/ws", self.addr)
    }

    /// Creates a run (admin token) from a built-in task with spec overrides; returns its id and
    /// agent token. The run decides every cycle unless the overrides say otherwise, as the
    /// synthetic episodes do (a random action per cycle). A `503` (the write queue still full
    /// of an earlier load) is retried, at most [`CREATE_RUN_ATTEMPTS`] times in all.
    pub async fn create_run(
        &self,
        admin_token: &str,
        task: &str,
        overrides: Value,
    ) -> anyhow::Result<RunAccess> {
        let mut body = json!({"task": task, "seed": 1, "decision_cycles": 1});
        if let (Some(b), Value::Object(o)) = (body.as_object_mut(), overrides) {
            b.extend(o);
        }
        // A server still draining an earlier load answers 503 with Retry-After: wait and retry,
        // a bounded number of times, as an agent would.
        let client = reqwest::Client::new();
        let mut attempts = 0;
        let text = loop {
            let answer = client
                .post(format!("{}/api/runs", self.base_url()))
                .bearer_auth(admin_token)
                .json(&body)
                .send()
                .await
                .context("POST /api/runs")?;
            let status = answer.status();
            let retry_after = answer
                .headers()
                .get(reqwest::header::RETRY_AFTER)
                .and_then(|v| v.to_str().ok()?.parse::<u64>().ok());
            let text = answer.text().await.context("reading the run answer")?;
            attempts += 1;
            if status.as_u16() == 503 && attempts < CREATE_RUN_ATTEMPTS {
                let wait = retry_after.unwrap_or(1).clamp(1, 5);
                tokio::time::sleep(std::time::Duration::from_secs(wait)).await;
                continue;
            }
            ensure!(status.as_u16() == 201, "creating a run: {status}: {text}");
            break text;
        };
        let v: Value = serde_json::from_str(&text).context("the run answer is not JSON")?;
        let field = |name: &str| {
            v[name]
                .as_str()
                .map(str::to_string)
                .with_context(|| format!("the run answer has no {name}: {text}"))
        };
        Ok(RunAccess {
            run_id: field("id")?,
            agent_token: field("agent_token")?,
        })
    }

    /// The run's stored episode and transition counts, from `GET /api/runs/{id}`.
    pub async fn run_counts(&self, run_id: &str) -> anyhow::Result<(u64, u64)> {
        let v = self.run_summary(run_id).await?;
        let n = |k: &str| v[k].as_u64().with_context(|| format!("no {k} in {v}"));
        Ok((n("episodes")?, n("transitions")?))
    }

    /// The run's summary, `GET /api/runs/{id}`.
    pub async fn run_summary(&self, run_id: &str) -> anyhow::Result<Value> {
        let answer = reqwest::Client::new()
            .get(format!("{}/api/runs/{run_id}", self.base_url()))
            .send()
            .await
            .context("GET /api/runs/{id}")?;
        let status = answer.status();
        ensure!(status.is_success(), "GET /api/runs/{run_id}: {status}");
        answer.json().await.context("the run summary is not JSON")
    }
}

/// What agents need to upload to a run.
#[derive(Debug, Clone)]
pub struct RunAccess {
    /// The run's id.
    pub run_id: String,
    /// Its agent token.
    pub agent_token: String,
}

fn is_loopback(ip: IpAddr) -> bool {
    match ip {
        IpAddr::V4(v4) => v4.is_loopback(),
        IpAddr::V6(v6) => {
            v6.is_loopback() || v6.to_ipv4_mapped().is_some_and(|v4| v4.is_loopback())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loopback_targets_are_accepted() {
        assert_eq!(
            Target::parse("http://127.0.0.1:8080").unwrap().addr,
            "127.0.0.1:8080".parse().unwrap()
        );
        assert!(Target::parse("127.0.0.5:1").is_ok());
        assert!(Target::parse("[::1]:9000").is_ok());
    }

    #[test]
    fn other_addresses_are_refused() {
        let e = Target::parse("http://10.0.0.1:8080").unwrap_err();
        assert!(e.to_string().contains("not a loopback"), "{e}");
        assert!(Target::parse("192.168.1.1:80").is_err());
        assert!(Target::parse("https://127.0.0.1:80").is_err());
        assert!(Target::parse("http://127.0.0.1:80/api").is_err());
        assert!(Target::loopback("8.8.8.8:53".parse().unwrap()).is_err());
    }
}
