//! The phase workload: one learning phase (K loops of targets + E-epoch fit) end to end, as the
//! trainer runs it.
//!
//! `--source memory` runs the phase on episodes held in memory. `--source sqlite` first writes
//! the episodes into a temporary database through the server's own store (its migrations and
//! `server::db` functions, WAL with `synchronous=FULL`), untimed, and then times the trainer's
//! path: read the run's episodes with `server::db::episodes::load_recorded`, fold them with
//! `server::trainer::fold`, build a `FittedQ` and run the phase. The load is reported beside
//! the phase.

use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use clap::{Args, ValueEnum};
use qbatch_core::presets::Regime;
use qbatch_core::wire::RunId;
use qbatch_core::{Episode, FitOptions, FittedQ, QFunction, TaskSpec};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};
use server::db::{self, Store, episodes, runs};
use server::domain::NewEpisode;
use sqlx::Connection;

use crate::data;
use crate::stats::{Summary, process_cpu_seconds};

/// Options of `qbatch-bench phase`.
#[derive(Debug, Args)]
pub struct PhaseArgs {
    /// Stored transitions.
    #[arg(long, default_value_t = 20_000, value_parser = clap::value_parser!(u32).range(1..=10_000_000))]
    pub transitions: u32,
    /// Episodes the transitions are spread over.
    #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    pub episodes: u32,
    /// Policy-evaluation loops K.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(1..=1000))]
    pub loops: u32,
    /// RProp epochs E per loop.
    #[arg(long, default_value_t = 300, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    pub epochs: u32,
    /// Threads of the batched passes.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=256))]
    pub threads: u32,
    /// Timed phases.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..=1000))]
    pub repeats: u32,
    /// Where the episodes come from.
    #[arg(long, value_enum, default_value_t = Source::Memory)]
    pub source: Source,
    /// Seed of the episodes and the networks.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The training regime applied to the workload's spec: `paper` (one network) or
    /// `ensemble` (the default presets' Q-function).
    #[arg(long, default_value = "paper", value_parser = parse_regime)]
    pub preset: Regime,
}

fn parse_regime(name: &str) -> Result<Regime, String> {
    Regime::from_name(name)
        .ok_or_else(|| format!("{name:?} is not a preset: paper, ensemble or nfq2"))
}

/// Where a phase reads its episodes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Source {
    /// Episodes already in memory (no store).
    Memory,
    /// Episodes read from a temporary SQLite store written through the server's `db` module.
    Sqlite,
}

impl Source {
    fn name(self) -> &'static str {
        match self {
            Source::Memory => "memory",
            Source::Sqlite => "sqlite",
        }
    }
}

/// Runs the phase workload; one figure.
pub fn run(args: &PhaseArgs) -> anyhow::Result<Vec<Value>> {
    let mut spec = args.preset.apply(data::spec_with_actions(6)?);
    spec.loops = args.loops;
    spec.epochs = args.epochs;
    spec.validate()?;
    let episodes = data::episodes(
        &spec,
        args.transitions as usize,
        args.episodes as usize,
        args.seed,
    )?;
    let store = match args.source {
        Source::Memory => None,
        Source::Sqlite => Some(SqliteSource::create(&spec, &episodes, args.seed)?),
    };
    let threads = args.threads as usize;
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed + 1);
    let start = FittedQ::new(&spec, FitOptions { threads }).fresh_network(&mut rng);
    let mut samples = Vec::new();
    let mut loads = Vec::new();
    let mut cpu = Vec::new();
    let mut last = None;
    for _ in 0..args.repeats {
        let cpu_began = process_cpu_seconds();
        let began = Instant::now();
        let loaded = match &store {
            None => None,
            Some(source) => {
                let stored = source.load(&spec, episodes.len())?;
                anyhow::ensure!(
                    stored.len() == episodes.len()
                        && stored
                            .iter()
                            .zip(&episodes)
                            .all(|(a, b)| a.len() == b.len()),
                    "the store returned other episodes than were written"
                );
                loads.push(began.elapsed().as_secs_f64());
                Some(stored)
            }
        };
        let phase_episodes = loaded.as_deref().unwrap_or(&episodes);
        let outcome = run_phase(&spec, threads, phase_episodes, &start, &mut rng);
        samples.push(began.elapsed().as_secs_f64());
        if let (Some(a), Some(b)) = (cpu_began, process_cpu_seconds()) {
            cpu.push(b - a);
        }
        anyhow::ensure!(!outcome.diverged, "a fit diverged");
        last = Some(outcome);
    }
    let outcome = last.ok_or_else(|| anyhow::anyhow!("no phase ran"))?;
    let phase_s = Summary::of(&samples).ok_or_else(|| anyhow::anyhow!("no timing samples"))?;
    let loop_s: Vec<f64> = outcome.loops.iter().map(|l| l.seconds).collect();
    Ok(vec![json!({
        "bench": "phase",
        "preset": args.preset.name(),
        "ensemble": spec.network.ensemble,
        "source": args.source.name(),
        "task": spec.name,
        "threads": args.threads,
        "loops": args.loops,
        "epochs": args.epochs,
        "episodes": episodes.len(),
        "transitions": outcome.transitions,
        "patterns": outcome.patterns,
        "phase_s": phase_s.to_json(),
        "load_s": Summary::of(&loads).map(|s| s.to_json()),
        "cpu_s": Summary::of(&cpu).map(|c| c.to_json()),
        "loop_s_last_phase": Summary::of(&loop_s).map(|s| s.to_json()),
        "final_fit_mse": outcome.loops.last().map(|l| l.fit_mse),
    })])
}

