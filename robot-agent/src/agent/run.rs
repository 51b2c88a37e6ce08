//! `robot-agent run`: the agent's lifecycle. Join the run, then loop (plan the episode from the
//! run's deployment, take its verified policy, run it (with `--stream live`, handing each cycle
//! to the uplink as it is recorded), write it to the outbox: [`super::recording`]) while the
//! uplink sends the outbox (and the live cycles), the deployment source follows the run's
//! deployment and the policy source the versions it names; at the end, send the backlog and
//! write the statistics.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use backon::Retryable;
use qbatch_core::TaskSpec;
use rand::Rng;
use tokio::sync::{mpsc, watch};
use tokio::task::JoinHandle;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

use super::args::{RunArgs, Stream};
use super::assignment::episodes_recorded;
use super::deployment::{DeploymentSource, DeploymentWatch};
use super::http::{RequestError, ServerClient};
use super::live::{self, LIVE_CAPACITY, LiveReceiver, LiveSender};
use super::outbox::Outbox;
use super::policy_source::{PolicySlot, PolicySource};
use super::recording::{Episodes, Outputs, Sources, record};
use super::stats::{AgentStats, StatsReport, write_report};
use super::uplink::{self, Transport, Uplink, UplinkHandle, retry_delays};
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
    let local = Local::open(&args)?;
    let tls = qbatch_tls_client::client_config(args.ca_cert.as_deref())?;
    let client = ServerClient::new(&args.server, &args.run, &args.token, tls)?;
    let Some(spec) = join(&client, &shutdown).await? else {
        return local.report(&args);
    };
    let mut robot = robot_for_run(robot, &args, &spec)?;
    let per_version = episodes_per_version(&args, &spec);
    tracing::info!(agent = %local.name, run = %args.run, task = %spec.name, realtime = args.realtime, per_version, "joined");
    let first_episode = episodes_recorded(&args.data_dir)
        .with_context(|| format!("reading recorded.log in {}", args.data_dir.display()))?;
    let seed = args.seed.unwrap_or_else(|| rand::rng().random());

    let mut background =
        Background::start(&args, client, &local, &spec, seed, robot.has_baseline()).await;
    let recording = record(
        robot.as_mut(),
        Episodes {
            spec: &spec,
            pinned: args.version,
            realtime: args.realtime,
            limit: args.episodes,
            deadline: args.duration().map(|d| started + d),
            per_version,
            first_episode,
            seed,
        },
        Sources {
            policies: &mut background.policies,
            deployment: &mut background.deployment,
            shutdown: &shutdown,
            uplink: &background.uplink.task,
        },
        Outputs {
            outbox: &local.outbox,
            data_dir: &args.data_dir,
            recorded: &background.recorded,
            live: background.live.take(),
            stats: &local.stats,
        },
    )
    .await;
    let uplink_result = background.stop(&args, &local.outbox).await?;
    let report = final_report(&args, &local)?;
    recording?;
    uplink_result?;
    Ok(report)
}

/// What the agent keeps locally: its name, its outbox and the statistics it counts.
struct Local {
    name: String,
    outbox: Arc<Outbox>,
    stats: Arc<AgentStats>,
}

impl Local {
    /// Prepares the data directory, names the agent and opens its outbox, counting the
    /// episodes an earlier process left in it.
    fn open(args: &RunArgs) -> anyhow::Result<Self> {
        prepare_data_dir(&args.data_dir)?;
        let name = agent_name(args)?;
        let (outbox, recovery) = Outbox::open(&args.data_dir)
            .with_context(|| format!("opening the outbox in {}", args.data_dir.display()))?;
        let stats = Arc::new(AgentStats::default());
        stats.recovered(recovery.pending as u64);
        tracing::info!(agent = %name, pending = recovery.pending, removed_partial = recovery.removed_partial, "outbox open");
        Ok(Self {
            name,
            outbox: Arc::new(outbox),
            stats,
        })
    }

    /// The statistics now.
    fn report(&self, args: &RunArgs) -> anyhow::Result<StatsReport> {
        Ok(self.stats.report(
            &self.name,
            &args.run,
            args.realtime,
            self.outbox.len()? as u64,
        ))
    }
}

/// The robot to drive: `robot` if given, else the simulated task of `--task` or of the run.
fn robot_for_run(
    robot: Option<Box<dyn Robot>>,
    args: &RunArgs,
    spec: &TaskSpec,
) -> anyhow::Result<Box<dyn Robot>> {
    let robot: Box<dyn Robot> = match (robot, args.task) {
        (Some(r), _) => r,
        (None, Some(task)) => Box::new(SimulatedRobot::of(task)),
        (None, None) => Box::new(SimulatedRobot::by_name(&spec.name)?),
    };
    check_robot_fits(robot.as_ref(), spec)?;
    Ok(robot)
}

/// Episodes per newest version before waiting for the next: `--episodes-per-version`, else
/// the run's phase size; 0 (never wait) for an agent pinned to a version.
fn episodes_per_version(args: &RunArgs, spec: &TaskSpec) -> u64 {
    if args.version.is_some() {
        0
    } else {
        args.episodes_per_version
            .unwrap_or(u64::from(spec.episodes_per_phase))
    }
}

