//! `robot-agent run`: the agent's lifecycle. Join the run, then loop (plan the episode from the
//! run's deployment, take its verified policy, run it (with `--stream live`, handing each cycle
//! to the uplink as it is recorded), write it to the outbox) while the uplink sends the outbox
//! (and the live cycles), the deployment source follows the run's deployment and the policy
//! source the versions it names; at the end, send the backlog and write the statistics.

use std::collections::HashMap;
use std::collections::hash_map::Entry;
use std::io::Write as _;
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use backon::Retryable;
use qbatch_core::decisions::HeldDecision;
use qbatch_core::greedy::Explorer;
use qbatch_core::spec::Exploration;
use qbatch_core::wire::Purpose;
use qbatch_core::{GreedyPolicy, TaskSpec};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::sync::{mpsc, watch};
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

use super::args::{RunArgs, Stream};
use super::assignment::{Plan, Runs, episodes_recorded, plan, role_name};
use super::control_loop::{CONTROL_PERIOD, Chooser, Decider, Pacer, run_episode};
use super::deployment::{DeploymentSource, DeploymentWatch};
use super::http::{RequestError, ServerClient};
use super::live::{self, LIVE_CAPACITY, LiveSender};
use super::outbox::Outbox;
use super::policy_source::{PolicySlot, PolicySource, VerifiedPolicy};
use super::stats::{AgentStats, StatsReport, write_report};
use super::uplink::{self, Transport, Uplink, retry_delays};
use super::ws::SessionContext;
use crate::robot::{Robot, SimulatedRobot};

/// Most episodes sent over the WebSocket and not yet acknowledged.
const WS_WINDOW: usize = 16;
/// How often `--stats` is rewritten while running.
const STATS_EVERY: Duration = Duration::from_secs(2);

/// The agent's stable name: `--name`, else the one kept in the data directory (created once).
fn agent_name(args: &RunArgs) -> anyhow::Result<String> {
    if let Some(n) = &args.name {
        return Ok(n.clone());
    }
    let path = args.data_dir.join("agent-name");
    if let Ok(name) = std::fs::read_to_string(&path) {
        let name = name.trim().to_string();
        if !name.is_empty() {
            return Ok(name);
        }
    }
    let name = format!("robot-{}", &uuid::Uuid::new_v4().simple().to_string()[..12]);
    std::fs::write(&path, &name).with_context(|| format!("writing {}", path.display()))?;
    Ok(name)
}

/// Reads the run's spec, retrying while the server is unreachable (after at most 200 ms at
/// first, doubling up to 5 s, or the server's `Retry-After`).
async fn join(
    client: &ServerClient,
    cancel: &CancellationToken,
) -> anyhow::Result<Option<TaskSpec>> {
    let retry_after = |e: &RequestError| match e {
        RequestError::Unavailable { retry_after, .. } => Some(retry_after.unwrap_or_default()),
        _ => None,
    };
    let joining = (|| client.run_info())
        .retry(retry_delays(
            Duration::from_millis(200),
            Duration::from_secs(5),
        ))
        .sleep(tokio::time::sleep)
        .when(|e| retry_after(e).is_some())
        .adjust(move |e, delay| Some(delay?.max(retry_after(e).unwrap_or_default())))
        .notify(|e, wait| {
            tracing::warn!(detail = %e, retry_in_ms = wait.as_millis() as u64, "the server is not reachable yet");
        });
    tokio::select! {
        _ = cancel.cancelled() => Ok(None),
        joined = joining => match joined {
            Ok(info) => Ok(Some(info.spec)),
            // Its message names the server and the fix already.
            Err(RequestError::Tls(why)) => Err(anyhow::anyhow!(why)),
            Err(e) => Err(e).context(format!("joining run {}", client.run_id())),
        },
    }
}

