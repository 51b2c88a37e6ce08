//! What the robots learned: the version they run (the run summary's deployed version, or the
//! newest under newest serving), and the run's best one, each evaluated
//! in-process against the task's continuous hand-coded controller on the same fresh starts (starts no
//! agent trained on). The simulations run off the async runtime (`spawn_blocking`); the
//! hand-coded controller's episodes and every version's comparison are computed once.

use std::collections::HashMap;
use std::sync::Arc;

use anyhow::Context;
use qbatch_core::presets::TaskName;
use qbatch_core::wire::{Serving, Version};
use qbatch_core::{PolicyDocument, TaskSpec};
use qbatch_lab::evaluation::{hand_coded_runs, policy_from_document, policy_runs, start_seeds};
use qbatch_sim::tasks::runner::EpisodeRun;

use crate::admin::Summary;
use crate::comparison::Comparison;

/// Starts per comparison in the progress lines.
pub const LIVE_STARTS: usize = 40;
/// Starts per comparison in the final report.
pub const FINAL_STARTS: usize = 200;
/// The seed of the evaluation starts; the agents draw theirs at random, so these are fresh.
const START_SEED: u64 = 0x0051_EA7C_5EED;

/// What a run's robots run greedily, from its summary.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Robots {
    /// This version, in this role (`champion`, `pinned` or, under newest serving, `newest`).
    Run(u64, &'static str),
    /// Nothing yet, and what runs instead.
    Nothing(&'static str),
}

/// What the robots of the run with `summary` run: the deployed version (the champion or a pin)
/// under champion serving, the newest under newest serving. The serving mode is the summary's,
/// or `requested` when the server reports no deployment.
pub fn robots(summary: &Summary, requested: Serving) -> Robots {
    let deployment = summary.deployment.as_ref().map(|d| &d.deployment);
    let serving = deployment.map_or(requested, |d| d.config.serving);
    match serving {
        Serving::Newest => summary
            .policy_version
            .map_or(Robots::Nothing("no policy yet"), |v| {
                Robots::Run(v, "newest")
            }),
        Serving::Champion => match summary.deployed_version {
            Some(v) if deployment.is_some_and(|d| d.pinned == Some(Version::new(v))) => {
                Robots::Run(v, "pinned")
            }
            Some(v) => Robots::Run(v, "champion"),
            None => Robots::Nothing("no version deployed yet (the quantised baseline runs)"),
        },
    }
}

/// Version `version` of the run, `None` on `404`.
async fn version_policy(
    http: &reqwest::Client,
    base: &str,
    run_id: &str,
    version: u64,
) -> anyhow::Result<Option<PolicyDocument>> {
    fetch_document(
        http,
        &format!("{base}/api/runs/{run_id}/policies/{version}"),
    )
    .await
}

/// The run's best-measured version (the server's pick), `None` while nothing is published.
async fn best_policy(
    http: &reqwest::Client,
    base: &str,
    run_id: &str,
) -> anyhow::Result<Option<PolicyDocument>> {
    fetch_document(http, &format!("{base}/api/runs/{run_id}/policy?best=true")).await
}

/// What a run's robots run and the best version, each against the continuous hand-coded
/// controller.
#[derive(Clone, Debug)]
pub struct Learned {
    /// The version the robots run.
    pub deployed: Comparison,
    /// Its role: `champion`, `pinned` or `newest`.
    pub role: &'static str,
    /// The best-measured version (the server's pick), when it is another one.
    pub best: Option<Comparison>,
}

/// Evaluates runs' policies, remembering what it computed.
#[derive(Default)]
pub struct Evaluator {
    hand_coded: HashMap<(&'static str, usize), Arc<Vec<EpisodeRun>>>,
    comparisons: HashMap<(String, u64, usize), Comparison>,
}

impl Learned {
    /// `robots run champion v5 80 % 0.0123/cycle, best v4 ..., continuous hand-coded 95 %
    /// 0.0100/cycle
    /// (40 starts): worse`: the short form for the progress lines.
    pub fn short(&self) -> String {
        let d = &self.deployed;
        let best = self
            .best
            .as_ref()
            .map(|b| format!(", best {}", b.short()))
            .unwrap_or_default();
        format!(
            "robots run {} {}{best}, continuous hand-coded {:.0} % {:.4}/cycle ({} starts): {}",
            self.role,
            d.short(),
            100.0 * d.hand_coded.success_rate,
            d.hand_coded.cost_per_cycle,
            d.starts,
            d.verdict.word()
        )
    }

    /// The final report's lines: the figures of each controller and the verdicts.
    pub fn report(&self) -> Vec<String> {
        let d = &self.deployed;
        let row = |label: String, f: &crate::comparison::Figures| {
            format!(
                "    {label:<32} success {:>5.1} %, cost per cycle {:.4}",
                100.0 * f.success_rate,
                f.cost_per_cycle
            )
        };
        let mut lines = vec![format!(
            "  what was learned ({} fresh starts, the same for every controller):",
            d.starts
        )];
        lines.push(row(
            format!("robots' v{} ({})", d.version, self.role),
            &d.policy,
        ));
        if let Some(b) = &self.best {
            lines.push(row(format!("best policy v{}", b.version), &b.policy));
        }
        lines.push(row(
            "continuous hand-coded controller".into(),
            &d.hand_coded,
        ));
        lines.push(format!("  verdict: {}", d.verdict_line()));
        if let Some(b) = &self.best {
            lines.push(format!("  best:    {}", b.verdict_line()));
        }
        lines
    }
}

impl Evaluator {
    /// The robots' ([`robots`], `serving` asked for) and the best policy of the run with
    /// `summary` (task `task`) on `starts` starts; `Err` with what runs instead while the robots
    /// run no version.
    pub async fn learned(
        &mut self,
        http: &reqwest::Client,
        base: &str,
        (summary, serving): (&Summary, Serving),
        task: TaskName,
        starts: usize,
    ) -> anyhow::Result<Result<Learned, &'static str>> {
        let run_id = summary.id.as_str();
        let (version, role) = match robots(summary, serving) {
            Robots::Run(version, role) => (version, role),
            Robots::Nothing(why) => return Ok(Err(why)),
        };
        let deployed = version_policy(http, base, run_id, version)
            .await?
            .with_context(|| format!("version {version} of run {run_id} is not served"))?;
        let best = best_policy(http, base, run_id).await?;
        let spec: TaskSpec =
            serde_json::from_value(summary.spec.clone()).context("the run's spec")?;
        let deployed = self.compare(run_id, task, &spec, deployed, starts).await?;
        let best = match best {
            Some(doc) if doc.version != deployed.version => {
                Some(self.compare(run_id, task, &spec, doc, starts).await?)
            }
            _ => None,
        };
        Ok(Ok(Learned {
            deployed,
            role,
            best,
        }))
    }

    /// The hand-coded controller's success on `task`'s first `starts` evaluation starts.
    pub async fn hand_coded_success(
        &mut self,
        task: TaskName,
        starts: usize,
    ) -> anyhow::Result<f64> {
        let runs = self.hand_coded(task, starts).await?;
        let n = runs.len().max(1) as f64;
        Ok(runs.iter().filter(|r| r.measures.success).count() as f64 / n)
    }

    async fn hand_coded(
        &mut self,
        task: TaskName,
        starts: usize,
    ) -> anyhow::Result<Arc<Vec<EpisodeRun>>> {
        let key = (task.name(), starts);
        if let Some(h) = self.hand_coded.get(&key) {
            return Ok(h.clone());
        }
        let runs = tokio::task::spawn_blocking(move || {
            let mut sim = qbatch_sim::tasks::of(task);
            hand_coded_runs(sim.as_mut(), &start_seeds(START_SEED, starts))
        })
        .await?;
        let runs = Arc::new(runs);
        self.hand_coded.insert(key, runs.clone());
        Ok(runs)
    }

    async fn compare(
        &mut self,
        run_id: &str,
        task: TaskName,
        spec: &TaskSpec,
        doc: PolicyDocument,
        starts: usize,
    ) -> anyhow::Result<Comparison> {
        let key = (run_id.to_string(), doc.version, starts);
        if let Some(c) = self.comparisons.get(&key) {
            return Ok(c.clone());
        }
        let hand = self.hand_coded(task, starts).await?;
        let spec = spec.clone();
        let comparison = tokio::task::spawn_blocking(move || {
            let mut policy = policy_from_document(&spec, None, &doc)
                .with_context(|| format!("policy v{} of the {task} run", doc.version))?;
            let mut sim = qbatch_sim::tasks::of(task);
            let runs = policy_runs(sim.as_mut(), &mut policy, &start_seeds(START_SEED, starts));
            anyhow::Ok(Comparison::of(doc.version, &runs, &hand))
        })
        .await??;
        self.comparisons.insert(key, comparison.clone());
        Ok(comparison)
    }
}

/// A policy document, or `None` on `404` (nothing published yet).
async fn fetch_document(
    http: &reqwest::Client,
    url: &str,
) -> anyhow::Result<Option<PolicyDocument>> {
    let response = http.get(url).send().await?;
    if response.status() == reqwest::StatusCode::NOT_FOUND {
        return Ok(None);
    }
    let status = response.status();
    anyhow::ensure!(status.is_success(), "GET {url}: {status}");
    let bytes = response.bytes().await?;
    Ok(Some(
        PolicyDocument::decode(&bytes).with_context(|| format!("GET {url}"))?,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use qbatch_sim::tasks::EpisodeMeasures;

    fn runs(successes: usize, cost: f32) -> Vec<EpisodeRun> {
        (0..10)
            .map(|i| EpisodeRun {
                costs: vec![cost; 20],
                terminal: false,
                measures: EpisodeMeasures {
                    success: i < successes,
                    values: Vec::new(),
                },
                trace: Vec::new(),
            })
            .collect()
    }

    #[test]
    fn the_report_gives_every_controllers_figures_and_the_verdicts() {
        let hand = runs(5, 0.02);
        let learned = Learned {
            deployed: Comparison::of(9, &runs(10, 0.01), &hand),
            role: "champion",
            best: Some(Comparison::of(4, &runs(2, 0.03), &hand)),
        };
        let report = learned.report().join("\n");
        for figure in [
            "(10 fresh starts, the same for every controller)",
            "robots' v9 (champion)            success 100.0 %, cost per cycle 0.0100",
            "best policy v4                   success  20.0 %, cost per cycle 0.0300",
            "continuous hand-coded controller success  50.0 %, cost per cycle 0.0200",
            "verdict: v9 is better than the continuous hand-coded controller: success +50.0 points",
            "best:    v4 is worse than the continuous hand-coded controller: success -30.0 points",
        ] {
            assert!(report.contains(figure), "{figure:?} in\n{report}");
        }
        assert_eq!(
            learned.short(),
            "robots run champion v9 100 % 0.0100/cycle, best v4 20 % 0.0300/cycle, continuous hand-coded 50 % 0.0200/cycle (10 starts): better"
        );
    }

    #[test]
    fn the_robots_run_the_deployed_version_or_the_newest_under_newest_serving() {
        use crate::baseline::tests::summary;
        use qbatch_core::wire::Serving;
        let asked = Serving::Champion;
        assert_eq!(
            robots(&summary(Serving::Champion, Some(2), None), asked),
            Robots::Run(2, "champion")
        );
        assert_eq!(
            robots(&summary(Serving::Champion, None, None), asked),
            Robots::Nothing("no version deployed yet (the quantised baseline runs)")
        );
        let mut pinned = summary(Serving::Champion, Some(1), None);
        if let Some(d) = pinned.deployment.as_mut() {
            d.deployment.pinned = Some(Version::new(1));
        }
        assert_eq!(robots(&pinned, asked), Robots::Run(1, "pinned"));
        // Newest serving runs the newest version (3 in the summary), deployed or not; the
        // summary's mode wins over the one asked for.
        assert_eq!(
            robots(&summary(Serving::Newest, None, None), asked),
            Robots::Run(3, "newest")
        );
        let mut fresh = summary(Serving::Newest, None, None);
        fresh.policy_version = None;
        assert_eq!(robots(&fresh, asked), Robots::Nothing("no policy yet"));
        // A server that reports no deployment: the mode asked for.
        let mut bare = summary(Serving::Champion, Some(2), None);
        bare.deployment = None;
        assert_eq!(robots(&bare, Serving::Newest), Robots::Run(3, "newest"));
        assert_eq!(robots(&bare, Serving::Champion), Robots::Run(2, "champion"));
    }
}
