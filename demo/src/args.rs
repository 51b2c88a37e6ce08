//! The options of `qbatch-demo`.

use std::net::SocketAddr;
use std::path::PathBuf;

/// The training server with one run per built-in task and simulated robot agents for each.
#[derive(Clone, Debug, clap::Parser)]
#[command(name = "qbatch-demo", version, about)]
pub struct DemoArgs {
    /// The SQLite database file (created when missing; earlier runs in it stay).
    #[arg(long, env = "QBATCH_DB", default_value = "./qbatch.sqlite")]
    pub db: PathBuf,
    /// The address the server listens on (port 0: any free port).
    #[arg(long, env = "QBATCH_BIND", default_value = "127.0.0.1:8080")]
    pub bind: SocketAddr,
    /// The tasks to learn, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "rotate,dribble,pass")]
    pub tasks: Vec<String>,
    /// Simulated agents per run.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..=64))]
    pub agents_per_run: u32,
    /// One control cycle per 33 ms tick, as on real robots (default: as fast as the simulator runs).
    #[arg(long)]
    pub realtime: bool,
    /// Stop when every run has done this many training iterations.
    #[arg(long)]
    pub iterations: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long)]
    pub duration: Option<f64>,
    /// Where the agents keep their outboxes (one directory per agent).
    #[arg(long, default_value = "./qbatch-demo-agents")]
    pub agents_dir: PathBuf,
    /// Fits that may run at the same time, across runs.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u16).range(1..=64))]
    pub max_concurrent_fits: u16,
    /// Threads each fit may use.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=256))]
    pub fit_threads: u16,
    /// Training-loop overrides for every run, as `key=value` spec fields (e.g. `epochs=150`).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
}

impl DemoArgs {
    /// Checks what clap cannot.
    pub fn validate(&self) -> anyhow::Result<()> {
        if self.tasks.is_empty() {
            anyhow::bail!("--tasks must name at least one of rotate, dribble, pass");
        }
        for t in &self.tasks {
            if !robot_agent::tasks::TASK_NAMES.contains(&t.as_str()) {
                anyhow::bail!(
                    "--tasks: unknown task {t:?}; known: {:?}",
                    robot_agent::tasks::TASK_NAMES
                );
            }
        }
        if let Some(d) = self.duration
            && !(d.is_finite() && d > 0.0)
        {
            anyhow::bail!("--duration must be a positive number of seconds, got {d}");
        }
        for o in &self.overrides {
            if o.split_once('=').is_none_or(|(k, _)| k.trim().is_empty()) {
                anyhow::bail!("--set takes KEY=VALUE, got {o:?}");
            }
        }
        Ok(())
    }

    /// The overrides as JSON values (numbers and booleans parsed, anything else a string).
    pub fn override_map(&self) -> serde_json::Map<String, serde_json::Value> {
        self.overrides
            .iter()
            .filter_map(|o| o.split_once('='))
            .map(|(k, v)| {
                let value = serde_json::from_str(v.trim())
                    .unwrap_or_else(|_| serde_json::Value::String(v.trim().into()));
                (k.trim().to_string(), value)
            })
            .collect()
    }
}
