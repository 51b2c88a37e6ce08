//! The server's HTTP API as the agent uses it: the run's spec, policy documents, the agent's
//! assignment, and whole-episode uploads (the fallback when the WebSocket is not available).

use std::sync::Arc;
use std::time::Duration;

use reqwest::StatusCode;
use reqwest::header::{AUTHORIZATION, ETAG, IF_NONE_MATCH, RETRY_AFTER};

use qbatch_core::wire::{
    AssignmentAnswer, EpisodeUpload, ErrorBody, RunSummary, UploadRequest, UploadResult,
};

use qbatch_tls_client::TlsProblem;

/// Most bytes of a policy document the agent accepts.
pub const MAX_POLICY_BYTES: usize = 4 * 1024 * 1024;

/// Why a request did not succeed.
#[derive(Debug, thiserror::Error)]
pub enum RequestError {
    /// The server could not be reached or answered with a load or storage error: try again.
    #[error("unavailable: {detail}")]
    Unavailable {
        /// What happened.
        detail: String,
        /// The server's `Retry-After`, if it gave one.
        retry_after: Option<Duration>,
    },
    /// The server refused the request for what it contains; retrying will not help.
    #[error("refused ({status}): {} {}", .envelope.error, .envelope.detail)]
    Refused {
        /// The HTTP status.
        status: u16,
        /// The error envelope.
        envelope: ErrorBody,
    },
    /// The token is not valid for this run: nothing will work until it is fixed.
    #[error("access denied ({status}): {detail}")]
    Denied {
        /// The HTTP status.
        status: u16,
        /// The server's explanation.
        detail: String,
    },
    /// The server's certificate cannot be verified, or it does not speak TLS: retrying will
    /// not help ([`TlsProblem::explain`]).
    #[error("{0}")]
    Tls(String),
}

/// A policy fetch's outcome.
#[derive(Debug)]
pub enum PolicyFetch {
    /// The document is the one named in `If-None-Match`.
    NotModified,
    /// No policy has been published yet.
    NoPolicy,
    /// A document, with its `ETag` (the content hash, unquoted).
    Document {
        /// The body as received.
        bytes: Vec<u8>,
        /// The `ETag`, without quotes.
        etag: Option<String>,
    },
}

/// A client of one run on one server.
#[derive(Clone, Debug)]
pub struct ServerClient {
    http: reqwest::Client,
    tls: Arc<rustls::ClientConfig>,
    base: String,
    run_id: String,
    token: String,
}

async fn classify(response: reqwest::Response) -> RequestError {
    let status = response.status();
    let retry_after = response
        .headers()
        .get(RETRY_AFTER)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok())
        .map(Duration::from_secs);
    let body = response.bytes().await.unwrap_or_default();
    let envelope: ErrorBody = serde_json::from_slice(&body).unwrap_or_else(|_| ErrorBody {
        error: status.as_str().into(),
        detail: String::from_utf8_lossy(&body).chars().take(200).collect(),
        field: None,
    });
    match status {
        StatusCode::UNAUTHORIZED | StatusCode::FORBIDDEN => RequestError::Denied {
            status: status.as_u16(),
            detail: envelope.detail,
        },
        StatusCode::TOO_MANY_REQUESTS
        | StatusCode::SERVICE_UNAVAILABLE
        | StatusCode::INSUFFICIENT_STORAGE
        | StatusCode::REQUEST_TIMEOUT => RequestError::Unavailable {
            detail: format!("{status}: {}", envelope.detail),
            retry_after,
        },
        s if s.is_server_error() => RequestError::Unavailable {
            detail: format!("{status}: {}", envelope.detail),
            retry_after,
        },
        _ => RequestError::Refused {
            status: status.as_u16(),
            envelope,
        },
    }
}

/// An HTTP client whose `https://` connections use `tls` (built once per process, so the
/// WebSocket and HTTP trust the same CAs).
pub fn http_client(tls: &Arc<rustls::ClientConfig>) -> reqwest::Result<reqwest::Client> {
    reqwest::Client::builder()
        .use_preconfigured_tls(rustls::ClientConfig::clone(tls))
        .connect_timeout(Duration::from_secs(5))
        .timeout(Duration::from_secs(30))
        .build()
}

