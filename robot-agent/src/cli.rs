//! The `robot-agent` command line: `robot-agent run` joins a run on a server. The research
//! bench's commands (learn, eval, sweep, compare-rules, figures, calibrate) are `qbatch-lab`'s.

use clap::{Parser, Subcommand};

/// The qbatch robot agent: runs the policies a server assigns on a robot and sends its episodes.
#[derive(Debug, Parser)]
#[command(name = "robot-agent", version)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Joins a run on a server: runs the policy version (or the baseline) the server assigns
    /// to each episode every control cycle, records episodes durably and sends them (see
    /// `docs/real-robot.md`).
    Run(crate::agent::args::RunArgs),
}

/// Runs the command line.
pub fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Run(args) => crate::agent::run_blocking(args),
    }
}
