//! The demo's lifecycle: server, runs, agents; progress lines; a clean stop.

use std::future::Future;
use std::time::Duration;

use anyhow::Context;
use qbatch_core::wire::Serving;
use robot_agent::agent::RunArgs;
use server::{Application, Settings};
use tokio::task::JoinHandle;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

use crate::admin::{self, CreatedRun, Summary};
use crate::args::DemoArgs;
use crate::deployment_report::{self, Measurement, Report, RunRecord};
use crate::{baseline, learned, propagation};
use robot_agent::agent::stats::StatsReport;

/// How often progress is printed and the stop condition checked.
const PROGRESS_EVERY: Duration = Duration::from_secs(5);
/// How long stopping agents may keep sending their backlog.
const AGENT_DRAIN: f64 = 10.0;

/// Runs the demo until `shutdown` completes or a stop condition holds.
pub async fn run(
    args: DemoArgs,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    args.validate()?;
    let admin_token = server::auth::generate("qbatch_admin_");
    let server = InProcessServer::start(&args, &admin_token).await?;
    let demo = Demo::create_runs(&args, server.base.clone(), &admin_token).await?;
    demo.print_welcome(&admin_token);
    let agents_stop = CancellationToken::new();
    let agents = demo.start_agents(&agents_stop);
    demo.print_agents_line();

    let started = Instant::now();
    let mut evaluator = learned::Evaluator::default();
    let reason = demo
        .watch_progress(&agents, &mut evaluator, started, shutdown)
        .await;
    println!("stopping ({reason}): agents send their backlog, then the server stops");
    agents_stop.cancel();
    let reports = finished_agents(agents).await;
    let minutes = started.elapsed().as_secs_f64() / 60.0;
    let report = demo.final_report(&reports, &mut evaluator, minutes).await;
    write_report_json(&args, &report)?;
    server.stop().await?;
    let recorded: u64 = reports.iter().map(|(_, r)| r.episodes_recorded).sum();
    let pending: u64 = reports.iter().map(|(_, r)| r.outbox_pending).sum();
    println!(
        "stopped: {recorded} episodes recorded by the agents, {pending} left in their outboxes under {}",
        args.agents_dir.display()
    );
    Ok(())
}

/// The training server, running in-process until [`InProcessServer::stop`].
struct InProcessServer {
    base: String,
    stop: CancellationToken,
    task: JoinHandle<anyhow::Result<()>>,
}

impl InProcessServer {
    /// Builds the server on `--db` and `--bind` with this session's admin token and starts it.
    async fn start(args: &DemoArgs, admin_token: &str) -> anyhow::Result<Self> {
        let mut settings = Settings::for_database(&args.db);
        settings.bind = args.bind;
        settings.tls = args.tls.files()?;
        settings.admin_token = admin_token.to_string();
        settings.fit_threads = args.fit_threads.into();
        settings.max_concurrent_fits = args.max_concurrent_fits.into();
        // Its errors name the address or database and say what to do.
        let app = Application::build(settings).await?;
        let base = app.base_url();
        let stop = CancellationToken::new();
        let task = tokio::spawn(app.run_until(stop.clone().cancelled_owned()));
        Ok(Self { base, stop, task })
    }

    /// Stops the server and waits for it.
    async fn stop(self) -> anyhow::Result<()> {
        self.stop.cancel();
        self.task.await.context("the server task")?
    }
}

/// One simulated agent's task, with the run it joined.
struct Agent {
    run: CreatedRun,
    task: JoinHandle<anyhow::Result<StatsReport>>,
}

/// The demo's runs on the server, and how it reaches them.
struct Demo<'a> {
    args: &'a DemoArgs,
    http: reqwest::Client,
    base: String,
    runs: Vec<CreatedRun>,
}

impl<'a> Demo<'a> {
    /// Creates one run per `--tasks` entry on the server at `base`.
    async fn create_runs(
        args: &'a DemoArgs,
        base: String,
        admin_token: &str,
    ) -> anyhow::Result<Self> {
        let http = robot_agent::agent::http::http_client(&qbatch_tls_client::client_config(
            args.ca_cert.as_deref(),
        )?)?;
        let overrides = args.override_map();
        let mut runs = Vec::new();
        for (i, task) in args.tasks.iter().enumerate() {
            let request = admin::RunRequest {
                overrides: &overrides,
                deployment: args.deployment(),
                seed: args.run_seed(i),
            };
            runs.push(admin::create_run(&http, &base, admin_token, *task, &request).await?);
        }
        Ok(Self {
            args,
            http,
            base,
            runs,
        })
    }

