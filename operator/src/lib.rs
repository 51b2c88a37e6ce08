//! The operator's command line, `qbatch-server runs ...`: create runs and steer their
//! deployment on a running server, over its HTTP API (`docs/protocol.md`), with the admin token
//! from `QBATCH_ADMIN_TOKEN`. The server binary embeds [`Runs`] as its `runs` subcommand and
//! calls [`run`]; nothing here is part of the server itself. `docs/operator-cli.md` shows the
//! commands.
//!
//! Each command prints a short summary, or with `--json` the server's JSON answer (one
//! document on stdout). A failure is one error whose words name the fix: the server's refusal
//! with its code and message, an unreachable server with its URL, a missing admin token.
//!
//! Layout:
//! - `args`: the subcommands and their flags (clap).
//! - `creation`: the `POST /api/runs` body that `runs create`'s flags describe.
//! - `setting`: `--set KEY=VALUE`, dotted keys for nested fields.
//! - `client`: one method per route; `error`: why a request gave no answer, in words.
//! - `commands`: each subcommand's request and summary; `layout`: tables and `key: value` lines.
//! - `run_id`: [`RunId`], a run's id checked to be one URL path segment.

mod args;
mod client;
mod commands;
mod creation;
mod error;
mod layout;
mod run_id;
mod setting;

use std::io::Write;

pub use args::{Command, Create, Runs};
pub use run_id::RunId;
pub use setting::{Setting, SettingError};

use anyhow::Context;

use client::Client;
use error::ClientError;

/// Runs one `runs` command and writes what it prints to `out`. With `--json`, a refusal's
/// envelope (with its `status`) is written too, so a script always reads one document; the
/// error is returned either way, its context naming the command (`runs create: ...`).
pub async fn run(runs: Runs, out: &mut impl Write) -> anyhow::Result<()> {
    let context = format!("runs {}", runs.command.name());
    let client = Client::new(
        &runs.server,
        runs.admin_token.clone(),
        runs.ca_cert.as_deref(),
    )
    .context(context.clone())?;
    match commands::execute(&client, &runs.command).await {
        Ok(answer) if runs.json => print_json(out, &answer.json),
        Ok(answer) => writeln!(out, "{}", answer.text).map_err(Into::into),
        Err(e) => {
            if let (true, Some(ClientError::Refused { status, body, .. })) =
                (runs.json, e.downcast_ref::<ClientError>())
            {
                let mut envelope = serde_json::to_value(body)?;
                envelope["status"] = (*status).into();
                print_json(out, &envelope)?;
            }
            Err(e.context(context))
        }
    }
}

fn print_json(out: &mut impl Write, json: &serde_json::Value) -> anyhow::Result<()> {
    serde_json::to_writer_pretty(&mut *out, json)?;
    writeln!(out)?;
    Ok(())
}
