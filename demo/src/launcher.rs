//! The demo's lifecycle: server, runs, agents; progress lines; a clean stop.

use std::future::Future;
use std::time::Duration;

use anyhow::Context;
use qbatch_core::wire::Serving;
use robot_agent::agent::RunArgs;
use server::{Application, Settings};
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

use crate::admin::{self, CreatedRun};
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
    let mut settings = Settings::for_database(&args.db);
    settings.bind = args.bind;
    settings.tls = args.tls.files()?;
    settings.admin_token = admin_token.clone();
    settings.fit_threads = args.fit_threads.into();
    settings.max_concurrent_fits = args.max_concurrent_fits.into();
    // Its errors name the address or database and say what to do.
    let app = Application::build(settings).await?;
    let base = app.base_url();
    let server_stop = CancellationToken::new();
    let server_task = tokio::spawn(app.run_until(server_stop.clone().cancelled_owned()));

    let http = robot_agent::agent::http::http_client(&qbatch_tls_client::client_config(
        args.ca_cert.as_deref(),
    )?)?;
    let overrides = args.override_map();
    let mut runs: Vec<CreatedRun> = Vec::new();
    for (i, task) in args.tasks.iter().enumerate() {
        let request = admin::RunRequest {
            overrides: &overrides,
            deployment: args.deployment(),
            seed: args.run_seed(i),
        };
        runs.push(admin::create_run(&http, &base, &admin_token, task, &request).await?);
    }

    println!(
        "qbatch demo: server on {base} (database {})",
        args.db.display()
    );
    println!("dashboard: {}", dashboard_url(&base, None));
    println!("admin token (this session only): {admin_token}");
    println!(
        "robots run {}{}",
        match args.serving {
            Serving::Champion => "the measured champion (challengers evaluated before promotion)",
            Serving::Newest => "the newest version (every episode explores)",
        },
        args.seed.map_or(String::new(), |s| format!("; seed {s}"))
    );
    for r in &runs {
        println!(
            "run {} ({}): {}",
            r.id,
            r.task,
            dashboard_url(&base, Some(&r.id))
        );
    }

    let agents_stop = CancellationToken::new();
    let mut agents = Vec::new();
    for (i, r) in runs.iter().enumerate() {
        let per_version = r
            .episodes_per_phase
            .div_ceil(u64::from(args.agents_per_run));
        for k in 1..=args.agents_per_run {
            let dir = args.agents_dir.join(&r.id).join(format!("agent-{k}"));
            let stats = dir.join("stats.json");
            let mut agent = RunArgs::for_run(&base, &r.id, &r.agent_token, dir);
            agent.stats = Some(stats);
            agent.ca_cert = args.ca_cert.clone();
            agent.name = Some(format!("{}-{k}", r.task));
            agent.realtime = args.realtime;
            agent.episodes_per_version = Some(per_version);
            agent.drain_timeout = AGENT_DRAIN;
            agent.seed = args.agent_seed(i, k);
            let stop = agents_stop.clone();
            let label = format!("{}-{k}", r.task);
            agents.push((
                r.clone(),
                tokio::spawn(async move {
                    let result = robot_agent::agent::run(agent, None, stop).await;
                    if let Err(e) = &result {
                        tracing::error!(agent = %label, error = %e, "agent stopped with an error");
                    }
                    result
                }),
            ));
        }
    }
    println!(
        "{} agents per run{}; Ctrl-C stops everything",
        args.agents_per_run,
        if args.realtime {
            ", real time (33 ms cycles)"
        } else {
            ""
        }
    );

    let started = Instant::now();
    let deadline = args.duration.map(|d| started + Duration::from_secs_f64(d));
    tokio::pin!(shutdown);
    let mut evaluator = learned::Evaluator::default();
    let mut every = tokio::time::interval(PROGRESS_EVERY);
    every.tick().await;
    let reason = loop {
        tokio::select! {
            _ = &mut shutdown => break "interrupted",
            _ = every.tick() => {}
        }
        let mut all_done = args.iterations.is_some();
        let minutes = started.elapsed().as_secs_f64() / 60.0;
        let at = format!("[{:>6.1} s]", started.elapsed().as_secs_f64());
        for r in &runs {
            let line = match admin::summary(&http, &base, &r.id).await {
                Ok(s) => {
                    if args.iterations.is_some_and(|n| s.iterations < n) {
                        all_done = false;
                    }
                    let learned = match evaluator
                        .learned(
                            &http,
                            &base,
                            (&s, args.serving),
                            &r.task,
                            learned::LIVE_STARTS,
                        )
                        .await
                    {
                        Ok(Ok(l)) => l.short(),
                        Ok(Err(why)) => why.into(),
                        Err(e) => format!("evaluation failed: {e:#}"),
                    };
                    format!(
                        "{}: iteration {} ({:.1}/min), {} episodes; {learned}",
                        r.task,
                        s.iterations,
                        s.iterations as f64 / minutes,
                        s.episodes,
                    )
                }
                Err(e) => {
                    all_done = false;
                    format!("{}: {e}", r.task)
                }
            };
            println!("{at} {line}");
        }
        if all_done {
            break "every run reached the iterations asked for";
        }
        if deadline.is_some_and(|d| Instant::now() >= d) {
            break "the duration is over";
        }
        if agents.iter().all(|(_, a)| a.is_finished()) {
            break "every agent stopped";
        }
    };
    println!("stopping ({reason}): agents send their backlog, then the server stops");
    agents_stop.cancel();
    let mut recorded = 0;
    let mut pending = 0;
    let mut reports: Vec<(CreatedRun, StatsReport)> = Vec::new();
    for (r, a) in agents {
        match a.await {
            Ok(Ok(report)) => {
                recorded += report.episodes_recorded;
                pending += report.outbox_pending;
                reports.push((r, report));
            }
            Ok(Err(_)) => {}
            Err(e) => tracing::error!(error = %e, "an agent task failed"),
        }
    }
    let minutes = started.elapsed().as_secs_f64() / 60.0;
    let mut report = Report {
        serving: args.serving,
        seed: args.seed,
        iterations: args.iterations,
        tasks: Vec::new(),
        errors: Vec::new(),
    };
    for r in &runs {
        let mine: Vec<&StatsReport> = reports
            .iter()
            .filter(|(x, _)| x.id == r.id)
            .map(|(_, s)| s)
            .collect();
        print_run_report(&http, &base, r, &mine, minutes).await;
        let summary = match admin::summary(&http, &base, &r.id).await {
            Ok(s) => s,
            Err(e) => {
                println!("  what was learned: {e:#}");
                report.errors.push(format!("{}: {e:#}", r.task));
                continue;
            }
        };
        match evaluator
            .learned(
                &http,
                &base,
                (&summary, args.serving),
                &r.task,
                learned::FINAL_STARTS,
            )
            .await
        {
            Ok(Ok(l)) => l.report().iter().for_each(|line| println!("{line}")),
            Ok(Err(why)) => println!("  what was learned: {why}"),
            Err(e) => println!("  what was learned: the evaluation failed: {e:#}"),
        }
        baseline::lines(&summary)
            .iter()
            .for_each(|line| println!("{line}"));
        match measure_run(&http, &base, r, args.serving, &mut evaluator).await {
            Ok(m) => {
                m.lines().iter().for_each(|line| println!("{line}"));
                report.tasks.push(m);
            }
            Err(e) => {
                println!("  deployment: the measurement failed: {e:#}");
                report.errors.push(format!("{}: {e:#}", r.task));
            }
        }
    }
    if let Some(path) = &args.report_json {
        let json = serde_json::to_string_pretty(&report)?;
        std::fs::write(path, json + "\n")
            .with_context(|| format!("writing --report-json {}", path.display()))?;
        println!("deployment measurement written to {}", path.display());
    }
    server_stop.cancel();
    server_task.await.context("the server task")??;
    println!(
        "stopped: {recorded} episodes recorded by the agents, {pending} left in their outboxes under {}",
        args.agents_dir.display()
    );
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
        .hand_coded_success(&run.task, learned::FINAL_STARTS)
        .await?;
    let level = deployment_report::level(&run.task, hand_coded);
    Ok(deployment_report::measure(
        &run.task,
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