    /// Prints where the server and its dashboard are, the admin token, what the robots run
    /// and each run's page.
    fn print_welcome(&self, admin_token: &str) {
        let (args, base) = (self.args, &self.base);
        println!(
            "qbatch demo: server on {base} (database {})",
            args.db.display()
        );
        println!("dashboard: {}", dashboard_url(base, None));
        println!("admin token (this session only): {admin_token}");
        println!(
            "robots run {}{}",
            match args.serving {
                Serving::Champion =>
                    "the measured champion (challengers evaluated before promotion)",
                Serving::Newest => "the newest version (every episode explores)",
            },
            args.seed.map_or(String::new(), |s| format!("; seed {s}"))
        );
        for r in &self.runs {
            println!(
                "run {} ({}): {}",
                r.id,
                r.task,
                dashboard_url(base, Some(&r.id))
            );
        }
    }

    /// Starts `--agents-per-run` agents on every run, each with its own data directory and
    /// seed, all stopping at `stop`.
    fn start_agents(&self, stop: &CancellationToken) -> Vec<Agent> {
        let mut agents = Vec::new();
        for (i, r) in self.runs.iter().enumerate() {
            for k in 1..=self.args.agents_per_run {
                let agent = self.agent_args(r, i, k);
                let (stop, label) = (stop.clone(), format!("{}-{k}", r.task));
                let task = tokio::spawn(async move {
                    let result = robot_agent::agent::run(agent, None, stop).await;
                    if let Err(e) = &result {
                        tracing::error!(agent = %label, error = %e, "agent stopped with an error");
                    }
                    result
                });
                agents.push(Agent {
                    run: r.clone(),
                    task,
                });
            }
        }
        agents
    }

    /// The options of agent `k` (from 1) of the `i`-th run (from 0): the run's phase shared
    /// among its agents, their outboxes under `--agents-dir`.
    fn agent_args(&self, run: &CreatedRun, i: usize, k: u32) -> RunArgs {
        let args = self.args;
        let dir = args.agents_dir.join(&run.id).join(format!("agent-{k}"));
        let stats = dir.join("stats.json");
        let mut agent = RunArgs::for_run(&self.base, &run.id, &run.agent_token, dir);
        agent.stats = Some(stats);
        agent.ca_cert = args.ca_cert.clone();
        agent.name = Some(format!("{}-{k}", run.task));
        agent.realtime = args.realtime;
        agent.episodes_per_version = Some(
            run.episodes_per_phase
                .div_ceil(u64::from(args.agents_per_run)),
        );
        agent.drain_timeout = AGENT_DRAIN;
        agent.seed = args.agent_seed(i, k);
        agent
    }

    /// Prints how many agents each run has and how they are paced.
    fn print_agents_line(&self) {
        println!(
            "{} agents per run{}; Ctrl-C stops everything",
            self.args.agents_per_run,
            if self.args.realtime {
                ", real time (33 ms cycles)"
            } else {
                ""
            }
        );
    }

