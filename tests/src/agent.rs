//! A real `robot-agent run` process for the end-to-end tests.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use serde_json::Value;

use crate::ChildGuard;
use crate::binaries;

/// A real `robot-agent run` process with its own data directory, restartable on the same
/// outbox. Its logs go to `<dir>/agent-<n>.log`, one per start.
pub struct AgentProcess {
    /// The agent's data directory (outbox, `recorded.log`).
    pub data_dir: PathBuf,
    /// Where `--stats` writes.
    pub stats: PathBuf,
    args: Vec<String>,
    token: String,
    starts: u32,
    child: Option<ChildGuard>,
}

impl AgentProcess {
    /// An agent of `run` at `base` (not started), living in `dir`, with extra arguments.
    pub fn new(dir: &Path, name: &str, base: &str, run: &str, token: &str, extra: &[&str]) -> Self {
        let data_dir = dir.join(name);
        let stats = dir.join(format!("{name}-stats.json"));
        let mut args: Vec<String> = ["run", "--server", base, "--run", run, "--name", name]
            .iter()
            .map(|s| s.to_string())
            .collect();
        args.push("--data-dir".into());
        args.push(data_dir.display().to_string());
        args.push("--stats".into());
        args.push(stats.display().to_string());
        args.extend(extra.iter().map(|s| s.to_string()));
        Self {
            data_dir,
            stats,
            args,
            token: token.into(),
            starts: 0,
            child: None,
        }
    }

    /// Starts the process (with `more` arguments for this start only).
    pub fn start(&mut self, more: &[&str]) {
        self.starts += 1;
        let log = self
            .data_dir
            .with_file_name(format!("{}-{}.log", self.name(), self.starts));
        let mut cmd = Command::new(binaries().join("robot-agent"));
        cmd.args(&self.args)
            .args(more)
            .env("QBATCH_AGENT_TOKEN", &self.token)
            .env("RUST_LOG", "info");
        self.child = Some(ChildGuard::spawn("robot-agent", &mut cmd, Some(&log)));
    }

    fn name(&self) -> String {
        self.data_dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
    }

    /// Whether the process is running.
    pub fn is_running(&mut self) -> bool {
        self.child.as_mut().is_some_and(ChildGuard::is_running)
    }

    /// Sends SIGTERM (a clean stop request) without waiting.
    pub fn terminate(&self) {
        if let Some(c) = &self.child {
            c.terminate();
        }
    }

    /// SIGKILL, and reap.
    pub fn sigkill(&mut self) {
        if let Some(mut c) = self.child.take() {
            c.kill();
        }
    }

    /// Waits up to `limit` for the process to exit by itself; whether it exited successfully.
    pub fn wait_exit(&mut self, limit: Duration) -> Option<bool> {
        let mut c = self.child.take()?;
        let status = c.wait_timeout(limit);
        if status.is_none() {
            self.child = Some(c);
        }
        status.map(|s| s.success())
    }

    /// SIGTERM, then wait up to `limit` for a clean exit; whether it exited successfully.
    pub fn stop(&mut self, limit: Duration) -> Option<bool> {
        self.terminate();
        self.wait_exit(limit)
    }

    /// Every log the agent wrote so far, concatenated.
    pub fn logs(&self) -> String {
        (1..=self.starts)
            .map(|i| {
                std::fs::read_to_string(
                    self.data_dir
                        .with_file_name(format!("{}-{i}.log", self.name())),
                )
                .unwrap_or_default()
            })
            .collect()
    }

    /// The episode ids of `recorded.log` (appended after each episode reached the outbox).
    pub fn recorded_ids(&self) -> Vec<String> {
        std::fs::read_to_string(self.data_dir.join("recorded.log"))
            .unwrap_or_default()
            .lines()
            .filter(|l| !l.trim().is_empty())
            .map(str::to_string)
            .collect()
    }

    /// The complete episode files in the outbox now: `(episode id, file content)`; also how
    /// many half-written `.tmp-` files there are.
    pub fn outbox_files(&self) -> (Vec<(String, Vec<u8>)>, usize) {
        let mut files = Vec::new();
        let mut partial = 0;
        let Ok(dir) = std::fs::read_dir(self.data_dir.join("outbox")) else {
            return (files, 0);
        };
        for item in dir.flatten() {
            let name = item.file_name().to_string_lossy().into_owned();
            if name.starts_with(".tmp-") {
                partial += 1;
                continue;
            }
            let Some(stem) = name.strip_suffix(".json") else {
                continue;
            };
            let Some((_, id)) = stem.split_once('-') else {
                continue;
            };
            // A file may be deleted (acknowledged) between the listing and the read.
            if let Ok(bytes) = std::fs::read(item.path()) {
                files.push((id.to_string(), bytes));
            }
        }
        (files, partial)
    }

    /// The last statistics the agent wrote (`Null` if none yet).
    pub fn read_stats(&self) -> Value {
        std::fs::read_to_string(&self.stats)
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or(Value::Null)
    }
}
