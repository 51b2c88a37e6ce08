//! Resident memory of the server process with a million stored transitions and a learning phase
//! running, and of a robot agent (`robot-agent run`) talking to it, from `/proc/<pid>/status`
//! (VmRSS now, VmHWM the peak).

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Args;
use serde_json::{Value, json};

use crate::harness::{ADMIN_TOKEN, ChildServer, client_runtime, sibling_binary};
use crate::load::http::{self, UploadLoad};
use crate::load::{EpisodeBank, Shape};

/// Options of `qbatch-bench memory`.
#[derive(Debug, Clone, Args)]
pub struct MemoryArgs {
    /// Stored transitions (episodes of 100 steps) before the phase.
    #[arg(long, default_value_t = 1_000_000)]
    pub transitions: u64,
    /// Policy-evaluation loops of the phase (memory depends on the data, not on the loop count).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=100))]
    pub loops: u32,
    /// RProp epochs per loop.
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u32).range(1..=10_000))]
    pub epochs: u32,
    /// Threads of each fit.
    #[arg(long, default_value_t = 1)]
    pub fit_threads: u32,
    /// Longest wait for the phase to finish, in seconds.
    #[arg(long, default_value_t = 900.0)]
    pub phase_timeout: f64,
    /// Seconds the robot agent runs (0 skips the agent).
    #[arg(long, default_value_t = 20.0)]
    pub agent_seconds: f64,
    /// The server binary (default: `qbatch-server` next to this program).
    #[arg(long)]
    pub server_bin: Option<PathBuf>,
    /// The agent binary (default: `robot-agent` next to this program).
    #[arg(long)]
    pub agent_bin: Option<PathBuf>,
}

/// Resident set figures of a process, in MiB.
#[derive(Debug, Clone, Copy, Default)]
pub struct Resident {
    /// VmRSS.
    pub rss_mib: f64,
    /// VmHWM: the peak resident set so far.
    pub hwm_mib: f64,
}

/// Reads VmRSS and VmHWM of a process from `/proc/<pid>/status`.
pub fn resident(pid: u32) -> anyhow::Result<Resident> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status"))
        .with_context(|| format!("reading /proc/{pid}/status"))?;
    let field = |name: &str| -> anyhow::Result<f64> {
        let line = status
            .lines()
            .find(|l| l.starts_with(name))
            .with_context(|| format!("no {name} in /proc/{pid}/status"))?;
        let kib: f64 = line
            .split_whitespace()
            .nth(1)
            .and_then(|v| v.parse().ok())
            .with_context(|| format!("unreadable {line:?}"))?;
        Ok(kib / 1024.0)
    };
    Ok(Resident {
        rss_mib: field("VmRSS:")?,
        hwm_mib: field("VmHWM:")?,
    })
}