impl ServerClient {
    /// A client for run `run_id` at `base` (e.g. `http://127.0.0.1:8080`) with the run's agent
    /// token, over `tls` for an `https://` base ([`qbatch_tls_client::client_config`]).
    pub fn new(
        base: &str,
        run_id: &str,
        token: &str,
        tls: Arc<rustls::ClientConfig>,
    ) -> anyhow::Result<Self> {
        let base = base.trim_end_matches('/').to_string();
        if !(base.starts_with("http://") || base.starts_with("https://")) {
            anyhow::bail!("--server must be an http:// or https:// URL, got {base:?}");
        }
        Ok(Self {
            http: http_client(&tls)?,
            tls,
            base,
            run_id: run_id.into(),
            token: token.into(),
        })
    }

    /// The TLS configuration of `wss://` connections.
    pub fn tls(&self) -> Arc<rustls::ClientConfig> {
        self.tls.clone()
    }

    /// The server's base URL.
    pub fn base(&self) -> &str {
        &self.base
    }

    /// A request or body that failed: a TLS problem retrying cannot mend, else the server is
    /// unavailable for now.
    fn unreachable(&self, e: reqwest::Error) -> RequestError {
        match TlsProblem::of(&e) {
            Some(problem) => RequestError::Tls(problem.explain(&self.base)),
            None => RequestError::Unavailable {
                detail: e.to_string(),
                retry_after: None,
            },
        }
    }

    /// The run's id.
    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    /// The WebSocket URL of the run.
    pub fn ws_url(&self) -> String {
        let rest = self
            .base
            .strip_prefix("https://")
            .map(|r| format!("wss://{r}"))
            .unwrap_or_else(|| format!("ws://{}", self.base.trim_start_matches("http://")));
        format!("{rest}/api/runs/{}/ws", self.run_id)
    }

    /// The `Authorization` header value.
    pub fn bearer(&self) -> String {
        format!("Bearer {}", self.token)
    }

    /// `GET /api/runs/{id}`: the run and its spec (with the agent token, for private reads).
    pub async fn run_info(&self) -> Result<RunSummary, RequestError> {
        let url = format!("{}/api/runs/{}", self.base, self.run_id);
        let response = self
            .http
            .get(url)
            .header(AUTHORIZATION, self.bearer())
            .send()
            .await
            .map_err(|e| self.unreachable(e))?;
        if !response.status().is_success() {
            return Err(classify(response).await);
        }
        response.json().await.map_err(|e| self.unreachable(e))
    }

    /// `GET /api/runs/{id}/policy` (the newest) or `.../policies/{version}`, conditional on
    /// `if_none_match` (a content hash).
    pub async fn policy(
        &self,
        version: Option<u64>,
        if_none_match: Option<&str>,
    ) -> Result<PolicyFetch, RequestError> {
        let url = match version {
            None => format!("{}/api/runs/{}/policy", self.base, self.run_id),
            Some(v) => format!("{}/api/runs/{}/policies/{v}", self.base, self.run_id),
        };
        // The token is sent on reads too: a server with private reads accepts the run's agent token.
        let mut request = self.http.get(url).header(AUTHORIZATION, self.bearer());
        if let Some(hash) = if_none_match {
            request = request.header(IF_NONE_MATCH, format!("\"{hash}\""));
        }
        let response = request.send().await.map_err(|e| self.unreachable(e))?;
        match response.status() {
            StatusCode::NOT_MODIFIED => Ok(PolicyFetch::NotModified),
            StatusCode::NOT_FOUND => Ok(PolicyFetch::NoPolicy),
            s if s.is_success() => {
                let etag = response
                    .headers()
                    .get(ETAG)
                    .and_then(|v| v.to_str().ok())
                    .map(|v| v.trim_start_matches("W/").trim_matches('"').to_string());
                if response
                    .content_length()
                    .is_some_and(|n| n as usize > MAX_POLICY_BYTES)
                {
                    return Err(RequestError::Refused {
                        status: s.as_u16(),
                        envelope: ErrorBody {
                            error: "policy_too_large".into(),
                            detail: format!("a policy document over {MAX_POLICY_BYTES} bytes"),
                            field: None,
                        },
                    });
                }
                let bytes = response
                    .bytes()
                    .await
                    .map_err(|e| self.unreachable(e))?
                    .to_vec();
                Ok(PolicyFetch::Document { bytes, etag })
            }
            _ => Err(classify(response).await),
        }
    }