    /// Prints every run's progress every [`PROGRESS_EVERY`] until `shutdown` or a stop
    /// condition (`--iterations` reached, `--duration` over, every agent stopped); why it
    /// stopped.
    async fn watch_progress(
        &self,
        agents: &[Agent],
        evaluator: &mut learned::Evaluator,
        started: Instant,
        shutdown: impl Future<Output = ()>,
    ) -> &'static str {
        let deadline = self
            .args
            .duration
            .map(|d| started + Duration::from_secs_f64(d));
        tokio::pin!(shutdown);
        let mut every = tokio::time::interval(PROGRESS_EVERY);
        every.tick().await;
        loop {
            tokio::select! {
                _ = &mut shutdown => return "interrupted",
                _ = every.tick() => {}
            }
            if self.print_progress(evaluator, started).await {
                return "every run reached the iterations asked for";
            }
            if deadline.is_some_and(|d| Instant::now() >= d) {
                return "the duration is over";
            }
            if agents.iter().all(|a| a.task.is_finished()) {
                return "every agent stopped";
            }
        }
    }

    /// Prints one progress line per run; whether every run has done `--iterations`.
    async fn print_progress(&self, evaluator: &mut learned::Evaluator, started: Instant) -> bool {
        let mut all_done = self.args.iterations.is_some();
        let minutes = started.elapsed().as_secs_f64() / 60.0;
        let at = format!("[{:>6.1} s]", started.elapsed().as_secs_f64());
        for r in &self.runs {
            let (line, done) = self.progress_line(r, evaluator, minutes).await;
            all_done &= done;
            println!("{at} {line}");
        }
        all_done
    }

    /// A run's progress line (iterations, their rate, episodes, what the robots run against
    /// the continuous hand-coded controller) and whether it has done `--iterations`.
    async fn progress_line(
        &self,
        run: &CreatedRun,
        evaluator: &mut learned::Evaluator,
        minutes: f64,
    ) -> (String, bool) {
        let s = match admin::summary(&self.http, &self.base, &run.id).await {
            Ok(s) => s,
            Err(e) => return (format!("{}: {e}", run.task), false),
        };
        let done = self.args.iterations.is_none_or(|n| s.iterations >= n);
        let learned = match self.learned(evaluator, &s, run, learned::LIVE_STARTS).await {
            Ok(Ok(l)) => l.short(),
            Ok(Err(why)) => why.into(),
            Err(e) => format!("evaluation failed: {e:#}"),
        };
        let line = format!(
            "{}: iteration {} ({:.1}/min), {} episodes; {learned}",
            run.task,
            s.iterations,
            s.iterations as f64 / minutes,
            s.episodes,
        );
        (line, done)
    }

    /// The version the run's robots run and the best one, each against the continuous
    /// hand-coded controller on `starts` fresh starts ([`learned::Evaluator::learned`]).
    async fn learned(
        &self,
        evaluator: &mut learned::Evaluator,
        summary: &Summary,
        run: &CreatedRun,
        starts: usize,
    ) -> anyhow::Result<Result<learned::Learned, &'static str>> {
        evaluator
            .learned(
                &self.http,
                &self.base,
                (summary, self.args.serving),
                run.task,
                starts,
            )
            .await
    }

    /// Prints every run's final figures and collects their deployment measurements.
    async fn final_report(
        &self,
        agents: &[(CreatedRun, StatsReport)],
        evaluator: &mut learned::Evaluator,
        minutes: f64,
    ) -> Report {
        let mut report = Report {
            serving: self.args.serving,
            seed: self.args.seed,
            iterations: self.args.iterations,
            tasks: Vec::new(),
            errors: Vec::new(),
        };
        for r in &self.runs {
            let mine: Vec<&StatsReport> = agents
                .iter()
                .filter(|(x, _)| x.id == r.id)
                .map(|(_, s)| s)
                .collect();
            print_run_report(&self.http, &self.base, r, &mine, minutes).await;
            if let Err(e) = self.report_learned(r, evaluator, &mut report).await {
                report.errors.push(format!("{}: {e:#}", r.task));
            }
        }
        report
    }

    /// Prints what the run learned (on fresh starts, then as the server measured it on the
    /// robots' episodes) and its deployment measurement, which goes into `report`; `Err` when
    /// the run or its measurement could not be read.
    async fn report_learned(
        &self,
        run: &CreatedRun,
        evaluator: &mut learned::Evaluator,
        report: &mut Report,
    ) -> anyhow::Result<()> {
        let summary = admin::summary(&self.http, &self.base, &run.id)
            .await
            .inspect_err(|e| println!("  what was learned: {e:#}"))?;
        match self
            .learned(evaluator, &summary, run, learned::FINAL_STARTS)
            .await
        {
            Ok(Ok(l)) => l.report().iter().for_each(|line| println!("{line}")),
            Ok(Err(why)) => println!("  what was learned: {why}"),
            Err(e) => println!("  what was learned: the evaluation failed: {e:#}"),
        }
        baseline::lines(&summary)
            .iter()
            .for_each(|line| println!("{line}"));
        let measurement = measure_run(&self.http, &self.base, run, self.args.serving, evaluator)
            .await
            .inspect_err(|e| println!("  deployment: the measurement failed: {e:#}"))?;
        measurement
            .lines()
            .iter()
            .for_each(|line| println!("{line}"));
        report.tasks.push(measurement);
        Ok(())
    }
}

