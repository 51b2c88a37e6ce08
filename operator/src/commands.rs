//! Each `runs` subcommand: its request, and its answer in words.

use qbatch_core::wire::{DeploymentEvent, RunCreated, RunList, RunSummary, Version};
use serde::Deserialize;
use serde::de::DeserializeOwned;
use serde_json::Value;

use crate::args::Command;
use crate::client::Client;
use crate::creation;
use crate::error::ClientError;
use crate::layout::{best, fields, table, version};

/// What a command prints: the server's JSON answer (`--json`) or a summary of it.
#[derive(Debug)]
pub struct Answer {
    /// The server's answer as it came.
    pub json: Value,
    /// The summary for a person.
    pub text: String,
}

/// `POST /api/runs/{id}/token`'s answer.
#[derive(Debug, Deserialize)]
struct TokenRotated {
    agent_token: String,
}

/// Carries out `command` against the server behind `client`.
pub async fn execute(client: &Client, command: &Command) -> anyhow::Result<Answer> {
    let (json, text) = match command {
        Command::Create(create) => {
            let json = client.create_run(creation::body(create)?).await?;
            let created: RunCreated = typed(&json)?;
            let text = format!(
                "run {}\nagent token (shown once): {}",
                created.id, created.agent_token
            );
            (json, text)
        }
        Command::List => {
            let json = client.list_runs().await?;
            let text = runs(&typed(&json)?);
            (json, text)
        }
        Command::Show { run } => {
            let json = client.run(run).await?;
            let text = summary(&typed(&json)?);
            (json, text)
        }
        Command::Pin { run, version } => event(client.pin(run, *version).await?)?,
        Command::Unpin { run } => event(client.unpin(run).await?)?,
        Command::Rollback { run } => event(client.rollback(run).await?)?,
        Command::Token { run } => {
            let json = client.rotate_token(run).await?;
            let rotated: TokenRotated = typed(&json)?;
            let text = format!("agent token (shown once): {}", rotated.agent_token);
            (json, text)
        }
    };
    Ok(Answer { json, text })
}

/// The answer read as the wire type the summary is written from.
fn typed<T: DeserializeOwned>(json: &Value) -> Result<T, ClientError> {
    T::deserialize(json).map_err(|e| ClientError::BadAnswer {
        status: 200,
        detail: e.to_string(),
    })
}

/// An admin control's event, `pin: version 2, champion 1` (as the Python `qbatch` prints it).
fn event(json: Value) -> anyhow::Result<(Value, String)> {
    let e: DeploymentEvent = typed(&json)?;
    let number = |v: Option<Version>| v.map_or_else(|| "none".into(), |v| v.to_string());
    let text = format!(
        "{}: version {}, champion {}",
        e.kind.as_str(),
        number(e.version),
        number(e.champion)
    );
    Ok((json, text))
}

/// Every run, one line each.
fn runs(list: &RunList) -> String {
    if list.runs.is_empty() {
        return "no runs".into();
    }
    let rows: Vec<Vec<String>> = list
        .runs
        .iter()
        .map(|r| {
            vec![
                r.id.to_string(),
                r.name.clone(),
                r.task.clone(),
                r.episodes.to_string(),
                r.iterations.to_string(),
                version(r.policy_version),
                version(r.deployed_version),
                r.trainer.state.clone(),
            ]
        })
        .collect();
    table(
        &[
            "ID",
            "NAME",
            "TASK",
            "EPISODES",
            "ITERATIONS",
            "NEWEST",
            "DEPLOYED",
            "TRAINER",
        ],
        &rows,
    )
}

/// One run, one field per line.
fn summary(r: &RunSummary) -> String {
    let trainer = match &r.trainer.detail {
        Some(detail) => format!("{} ({detail})", r.trainer.state),
        None => r.trainer.state.clone(),
    };
    let mut pairs = vec![
        ("id", r.id.to_string()),
        ("name", r.name.clone()),
        ("task", format!("{} ({})", r.task, r.rule)),
        ("seed", r.seed.to_string()),
        ("created", r.created_at.clone()),
        (
            "episodes",
            format!("{} ({} transitions)", r.episodes, r.transitions),
        ),
        ("iterations", r.iterations.to_string()),
        ("newest", version(r.policy_version)),
        ("best", best(r.best.as_ref())),
        ("deployed", version(r.deployed_version)),
        ("trainer", trainer),
    ];
    if let Some(status) = &r.deployment {
        let d = &status.deployment;
        pairs.extend([
            ("champion", version(d.champion)),
            ("challenger", version(d.challenger)),
            ("pinned", version(d.pinned)),
            ("agents", status.agents.len().to_string()),
        ]);
        if let Some(vs) = &status.champion_vs_baseline {
            pairs.push(("vs quantised baseline", vs.verdict.clone()));
        }
    }
    fields(&pairs)
}
