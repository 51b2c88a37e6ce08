//! The export workload: a run of a million stored transitions exported by the real server
//! (`GET /api/runs/{id}/export`, plain and gzip) on SQLite and on PostgreSQL: transitions and
//! bytes per second at the client, and the server's peak resident set during the export
//! (`VmHWM` after resetting it through `/proc/<pid>/clear_refs` once the run is stored), beside
//! its resident set before.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use qbatch_pgtest::PgCluster;
use serde_json::{Value, json};

use crate::harness::{ADMIN_TOKEN, ChildServer, client_runtime, sibling_binary};
use crate::load::http::{self, UploadLoad};
use crate::load::{EpisodeBank, Shape};
use crate::memory::resident;

/// Options of `qbatch-bench export`.
#[derive(Debug, Clone, Args)]
pub struct ExportArgs {
    /// Stored transitions (episodes of 100 steps), a multiple of 20,000.
    #[arg(long, default_value_t = 1_000_000)]
    pub transitions: u64,
    /// Exports of each kind (plain, gzip) per database; the median is reported beside the range.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..=20))]
    pub repeats: u32,
    /// Databases to measure, comma-separated: `sqlite`, `postgres`.
    #[arg(long, value_delimiter = ',', default_value = "sqlite,postgres")]
    pub databases: Vec<String>,
    /// The server binary (default: `qbatch-server` next to this program).
    #[arg(long)]
    pub server_bin: Option<PathBuf>,
}

/// Runs the export figures, one per database and encoding.
pub fn run(args: &ExportArgs) -> anyhow::Result<Vec<Value>> {
    let shape = Shape::DRIBBLE;
    let per_fill = 4 * 50 * shape.steps as u64;
    anyhow::ensure!(
        args.transitions >= per_fill && args.transitions.is_multiple_of(per_fill),
        "--transitions must be a positive multiple of {per_fill} (4 clients x 50 episodes x 100 steps)"
    );
    let server_bin = match &args.server_bin {
        Some(p) => p.clone(),
        None => sibling_binary("qbatch-server")?,
    };
    let mut cluster = None;
    let mut figures = Vec::new();
    for database in &args.databases {
        let url = match database.as_str() {
            "sqlite" => None,
            "postgres" => {
                let c = match &cluster {
                    Some(c) => c,
                    None => cluster.insert(PgCluster::start().context("a PostgreSQL cluster")?),
                };
                Some(c.fresh_database()?)
            }
            other => {
                anyhow::bail!("--databases: unknown database {other:?}; known: sqlite, postgres")
            }
        };
        let server =
            ChildServer::start_on(&server_bin, url.as_deref(), &["--rate-limit", "1000000"])?;
        figures.extend(measure(args, database, &server, shape)?);
    }
    Ok(figures)
}

/// Fills one run on `server`, then exports it `repeats` times plain and gzip, alternating.
fn measure(
    args: &ExportArgs,
    database: &str,
    server: &ChildServer,
    shape: Shape,
) -> anyhow::Result<Vec<Value>> {
    let client = client_runtime(2)?;
    let target = server.target().clone();
    let episodes = args.transitions / shape.steps as u64;
    // One short phase becomes due with the last episode; the export starts after it, alone.
    let access = client.block_on(target.create_run(
        ADMIN_TOKEN,
        "dribble",
        json!({"episodes_per_phase": episodes.min(10_000), "loops": 1, "epochs": 1}),
    ))?;
    let load = UploadLoad {
        clients: 4,
        episodes_per_request: 50,
        rate: None,
        duration: Duration::from_secs(3600),
        max_requests: episodes / 50,
    };
    let bank = Arc::new(EpisodeBank::new(shape, 64, 3));
    let (tally, _) = client.block_on(http::run(&target, &access, bank, &load))?;
    anyhow::ensure!(
        tally.error_count() == 0,
        "uploads failed: {:?}",
        tally.errors
    );
    let (stored_episodes, stored) = client.block_on(target.run_counts(&access.run_id))?;
    let deadline = Instant::now() + Duration::from_secs(900);
    while crate::memory::iterations(&client, &target, &access.run_id)? == 0 {
        anyhow::ensure!(
            Instant::now() < deadline,
            "the phase did not end within 900 s"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let url = format!("{}/api/runs/{}/export", target.base_url(), access.run_id);
    let mut samples: [Vec<Sample>; 2] = [Vec::new(), Vec::new()];
    for _ in 0..args.repeats {
        for (k, gzip) in [false, true].into_iter().enumerate() {
            let before = resident(server.pid())?;
            std::fs::write(format!("/proc/{}/clear_refs", server.pid()), "5")
                .context("resetting the server's peak resident set (/proc/PID/clear_refs)")?;
            let began = Instant::now();
            let (bytes, lines) = client.block_on(read_export(&url, gzip))?;
            let seconds = began.elapsed().as_secs_f64();
            let peak = resident(server.pid())?;
            if !gzip {
                anyhow::ensure!(
                    lines == stored_episodes,
                    "the export has {lines} lines for {stored_episodes} stored episodes"
                );
            }
            samples[k].push(Sample {
                seconds,
                bytes,
                rss_before_mib: before.rss_mib,
                peak_mib: peak.hwm_mib,
            });
        }
    }
    Ok(["plain", "gzip"]
        .iter()
        .zip(samples)
        .map(|(encoding, s)| {
            let median = |f: fn(&Sample) -> f64| {
                crate::stats::Summary::of(&s.iter().map(f).collect::<Vec<_>>()).map(|m| m.median)
            };
            let max = |f: fn(&Sample) -> f64| s.iter().map(f).fold(f64::MIN, f64::max);
            json!({
                "bench": "export",
                "database": database,
                "encoding": encoding,
                "stored_episodes": stored_episodes,
                "stored_transitions": stored,
                "repeats": s.len(),
                "seconds_median": median(|x| x.seconds),
                "transitions_per_s_median": median(|x| x.seconds).map(|t| stored as f64 / t),
                "body_mib": s[0].bytes as f64 / (1024.0 * 1024.0),
                "mib_per_s_median": median(|x| x.bytes as f64 / (1024.0 * 1024.0) / x.seconds),
                "server_rss_mib_before_median": median(|x| x.rss_before_mib),
                "server_peak_rss_mib_median": median(|x| x.peak_mib),
                "server_peak_rss_mib_max": max(|x| x.peak_mib),
            })
        })
        .collect())
}

/// One export as the client saw it, and the server's resident sets.
struct Sample {
    seconds: f64,
    bytes: u64,
    rss_before_mib: f64,
    peak_mib: f64,
}

/// Reads a whole export, chunk by chunk, keeping none: its body bytes and lines (newlines, of
/// the plain body).
async fn read_export(url: &str, gzip: bool) -> anyhow::Result<(u64, u64)> {
    let mut request = reqwest::Client::new().get(url).bearer_auth(ADMIN_TOKEN);
    if gzip {
        request = request.header("accept-encoding", "gzip");
    }
    let mut answer = request.send().await.context("GET .../export")?;
    anyhow::ensure!(
        answer.status().is_success(),
        "the export answered {}",
        answer.status()
    );
    let (mut bytes, mut lines) = (0u64, 0u64);
    while let Some(chunk) = answer.chunk().await.context("reading the export")? {
        bytes += chunk.len() as u64;
        lines += chunk.iter().filter(|&&b| b == b'\n').count() as u64;
    }
    Ok((bytes, lines))
}
