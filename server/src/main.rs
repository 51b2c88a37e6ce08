//! `qbatch-server`: the training server's command line (serves by default; `runs ...` is the
//! operator's client of a running server, `qbatch_operator`).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use server::{Application, Settings};

/// The qbatch training server: runs, episode ingestion, the background trainer and the
/// dashboard. With no command it serves; `runs` creates and steers runs on a running server.
#[derive(Debug, Parser)]
#[command(version, about, args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    serve: Args,
}

#[derive(Debug, clap::Subcommand)]
enum Command {
    /// Create runs and steer their deployment on a running server, over its HTTP API.
    Runs(qbatch_operator::Runs),
    /// Write a run's stored episodes as NDJSON, as `GET /api/runs/{id}/export` serves them,
    /// from the database itself (no server needed).
    Export(ExportArgs),
    /// Re-run a run's training offline from its record and check that every version it
    /// publishes has the stored content hash; with --rule, --preset or --spec-patch, replay the
    /// same episodes under that alternative and compare the learning curves.
    Replay(ReplayArgs),
}

/// The flags of `replay`.
#[derive(Debug, clap::Args)]
struct ReplayArgs {
    /// The database, as for serving.
    #[arg(long, env = "QBATCH_DB", default_value = "./qbatch.sqlite")]
    db: String,
    /// The run to replay.
    #[arg(long)]
    run: String,
    /// What-if: the update rule (`q-learning`, `q-batch`).
    #[arg(long, value_parser = parse_rule)]
    rule: Option<qbatch_core::UpdateRule>,
    /// What-if: a built-in regime's learner settings (`paper`, `ensemble`).
    #[arg(long, value_parser = parse_regime)]
    preset: Option<qbatch_core::presets::Regime>,
    /// What-if: a spec patch, as JSON or a file holding it (`{"loops": 5}`).
    #[arg(long, value_name = "FILE|JSON")]
    spec_patch: Option<String>,
    /// Write both learning curves here (`original.csv`, `alternative.csv`, `curves.svg`).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Greedy evaluation episodes per version on the simulator (simulated tasks).
    #[arg(long, default_value_t = 50, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    eval_episodes: u32,
    /// The seed of the evaluation's fresh starts.
    #[arg(long, default_value_t = 1)]
    eval_seed: u64,
    /// Kernel threads for iterations recorded without their kernel.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=256))]
    fit_threads: u16,
}

fn parse_rule(name: &str) -> Result<qbatch_core::UpdateRule, String> {
    qbatch_core::UpdateRule::parse(name)
        .ok_or_else(|| format!("unknown rule {name:?}: q-learning or q-batch"))
}

fn parse_regime(name: &str) -> Result<qbatch_core::presets::Regime, String> {
    qbatch_core::presets::Regime::from_name(name)
        .ok_or_else(|| format!("unknown preset {name:?}: paper, ensemble or nfq2"))
}

/// The flags of `export`.
#[derive(Debug, clap::Args)]
struct ExportArgs {
    /// The database, as for serving.
    #[arg(long, env = "QBATCH_DB", default_value = "./qbatch.sqlite")]
    db: String,
    /// The run to export.
    #[arg(long)]
    run: String,
    /// Only episodes with an index above this one (to resume).
    #[arg(long)]
    after: Option<u64>,
    /// Write to this file instead of standard output.
    #[arg(long)]
    out: Option<PathBuf>,
}