/// One phase as the trainer runs it: a new learner for the phase, then its K loops.
fn run_phase(
    spec: &TaskSpec,
    threads: usize,
    episodes: &[Episode],
    start: &QFunction,
    rng: &mut ChaCha8Rng,
) -> qbatch_core::PhaseOutcome {
    let mut learner = FittedQ::new(spec, FitOptions { threads });
    learner.run_phase(episodes, start, rng, &|| false)
}

/// A temporary store holding one run's episodes, with the runtime to read it.
struct SqliteSource {
    runtime: tokio::runtime::Runtime,
    store: Store,
    run_id: RunId,
    /// Keeps the database directory until the figures are taken.
    _dir: tempfile::TempDir,
}

impl SqliteSource {
    /// Creates the database (migrations included) and stores `episodes` under a new run, in
    /// one transaction.
    fn create(spec: &TaskSpec, episodes: &[Episode], seed: u64) -> anyhow::Result<Self> {
        let dir = tempfile::tempdir().context("a temporary directory for the database")?;
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .context("the database runtime")?;
        let run_id = RunId::from(uuid::Uuid::new_v4());
        let store = runtime.block_on(write(
            &dir.path().join("phase.sqlite"),
            spec,
            episodes,
            seed,
            &run_id,
        ))?;
        Ok(Self {
            runtime,
            store,
            run_id,
            _dir: dir,
        })
    }

    /// The run's first `count` episodes, read the way the trainer reads them.
    fn load(&self, spec: &TaskSpec, count: usize) -> anyhow::Result<Vec<Episode>> {
        let recorded = self.runtime.block_on(episodes::load_recorded(
            &self.store.readers,
            &self.run_id,
            count as u64,
        ))?;
        server::trainer::fold(spec, recorded)
    }
}

async fn write(
    path: &Path,
    spec: &TaskSpec,
    stored: &[Episode],
    seed: u64,
    run_id: &RunId,
) -> anyhow::Result<Store> {
    let mut store = db::open(path, None).await?;
    let run = runs::NewRun {
        id: run_id.clone(),
        name: "phase benchmark".into(),
        spec: spec.clone(),
        seed,
        token_digest: [0; 32],
        deployment: Default::default(),
    };
    runs::insert(&mut store.writer.conn, &run).await?;
    let mut tx = store.writer.conn.begin().await?;
    for (index, episode) in stored.iter().enumerate() {
        let mut digest = [0u8; 32];
        digest[..8].copy_from_slice(&(index as u64).to_le_bytes());
        let new = NewEpisode {
            id: uuid::Uuid::new_v4().into(),
            episode: episode.clone(),
            policy_version: None,
            success: None,
            trace: None,
            purpose: Default::default(),
            digest,
        };
        episodes::insert(&mut *tx, run_id, index as u64, &new).await?;
    }
    tx.commit().await?;
    Ok(store)
}
