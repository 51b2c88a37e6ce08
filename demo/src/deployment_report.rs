//! The deployment measurement of a run, from what its API serves: after the robots' controller
//! first reaches the task's success level, how many greedy episodes were run by a clearly worse
//! version, and how steady the champion's success stayed.
//!
//! A version's success `S(v)` is its evaluated success: the success rate of its `evaluate`
//! episodes under champion serving, of all its episodes under newest serving (where every
//! episode explores). The reach point `t0` is a stored-episode index: under champion serving
//! the `episodes` of the first promote or rollback event whose champion has `S >= level`, under
//! newest serving the index of the first episode of a version with `S >= level`. A greedy
//! episode from `t0` on (`evaluate` under champion serving; every episode with a version under
//! newest serving, since the robots run them) is *bad* when `S` of its version is under
//! [`BAD_FRACTION`] of the reference's: the champion at that episode (the last promote,
//! rollback, pin or unpin event with `episodes <=` its index), or under newest serving the
//! version that first reached the level.

use std::collections::{HashMap, HashSet};

use qbatch_core::presets::TaskName;
use qbatch_core::wire::{
    DeploymentEvent, EpisodeSummary, EventKind, MetricEntry, Purpose, Serving, Version,
    VersionStats,
};
use serde::Serialize;

/// The success level of the rotation task.
pub const ROTATE_LEVEL: f64 = 0.95;
/// A version is bad when its success is under this share of the reference's.
pub const BAD_FRACTION: f64 = 0.9;

/// The success level of `task`: rotate's fixed level, else the continuous hand-coded
/// controller's success on the demo's final fresh starts.
pub fn level(task: TaskName, hand_coded_success: f64) -> f64 {
    match task {
        TaskName::Rotate => ROTATE_LEVEL,
        TaskName::Dribble | TaskName::Pass | TaskName::CartPole | TaskName::Acrobot => {
            hand_coded_success
        }
    }
}

/// What a run's API served at the end.
#[derive(Clone, Copy, Debug)]
pub struct RunRecord<'a> {
    /// Every stored episode.
    pub episodes: &'a [EpisodeSummary],
    /// `GET /api/runs/{id}/versions`.
    pub versions: &'a [VersionStats],
    /// `GET /api/runs/{id}/metrics`.
    pub metrics: &'a [MetricEntry],
    /// `GET /api/runs/{id}/deployment/events`.
    pub events: &'a [DeploymentEvent],
}

/// When the robots' controller first reached the level.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Reach {
    /// `t0`: the stored-episode index from which the level holds.
    pub episode: u64,
    /// The version that reached it.
    pub version: Version,
    /// Its success `S`.
    pub success: f64,
    /// Training iterations whose phase used at most `t0` episodes.
    pub iterations: u64,
}

/// Bad greedy episodes among those counted.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Share {
    /// Greedy episodes from `t0` on with a known reference.
    pub episodes: u64,
    /// Those whose version's success is under [`BAD_FRACTION`] of the reference's.
    pub bad: u64,
    /// `bad / episodes` (`null` without episodes).
    pub share: Option<f64>,
}

impl Share {
    fn count(&mut self, bad: bool) {
        self.episodes += 1;
        self.bad += u64::from(bad);
        self.share = Some(self.bad as f64 / self.episodes as f64);
    }
}

/// A version and its success `S` (`null` without episodes to measure it).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct VersionSuccess {
    /// The version.
    pub version: Version,
    /// Its `S`.
    pub success: Option<f64>,
}