/// The flags of serving.
#[derive(Debug, clap::Args)]
struct Args {
    /// The database: an SQLite file (created when missing; `sqlite://FILE` also works) or a
    /// PostgreSQL URL (`postgres://USER@HOST:PORT/DB`), which several instances can share.
    #[arg(long, env = "QBATCH_DB", default_value = "./qbatch.sqlite")]
    db: String,
    /// The address to listen on.
    #[arg(long, env = "QBATCH_BIND", default_value = "127.0.0.1:8080")]
    bind: SocketAddr,
    /// The admin token (creating runs); generated and printed once when absent.
    #[arg(long, env = "QBATCH_ADMIN_TOKEN", hide_env_values = true)]
    admin_token: Option<String>,
    /// Serve the dashboard from this folder instead of the copy built into the binary (for
    /// working on `web/` without rebuilding).
    #[arg(long, env = "QBATCH_WEB_DIR")]
    web_dir: Option<PathBuf>,
    /// Threads each fit may use.
    #[arg(long, env = "QBATCH_FIT_THREADS", default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=256))]
    fit_threads: u16,
    /// Fits that may run at the same time, across runs.
    #[arg(long, env = "QBATCH_MAX_CONCURRENT_FITS", default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=64))]
    max_concurrent_fits: u16,
    /// Require the admin token for reads too (reads are open by default, for a loopback dashboard).
    #[arg(long, env = "QBATCH_PRIVATE_READS")]
    private_reads: bool,
    /// Most bytes in one request body.
    #[arg(long, env = "QBATCH_MAX_BODY_BYTES", default_value_t = server::Limits::default().max_body_bytes)]
    max_body_bytes: usize,
    /// Requests per second allowed per token.
    #[arg(long, env = "QBATCH_RATE_LIMIT", default_value_t = server::Limits::default().requests_per_second)]
    rate_limit: f64,
    /// Requests a token may send in one burst before the rate limit applies.
    #[arg(long, env = "QBATCH_RATE_BURST", default_value_t = server::Limits::default().request_burst)]
    rate_burst: f64,
    /// Write requests that may wait for the writer before new ones get `503`.
    #[arg(long, env = "QBATCH_WRITE_QUEUE", default_value_t = server::Limits::default().write_queue as u32, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    write_queue: u32,
    /// This instance's id among the servers of one PostgreSQL database (default: a new UUID).
    #[arg(long, env = "QBATCH_INSTANCE")]
    instance: Option<String>,
    /// Seconds a trainer lease holds unless renewed: how soon another instance takes over the
    /// runs of one that died.
    #[arg(long, env = "QBATCH_LEASE_SECONDS", default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..=3600))]
    lease_seconds: u64,
    /// Cap the database at this many pages (SQLite max_page_count), e.g. to test a full disk.
    #[arg(long, env = "QBATCH_MAX_DB_PAGES")]
    max_db_pages: Option<u64>,
    /// How log lines are written: `text` (coloured only on a terminal) or `json` (one object
    /// per line).
    #[arg(long, value_enum, env = "QBATCH_LOG_FORMAT", default_value = "text")]
    log_format: qbatch_logs::LogFormat,
    #[command(flatten)]
    tls: server::tls::TlsFlags,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = tokio::runtime::Runtime::new()
        .map_err(anyhow::Error::from)
        .and_then(|runtime| {
            runtime.block_on(async {
                match cli.command {
                    Some(Command::Runs(runs)) => {
                        qbatch_operator::run(runs, &mut std::io::stdout()).await
                    }
                    Some(Command::Export(args)) => export(args).await,
                    Some(Command::Replay(args)) => replay(args).await,
                    None => serve(cli.serve).await,
                }
            })
        });
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => server::cli::fail("qbatch-server", &e),
    }
}

/// Opens the database `db` names (an SQLite file must exist) and checks that it holds `run`.
async fn open_run(
    db: &str,
    run: &str,
) -> anyhow::Result<(server::db::Store, qbatch_core::wire::RunId)> {
    let target = server::db::Target::parse(db);
    if let server::db::Target::Sqlite(path) = &target {
        anyhow::ensure!(
            path.exists(),
            "no database at {}: pass --db with the server's database file",
            path.display()
        );
    }
    let store = server::db::open(target, None).await?;
    let run = qbatch_core::wire::RunId::from(run);
    anyhow::ensure!(
        server::db::runs::get(&store.readers, &run).await?.is_some(),
        "no run {run} in {db}: `qbatch-server runs list` names the runs"
    );
    Ok((store, run))
}

