//! The ingestion workload: whole-episode uploads over HTTP into the real server, durable
//! (acknowledged after a `synchronous=FULL` commit), from many concurrent clients, swept over
//! client counts and episodes per request; beside each configuration, in the same run, a raw
//! SQLite insert of the same rows in the same schema at the batch size the server's group commit
//! reached; and a breakdown of the server's per-request work (JSON parsing, validation, digest,
//! blob packing) timed stage by stage on one request body.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use serde_json::{Value, json};

use crate::harness::{ADMIN_TOKEN, LocalServer, ServerOptions, client_runtime};
use crate::load::http::{self, UploadLoad};
use crate::load::{EpisodeBank, Shape, Tally};
use crate::raw_sqlite;
use crate::stats::{Summary, process_cpu_seconds};

/// Options of `qbatch-bench ingest`.
#[derive(Debug, Clone, Args)]
pub struct IngestArgs {
    /// Concurrent clients to sweep (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "16,64,256")]
    pub clients: Vec<usize>,
    /// Episodes per request to sweep (comma-separated; 100 steps each).
    #[arg(long, value_delimiter = ',', default_value = "1,10,50")]
    pub episodes_per_request: Vec<usize>,
    /// Seconds of load per repeat.
    #[arg(long, default_value_t = 5.0)]
    pub seconds: f64,
    /// Repeats of each configuration (the median is reported).
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..=100))]
    pub repeats: u32,
    /// Requests per second over all clients (open loop); default: every client sends back to
    /// back.
    #[arg(long)]
    pub rate: Option<f64>,
    /// Most requests per repeat.
    #[arg(long, default_value_t = 1_000_000)]
    pub max_requests: u64,
    /// Worker threads of the server's runtime.
    #[arg(long, default_value_t = 2)]
    pub server_threads: usize,
    /// Worker threads of the load generator.
    #[arg(long, default_value_t = 2)]
    pub client_threads: usize,
    /// Most episode rows of each raw SQLite insert.
    #[arg(long, default_value_t = 20_000)]
    pub raw_rows: u64,
    /// Rows per commit of the raw SQLite inserts measured beside the sweep (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "1,10,100")]
    pub raw_rows_per_commit: Vec<u64>,
    /// Beside each configuration, a raw insert at the batch size its group commit reached.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub matched_raw: bool,
    /// Timed repetitions of each stage of the breakdown.
    #[arg(long, default_value_t = 200)]
    pub breakdown_repeats: u32,
}

/// Runs the sweep, the raw comparison and the breakdown.
pub fn run(args: &IngestArgs) -> anyhow::Result<Vec<Value>> {
    anyhow::ensure!(
        args.seconds > 0.0 && args.seconds <= 3600.0,
        "--seconds must be in (0, 3600], got {}",
        args.seconds
    );
    anyhow::ensure!(
        args.clients.iter().all(|&c| (1..=4096).contains(&c)),
        "--clients must each be in [1, 4096], got {:?}",
        args.clients
    );
    anyhow::ensure!(
        args.episodes_per_request
            .iter()
            .all(|&e| (1..=256).contains(&e)),
        "--episodes-per-request must each be in [1, 256] (the server's limit), got {:?}",
        args.episodes_per_request
    );
    let shape = Shape::DRIBBLE;
    let bank = Arc::new(EpisodeBank::new(shape, 64, 1));
    let client = client_runtime(args.client_threads)?;
    let mut figures = Vec::new();
    for &episodes_per_request in &args.episodes_per_request {
        for &clients in &args.clients {
            figures.extend(configuration(
                args,
                &client,
                bank.clone(),
                clients,
                episodes_per_request,
            )?);
        }
    }
    for &batch in &args.raw_rows_per_commit {
        figures.push(raw(&client, bank.shape, args.raw_rows, batch)?);
    }
    for &n in &args.episodes_per_request {
        figures.push(breakdown(&bank, n, args.breakdown_repeats)?);
    }
    Ok(figures)
}

