//! What the binaries log when their output is not a terminal (here: files, as when piped into
//! another program or a log collector): text lines without colour escape codes, and with
//! `--log-format json` one JSON object per line. Each process's stdout and stderr go to the same
//! file, so the agent's closing report (stdout) is in its log too.

use std::time::Duration;

use qbatch_e2e::{AgentProcess, Server, ServerOptions};
use serde_json::Value;

/// The JSON objects of `log`, asserting that every line is one (`plain` lines excepted: the
/// server's own `listening on` line, which is its stdout's report rather than a log event).
fn json_lines(what: &str, log: &str, plain: &[&str]) -> Vec<Value> {
    log.lines()
        .filter(|l| !l.trim().is_empty() && !plain.iter().any(|p| l.starts_with(p)))
        .map(|l| {
            serde_json::from_str(l)
                .unwrap_or_else(|e| panic!("{what}: a line that is not JSON ({e}): {l:?}"))
        })
        .collect()
}

fn assert_no_escape_codes(what: &str, log: &str) {
    assert!(!log.contains('\u{1b}'), "{what}: escape codes in {log:?}");
}

/// An agent of the run that records `episodes` episodes with `args`, then exits.
fn agent_logs(server: &Server, run: &str, token: &str, name: &str, args: &[&str]) -> String {
    let episodes = ["--episodes", "2"];
    let args: Vec<&str> = episodes.iter().chain(args).copied().collect();
    let mut agent = AgentProcess::new(server.dir.path(), name, &server.base(), run, token, &args);
    agent.start(&[]);
    assert_eq!(
        agent.wait_exit(Duration::from_secs(120)),
        Some(true),
        "{name} did not finish its episodes; its log:\n{}",
        agent.logs()
    );
    agent.logs()
}

#[tokio::test]
async fn piped_logs_have_no_escape_codes_and_json_logs_are_one_object_per_line() {
    let server = Server::start(ServerOptions {
        args: vec!["--log-format".into(), "json".into()],
        ..ServerOptions::default()
    });
    let (run, token) = server.api().quiet_run().await;

    let text = agent_logs(&server, &run, &token, "text-agent", &[]);
    assert!(
        text.contains("INFO"),
        "the text agent logged nothing: {text}"
    );
    assert_no_escape_codes("the text agent", &text);

    let json = agent_logs(
        &server,
        &run,
        &token,
        "json-agent",
        &["--log-format", "json"],
    );
    assert_no_escape_codes("the JSON agent", &json);
    // Every line is JSON: the log events on stderr and, last, the agent's report on stdout.
    let (reports, events): (Vec<Value>, Vec<Value>) = json_lines("the JSON agent", &json, &[])
        .into_iter()
        .partition(|line| line.get("episodes_recorded").is_some());
    assert_eq!(reports.len(), 1, "the agent's one report: {json}");
    assert!(!events.is_empty(), "the JSON agent logged nothing");
    for event in &events {
        assert!(event["level"].is_string(), "no level: {event}");
        assert!(event["fields"].is_object(), "no fields: {event}");
    }

    let logs = server.logs();
    assert_no_escape_codes("the server", &logs);
    let events = json_lines("the server", &logs, &["listening on http://"]);
    assert!(
        events
            .iter()
            .any(|e| e["fields"]["message"].as_str().is_some()),
        "the server logged no message: {logs}"
    );
}