    /// `GET /api/runs/{id}/assignment?agent=NAME&baseline=B`: the agent's slot and the run's
    /// deployment, telling the server whether the robot has a baseline controller; `None` when
    /// the server has no such endpoint (`404`, a server without deployments).
    pub async fn assignment(
        &self,
        agent: &str,
        has_baseline: bool,
    ) -> Result<Option<AssignmentAnswer>, RequestError> {
        let url = format!("{}/api/runs/{}/assignment", self.base, self.run_id);
        let baseline = if has_baseline { "true" } else { "false" };
        let response = self
            .http
            .get(url)
            .query(&[("agent", agent), ("baseline", baseline)])
            .header(AUTHORIZATION, self.bearer())
            .send()
            .await
            .map_err(|e| self.unreachable(e))?;
        match response.status() {
            StatusCode::NOT_FOUND => Ok(None),
            s if s.is_success() => response
                .json()
                .await
                .map(Some)
                .map_err(|e| self.unreachable(e)),
            _ => Err(classify(response).await),
        }
    }

    /// `POST /api/runs/{id}/episodes`: answered after the server committed them.
    pub async fn upload(&self, episodes: &[EpisodeUpload]) -> Result<UploadResult, RequestError> {
        let url = format!("{}/api/runs/{}/episodes", self.base, self.run_id);
        let response = self
            .http
            .post(url)
            .header(AUTHORIZATION, self.bearer())
            .json(&UploadRequest {
                episodes: episodes.to_vec(),
            })
            .send()
            .await
            .map_err(|e| self.unreachable(e))?;
        if !response.status().is_success() {
            return Err(classify(response).await);
        }
        response.json().await.map_err(|e| self.unreachable(e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    use tokio::net::TcpListener;

    /// A client of run `r1` at `base` with a test agent token.
    fn client(base: &str) -> ServerClient {
        let tls = qbatch_tls_client::client_config(None).unwrap();
        ServerClient::new(base, "r1", "qbatch_agent_abc", tls).unwrap()
    }

    /// A loopback stub that answers every request `404` and returns the request heads it saw.
    async fn stub(requests: usize) -> (String, tokio::task::JoinHandle<Vec<String>>) {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let base = format!("http://{}", listener.local_addr().unwrap());
        let task = tokio::spawn(async move {
            let mut heads = Vec::new();
            while heads.len() < requests {
                let (mut socket, _) = listener.accept().await.unwrap();
                let mut buf = vec![0u8; 8192];
                let mut head = String::new();
                while !head.contains("\r\n\r\n") {
                    let n = socket.read(&mut buf).await.unwrap();
                    assert!(n > 0, "the request head ends");
                    head.push_str(&String::from_utf8_lossy(&buf[..n]));
                }
                let body = r#"{"error":"not_found","detail":"stub"}"#;
                let answer = format!(
                    "HTTP/1.1 404 Not Found\r\ncontent-type: application/json\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}",
                    body.len()
                );
                socket.write_all(answer.as_bytes()).await.unwrap();
                heads.push(head.to_ascii_lowercase());
            }
            heads
        });
        (base, task)
    }

    #[tokio::test]
    async fn the_assignment_names_the_agent_and_a_404_means_no_deployment() {
        let (base, seen) = stub(1).await;
        let client = client(&base);
        assert!(matches!(
            client.assignment("robot 1&x", false).await,
            Ok(None)
        ));
        let heads = tokio::time::timeout(Duration::from_secs(10), seen)
            .await
            .expect("one request within 10 s")
            .unwrap();
        assert!(
            heads[0].starts_with("get /api/runs/r1/assignment?agent=robot+1%26x&baseline=false "),
            "{}",
            heads[0]
        );
        assert!(heads[0].contains("authorization: bearer qbatch_agent_abc\r\n"));
    }

    #[tokio::test]
    async fn policy_and_run_reads_carry_the_agent_token() {
        let (base, seen) = stub(3).await;
        let client = client(&base);
        assert!(matches!(
            client.policy(None, Some("sha256:00")).await,
            Ok(PolicyFetch::NoPolicy)
        ));
        assert!(matches!(
            client.policy(Some(2), None).await,
            Ok(PolicyFetch::NoPolicy)
        ));
        assert!(client.run_info().await.is_err());
        let heads = tokio::time::timeout(Duration::from_secs(10), seen)
            .await
            .expect("three requests within 10 s")
            .unwrap();
        for (head, path) in heads.iter().zip([
            "/api/runs/r1/policy",
            "/api/runs/r1/policies/2",
            "/api/runs/r1",
        ]) {
            assert!(head.starts_with(&format!("get {path} ")), "{head}");
            assert!(
                head.contains("authorization: bearer qbatch_agent_abc\r\n"),
                "{head}"
            );
        }
    }
}