fn check_robot_fits(robot: &dyn Robot, spec: &TaskSpec) -> anyhow::Result<()> {
    let mine = robot.spec();
    if mine.state_dim() != spec.state_dim() || mine.actions != spec.actions {
        anyhow::bail!(
            "the robot's task {} (state size {}, {} actions) does not fit the run's task {} (state size {}, {} actions)",
            mine.name,
            mine.state_dim(),
            mine.actions.len(),
            spec.name,
            spec.state_dim(),
            spec.actions.len()
        );
    }
    Ok(())
}

/// Appends the episode's id as one line with a single `write` (`writeln!` on a `File` writes
/// the id and the newline separately, and a kill between the two ran two ids together).
fn append_recorded_log(data_dir: &Path, id: uuid::Uuid) -> std::io::Result<()> {
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(data_dir.join("recorded.log"))?;
    f.write_all(format!("{id}\n").as_bytes())
}

/// Creates the data directory when missing and checks it takes files, so a wrong `--data-dir`
/// is refused at once with the fix, before anything is recorded.
pub fn prepare_data_dir(dir: &Path) -> anyhow::Result<()> {
    let check = || -> std::io::Result<()> {
        std::fs::create_dir_all(dir)?;
        let probe = dir.join(".write-check");
        std::fs::write(&probe, b"")?;
        std::fs::remove_file(probe)
    };
    check().map_err(|e| {
        anyhow::anyhow!(
            "cannot use {} as the agent's data directory ({e}): pass --data-dir with a directory this user can write (it is created when missing)",
            dir.display()
        )
    })
}