/// A run's deployment measurement.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Measurement {
    /// The task.
    pub task: String,
    /// The run's serving mode.
    pub serving: Serving,
    /// The success level.
    pub level: f64,
    /// Stored episodes.
    pub episodes: u64,
    /// Training iterations.
    pub iterations: u64,
    /// When the level was first reached (`null`: never).
    pub reached: Option<Reach>,
    /// Every greedy episode from `t0` on.
    pub bad: Share,
    /// The same without trial episodes: those of a version that was neither the champion at
    /// the episode nor an earlier one (challenger evaluations). Equal to `bad` under newest
    /// serving, which has no trials.
    pub bad_without_trials: Share,
    /// The champions from `t0` on, in order (champion serving).
    pub champions: Vec<VersionSuccess>,
    /// Their lowest `S` over their highest (champion serving, once reached).
    pub stability: Option<f64>,
    /// What the robots ran as their deployed controller, the quantised baseline counted
    /// (champion serving).
    pub with_baseline: Option<WithBaseline>,
}

/// The deployment measured with the quantised baseline as the deployed controller until the
/// first champion: it is what the robots run greedily then, and it may be at the level itself.
/// The deployed controller at an episode is the version of the last deploying event before
/// it, or the baseline before any; a greedy episode (`evaluate` or `baseline`) is bad when its
/// controller's success is under [`BAD_FRACTION`] of the deployed one's. Trials are counted.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct WithBaseline {
    /// The baseline's success on its own episodes (`null` without any).
    pub baseline_success: Option<f64>,
    /// The first stored-episode index from which the deployed controller is at the level:
    /// 0 when the baseline is, else the reach point of a champion (`null`: never).
    pub reached_episode: Option<u64>,
    /// Training iterations whose phase used at most that many episodes.
    pub reached_iterations: Option<u64>,
    /// Every greedy episode from there on, trials included.
    pub bad: Share,
}

/// The demo's deployment measurement (`--report-json`).
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    /// The serving mode of every run.
    pub serving: Serving,
    /// `--seed`, if given.
    pub seed: Option<u64>,
    /// `--iterations`, if given.
    pub iterations: Option<u64>,
    /// One measurement per task.
    pub tasks: Vec<Measurement>,
    /// The runs that could not be measured, and why.
    pub errors: Vec<String>,
}

/// Each version's success `S` under `serving`.
pub fn successes(versions: &[VersionStats], serving: Serving) -> HashMap<Version, f64> {
    versions
        .iter()
        .filter_map(|v| {
            let purposes = match serving {
                Serving::Champion => vec![&v.evaluate],
                Serving::Newest => vec![&v.evaluate, &v.explore],
            };
            let reported: u64 = purposes.iter().map(|p| p.reported).sum();
            let succeeded: f64 = purposes
                .iter()
                .map(|p| p.success_rate.unwrap_or(0.0) * p.reported as f64)
                .sum();
            let version = v.version?;
            (reported > 0).then(|| (version, succeeded / reported as f64))
        })
        .collect()
}

/// The version an event deploys, if it changes what the robots run greedily.
fn deploys(e: &DeploymentEvent) -> Option<Option<Version>> {
    match e.kind {
        EventKind::Promote | EventKind::Rollback | EventKind::Unpin => Some(e.champion),
        EventKind::Pin => Some(e.version),
        EventKind::Trial | EventKind::Retire => None,
    }
}

