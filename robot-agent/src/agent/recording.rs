//! The recording loop of `robot-agent run`: between episodes, plan the next one from the run's
//! deployment and the episode counter and wait until its version is verified; run it on the
//! robot, streaming it live; write it to the outbox.

use std::collections::HashMap;
use std::collections::hash_map::Entry;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use qbatch_core::decisions::HeldDecision;
use qbatch_core::greedy::Explorer;
use qbatch_core::spec::Exploration;
use qbatch_core::wire::{EpisodeUpload, Purpose};
use qbatch_core::{GreedyPolicy, TaskSpec};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::sync::watch;
use tokio::task::JoinHandle;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

use super::assignment::{Plan, Runs, plan};
use super::control_loop::{CONTROL_PERIOD, Chooser, Decider, Pacer, run_episode};
use super::deployment::DeploymentWatch;
use super::live::LiveSender;
use super::outbox::Outbox;
use super::policy_source::{PolicySlot, VerifiedPolicy};
use super::stats::AgentStats;
use super::uplink::UplinkError;
use crate::robot::Robot;

/// What the episodes are: the settings the loop records under.
pub struct Episodes<'a> {
    /// The run's task spec: its exploration and decision period.
    pub spec: &'a TaskSpec,
    /// `--version`: the version every episode runs, instead of the deployment's assignment.
    pub pinned: Option<u64>,
    /// One control cycle per 33 ms tick (`--realtime`), else as fast as the robot steps.
    pub realtime: bool,
    /// `--episodes`: stop after recording this many.
    pub limit: Option<u64>,
    /// The end of `--duration`: no episode starts after it.
    pub deadline: Option<Instant>,
    /// Episodes per newest version before waiting for the next one (0: never wait).
    pub per_version: u64,
    /// The agent's episode counter at start (episodes recorded by earlier processes).
    pub first_episode: u64,
    /// Seeds the exploration and the episodes' starts.
    pub seed: u64,
}

/// What the recording loop follows.
pub struct Sources<'a> {
    /// The verified policies.
    pub policies: &'a mut PolicySlot,
    /// The run's deployment and the agent's slot.
    pub deployment: &'a mut DeploymentWatch,
    /// Stops the loop between episodes.
    pub shutdown: &'a CancellationToken,
    /// The uplink's task: once it has ended (given up), nothing more is recorded.
    pub uplink: &'a JoinHandle<Result<(), UplinkError>>,
}

/// Where the recording loop puts what it records.
pub struct Outputs<'a> {
    /// The durable outbox.
    pub outbox: &'a Arc<Outbox>,
    /// The data directory, whose `recorded.log` lists every episode recorded.
    pub data_dir: &'a Path,
    /// Counts the episodes added to the outbox (wakes the uplink).
    pub recorded: &'a watch::Sender<u64>,
    /// The running episode's cycles, handed to the uplink as they are recorded.
    pub live: Option<LiveSender>,
    /// The agent's counters and timings.
    pub stats: &'a Arc<AgentStats>,
}

/// The recording loop: at the start of each episode, plan it from the deployment and the
/// episode counter, wait until its version is verified; run the episode, streaming it live;
/// write it to the outbox. Returns at a stop, at the deadline, after `--episodes` or once the
/// uplink has ended.
pub async fn record(
    robot: &mut dyn Robot,
    episodes: Episodes<'_>,
    mut sources: Sources<'_>,
    mut outputs: Outputs<'_>,
) -> anyhow::Result<()> {
    let mut recorder = Recorder::new(&episodes);
    while !recorder.is_done(&episodes, &sources) {
        let Some(next) = recorder.next_episode(&episodes, &mut sources, robot.has_baseline())
        else {
            wait(&mut sources, episodes.deadline).await;
            continue;
        };
        let episode = recorder
            .run(robot, episodes.spec, &next, &mut outputs)
            .await?;
        store(episode, &outputs).await?;
        recorder.stored(&next.plan, &outputs);
    }
    Ok(())
}

/// The next episode as decided at its start: its plan and the verified policy it runs.
struct NextEpisode {
    plan: Plan,
    chosen: Option<Arc<VerifiedPolicy>>,
}

/// What the loop carries from one episode to the next.
struct Recorder {
    /// The exploration randomness, which also draws each episode's start.
    rng: ChaCha8Rng,
    pacer: Pacer,
    /// The greedy policies of the verified versions, built once per version.
    policies: HashMap<u64, GreedyPolicy>,
    /// The newest verified version, for the `--episodes-per-version` pacing, which counts
    /// episodes since it changed.
    newest_seen: Option<u64>,
    with_this_version: u64,
    /// Episodes recorded by this process.
    recorded: u64,
    /// The agent's episode counter (across processes), which the plan is made from.
    episode_counter: u64,
    announcer: Announcer,
}

