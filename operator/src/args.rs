//! The command line of `qbatch-server runs ...` (clap), embedded by the server binary.

use std::path::PathBuf;

use serde_json::{Map, Value};

use crate::run_id::RunId;
use crate::setting::Setting;

/// Create runs and steer their deployment on a running server, over its HTTP API.
#[derive(Debug, clap::Args)]
pub struct Runs {
    /// The server's URL.
    #[arg(
        long,
        global = true,
        env = "QBATCH_SERVER",
        default_value = "http://127.0.0.1:8080"
    )]
    pub server: String,
    /// The admin token, needed to create and change runs (prefer the environment variable,
    /// which keeps it out of the process list).
    #[arg(
        long,
        global = true,
        env = "QBATCH_ADMIN_TOKEN",
        hide_env_values = true
    )]
    pub admin_token: Option<String>,
    /// A PEM file of CA certificates to trust for an `https://` server, besides the platform's
    /// (a server with its own `--tls-cert`).
    #[arg(long, global = true, env = "QBATCH_CA_CERT", value_name = "FILE")]
    pub ca_cert: Option<PathBuf>,
    /// Print the server's JSON answer, one document on stdout, instead of a summary.
    #[arg(long, global = true)]
    pub json: bool,
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// One operation on the server's runs.
#[derive(Debug, clap::Subcommand)]
pub enum Command {
    /// Create a run (admin); prints its id and its agent token, which is shown only once.
    Create(Create),
    /// Every run, oldest first.
    List,
    /// One run: its counts, versions, trainer and deployment.
    Show {
        /// The run's id.
        run: RunId,
    },
    /// Deploy one published version to every agent and pause promotions (admin).
    Pin {
        /// The run's id.
        run: RunId,
        /// A published version of the run.
        version: u64,
    },
    /// Remove the pin; the champion is deployed again (admin).
    Unpin {
        /// The run's id.
        run: RunId,
    },
    /// Make the previous champion the champion again (admin).
    Rollback {
        /// The run's id.
        run: RunId,
    },
    /// Issue a new agent token; the old one stops working at once (admin).
    Token {
        /// The run's id.
        run: RunId,
    },
}

impl Command {
    /// The subcommand's name, as typed.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Create(_) => "create",
            Self::List => "list",
            Self::Show { .. } => "show",
            Self::Pin { .. } => "pin",
            Self::Unpin { .. } => "unpin",
            Self::Rollback { .. } => "rollback",
            Self::Token { .. } => "token",
        }
    }
}

/// `runs create`: a built-in task with its preset and overrides, or a full spec from a file.
#[derive(Debug, clap::Args)]
pub struct Create {
    /// A built-in task: rotate, dribble or pass.
    #[arg(long, required_unless_present = "spec", conflicts_with = "spec")]
    pub task: Option<String>,
    /// A file holding a full task spec (JSON), instead of --task.
    #[arg(long, value_name = "FILE")]
    pub spec: Option<PathBuf>,
    /// The training regime of the task's preset (with --task; default: ensemble).
    #[arg(long, value_parser = ["ensemble", "paper", "nfq2"], conflicts_with = "spec")]
    pub preset: Option<String>,
    /// The update rule (default: the spec's).
    #[arg(long, value_parser = ["q-batch", "q-learning"])]
    pub rule: Option<String>,
    /// The run's display name (default: the task's name).
    #[arg(long)]
    pub name: Option<String>,
    /// The trainer's RNG seed (default: random, and recorded).
    #[arg(long)]
    pub seed: Option<u64>,
    /// The deployment settings as a JSON object, e.g. '{"baseline_share": 0}'.
    #[arg(long, value_name = "JSON", value_parser = json_object)]
    pub deployment: Option<Map<String, Value>>,
    /// A field of the request, repeatable: VALUE is JSON when it parses, else text; a dotted
    /// KEY sets a field inside an object (`--set loops=5 --set deployment.baseline_share=0`).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub settings: Vec<Setting>,
}

/// A JSON object given as a flag's value.
fn json_object(text: &str) -> Result<Map<String, Value>, String> {
    match serde_json::from_str(text) {
        Ok(Value::Object(object)) => Ok(object),
        Ok(_) => Err("expected a JSON object, {...}".into()),
        Err(e) => Err(format!("not JSON: {e}")),
    }
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    /// `runs` as the top of a command line, as the server binary embeds it.
    #[derive(Debug, Parser)]
    struct Cli {
        #[command(flatten)]
        runs: Runs,
    }

    fn parse(args: &[&str]) -> Result<Runs, clap::Error> {
        Cli::try_parse_from(std::iter::once("runs").chain(args.iter().copied())).map(|c| c.runs)
    }

    #[test]
    fn the_command_line_is_consistent() {
        use clap::CommandFactory;
        Cli::command().debug_assert();
    }

    #[test]
    fn global_flags_may_follow_the_subcommand() {
        let runs = parse(&["show", "abc", "--json", "--server", "http://h:1"]).unwrap();
        assert!(runs.json);
        assert_eq!(runs.server, "http://h:1");
        assert_eq!(runs.command.name(), "show");
    }

    #[test]
    fn create_takes_a_task_or_a_spec_but_not_both() {
        assert!(parse(&["create"]).is_err());
        assert!(parse(&["create", "--task", "rotate", "--spec", "s.json"]).is_err());
        assert!(parse(&["create", "--spec", "s.json", "--preset", "paper"]).is_err());
        let runs = parse(&["create", "--task", "rotate", "--set", "loops=2"]).unwrap();
        let Command::Create(create) = runs.command else {
            panic!("a create command");
        };
        assert_eq!(create.settings, vec!["loops=2".parse().unwrap()]);
    }

    #[test]
    fn a_malformed_setting_or_deployment_is_a_usage_error() {
        for args in [
            &["create", "--task", "rotate", "--set", "loops"][..],
            &["create", "--task", "rotate", "--deployment", "[1]"],
            &["create", "--task", "rotate", "--deployment", "{"],
            &["show", "../etc"],
            &["pin", "abc", "one"],
        ] {
            let e = parse(args).unwrap_err();
            assert_eq!(
                e.kind(),
                clap::error::ErrorKind::ValueValidation,
                "{args:?}"
            );
        }
    }
}