/// The tasks beside the recording loop (the policy and deployment sources, the uplink, the
/// `--stats` writer) and the loop's ends of their channels.
struct Background {
    /// Stops the sources and the statistics writer.
    cancel: CancellationToken,
    policy_source: JoinHandle<()>,
    /// `None` for an agent pinned to a version: it follows no deployment.
    deployment_source: Option<JoinHandle<()>>,
    stats_writer: Option<JoinHandle<()>>,
    uplink: UplinkHandle,
    /// The verified policies.
    policies: PolicySlot,
    /// The run's deployment and the agent's slot.
    deployment: DeploymentWatch,
    /// Counts the episodes added to the outbox.
    recorded: watch::Sender<u64>,
    /// The live channel's sending end, with `--stream live` over the WebSocket.
    live: Option<LiveSender>,
}

impl Background {
    /// Starts the tasks: the deployment source (asked once first, unless pinned) and the
    /// policy source it steers, the uplink carrying their pushes, the statistics writer. Both
    /// the deployment source and the WebSocket's `hello` tell the server whether the robot
    /// has a baseline controller.
    async fn start(
        args: &RunArgs,
        client: ServerClient,
        local: &Local,
        spec: &TaskSpec,
        seed: u64,
        has_baseline: bool,
    ) -> Self {
        let poll_interval = Duration::from_secs_f64(args.poll_interval);
        let (announce_tx, announce_rx) = mpsc::channel(16);
        let (deployment_tx, deployment_rx) = mpsc::channel(16);
        // A local pin overrides the deployment: it is not asked for nor followed.
        let initial = match args.version {
            Some(_) => None,
            None => DeploymentSource::ask(&client, &local.name, has_baseline).await,
        };
        let (deployments, deployment) = DeploymentSource::new(
            client.clone(),
            local.name.clone(),
            has_baseline,
            initial,
            deployment_rx,
            poll_interval,
        );
        let (source, policies) = PolicySource::new(
            client.clone(),
            spec.clone(),
            announce_rx,
            deployment.clone(),
            poll_interval,
            local.stats.clone(),
        );
        let cancel = CancellationToken::new();
        let policy_source = tokio::spawn(source.pinned_to(args.version).run(cancel.clone()));
        let deployment_source = args
            .version
            .is_none()
            .then(|| tokio::spawn(deployments.run(cancel.clone())));
        let (recorded, recorded_rx) = watch::channel(0u64);
        let (live, live_rx) = live_channel(args);
        let ctx = SessionContext {
            outbox: local.outbox.clone(),
            agent: local.name.clone(),
            has_baseline,
            stats: local.stats.clone(),
            announcements: announce_tx,
            deployments: deployment_tx,
            recorded: recorded_rx,
            window: WS_WINDOW,
            begun_live: Arc::default(),
        };
        let uplink = uplink::spawn(Uplink::new(
            client,
            ctx,
            args.transport,
            live_rx,
            seed ^ 0x5eed,
        ));
        let stats_writer = args
            .stats
            .clone()
            .map(|path| spawn_stats_writer(path, args, local, cancel.clone()));
        Self {
            cancel,
            policy_source,
            deployment_source,
            stats_writer,
            uplink,
            policies,
            deployment,
            recorded,
            live,
        }
    }

    /// Sends the backlog (up to `--drain-timeout`, unless the uplink already gave up), then
    /// stops every task and waits for them; the uplink's own result.
    async fn stop(
        self,
        args: &RunArgs,
        outbox: &Outbox,
    ) -> anyhow::Result<Result<(), uplink::UplinkError>> {
        let drain_until = Instant::now() + Duration::from_secs_f64(args.drain_timeout);
        while !self.uplink.task.is_finished()
            && Instant::now() < drain_until
            && !outbox.is_empty()?
        {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        self.uplink.cancel.cancel();
        self.cancel.cancel();
        let uplink_result = self.uplink.task.await.context("the uplink task")?;
        let _ = self.policy_source.await;
        if let Some(t) = self.deployment_source {
            let _ = t.await;
        }
        if let Some(t) = self.stats_writer {
            let _ = t.await;
        }
        Ok(uplink_result)
    }
}

/// The live channel: steps stream live over the WebSocket only (HTTP uploads whole episodes).
fn live_channel(args: &RunArgs) -> (Option<LiveSender>, Option<LiveReceiver>) {
    match (args.stream, args.transport) {
        (Stream::Live, Transport::Auto | Transport::Ws) => {
            let (tx, rx) = live::channel(LIVE_CAPACITY);
            (Some(tx), Some(rx))
        }
        (Stream::Episodes, _) | (_, Transport::Http) => (None, None),
    }
}

/// Rewrites the statistics at `path` every [`STATS_EVERY`] until `cancel`.
fn spawn_stats_writer(
    path: PathBuf,
    args: &RunArgs,
    local: &Local,
    cancel: CancellationToken,
) -> JoinHandle<()> {
    let (stats, name, run, realtime, outbox) = (
        local.stats.clone(),
        local.name.clone(),
        args.run.clone(),
        args.realtime,
        local.outbox.clone(),
    );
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
}

/// The final statistics, written to `--stats` and logged.
fn final_report(args: &RunArgs, local: &Local) -> anyhow::Result<StatsReport> {
    let report = local.report(args)?;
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
    Ok(report)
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