impl Recorder {
    fn new(episodes: &Episodes<'_>) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(episodes.seed),
            pacer: if episodes.realtime {
                Pacer::realtime(CONTROL_PERIOD)
            } else {
                Pacer::unpaced()
            },
            policies: HashMap::new(),
            newest_seen: None,
            with_this_version: 0,
            recorded: 0,
            episode_counter: episodes.first_episode,
            announcer: Announcer::default(),
        }
    }

    /// Whether recording is over: a stop, the deadline, `--episodes` reached or the uplink gone.
    fn is_done(&self, episodes: &Episodes<'_>, sources: &Sources<'_>) -> bool {
        sources.shutdown.is_cancelled()
            || episodes.deadline.is_some_and(|d| Instant::now() >= d)
            || sources.uplink.is_finished()
            || episodes.limit.is_some_and(|n| self.recorded >= n)
    }

    /// The next episode, decided only here, between episodes, from the verified policies and
    /// the deployment; `None` while its assigned version is not verified yet or the pacing
    /// holds it back (then nothing else runs).
    fn next_episode(
        &mut self,
        episodes: &Episodes<'_>,
        sources: &mut Sources<'_>,
        has_baseline: bool,
    ) -> Option<NextEpisode> {
        let set = sources.policies.borrow_and_update().clone();
        let known = *sources.deployment.borrow_and_update();
        let newest = set.newest().map(|p| p.document.version);
        if newest != self.newest_seen {
            self.newest_seen = newest;
            self.with_this_version = 0;
        }
        let plan = plan(episodes.pinned, known, self.episode_counter, has_baseline);
        let chosen = match plan.runs {
            Runs::Newest => Ok(set.newest().cloned()),
            Runs::Version(v) => set.get(v).cloned().map(Some).ok_or(v),
            Runs::Baseline => Ok(None),
        };
        let paced = episodes.per_version == 0 || self.with_this_version < episodes.per_version;
        let chosen = match chosen {
            Ok(chosen) if paced => chosen,
            _ => return None,
        };
        self.policies.retain(|v, _| set.get(*v).is_some());
        Some(NextEpisode { plan, chosen })
    }

    /// Runs the episode on the robot: the chosen policy (ε-greedy when it explores, greedy
    /// when it evaluates), the robot's baseline, or random actions before any policy.
    async fn run(
        &mut self,
        robot: &mut dyn Robot,
        spec: &TaskSpec,
        next: &NextEpisode,
        outputs: &mut Outputs<'_>,
    ) -> anyhow::Result<EpisodeUpload> {
        let chooser = match (&next.chosen, next.plan.runs) {
            (Some(p), _) => {
                let policy = match self.policies.entry(p.document.version) {
                    Entry::Occupied(e) => e.into_mut(),
                    Entry::Vacant(e) => e.insert(GreedyPolicy::from_document(&p.document)?),
                };
                Chooser::Policy(policy)
            }
            (None, Runs::Baseline) => Chooser::Baseline,
            (None, _) => Chooser::Random,
        };
        self.announcer.announce(&next.plan, &next.chosen);
        outputs.stats.episode_started(
            next.chosen
                .as_ref()
                .map(|p| (p.document.version, p.received_unix_ms)),
        );
        // Exploration is the spec's (ε-greedy, around the mean or an ensemble member);
        // evaluation (and the baseline) is greedy on the mean.
        let exploration = match next.plan.purpose {
            Purpose::Explore => spec.exploration,
            _ => Exploration::epsilon_greedy(0.0),
        };
        let mut decider = Decider {
            chooser,
            explorer: Explorer::new(exploration),
            held: HeldDecision::new(spec.decision_cycles),
            rng: &mut self.rng,
            purpose: next.plan.purpose,
        };
        let start_seed = decider.rng.random::<u64>();
        Ok(run_episode(
            robot,
            &mut decider,
            start_seed,
            &mut self.pacer,
            outputs.stats,
            outputs.live.as_mut(),
        )
        .await)
    }

    /// Counts an episode written to the outbox and wakes the uplink.
    fn stored(&mut self, plan: &Plan, outputs: &Outputs<'_>) {
        outputs.stats.recorded();
        outputs.stats.role_recorded(plan.role.as_str());
        self.recorded += 1;
        self.episode_counter += 1;
        self.with_this_version += 1;
        outputs.recorded.send_modify(|n| *n += 1);
    }
}

/// Writes the episode to the outbox and its id to `recorded.log`, off the async threads.
async fn store(episode: EpisodeUpload, outputs: &Outputs<'_>) -> anyhow::Result<()> {
    let (outbox, data_dir) = (outputs.outbox.clone(), PathBuf::from(outputs.data_dir));
    tokio::task::spawn_blocking(move || {
        outbox.put(&episode)?;
        append_recorded_log(&data_dir, episode.id)
    })
    .await
    .context("the outbox task")?
    .context("writing an episode to the outbox")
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

/// Logs what the episodes run when it changes.
#[derive(Default)]
struct Announcer {
    /// The previous episode's version and role.
    last: Option<(Option<u64>, &'static str)>,
    /// Whether the robot's missing baseline was warned of.
    warned_no_baseline: bool,
}

impl Announcer {
    /// Logs a line when the episode's version or role differs from the previous episode's,
    /// and warns once when the robot cannot run its baseline episodes.
    fn announce(&mut self, plan: &Plan, chosen: &Option<Arc<VerifiedPolicy>>) {
        if plan.baseline_unavailable && !self.warned_no_baseline {
            tracing::warn!(
                "this robot has no baseline controller: its baseline episodes explore with the newest version instead"
            );
            self.warned_no_baseline = true;
        }
        let now = (
            chosen.as_ref().map(|p| p.document.version),
            plan.role.as_str(),
        );
        if self.last != Some(now) {
            tracing::info!(version = ?now.0, role = now.1, purpose = ?plan.purpose, "assignment in use");
            self.last = Some(now);
        }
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
async fn wait(sources: &mut Sources<'_>, deadline: Option<Instant>) {
    let wait_until = deadline.unwrap_or_else(|| Instant::now() + Duration::from_secs(3600));
    tokio::select! {
        _ = sources.shutdown.cancelled() => {}
        _ = tokio::time::sleep_until(wait_until) => {}
        _ = changed(sources.policies) => {}
        _ = changed(sources.deployment) => {}
        _ = tokio::time::sleep(Duration::from_millis(250)) => {}
    }
}