/// Runs the agent until `shutdown`, `--episodes` or `--duration`; then sends the backlog (up
/// to `--drain-timeout`) and returns the final statistics. `robot` defaults to the simulated
/// task of the run.
pub async fn run(
    args: RunArgs,
    robot: Option<Box<dyn Robot>>,
    shutdown: CancellationToken,
) -> anyhow::Result<StatsReport> {
    args.validate()?;
    let started = Instant::now();
    prepare_data_dir(&args.data_dir)?;
    let name = agent_name(&args)?;
    let (outbox, recovery) = Outbox::open(&args.data_dir)
        .with_context(|| format!("opening the outbox in {}", args.data_dir.display()))?;
    let outbox = Arc::new(outbox);
    let stats = Arc::new(AgentStats::default());
    stats.recovered(recovery.pending as u64);
    tracing::info!(agent = %name, pending = recovery.pending, removed_partial = recovery.removed_partial, "outbox open");

    let tls = qbatch_tls_client::client_config(args.ca_cert.as_deref())?;
    let client = ServerClient::new(&args.server, &args.run, &args.token, tls)?;
    let Some(spec) = join(&client, &shutdown).await? else {
        return Ok(stats.report(&name, &args.run, args.realtime, outbox.len()? as u64));
    };
    let mut robot = match robot {
        Some(r) => r,
        None => Box::new(SimulatedRobot::by_name(
            args.task.as_deref().unwrap_or(&spec.name),
        )?),
    };
    check_robot_fits(robot.as_ref(), &spec)?;
    // A pinned agent never waits for a newer version.
    let per_version = if args.version.is_some() {
        0
    } else {
        args.episodes_per_version
            .unwrap_or(u64::from(spec.episodes_per_phase))
    };
    tracing::info!(agent = %name, run = %args.run, task = %spec.name, realtime = args.realtime, per_version, "joined");

    let seed = args.seed.unwrap_or_else(|| rand::rng().random());
    let poll_interval = Duration::from_secs_f64(args.poll_interval);
    let (announce_tx, announce_rx) = mpsc::channel(16);
    let (deployment_tx, deployment_rx) = mpsc::channel(16);
    // A local pin overrides the deployment: it is not asked for nor followed.
    let initial = match args.version {
        Some(_) => None,
        None => DeploymentSource::ask(&client, &name).await,
    };
    let (deployments, mut deployment) = DeploymentSource::new(
        client.clone(),
        name.clone(),
        initial,
        deployment_rx,
        poll_interval,
    );
    let (source, mut slot) = PolicySource::new(
        client.clone(),
        spec.clone(),
        announce_rx,
        deployment.clone(),
        poll_interval,
        stats.clone(),
    );
    let source = source.pinned_to(args.version);
    let background = CancellationToken::new();
    let source_task = tokio::spawn(source.run(background.clone()));
    let deployment_task = args
        .version
        .is_none()
        .then(|| tokio::spawn(deployments.run(background.clone())));
    let first_episode = episodes_recorded(&args.data_dir)
        .with_context(|| format!("reading recorded.log in {}", args.data_dir.display()))?;
    let (recorded_tx, recorded_rx) = watch::channel(0u64);
    // Steps stream live over the WebSocket only: HTTP uploads whole episodes.
    let (live_tx, live_rx) = match (args.stream, args.transport) {
        (Stream::Live, Transport::Auto | Transport::Ws) => {
            let (tx, rx) = live::channel(LIVE_CAPACITY);
            (Some(tx), Some(rx))
        }
        (Stream::Episodes, _) | (_, Transport::Http) => (None, None),
    };
    let ctx = SessionContext {
        outbox: outbox.clone(),
        agent: name.clone(),
        stats: stats.clone(),
        announcements: announce_tx,
        deployments: deployment_tx,
        recorded: recorded_rx,
        window: WS_WINDOW,
        begun_live: Arc::default(),
    };
    let uplink = uplink::spawn(Uplink::new(
        client,
        ctx.clone(),
        args.transport,
        live_rx,
        seed ^ 0x5eed,
    ));
    let stats_task = args.stats.clone().map(|path| {
        let (stats, name, run, realtime, outbox) = (
            stats.clone(),
            name.clone(),
            args.run.clone(),
            args.realtime,
            outbox.clone(),
        );
        let cancel = background.clone();
        tokio::spawn(async move {
            let mut every = tokio::time::interval(STATS_EVERY);
            loop {
                tokio::select! {
                    _ = cancel.cancelled() => return,
                    _ = every.tick() => {}
                }
                let report = stats.report(&name, &run, realtime, outbox.len().unwrap_or(0) as u64);
                if let Err(e) = write_report(&path, &report) {
                    tracing::warn!(error = %e, path = %path.display(), "writing the statistics");
                }
            }
        })
    });

    let recording = record(
        &args,
        robot.as_mut(),
        &spec,
        Sources {
            policies: &mut slot,
            deployment: &mut deployment,
            first_episode,
        },
        Outputs {
            outbox: &outbox,
            recorded: &recorded_tx,
            live: live_tx,
        },
        &stats,
        seed,
        per_version,
        started,
        &shutdown,
        &uplink.task,
    )
    .await;

    // Send the backlog, unless the uplink already gave up.
    let drain_until = Instant::now() + Duration::from_secs_f64(args.drain_timeout);
    while !uplink.task.is_finished() && Instant::now() < drain_until && !outbox.is_empty()? {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    uplink.cancel.cancel();
    background.cancel();
    let uplink_result = uplink.task.await.context("the uplink task")?;
    let _ = source_task.await;
    if let Some(t) = deployment_task {
        let _ = t.await;
    }
    if let Some(t) = stats_task {
        let _ = t.await;
    }
    let report = stats.report(&name, &args.run, args.realtime, outbox.len()? as u64);
    if let Some(path) = &args.stats {
        write_report(path, &report).with_context(|| format!("writing {}", path.display()))?;
    }
    tracing::info!(
        recorded = report.episodes_recorded,
        acknowledged = report.episodes_acknowledged,
        pending = report.outbox_pending,
        decision_median_us = ?report.decision_time.median_us,
        decision_p99_us = ?report.decision_time.p99_us,
        lateness_p99_us = ?report.tick_lateness.p99_us,
        "stopped"
    );
    recording?;
    uplink_result?;
    Ok(report)
}

/// What the recording loop follows.
struct Sources<'a> {
    /// The verified policies.
    policies: &'a mut PolicySlot,
    /// The run's deployment and the agent's slot.
    deployment: &'a mut DeploymentWatch,
    /// The agent's episode counter at start (episodes recorded by earlier processes).
    first_episode: u64,
}

