//! `qbatch-load`: the open-loop load generator against a running server on this machine.
//!
//!     qbatch-load --server http://127.0.0.1:8080 --admin-token T upload --clients 64 --episodes-per-request 10 --seconds 10
//!     qbatch-load --server http://127.0.0.1:8080 --run ID --token AGENT stream --agents 200 --steps-per-second 30 --seconds 60
//!
//! Only loopback addresses are accepted. Prints one JSON object: throughput, acknowledgement
//! latency percentiles from the intended send times, and errors by cause.

use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, Subcommand};
use qbatch_bench::load::http::{self, UploadLoad};
use qbatch_bench::load::ws::{self, StreamLoad};
use qbatch_bench::load::{EpisodeBank, RunAccess, Shape, Target};
use serde_json::json;

/// Open-loop HTTP upload and WebSocket streaming load against a qbatch server (loopback only).
#[derive(Debug, Parser)]
#[command(name = "qbatch-load", version, about)]
struct Cli {
    /// The server, `http://127.0.0.1:PORT` (loopback addresses only).
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    server: String,
    /// The run to load (with `--token`), one that decides every cycle like the synthetic episodes
    /// (`decision_cycles` 1); without it such a dribble run is created with `--admin-token`.
    #[arg(long, requires = "token")]
    run: Option<String>,
    /// The run's agent token.
    #[arg(long, env = "QBATCH_AGENT_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// The admin token, to create a run.
    #[arg(long, env = "QBATCH_ADMIN_TOKEN", hide_env_values = true)]
    admin_token: Option<String>,
    /// Worker threads of the generator.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// The workload.
    #[command(subcommand)]
    workload: Workload,
}

#[derive(Debug, Subcommand)]
enum Workload {
    /// Whole-episode uploads (100 steps, 5-dim states) from concurrent clients.
    Upload {
        /// Concurrent clients (one connection each).
        #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u32).range(1..=4096))]
        clients: u32,
        /// Episodes per request.
        #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(1..=256))]
        episodes_per_request: u32,
        /// Requests per second over all clients; default: back to back.
        #[arg(long)]
        rate: Option<f64>,
        /// Seconds of load.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Most requests.
        #[arg(long, default_value_t = 1_000_000)]
        max_requests: u64,
    },
    /// Step streaming over the WebSocket, every step acknowledged.
    Stream {
        /// Agents (one WebSocket each).
        #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u32).range(1..=5000))]
        agents: u32,
        /// Steps per second per agent.
        #[arg(long, default_value_t = 30.0)]
        steps_per_second: f64,
        /// Seconds of load.
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
        /// Seconds to wait for outstanding acknowledgements.
        #[arg(long, default_value_t = 10.0)]
        ack_timeout: f64,
    },
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let target = Target::parse(&cli.server)?;
    let runtime = qbatch_bench::harness::client_runtime(cli.threads)?;
    let figure = runtime.block_on(async {
        let access = match (&cli.run, &cli.token, &cli.admin_token) {
            (Some(run), Some(token), _) => RunAccess {
                run_id: run.clone(),
                agent_token: token.clone(),
            },
            (None, _, Some(admin)) => target.create_run(admin, "dribble", json!({})).await?,
            _ => anyhow::bail!("give --run and --token, or --admin-token to create a run"),
        };
        let bank = Arc::new(EpisodeBank::new(Shape::DRIBBLE, 64, 1));
        let seconds_ok = |s: f64| {
            anyhow::ensure!(
                s > 0.0 && s <= 3600.0,
                "--seconds must be in (0, 3600], got {s}"
            );
            Ok(Duration::from_secs_f64(s))
        };
        let mut figure = match cli.workload {
            Workload::Upload {
                clients,
                episodes_per_request,
                rate,
                seconds,
                max_requests,
            } => {
                let load = UploadLoad {
                    clients: clients as usize,
                    episodes_per_request: episodes_per_request as usize,
                    rate,
                    duration: seconds_ok(seconds)?,
                    max_requests,
                };
                let (tally, s) = http::run(&target, &access, bank, &load).await?;
                let mut f = tally.to_json(s);
                f["bench"] = json!("load_upload");
                f["clients"] = json!(clients);
                f["episodes_per_request"] = json!(episodes_per_request);
                f["offered_requests_per_s"] = json!(rate);
                f
            }
            Workload::Stream {
                agents,
                steps_per_second,
                seconds,
                ack_timeout,
            } => {
                anyhow::ensure!(
                    ack_timeout > 0.0 && ack_timeout <= 600.0,
                    "--ack-timeout must be in (0, 600], got {ack_timeout}"
                );
                let load = StreamLoad {
                    agents: agents as usize,
                    steps_per_second,
                    duration: seconds_ok(seconds)?,
                    ack_timeout: Duration::from_secs_f64(ack_timeout),
                    stop: None,
                };
                let (tally, s) = ws::run(&target, &access, bank, &load).await?;
                let mut f = tally.to_json(s);
                f["bench"] = json!("load_stream");
                f["agents"] = json!(agents);
                f["steps_per_second_per_agent"] = json!(steps_per_second);
                f["offered_steps_per_s"] = json!(steps_per_second * f64::from(agents));
                f
            }
        };
        figure["run_id"] = json!(access.run_id);
        Ok::<_, anyhow::Error>(figure)
    });
    let figure = figure.context("the load run")?;
    println!("{figure}");
    Ok(())
}
