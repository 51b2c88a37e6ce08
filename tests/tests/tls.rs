//! The server's own TLS (`--tls-cert`, `--tls-key`) with real `robot-agent run` processes over
//! loopback, with throwaway certificates (`qbatch_e2e::TestPki`: a CA and a server
//! certificate for 127.0.0.1 and localhost).
//!
//! - `an_agent_with_the_ca_sends_its_episodes_over_https_and_wss`: the agent trusts the CA
//!   (`--ca-cert`), joins over HTTPS, streams its episodes over WSS, and the server stores
//!   exactly the episodes it recorded; plain HTTP gets no answer from the TLS port.
//! - `an_agent_that_cannot_verify_the_certificate_stops_at_once_naming_the_fix`: without the
//!   CA, and with another CA, the agent exits with an error within seconds, naming the
//!   certificate problem and `--ca-cert`, instead of retrying.
//!
//! - `the_operator_command_line_works_over_https_and_names_an_unverified_certificate`:
//!   `qbatch-server runs list` with `--ca-cert` lists the run; without it, one line names the
//!   certificate problem and `--ca-cert`.
//!
//! Quiet unless `TEST_LOG=1`.

use std::time::Duration;

use qbatch_e2e::{
    ADMIN, AgentProcess, Server, ServerOptions, TestPki, assert_one_line, http_status, operator,
};

/// A server with HTTPS from a fresh CA, and the CA's files.
struct TlsSetup {
    server: Server,
    pki: TestPki,
    /// Where the certificates are (removed on drop).
    _certs: tempfile::TempDir,
}

fn tls_server() -> TlsSetup {
    let certs = tempfile::tempdir().expect("a temporary directory");
    let pki = TestPki::new(certs.path(), "lab");
    let server = Server::start(ServerOptions {
        tls: Some(pki.clone()),
        ..ServerOptions::default()
    });
    TlsSetup {
        server,
        pki,
        _certs: certs,
    }
}

#[tokio::test]
async fn an_agent_with_the_ca_sends_its_episodes_over_https_and_wss() {
    let TlsSetup { server, pki, .. } = &tls_server();
    assert!(
        server.logs().contains("listening on https://127.0.0.1:"),
        "the startup line names https: {}",
        server.logs()
    );
    assert_eq!(
        http_status(server.addr, "/healthz"),
        None,
        "plain HTTP is not answered on the TLS port"
    );
    let api = server.api();
    let (run, token) = api.quiet_run().await;
    let ca = pki.ca.display().to_string();
    let mut agent = AgentProcess::new(
        server.dir.path(),
        "tls-agent",
        &server.base(),
        &run,
        &token,
        &["--episodes", "3", "--transport", "ws", "--ca-cert", &ca],
    );
    agent.start(&[]);
    assert_eq!(
        agent.wait_exit(Duration::from_secs(120)),
        Some(true),
        "the agent did not finish its episodes over TLS; its log:\n{}",
        agent.logs()
    );

    let stats = agent.read_stats();
    assert_eq!(stats["episodes_acknowledged"], 3, "{stats}");
    assert!(
        stats["ws_sessions"].as_u64() >= Some(1),
        "the episodes went over wss: {stats}"
    );
    let mut stored = api.episode_ids(&run).await;
    let mut recorded = agent.recorded_ids();
    stored.sort();
    recorded.sort();
    assert_eq!(
        stored, recorded,
        "the server stores the episodes the agent recorded"
    );
}

#[tokio::test]
async fn an_agent_that_cannot_verify_the_certificate_stops_at_once_naming_the_fix() {
    let TlsSetup { server, .. } = &tls_server();
    let (run, token) = server.api().quiet_run().await;
    let other = TestPki::new(server.dir.path(), "other");
    let other_ca = other.ca.display().to_string();
    let expected = format!(
        "robot-agent: cannot verify the server's TLS certificate for {} (invalid peer certificate: UnknownIssuer): pass --ca-cert FILE with the CA that signed it",
        server.base()
    );
    for (name, extra) in [
        ("no-ca", vec![]),
        ("other-ca", vec!["--ca-cert", other_ca.as_str()]),
    ] {
        let args: Vec<&str> = ["--episodes", "3"].into_iter().chain(extra).collect();
        let mut agent =
            AgentProcess::new(server.dir.path(), name, &server.base(), &run, &token, &args);
        agent.start(&[]);
        assert_eq!(
            agent.wait_exit(Duration::from_secs(20)),
            Some(false),
            "{name}: the agent did not fail within 20 s; its log:\n{}",
            agent.logs()
        );
        let logs = agent.logs();
        assert!(
            logs.lines().any(|l| l == expected),
            "{name}: no line {expected:?} in its log:\n{logs}"
        );
        assert!(
            !logs.contains("retry_in_ms"),
            "{name}: the agent retried a certificate it cannot verify:\n{logs}"
        );
    }
}

#[tokio::test]
async fn the_operator_command_line_works_over_https_and_names_an_unverified_certificate() {
    let TlsSetup { server, pki, .. } = &tls_server();
    let (run, _token) = server.api().quiet_run().await;
    let ca = pki.ca.display().to_string();
    let listed = operator(
        &server.base(),
        Some(ADMIN),
        &["list", "--json", "--ca-cert", &ca],
    )
    .await;
    let stdout = String::from_utf8_lossy(&listed.stdout);
    assert!(
        listed.status.success() && stdout.contains(&run),
        "runs list over https: {listed:?}"
    );
    let refused = operator(&server.base(), Some(ADMIN), &["list"]).await;
    assert_one_line(
        "runs list without the CA",
        refused.status,
        &String::from_utf8_lossy(&refused.stderr),
        &[
            "cannot verify the server's TLS certificate",
            "UnknownIssuer",
            "pass --ca-cert FILE",
        ],
    );
}