/// Where the recording loop puts what it records.
struct Outputs<'a> {
    /// The durable outbox (and `recorded.log`).
    outbox: &'a Arc<Outbox>,
    /// Counts the episodes added to the outbox (wakes the uplink).
    recorded: &'a watch::Sender<u64>,
    /// The running episode's cycles, handed to the uplink as they are recorded.
    live: Option<LiveSender>,
}

/// The recording loop: at the start of each episode, plan it from the deployment and the
/// episode counter, wait until its version is verified; run the episode, streaming it live;
/// write it to the outbox.
#[allow(clippy::too_many_arguments)]
async fn record(
    args: &RunArgs,
    robot: &mut dyn Robot,
    spec: &TaskSpec,
    sources: Sources<'_>,
    outputs: Outputs<'_>,
    stats: &Arc<AgentStats>,
    seed: u64,
    per_version: u64,
    started: Instant,
    shutdown: &CancellationToken,
    uplink: &tokio::task::JoinHandle<Result<(), uplink::UplinkError>>,
) -> anyhow::Result<()> {
    let Sources {
        policies: slot,
        deployment,
        first_episode,
    } = sources;
    let Outputs {
        outbox,
        recorded: recorded_tx,
        mut live,
    } = outputs;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut pacer = if args.realtime {
        Pacer::realtime(CONTROL_PERIOD)
    } else {
        Pacer::unpaced()
    };
    let deadline = args.duration().map(|d| started + d);
    let mut policies: HashMap<u64, GreedyPolicy> = HashMap::new();
    // The `--episodes-per-version` pacing counts episodes since the newest version changed.
    let mut newest_seen: Option<u64> = None;
    let mut with_this_version = 0u64;
    let mut recorded = 0u64;
    let mut episode_counter = first_episode;
    let mut last_plan: Option<(Option<u64>, &'static str)> = None;
    let mut warned_no_baseline = false;
    loop {
        let out_of_time = deadline.is_some_and(|d| Instant::now() >= d);
        if shutdown.is_cancelled()
            || out_of_time
            || uplink.is_finished()
            || args.episodes.is_some_and(|n| recorded >= n)
        {
            return Ok(());
        }
        // Decide only here, between episodes.
        let set = slot.borrow_and_update().clone();
        let known = *deployment.borrow_and_update();
        let newest = set.newest().map(|p| p.document.version);
        if newest != newest_seen {
            newest_seen = newest;
            with_this_version = 0;
        }
        let plan = plan(args.version, known, episode_counter, robot.has_baseline());
        let chosen = match plan.runs {
            Runs::Newest => Ok(set.newest().cloned()),
            Runs::Version(v) => set.get(v).cloned().map(Some).ok_or(v),
            Runs::Baseline => Ok(None),
        };
        // An assigned version not verified yet, or the pacing: wait, run nothing else.
        let chosen = match chosen {
            Ok(c) if per_version == 0 || with_this_version < per_version => c,
            _ => {
                wait(slot, deployment, deadline, shutdown).await;
                continue;
            }
        };
        policies.retain(|v, _| set.get(*v).is_some());
        let chooser = match (&chosen, plan.runs) {
            (Some(p), _) => {
                let policy = match policies.entry(p.document.version) {
                    Entry::Occupied(e) => e.into_mut(),
                    Entry::Vacant(e) => e.insert(GreedyPolicy::from_document(&p.document)?),
                };
                Chooser::Policy(policy)
            }
            (None, Runs::Baseline) => Chooser::Baseline,
            (None, _) => Chooser::Random,
        };
        announce(&plan, &chosen, &mut last_plan, &mut warned_no_baseline);
        stats.episode_started(
            chosen
                .as_ref()
                .map(|p| (p.document.version, p.received_unix_ms)),
        );
        // Exploration is ε-greedy; evaluation (and the baseline) is greedy.
        let exploration = match plan.purpose {
            Purpose::Explore => spec.exploration,
            _ => Exploration::epsilon_greedy(0.0),
        };
        let mut decider = Decider {
            chooser,
            explorer: Explorer::new(exploration),
            held: HeldDecision::new(spec.decision_cycles),
            rng: &mut rng,
            purpose: plan.purpose,
        };
        let start_seed = decider.rng.random::<u64>();
        let episode = run_episode(
            robot,
            &mut decider,
            start_seed,
            &mut pacer,
            stats,
            live.as_mut(),
        )
        .await;
        let (outbox, data_dir) = (outbox.clone(), args.data_dir.clone());
        tokio::task::spawn_blocking(move || {
            outbox.put(&episode)?;
            append_recorded_log(&data_dir, episode.id)
        })
        .await
        .context("the outbox task")?
        .context("writing an episode to the outbox")?;
        stats.recorded();
        stats.role_recorded(role_name(plan.role));
        recorded += 1;
        episode_counter += 1;
        with_this_version += 1;
        recorded_tx.send_modify(|n| *n += 1);
    }
}

/// Logs a line when the episode's version or role differs from the previous episode's, and
/// warns once when the robot cannot run its baseline episodes.
fn announce(
    plan: &Plan,
    chosen: &Option<Arc<VerifiedPolicy>>,
    last: &mut Option<(Option<u64>, &'static str)>,
    warned_no_baseline: &mut bool,
) {
    if plan.baseline_unavailable && !*warned_no_baseline {
        tracing::warn!(
            "this robot has no baseline controller: its baseline episodes explore with the newest version instead"
        );
        *warned_no_baseline = true;
    }
    let now = (
        chosen.as_ref().map(|p| p.document.version),
        role_name(plan.role),
    );
    if *last != Some(now) {
        tracing::info!(version = ?now.0, role = now.1, purpose = ?plan.purpose, "assignment in use");
        *last = Some(now);
    }
}

/// Waits until `rx` changes (forever once its sender is gone: a pinned agent follows no
/// deployment).
async fn changed<T>(rx: &mut watch::Receiver<T>) {
    if rx.changed().await.is_err() {
        std::future::pending::<()>().await;
    }
}

/// Waits for a new policy, a changed deployment, the deadline or a stop (at most 250 ms).
async fn wait(
    slot: &mut PolicySlot,
    deployment: &mut DeploymentWatch,
    deadline: Option<Instant>,
    shutdown: &CancellationToken,
) {
    let wait_until = deadline.unwrap_or_else(|| Instant::now() + Duration::from_secs(3600));
    tokio::select! {
        _ = shutdown.cancelled() => {}
        _ = tokio::time::sleep_until(wait_until) => {}
        _ = changed(slot) => {}
        _ = changed(deployment) => {}
        _ = tokio::time::sleep(Duration::from_millis(250)) => {}
    }
}

/// The command line's entry: a runtime, Ctrl-C / SIGTERM for a clean stop, the agent.
pub fn run_blocking(args: RunArgs) -> anyhow::Result<()> {
    qbatch_logs::init(args.log_format, qbatch_logs::Stream::Stderr, "info");
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    runtime.block_on(async move {
        let shutdown = CancellationToken::new();
        let stop = shutdown.clone();
        tokio::spawn(async move {
            stop_signal().await;
            tracing::info!("stopping: finishing the episode and sending the backlog");
            stop.cancel();
        });
        let report = run(args, None, shutdown).await?;
        println!("{}", serde_json::to_string(&report)?);
        Ok(())
    })
}

async fn stop_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending().await,
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = terminate => {}
    }
}