/// Measures one run of `task` at `level`.
pub fn measure(task: &str, serving: Serving, level: f64, run: RunRecord<'_>) -> Measurement {
    let s = successes(run.versions, serving);
    let mut episodes: Vec<&EpisodeSummary> = run.episodes.iter().collect();
    episodes.sort_by_key(|e| e.index);
    let mut events: Vec<&DeploymentEvent> = run.events.iter().collect();
    events.sort_by_key(|e| e.seq);
    let at_level = |v: Version| s.get(&v).is_some_and(|&x| x >= level);

    // The reach point, and the event that made it (champion serving).
    let (reach, reach_seq) = match serving {
        Serving::Champion => events
            .iter()
            .filter(|e| matches!(e.kind, EventKind::Promote | EventKind::Rollback))
            .find_map(|e| {
                let c = e.champion.filter(|&c| at_level(c))?;
                Some(((e.episodes, c), Some(e.seq)))
            })
            .unzip(),
        Serving::Newest => (
            episodes.iter().find_map(|e| {
                let v = e.policy_version.filter(|&v| at_level(v))?;
                Some((e.index, v))
            }),
            None,
        ),
    };
    let reached = reach.map(|(t0, version)| Reach {
        episode: t0,
        version,
        success: s[&version],
        iterations: run.metrics.iter().filter(|m| m.episodes <= t0).count() as u64,
    });

    let mut bad = Share::default();
    let mut bad_without_trials = Share::default();
    if let Some((t0, first)) = reach {
        for e in episodes.iter().filter(|e| e.index >= t0) {
            let greedy = match serving {
                Serving::Champion => e.purpose == Purpose::Evaluate,
                Serving::Newest => true,
            };
            let Some(v) = e.policy_version.filter(|_| greedy) else {
                continue;
            };
            // The versions deployed by the events before this episode; the last is the champion.
            let deployed: Vec<Version> = match serving {
                Serving::Champion => events
                    .iter()
                    .filter(|x| x.episodes <= e.index)
                    .filter_map(|x| deploys(x))
                    .flatten()
                    .collect(),
                Serving::Newest => vec![first],
            };
            let (Some(reference), Some(&sv)) = (deployed.last(), s.get(&v)) else {
                continue;
            };
            let Some(&sr) = s.get(reference) else {
                continue;
            };
            let is_bad = sv < BAD_FRACTION * sr;
            bad.count(is_bad);
            let trial = serving == Serving::Champion && !deployed.contains(&v);
            if !trial {
                bad_without_trials.count(is_bad);
            }
        }
    }

    let champions: Vec<VersionSuccess> = match (serving, reach, reach_seq.flatten()) {
        (Serving::Champion, Some((_, first)), Some(seq)) => {
            let later = events
                .iter()
                .filter(|e| e.seq > seq)
                .filter_map(|e| deploys(e))
                .flatten();
            let mut seen = HashSet::new();
            std::iter::once(first)
                .chain(later)
                .filter(|v| seen.insert(*v))
                .map(|version| VersionSuccess {
                    version,
                    success: s.get(&version).copied(),
                })
                .collect()
        }
        _ => Vec::new(),
    };
    let measured: Vec<f64> = champions.iter().filter_map(|c| c.success).collect();
    let max = measured.iter().copied().fold(f64::NAN, f64::max);
    let min = measured.iter().copied().fold(f64::NAN, f64::min);
    let stability = (max > 0.0).then(|| min / max);

    let with_baseline = (serving == Serving::Champion).then(|| {
        let baseline_success = baseline_success(run.versions);
        let start = match baseline_success {
            Some(b) if b >= level => Some(0),
            _ => reach.map(|(t0, _)| t0),
        };
        let mut bad = Share::default();
        for e in episodes
            .iter()
            .filter(|e| start.is_some_and(|t| e.index >= t))
        {
            let ran = match e.purpose {
                Purpose::Evaluate => e.policy_version.and_then(|v| s.get(&v).copied()),
                Purpose::Baseline => baseline_success,
                Purpose::Explore => continue,
            };
            let deployed = events
                .iter()
                .filter(|x| x.episodes <= e.index)
                .filter_map(|x| deploys(x))
                .next_back()
                .flatten();
            let reference = match deployed {
                Some(v) => s.get(&v).copied(),
                None => baseline_success,
            };
            if let (Some(ran), Some(reference)) = (ran, reference) {
                bad.count(ran < BAD_FRACTION * reference);
            }
        }
        WithBaseline {
            baseline_success,
            reached_episode: start,
            reached_iterations: start
                .map(|t| run.metrics.iter().filter(|m| m.episodes <= t).count() as u64),
            bad,
        }
    });

    Measurement {
        task: task.into(),
        serving,
        level,
        episodes: run.episodes.len() as u64,
        iterations: run.metrics.len() as u64,
        reached,
        bad,
        bad_without_trials,
        champions,
        stability,
        with_baseline,
    }
}