async fn export(args: ExportArgs) -> anyhow::Result<()> {
    use anyhow::Context;
    let (store, run) = open_run(&args.db, &args.run).await?;
    let written = match &args.out {
        Some(path) => {
            let file = std::fs::File::create(path)
                .with_context(|| format!("cannot create {}", path.display()))?;
            let mut out = std::io::BufWriter::new(file);
            server::db::export::write_to(store.readers.clone(), run, args.after, &mut out).await?
        }
        None => {
            let mut out = std::io::BufWriter::new(std::io::stdout().lock());
            server::db::export::write_to(store.readers.clone(), run, args.after, &mut out).await?
        }
    };
    eprintln!(
        "exported {} episodes ({} transitions)",
        written.0, written.1
    );
    Ok(())
}

async fn replay(args: ReplayArgs) -> anyhow::Result<()> {
    use anyhow::Context;
    let patch = args
        .spec_patch
        .as_deref()
        .map(|p| {
            let text = if p.trim_start().starts_with('{') {
                p.to_string()
            } else {
                std::fs::read_to_string(p).with_context(|| format!("reading --spec-patch {p}"))?
            };
            serde_json::from_str::<serde_json::Value>(&text).context("--spec-patch is not JSON")
        })
        .transpose()?;
    let alternative = server::replay::Alternative {
        preset: args.preset,
        patch,
        rule: args.rule,
    };
    anyhow::ensure!(
        args.out.is_none() || !alternative.is_empty(),
        "--out writes a what-if's curves: add --rule, --preset or --spec-patch"
    );
    let (store, run) = open_run(&args.db, &args.run).await?;
    let record = server::replay::TrainingRecord::load(&store.readers, &run).await?;
    let threads = args.fit_threads.into();
    let set = server::replay::EvalSet {
        episodes: args.eval_episodes as usize,
        seed: args.eval_seed,
    };
    // The phases are blocking work, and the store is no longer needed.
    drop(store);
    tokio::task::spawn_blocking(move || {
        let mut out = std::io::stdout().lock();
        if alternative.is_empty() {
            server::replay::verify(&record, threads, &mut out)
        } else {
            let dir = args.out.as_deref();
            server::replay::what_if(&record, &alternative, threads, set, dir, &mut out)
        }
    })
    .await
    .context("the replay panicked")?
}

async fn serve(args: Args) -> anyhow::Result<()> {
    qbatch_logs::init(
        args.log_format,
        qbatch_logs::Stream::Stdout,
        "info,sqlx=warn,tower_http=info",
    );
    let admin_token = match args.admin_token {
        Some(t) if !t.trim().is_empty() => t,
        _ => {
            let t = server::auth::generate("qbatch_admin_");
            // Printed once, to stdout only, so the operator can copy it; never logged.
            println!("admin token (pass --admin-token or QBATCH_ADMIN_TOKEN to keep it): {t}");
            t
        }
    };
    for (flag, value, min) in [
        ("--rate-limit", args.rate_limit, 0.001),
        ("--rate-burst", args.rate_burst, 1.0),
    ] {
        if !(value.is_finite() && value >= min) {
            anyhow::bail!("{flag} must be a finite number of at least {min}, got {value}");
        }
    }
    let mut settings = Settings::for_database(server::db::Target::parse(&args.db));
    settings.bind = args.bind;
    settings.tls = args.tls.files()?;
    settings.admin_token = admin_token;
    settings.web_dir = args.web_dir;
    settings.fit_threads = args.fit_threads.into();
    settings.max_concurrent_fits = args.max_concurrent_fits.into();
    settings.open_reads = !args.private_reads;
    settings.limits.max_body_bytes = args.max_body_bytes;
    settings.limits.requests_per_second = args.rate_limit;
    settings.limits.request_burst = args.rate_burst;
    settings.limits.write_queue = args.write_queue as usize;
    settings.max_db_pages = args.max_db_pages;
    if let Some(instance) = args.instance {
        settings.instance = instance;
    }
    settings.lease_ttl = std::time::Duration::from_secs(args.lease_seconds);
    if server::settings::FAILPOINTS_HONOURED {
        let list = std::env::var("QBATCH_FAILPOINT").unwrap_or_default();
        settings.failpoints =
            server::settings::Failpoints::parse(&list).map_err(anyhow::Error::msg)?;
    }
    let app = Application::build(settings).await?;
    println!("listening on {}", app.base_url());
    app.run_until(server::shutdown_signal()).await
}
