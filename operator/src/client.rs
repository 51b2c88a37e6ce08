//! The server's HTTP API, one method per route the operator uses (`docs/protocol.md`).
//!
//! Every answer is the server's JSON as it came (answers may gain fields; `--json` prints them
//! all). Nothing is retried: creating a run or a token is not idempotent, and an operator at a
//! terminal sees a refusal at once and decides.

use std::path::Path;
use std::time::Duration;

use qbatch_core::wire::ErrorBody;
use qbatch_tls_client::TlsProblem;
use reqwest::{Method, Url};
use serde_json::{Map, Value, json};

use crate::error::{ClientError, hint, innermost};
use crate::run_id::RunId;

/// Who may call a route.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Access {
    /// The admin token is required: without one nothing is sent.
    Admin,
    /// Open reads; the admin token is sent when given (a server with `--private-reads` needs it).
    Read,
}

/// A client of one server.
#[derive(Debug)]
pub struct Client {
    http: reqwest::Client,
    base: Url,
    admin_token: Option<String>,
}

impl Client {
    /// A client of the server at `server` (`http://HOST:PORT`, a path prefix allowed), with
    /// the admin token when one is given (blank counts as none), trusting the CAs of
    /// `ca_cert` (PEM) besides the platform's for `https://`.
    pub fn new(
        server: &str,
        admin_token: Option<String>,
        ca_cert: Option<&Path>,
    ) -> Result<Self, ClientError> {
        let bad = || ClientError::BadServer(server.to_string());
        let mut base = Url::parse(server).map_err(|_| bad())?;
        if !matches!(base.scheme(), "http" | "https") || base.cannot_be_a_base() {
            return Err(bad());
        }
        if !base.path().ends_with('/') {
            let path = format!("{}/", base.path());
            base.set_path(&path);
        }
        let tls = qbatch_tls_client::client_config(ca_cert)
            .map_err(|e| ClientError::CaCert(format!("{e:#}")))?;
        let http = reqwest::Client::builder()
            .use_preconfigured_tls(rustls::ClientConfig::clone(&tls))
            .connect_timeout(Duration::from_secs(5))
            .timeout(Duration::from_secs(30))
            .build()
            .map_err(|e| ClientError::Failed {
                url: server.to_string(),
                cause: innermost(&e),
            })?;
        Ok(Self {
            http,
            base,
            admin_token: admin_token.filter(|t| !t.trim().is_empty()),
        })
    }

    /// `POST /api/runs`: `{"id", "agent_token", "run"}`.
    pub async fn create_run(&self, body: Map<String, Value>) -> Result<Value, ClientError> {
        let body = Value::Object(body);
        self.send(Method::POST, "api/runs", Some(&body), Access::Admin)
            .await
    }

    /// `GET /api/runs`: `{"runs": [...]}`, oldest first.
    pub async fn list_runs(&self) -> Result<Value, ClientError> {
        self.send(Method::GET, "api/runs", None, Access::Read).await
    }

    /// `GET /api/runs/{id}`: the run's summary.
    pub async fn run(&self, run: &RunId) -> Result<Value, ClientError> {
        self.send(Method::GET, &format!("api/runs/{run}"), None, Access::Read)
            .await
    }

    /// `POST /api/runs/{id}/deployment/pin`: the `pin` event.
    pub async fn pin(&self, run: &RunId, version: u64) -> Result<Value, ClientError> {
        let body = json!({ "version": version });
        let path = format!("api/runs/{run}/deployment/pin");
        self.send(Method::POST, &path, Some(&body), Access::Admin)
            .await
    }

    /// `POST /api/runs/{id}/deployment/unpin`: the `unpin` event.
    pub async fn unpin(&self, run: &RunId) -> Result<Value, ClientError> {
        let path = format!("api/runs/{run}/deployment/unpin");
        self.send(Method::POST, &path, None, Access::Admin).await
    }

    /// `POST /api/runs/{id}/deployment/rollback`: the `rollback` event.
    pub async fn rollback(&self, run: &RunId) -> Result<Value, ClientError> {
        let path = format!("api/runs/{run}/deployment/rollback");
        self.send(Method::POST, &path, None, Access::Admin).await
    }