/// Runs the server figure, then the agent figure.
pub fn run(args: &MemoryArgs) -> anyhow::Result<Vec<Value>> {
    anyhow::ensure!(
        (100..=20_000_000).contains(&args.transitions),
        "--transitions must be in [100, 20000000], got {}",
        args.transitions
    );
    let server_bin = match &args.server_bin {
        Some(p) => p.clone(),
        None => sibling_binary("qbatch-server")?,
    };
    let fit_threads = args.fit_threads.to_string();
    let server = ChildServer::start(
        &server_bin,
        &["--fit-threads", &fit_threads, "--rate-limit", "1000000"],
    )?;
    let target = server.target().clone();
    let client = client_runtime(2)?;
    let shape = Shape::DRIBBLE;
    let episodes = args.transitions.div_ceil(shape.steps as u64);
    let started = resident(server.pid())?;
    // The phase becomes due when the last episode is stored.
    let phase_episodes = episodes.min(10_000);
    let access = client.block_on(target.create_run(
        ADMIN_TOKEN,
        "dribble",
        json!({"episodes_per_phase": phase_episodes, "loops": args.loops, "epochs": args.epochs}),
    ))?;
    let bank = Arc::new(EpisodeBank::new(shape, 64, 3));
    let per_request = 50u64;
    let load = UploadLoad {
        clients: 4,
        episodes_per_request: per_request as usize,
        rate: None,
        duration: Duration::from_secs(1800),
        max_requests: episodes / per_request,
    };
    anyhow::ensure!(
        episodes.is_multiple_of(per_request * 4),
        "--transitions must be a multiple of {} (4 clients x 50 episodes x 100 steps)",
        per_request * 4 * shape.steps as u64
    );
    let began = Instant::now();
    let (tally, _) = client.block_on(http::run(&target, &access, bank, &load))?;
    anyhow::ensure!(
        tally.error_count() == 0,
        "uploads failed: {:?}",
        tally.errors
    );
    let upload_s = began.elapsed().as_secs_f64();
    let (stored_episodes, stored) = client.block_on(target.run_counts(&access.run_id))?;
    let after_upload = resident(server.pid())?;

    // Sample while the phase runs, until the iteration is recorded.
    let deadline = Instant::now() + Duration::from_secs_f64(args.phase_timeout);
    let mut peak_rss: f64 = after_upload.rss_mib;
    let mut samples = 0u64;
    let phase_began = Instant::now();
    loop {
        let r = resident(server.pid())?;
        peak_rss = peak_rss.max(r.rss_mib);
        samples += 1;
        if samples.is_multiple_of(10) && iterations(&client, &target, &access.run_id)? >= 1 {
            break;
        }
        if Instant::now() > deadline {
            bail!("the phase did not finish within {} s", args.phase_timeout);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let phase_s = phase_began.elapsed().as_secs_f64();
    let end = resident(server.pid())?;
    let mut figures = vec![json!({
        "bench": "memory_server",
        "stored_episodes": stored_episodes,
        "stored_transitions": stored,
        "loops": args.loops,
        "epochs": args.epochs,
        "fit_threads": args.fit_threads,
        "upload_s": upload_s,
        "phase_s_approx": phase_s,
        "rss_mib_at_start": started.rss_mib,
        "rss_mib_after_upload": after_upload.rss_mib,
        "rss_mib_peak_sampled": peak_rss,
        "rss_mib_after_phase": end.rss_mib,
        "hwm_mib": end.hwm_mib,
        "samples": samples,
    })];
    if args.agent_seconds > 0.0 {
        figures.push(agent(args, &client, &target, &access)?);
    }
    drop(server);
    Ok(figures)
}

/// The run's recorded training iterations, from its summary.
pub fn iterations(
    client: &tokio::runtime::Runtime,
    target: &crate::load::Target,
    run_id: &str,
) -> anyhow::Result<u64> {
    let url = format!("{}/api/runs/{run_id}", target.base_url());
    let v: Value = client.block_on(async { reqwest::get(url).await?.json().await })?;
    Ok(v["iterations"].as_u64().unwrap_or(0))
}

/// `robot-agent run` in real time against the server, sampled until it exits.
fn agent(
    args: &MemoryArgs,
    _client: &tokio::runtime::Runtime,
    target: &crate::load::Target,
    access: &crate::load::RunAccess,
) -> anyhow::Result<Value> {
    let agent_bin = match &args.agent_bin {
        Some(p) => p.clone(),
        None => sibling_binary("robot-agent")?,
    };
    let dir = tempfile::tempdir().context("the agent's data directory")?;
    let mut child = Command::new(&agent_bin)
        .arg("run")
        .args(["--server", &target.base_url(), "--run", &access.run_id])
        .args([
            "--token",
            &access.agent_token,
            "--task",
            "dribble",
            "--realtime",
        ])
        .arg("--data-dir")
        .arg(dir.path())
        .args([
            "--duration",
            &args.agent_seconds.to_string(),
            "--name",
            "memory-probe",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .with_context(|| format!("starting {}", agent_bin.display()))?;
    let pid = child.id();
    let deadline = Instant::now() + Duration::from_secs_f64(args.agent_seconds + 60.0);
    let mut last = Resident::default();
    let mut peak_rss: f64 = 0.0;
    let status = loop {
        if let Some(status) = child.try_wait()? {
            break status;
        }
        if let Ok(r) = resident(pid) {
            peak_rss = peak_rss.max(r.rss_mib);
            last = r;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            bail!(
                "the agent did not stop within {} s",
                args.agent_seconds + 60.0
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    anyhow::ensure!(status.success(), "the agent failed: {status}");
    Ok(json!({
        "bench": "memory_agent",
        "seconds": args.agent_seconds,
        "mode": "realtime, dribble, HTTP/WebSocket to the server",
        "rss_mib_last_sample": last.rss_mib,
        "rss_mib_peak_sampled": peak_rss,
        "hwm_mib": last.hwm_mib,
    }))
}