/// One configuration on a fresh server: the repeats, then the raw insert at its batch size.
fn configuration(
    args: &IngestArgs,
    client: &tokio::runtime::Runtime,
    bank: Arc<EpisodeBank>,
    clients: usize,
    episodes_per_request: usize,
) -> anyhow::Result<Vec<Value>> {
    let server = LocalServer::start(ServerOptions {
        worker_threads: args.server_threads,
        ..ServerOptions::default()
    })?;
    let target = server.target().clone();
    let access = client.block_on(target.create_run(ADMIN_TOKEN, "dribble", json!({})))?;
    let load = UploadLoad {
        clients,
        episodes_per_request,
        rate: args.rate,
        duration: Duration::from_secs_f64(args.seconds),
        max_requests: args.max_requests,
    };
    let mut rates = Vec::new();
    let mut cpu = Vec::new();
    let mut all = Tally::default();
    let before = server.writer_stats();
    for _ in 0..args.repeats {
        let cpu_before = process_cpu_seconds();
        let (tally, seconds) = client.block_on(http::run(&target, &access, bank.clone(), &load))?;
        if let (Some(a), Some(b)) = (cpu_before, process_cpu_seconds()) {
            cpu.push((b - a) / seconds);
        }
        rates.push(tally.acked_transitions as f64 / seconds);
        all.merge(tally);
    }
    let (episodes, transitions) = client.block_on(target.run_counts(&access.run_id))?;
    anyhow::ensure!(
        transitions == all.acked_transitions,
        "the run stores {transitions} transitions but {} were acknowledged",
        all.acked_transitions
    );
    let stats = server.writer_stats().since(&before);
    server.stop()?;
    let per_commit = stats.episodes as f64 / stats.commits.max(1) as f64;
    let throughput = Summary::of(&rates).context("no repeats")?;
    let mut figure = json!({
        "bench": "ingest",
        "clients": clients,
        "episodes_per_request": episodes_per_request,
        "steps_per_episode": bank.shape.steps,
        "state_dim": bank.shape.state_dim,
        "seconds_per_repeat": args.seconds,
        "offered_requests_per_s": args.rate,
        "transitions_per_s": throughput.to_json(),
        "ack_latency_ms": crate::load::tally::latency_json(&all.latencies_ms),
        "acked_requests": all.acked,
        "stored_episodes": episodes,
        "errors": all.error_count(),
        "errors_by_cause": all.errors,
        "process_cpu_cores": Summary::of(&cpu).map(|c| c.to_json()),
        "commits": stats.commits,
        "episodes_per_commit": per_commit,
    });
    let mut out = vec![];
    if args.matched_raw && episodes > 0 {
        // The same rows, at the batch size the group commit reached, measured right after.
        let batch = per_commit.round().max(1.0) as u64;
        let r = raw(client, bank.shape, episodes.min(args.raw_rows), batch)?;
        let raw_tps = r["transitions_per_s"].as_f64().unwrap_or(f64::NAN);
        figure["raw_sqlite_same_batch_transitions_per_s"] = json!(raw_tps);
        figure["ratio_to_raw_sqlite"] = json!(throughput.median / raw_tps);
        out.push(r);
    }
    out.insert(0, figure);
    Ok(out)
}

/// A raw SQLite insert of up to `rows` episode rows, `batch` per commit.
fn raw(
    client: &tokio::runtime::Runtime,
    shape: Shape,
    rows: u64,
    batch: u64,
) -> anyhow::Result<Value> {
    let dir = tempfile::tempdir().context("a directory for the raw insert")?;
    let raw = client.block_on(raw_sqlite::insert(
        &dir.path().join("raw.sqlite"),
        shape,
        rows,
        batch,
    ))?;
    Ok(json!({
        "bench": "ingest_raw_sqlite",
        "rows": raw.rows,
        "rows_per_commit": raw.rows_per_commit,
        "seconds": raw.seconds,
        "commit_seconds": raw.commit_seconds,
        "commit_share": raw.commit_seconds / raw.seconds.max(1e-9),
        "transitions_per_s": raw.transitions_per_second(shape.steps),
    }))
}

/// Times the server's per-request stages on one body of `n` episodes, single-threaded.
fn breakdown(bank: &EpisodeBank, n: usize, repeats: u32) -> anyhow::Result<Value> {
    use qbatch_core::wire::UploadRequest;
    use server::domain::digest;
    use server::validation::validate_upload;
    let spec = crate::data::dribble_spec();
    let body = bank.upload_body(0, n);
    let bytes = axum::body::Bytes::from(body.clone());
    let transitions = (n * bank.shape.steps) as f64;
    let mut parse = Vec::new();
    let mut validate = Vec::new();
    let mut digests = Vec::new();
    let mut pack = Vec::new();
    for _ in 0..repeats.max(1) {
        let t = Instant::now();
        let request: UploadRequest = server::error::parse_json(&bytes)
            .map_err(|e| anyhow::anyhow!("the body does not parse: {e}"))?;
        parse.push(t.elapsed().as_secs_f64());

        let t = Instant::now();
        let valid = request
            .episodes
            .into_iter()
            .enumerate()
            .map(|(i, e)| validate_upload(&spec, e, &format!("episodes[{i}]")))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| anyhow::anyhow!("the body does not validate: {e}"))?;
        validate.push(t.elapsed().as_secs_f64());

        let t = Instant::now();
        for e in &valid {
            std::hint::black_box(digest(
                &e.episode,
                e.policy_version,
                e.success,
                e.trace.as_deref(),
                e.purpose,
            ));
        }
        digests.push(t.elapsed().as_secs_f64());

        let t = Instant::now();
        for e in &valid {
            std::hint::black_box(server::db::codec::pack_f32(e.episode.states()));
            std::hint::black_box(server::db::codec::pack_u32(e.episode.actions()));
            std::hint::black_box(server::db::codec::pack_f32(e.episode.costs()));
        }
        pack.push(t.elapsed().as_secs_f64());
    }
    let per_transition_us =
        |samples: &[f64]| Summary::of(samples).map(|s| s.median / transitions * 1e6);
    // The validation computes the digest: it is timed with it, and the digest alone beside it
    // (a difference of the two would be noise around the validation's few nanoseconds).
    let stages = [
        ("json_parse", per_transition_us(&parse)),
        ("validate_with_digest", per_transition_us(&validate)),
        ("blob_pack", per_transition_us(&pack)),
    ];
    let total: f64 = stages.iter().filter_map(|(_, v)| *v).sum();
    Ok(json!({
        "bench": "ingest_breakdown",
        "episodes_per_request": n,
        "body_bytes": body.len(),
        "bytes_per_transition": body.len() as f64 / transitions,
        "us_per_transition": stages.iter().map(|(k, v)| (k.to_string(), json!(v))).collect::<serde_json::Map<_, _>>(),
        "us_per_transition_total": total,
        "digest_us_per_transition": per_transition_us(&digests),
        "one_core_ceiling_transitions_per_s": 1e6 / total.max(1e-12),
        "repeats": repeats,
    }))
}