    /// `POST /api/runs/{id}/token`: `{"agent_token"}`, the old token revoked.
    pub async fn rotate_token(&self, run: &RunId) -> Result<Value, ClientError> {
        let path = format!("api/runs/{run}/token");
        self.send(Method::POST, &path, None, Access::Admin).await
    }

    /// Sends one request and returns the JSON of a `2xx` answer, or why there is none.
    async fn send(
        &self,
        method: Method,
        path: &str,
        body: Option<&Value>,
        access: Access,
    ) -> Result<Value, ClientError> {
        if access == Access::Admin && self.admin_token.is_none() {
            return Err(ClientError::NoAdminToken);
        }
        let url = self
            .base
            .join(path)
            .map_err(|_| ClientError::BadServer(self.base.to_string()))?;
        let mut request = self.http.request(method, url.clone());
        if let Some(token) = &self.admin_token {
            request = request.bearer_auth(token);
        }
        if let Some(body) = body {
            request = request.json(body);
        }
        let response = request.send().await.map_err(|e| {
            let cause = innermost(&e);
            if let Some(problem) = TlsProblem::of(&e) {
                ClientError::Tls(problem.explain(self.base.as_str()))
            } else if e.is_connect() {
                ClientError::Unreachable {
                    url: self.base.to_string(),
                    cause,
                }
            } else {
                ClientError::Failed {
                    url: url.to_string(),
                    cause,
                }
            }
        })?;
        let status = response.status().as_u16();
        let bytes = response.bytes().await.map_err(|e| ClientError::Failed {
            url: url.to_string(),
            cause: innermost(&e),
        })?;
        let not_json = |e: serde_json::Error| ClientError::BadAnswer {
            status,
            detail: format!("{e}: {}", excerpt(&bytes)),
        };
        if (200..300).contains(&status) {
            return serde_json::from_slice(&bytes).map_err(not_json);
        }
        let body: ErrorBody = serde_json::from_slice(&bytes).map_err(not_json)?;
        Err(ClientError::Refused {
            status,
            hint: hint(status, self.admin_token.is_some()),
            body,
        })
    }
}

/// The start of a body that is not the expected JSON, for the error message.
fn excerpt(bytes: &[u8]) -> String {
    let text = String::from_utf8_lossy(bytes);
    let text = text.trim();
    match text.char_indices().nth(120) {
        Some((end, _)) => format!("{:?}...", &text[..end]),
        None => format!("{text:?}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_server_url_must_be_http_or_https() {
        for bad in ["127.0.0.1:8080", "ftp://h/", "not a url", "mailto:a@b"] {
            assert!(
                matches!(Client::new(bad, None, None), Err(ClientError::BadServer(_))),
                "{bad}"
            );
        }
    }

    #[test]
    fn routes_join_below_the_servers_path() {
        let c = Client::new("http://h:1/qbatch", Some(" ".into()), None).unwrap();
        assert_eq!(
            c.base.join("api/runs").unwrap().as_str(),
            "http://h:1/qbatch/api/runs"
        );
        assert_eq!(c.admin_token, None, "a blank token counts as none");
        let c = Client::new("http://h:1", None, None).unwrap();
        assert_eq!(
            c.base.join("api/runs").unwrap().as_str(),
            "http://h:1/api/runs"
        );
    }

    #[test]
    fn a_ca_file_that_is_missing_or_holds_no_certificate_is_refused_by_name() {
        let missing = Path::new("/nonexistent/ca.pem");
        let e = Client::new("https://h:1", None, Some(missing)).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("--ca-cert /nonexistent/ca.pem: cannot read"),
            "{e}"
        );
        let file = std::env::temp_dir().join(format!("qbatch-operator-ca-{}", std::process::id()));
        std::fs::write(&file, "not a certificate\n").unwrap();
        let e = Client::new("https://h:1", None, Some(&file)).unwrap_err();
        std::fs::remove_file(&file).unwrap();
        assert!(
            e.to_string().contains("qbatch-operator-ca-")
                && e.to_string().contains("holds no PEM certificate"),
            "{e}"
        );
    }

    #[test]
    fn a_long_body_is_cut_in_the_message() {
        assert_eq!(excerpt(b"  <html>  "), "\"<html>\"");
        let long = "x".repeat(500);
        assert_eq!(
            excerpt(long.as_bytes()),
            format!("{:?}...", "x".repeat(120))
        );
    }
}