/// The success rate of the run's baseline episodes, over every version row.
fn baseline_success(versions: &[VersionStats]) -> Option<f64> {
    let reported: u64 = versions.iter().map(|v| v.baseline.reported).sum();
    let succeeded: f64 = versions
        .iter()
        .map(|v| v.baseline.success_rate.unwrap_or(0.0) * v.baseline.reported as f64)
        .sum();
    (reported > 0).then(|| succeeded / reported as f64)
}

fn percent(share: &Share) -> String {
    match share.share {
        Some(x) => format!("{:.1} % ({} of {})", 100.0 * x, share.bad, share.episodes),
        None => "no greedy episodes".into(),
    }
}

impl Measurement {
    /// The report's lines for this run.
    pub fn lines(&self) -> Vec<String> {
        let serving = match self.serving {
            Serving::Champion => "champion",
            Serving::Newest => "newest",
        };
        let head = format!(
            "  deployment ({serving} serving, level {:.1} % success):",
            100.0 * self.level
        );
        let Some(r) = &self.reached else {
            let mut lines = vec![
                head,
                format!(
                    "    the level was not reached by a learned version ({} episodes, {} iterations)",
                    self.episodes, self.iterations
                ),
            ];
            lines.extend(self.with_baseline_line());
            return lines;
        };
        let mut lines = vec![
            head,
            format!(
                "    reached by v{} ({:.1} %) at episode {} after {} of {} iterations",
                r.version,
                100.0 * r.success,
                r.episode,
                r.iterations,
                self.iterations
            ),
            format!(
                "    greedy episodes since by a version under {:.0} % of the reference's success: {}",
                100.0 * BAD_FRACTION,
                percent(&self.bad)
            ),
        ];
        if self.serving == Serving::Champion {
            lines.push(format!(
                "    the same without the challengers' trial episodes: {}",
                percent(&self.bad_without_trials)
            ));
            let champions: Vec<String> = self
                .champions
                .iter()
                .map(|c| match c.success {
                    Some(x) => format!("v{} {:.1} %", c.version, 100.0 * x),
                    None => format!("v{} -", c.version),
                })
                .collect();
            lines.push(format!(
                "    champions since: {}; lowest over highest success {}",
                champions.join(", "),
                self.stability.map_or("-".into(), |x| format!("{x:.3}"))
            ));
        }
        lines.extend(self.with_baseline_line());
        lines
    }