/// Waits for every agent; the final statistics of those that stopped cleanly, with their runs.
async fn finished_agents(agents: Vec<Agent>) -> Vec<(CreatedRun, StatsReport)> {
    let mut reports = Vec::new();
    for Agent { run, task } in agents {
        match task.await {
            Ok(Ok(report)) => reports.push((run, report)),
            // The agent's task logged its error.
            Ok(Err(_)) => {}
            Err(e) => tracing::error!(error = %e, "an agent task failed"),
        }
    }
    reports
}

/// Writes the deployment measurement to `--report-json`, if asked for.
fn write_report_json(args: &DemoArgs, report: &Report) -> anyhow::Result<()> {
    let Some(path) = &args.report_json else {
        return Ok(());
    };
    let json = serde_json::to_string_pretty(report)?;
    std::fs::write(path, json + "\n")
        .with_context(|| format!("writing --report-json {}", path.display()))?;
    println!("deployment measurement written to {}", path.display());
    Ok(())
}

/// Reads what the run's API serves and measures its deployment at the task's level.
async fn measure_run(
    http: &reqwest::Client,
    base: &str,
    run: &CreatedRun,
    serving: Serving,
    evaluator: &mut learned::Evaluator,
) -> anyhow::Result<Measurement> {
    let episodes = admin::episodes(http, base, &run.id).await?;
    let versions = admin::versions(http, base, &run.id).await?;
    let metrics = admin::metrics(http, base, &run.id).await?;
    // Newest serving has no champion, so the measurement needs no deployment events.
    let events = match serving {
        Serving::Champion => admin::deployment_events(http, base, &run.id).await?,
        Serving::Newest => Vec::new(),
    };
    let hand_coded = evaluator
        .hand_coded_success(run.task, learned::FINAL_STARTS)
        .await?;
    let level = deployment_report::level(run.task, hand_coded);
    Ok(deployment_report::measure(
        run.task.name(),
        serving,
        level,
        RunRecord {
            episodes: &episodes,
            versions: &versions,
            metrics: &metrics,
            events: &events,
        },
    ))
}

/// The dashboard's page of a run, or its overview: the dashboard routes in the URL's fragment.
pub fn dashboard_url(base: &str, run: Option<&str>) -> String {
    match run {
        Some(id) => format!("{base}/#/runs/{id}"),
        None => format!("{base}/#/"),
    }
}

fn fmt_us(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.1} µs"))
}

/// Prints a run's final figures: iterations per minute, the agents' cycle timing and how long
/// published policies took to reach every agent.
async fn print_run_report(
    http: &reqwest::Client,
    base: &str,
    run: &CreatedRun,
    agents: &[&StatsReport],
    minutes: f64,
) {
    let iterations = admin::summary(http, base, &run.id)
        .await
        .map(|s| s.iterations)
        .unwrap_or(0);
    println!(
        "{}: {iterations} iterations in {minutes:.1} min ({:.1}/min)",
        run.task,
        iterations as f64 / minutes.max(1e-9)
    );
    for a in agents {
        println!(
            "  {}: {} cycles, decision median {} p99 {}; tick lateness p99 {}, {} skipped ticks; {} episodes, policy v{}",
            a.agent,
            a.cycles,
            fmt_us(a.decision_time.median_us),
            fmt_us(a.decision_time.p99_us),
            fmt_us(a.tick_lateness.p99_us),
            a.missed_ticks,
            a.episodes_recorded,
            a.policy_version.map_or("-".into(), |v| v.to_string()),
        );
    }
    let published = match admin::policies(http, base, &run.id).await {
        Ok(p) => p,
        Err(e) => {
            println!("  policies: {e}");
            return;
        }
    };
    let swaps: Vec<_> = agents.iter().map(|a| a.policy_swaps.clone()).collect();
    let mut lat = propagation::latencies(&published, &swaps);
    if lat.is_empty() {
        return;
    }
    let n = lat.len();
    lat.sort_by_key(|l| l.1);
    let (recv_median, recv_max) = (lat[n / 2].1, lat[n - 1].1);
    lat.sort_by_key(|l| l.2);
    let (used_median, used_max) = (lat[n / 2].2, lat[n - 1].2);
    println!(
        "  policy publication to every agent ({n} versions): received median {recv_median} ms, max {recv_max} ms; in use median {used_median} ms, max {used_max} ms"
    );
}