    /// The line of [`WithBaseline`], under champion serving.
    fn with_baseline_line(&self) -> Option<String> {
        let w = self.with_baseline.as_ref()?;
        let baseline = w
            .baseline_success
            .map_or("not measured".into(), |b| format!("{:.1} %", 100.0 * b));
        Some(match w.reached_episode {
            Some(t) => format!(
                "    the quantised baseline counted ({baseline}): at the level from episode {t}, \
                 after {} iterations; greedy episodes since, trials included, by a controller \
                 under {:.0} % of the deployed one's success: {}",
                w.reached_iterations.unwrap_or(0),
                100.0 * BAD_FRACTION,
                percent(&w.bad)
            ),
            None => format!(
                "    the quantised baseline counted ({baseline}): the deployed controller never \
                 reached the level"
            ),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use qbatch_core::wire::VersionPurposeStats;

    fn v(n: u64) -> Version {
        Version::new(n)
    }

    fn ep(index: u64, purpose: Purpose, version: Option<u64>) -> EpisodeSummary {
        EpisodeSummary {
            id: format!("e{index}").into(),
            index,
            steps: 10,
            terminal: false,
            policy_version: version.map(Version::new),
            purpose,
            mean_cost: 0.01,
            success: Some(true),
            created_at: "2026-01-01T00:00:00Z".into(),
        }
    }

    fn purpose(success: f64, reported: u64) -> VersionPurposeStats {
        VersionPurposeStats {
            episodes: reported,
            mean_cost_per_cycle: None,
            cost_sd: None,
            success_rate: (reported > 0).then_some(success),
            reported,
        }
    }

    /// Version `v` with its evaluate and explore success over 20 episodes each.
    fn version(v: u64, evaluate: f64, explore: f64) -> VersionStats {
        VersionStats {
            version: Some(Version::new(v)),
            iteration: Some(v),
            explore: purpose(explore, 20),
            evaluate: purpose(evaluate, 20),
            baseline: purpose(0.0, 0),
        }
    }

    fn event(seq: u64, kind: EventKind, version: u64, champion: u64, at: u64) -> DeploymentEvent {
        DeploymentEvent {
            run_id: "r".into(),
            seq,
            kind,
            version: Some(Version::new(version)),
            previous_champion: None,
            champion: Some(Version::new(champion)),
            actor: "referee".into(),
            figures: None,
            episodes: at,
            time: "2026-01-01T00:00:00Z".into(),
        }
    }

    /// One phase a dozen episodes.
    fn metrics(n: u64) -> Vec<MetricEntry> {
        (1..=n)
            .map(|i| MetricEntry {
                iteration: i,
                policy_version: Some(Version::new(i)),
                episodes: 12 * i,
                transitions: 0,
                mean_cost_per_cycle: None,
                success_rate: None,
                fit_loss: None,
                fit_seconds: 0.0,
                diverged: false,
                time: String::new(),
            })
            .collect()
    }

    fn run<'a>(
        episodes: &'a [EpisodeSummary],
        versions: &'a [VersionStats],
        metrics: &'a [MetricEntry],
        events: &'a [DeploymentEvent],
    ) -> RunRecord<'a> {
        RunRecord {
            episodes,
            versions,
            metrics,
            events,
        }
    }

    #[test]
    fn with_the_baseline_counted_the_robots_are_at_the_level_from_the_start_and_trials_count() {
        let baseline = |success| VersionStats {
            version: None,
            iteration: None,
            explore: purpose(0.0, 0),
            evaluate: purpose(0.0, 0),
            baseline: purpose(success, 10),
        };
        // v1 (50 %) is tried and retired while the baseline is deployed; v2 (100 %) takes over.
        let events = [
            event(1, EventKind::Trial, 1, 0, 0),
            event(2, EventKind::Retire, 1, 0, 20),
            event(3, EventKind::Trial, 2, 0, 20),
            event(4, EventKind::Promote, 2, 2, 40),
        ];
        let episodes: Vec<EpisodeSummary> = (0..60)
            .map(|i| match i {
                _ if i % 3 == 0 => ep(i, Purpose::Explore, Some(2)),
                0..20 if i % 2 == 0 => ep(i, Purpose::Baseline, None),
                0..20 => ep(i, Purpose::Evaluate, Some(1)),
                _ => ep(i, Purpose::Evaluate, Some(2)),
            })
            .collect();
        let m = metrics(5);
        let measured = |baseline_success| {
            let versions = [
                baseline(baseline_success),
                version(1, 0.5, 0.5),
                version(2, 1.0, 1.0),
            ];
            measure(
                "rotate",
                Serving::Champion,
                ROTATE_LEVEL,
                run(&episodes, &versions, &m, &events),
            )
            .with_baseline
            .expect("champion serving")
        };
        let at_level = measured(1.0);
        assert_eq!(at_level.reached_episode, Some(0));
        assert_eq!(at_level.reached_iterations, Some(0));
        // Greedy: 13 of 0..20 (7 of v1's trial, all bad; 6 baseline) and 27 of 20..60 (v2).
        assert_eq!((at_level.bad.episodes, at_level.bad.bad), (40, 7));
        // A baseline under the level: counted from v2's promotion at 40, as the learned reach.
        let below = measured(0.5);
        assert_eq!(below.baseline_success, Some(0.5));
        assert_eq!(
            (below.reached_episode, below.reached_iterations),
            (Some(40), Some(3))
        );
        assert_eq!((below.bad.episodes, below.bad.bad), (14, 0));
    }

    #[test]
    fn the_level_is_fixed_for_rotate_and_the_hand_coded_controllers_elsewhere() {
        assert_eq!(level(TaskName::Rotate, 0.4), 0.95);
        assert_eq!(level(TaskName::Dribble, 0.4), 0.4);
        assert_eq!(level(TaskName::Pass, 0.75), 0.75);
    }

    #[test]
    fn success_is_evaluated_under_champion_serving_and_over_every_episode_under_newest() {
        let mut v = version(1, 1.0, 0.5);
        v.explore = purpose(0.5, 60);
        let s = successes(&[v.clone()], Serving::Champion);
        assert_eq!(s[&Version::new(1)], 1.0);
        // (20 × 1.0 + 60 × 0.5) / 80.
        let s = successes(&[v], Serving::Newest);
        assert!((s[&Version::new(1)] - 0.625).abs() < 1e-12);
        let none = VersionStats {
            version: None,
            ..version(0, 1.0, 1.0)
        };
        assert!(successes(&[none], Serving::Champion).is_empty());
    }

    /// Versions swing: v2 and v4 succeed, v3 and v5 do not; v1 is mediocre.
    fn swinging() -> Vec<VersionStats> {
        vec![
            version(1, 0.5, 0.4),
            version(2, 1.0, 0.98),
            version(3, 0.3, 0.3),
            version(4, 0.96, 0.96),
            version(5, 0.5, 0.5),
        ]
    }

    #[test]
    fn the_champion_passes_where_newest_serving_runs_bad_versions() {
        let versions = swinging();
        // Champion serving: v1 promoted at 12, v2 at 36; v3's trial is cut short (two episodes),
        // v4 is promoted at 72, v5's trial gets two episodes.
        let events = [
            event(1, EventKind::Trial, 1, 0, 0),
            event(2, EventKind::Promote, 1, 1, 12),
            event(3, EventKind::Trial, 2, 1, 12),
            event(4, EventKind::Promote, 2, 2, 36),
            event(5, EventKind::Trial, 3, 2, 36),
            event(6, EventKind::Retire, 3, 2, 40),
            event(7, EventKind::Trial, 4, 2, 40),
            event(8, EventKind::Promote, 4, 4, 72),
            event(9, EventKind::Trial, 5, 4, 72),
            event(10, EventKind::Retire, 5, 4, 76),
        ];
        let mut episodes = Vec::new();
        for i in 0..120 {
            let (purpose, version) = match i {
                _ if i % 3 == 0 => (Purpose::Explore, Some(5)),
                0..12 => (Purpose::Baseline, None),
                12..36 => (Purpose::Evaluate, Some(if i % 2 == 0 { 1 } else { 2 })),
                36..38 => (Purpose::Evaluate, Some(3)),
                38..72 => (Purpose::Evaluate, Some(if i % 2 == 0 { 2 } else { 4 })),
                72..74 => (Purpose::Evaluate, Some(5)),
                _ => (Purpose::Evaluate, Some(4)),
            };
            episodes.push(ep(i, purpose, version));
        }
        let m = metrics(9);
        let champion = measure(
            "rotate",
            Serving::Champion,
            ROTATE_LEVEL,
            run(&episodes, &versions, &m, &events),
        );
        let reached = champion.reached.clone().unwrap();
        assert_eq!((reached.episode, reached.version), (36, v(2)));
        // Phases used 12, 24, 36 episodes by then.
        assert_eq!(reached.iterations, 3);
        // Greedy from 36: 56 of the 84 episodes (the rest explore); v3 and v5 run 1 + 1 of them
        // (36..38 and 72..74 minus the exploring 36 and 72).
        assert_eq!(champion.bad.episodes, 56);
        assert_eq!(champion.bad.bad, 2);
        assert!(champion.bad.share.unwrap() <= 0.05, "{:?}", champion.bad);
        // Without trials: v3, v5 and v4 before its promotion (38..72, odd, not a multiple of 3).
        let v4_trial = (38..72).filter(|i| i % 2 == 1 && i % 3 != 0).count() as u64;
        assert_eq!(champion.bad_without_trials.episodes, 56 - 2 - v4_trial);
        assert_eq!(champion.bad_without_trials.bad, 0);
        assert_eq!(
            champion.champions,
            vec![
                VersionSuccess {
                    version: v(2),
                    success: Some(1.0)
                },
                VersionSuccess {
                    version: v(4),
                    success: Some(0.96)
                },
            ]
        );
        assert!((champion.stability.unwrap() - 0.96).abs() < 1e-12);

        // Newest serving: every episode explores with the newest version.
        let newest_episodes: Vec<_> = (0..120)
            .map(|i| ep(i, Purpose::Explore, Some(1 + i / 24)))
            .collect();
        let newest = measure(
            "rotate",
            Serving::Newest,
            ROTATE_LEVEL,
            run(&newest_episodes, &versions, &m, &[]),
        );
        let reached = newest.reached.clone().unwrap();
        // v2 (0.99 over all its episodes) runs from episode 24.
        assert_eq!((reached.episode, reached.version), (24, v(2)));
        assert_eq!(reached.iterations, 2);
        // From 24: v2 24, v3 24 (bad), v4 24, v5 24 (bad).
        assert_eq!((newest.bad.episodes, newest.bad.bad), (96, 48));
        assert_eq!(newest.bad_without_trials, newest.bad);
        assert!(newest.champions.is_empty() && newest.stability.is_none());
        let lines = newest.lines().join("\n");
        assert!(lines.contains("reached by v2 (99.0 %) at episode 24 after 2 of 9 iterations"));
        assert!(lines.contains("success: 50.0 % (48 of 96)"), "{lines}");
        assert!(!lines.contains("champions since"));
    }

    #[test]
    fn trial_episodes_are_counted_apart_from_the_champions_own() {
        let versions = swinging();
        // v1 is champion from 0, v2 from 5; v3's long trial runs 10 bad episodes, two more arrive
        // after its retirement; after v4's promotion an agent still runs v2 once and the former
        // champion v1 once.
        let events = [
            event(1, EventKind::Promote, 1, 1, 0),
            event(2, EventKind::Promote, 2, 2, 5),
            event(3, EventKind::Trial, 3, 2, 5),
            event(4, EventKind::Retire, 3, 2, 25),
            event(5, EventKind::Trial, 4, 2, 27),
            event(6, EventKind::Promote, 4, 4, 47),
        ];
        let mut episodes: Vec<_> = (0..5).map(|i| ep(i, Purpose::Evaluate, Some(1))).collect();
        for i in 5..25 {
            episodes.push(ep(
                i,
                Purpose::Evaluate,
                Some(if i % 2 == 1 { 2 } else { 3 }),
            ));
        }
        episodes.extend([25, 26].map(|i| ep(i, Purpose::Evaluate, Some(3))));
        for i in 27..47 {
            episodes.push(ep(
                i,
                Purpose::Evaluate,
                Some(if i % 2 == 1 { 2 } else { 4 }),
            ));
        }
        episodes.push(ep(47, Purpose::Evaluate, Some(2)));
        episodes.push(ep(48, Purpose::Evaluate, Some(1)));
        episodes.extend((49..60).map(|i| ep(i, Purpose::Evaluate, Some(4))));
        let m = metrics(5);
        let got = measure(
            "pass",
            Serving::Champion,
            0.9,
            run(&episodes, &versions, &m, &events),
        );
        let reached = got.reached.clone().unwrap();
        assert_eq!((reached.episode, reached.version), (5, v(2)));
        assert_eq!(reached.iterations, 0, "no phase had used 5 episodes");
        // From 5: 55 greedy episodes; bad: v3's 10 + 2, and v1 against champion v4.
        assert_eq!((got.bad.episodes, got.bad.bad), (55, 13));
        // Without trials: v3's 12 and v4's 10 trial episodes are left out; v1 was a champion.
        assert_eq!(
            (got.bad_without_trials.episodes, got.bad_without_trials.bad),
            (33, 1)
        );
        let lines = got.lines().join("\n");
        assert!(lines.contains("23.6 % (13 of 55)"), "{lines}");
        assert!(
            lines.contains("without the challengers' trial episodes: 3.0 % (1 of 33)"),
            "{lines}"
        );
        assert!(
            lines.contains(
                "champions since: v2 100.0 %, v4 96.0 %; lowest over highest success 0.960"
            ),
            "{lines}"
        );
    }

    #[test]
    fn a_level_never_reached_measures_nothing_after_it() {
        let versions = swinging();
        let events = [event(1, EventKind::Promote, 1, 1, 10)];
        let episodes: Vec<_> = (0..30).map(|i| ep(i, Purpose::Evaluate, Some(1))).collect();
        let m = metrics(2);
        let got = measure(
            "dribble",
            Serving::Champion,
            0.8,
            run(&episodes, &versions, &m, &events),
        );
        assert!(got.reached.is_none() && got.stability.is_none());
        assert_eq!(got.bad, Share::default());
        assert_eq!(
            got.lines()[1],
            "    the level was not reached by a learned version (30 episodes, 2 iterations)"
        );
        assert_eq!(
            got.lines()[2],
            "    the quantised baseline counted (not measured): the deployed controller never \
             reached the level"
        );
        // A rollback to a good champion reaches it.
        let events = [
            event(1, EventKind::Promote, 2, 2, 10),
            event(2, EventKind::Promote, 3, 3, 20),
            event(3, EventKind::Rollback, 2, 2, 25),
        ];
        let got = measure(
            "dribble",
            Serving::Champion,
            1.0,
            run(&episodes, &versions, &m, &events),
        );
        assert_eq!(got.reached.unwrap().episode, 10);
        // v2, then v3, then v2 again: counted once.
        assert_eq!(got.champions.len(), 2);
        assert!((got.stability.unwrap() - 0.3).abs() < 1e-12);
    }

    #[test]
    fn a_pinned_version_is_the_reference_while_pinned() {
        let versions = swinging();
        let mut pin = event(3, EventKind::Pin, 5, 2, 10);
        pin.actor = "admin".into();
        let events = [
            event(1, EventKind::Promote, 1, 1, 0),
            event(2, EventKind::Promote, 2, 2, 0),
            pin,
            event(4, EventKind::Unpin, 5, 2, 20),
        ];
        // v5 runs while pinned (it is the reference then); the former champion v1 runs after the
        // unpin, against champion v2 again.
        let episodes: Vec<_> = (0..30)
            .map(|i| {
                let v = match i {
                    0..10 => 2,
                    10..20 => 5,
                    _ => 1,
                };
                ep(i, Purpose::Evaluate, Some(v))
            })
            .collect();
        let m = metrics(2);
        let got = measure(
            "rotate",
            Serving::Champion,
            ROTATE_LEVEL,
            run(&episodes, &versions, &m, &events),
        );
        assert_eq!((got.bad.episodes, got.bad.bad), (30, 10));
        assert_eq!(got.bad_without_trials, got.bad, "no trials here");
        assert!((got.stability.unwrap() - 0.5).abs() < 1e-12);
    }
}
