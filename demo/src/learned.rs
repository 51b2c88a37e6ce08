//! What the robots learned: the policy they run, and the run's best one, each evaluated
//! in-process against the task's hand-coded controller on the same fresh starts (starts no
//! agent trained on). The simulations run off the async runtime (`spawn_blocking`); the
//! hand-coded controller's episodes and every version's comparison are computed once.

use std::collections::HashMap;
use std::sync::Arc;

use anyhow::Context;
use qbatch_core::{PolicyDocument, TaskSpec};
use robot_agent::evaluation::{hand_coded_runs, policy_from_document, policy_runs, start_seeds};
use robot_agent::tasks::runner::EpisodeRun;

use crate::comparison::Comparison;

/// Starts per comparison in the progress lines.
pub const LIVE_STARTS: usize = 40;
/// Starts per comparison in the final report.
pub const FINAL_STARTS: usize = 200;
/// The seed of the evaluation starts; the agents draw theirs at random, so these are fresh.
const START_SEED: u64 = 0x0051_EA7C_5EED;

/// The policy a run's robots run: for now the newest published version, which every agent
/// takes as soon as it has verified it. `None` while nothing is published.
pub async fn deployed_policy(
    http: &reqwest::Client,
    base: &str,
    run_id: &str,
) -> anyhow::Result<Option<PolicyDocument>> {
    fetch_document(http, &format!("{base}/api/runs/{run_id}/policy")).await
}

/// The run's best-measured version (the server's pick), `None` while nothing is published.
async fn best_policy(
    http: &reqwest::Client,
    base: &str,
    run_id: &str,
) -> anyhow::Result<Option<PolicyDocument>> {
    fetch_document(http, &format!("{base}/api/runs/{run_id}/policy?best=true")).await
}

/// What a run's robots run and the best version, each against the hand-coded controller.
#[derive(Clone, Debug)]
pub struct Learned {
    /// The version the robots run.
    pub deployed: Comparison,
    /// The best-measured version (the server's pick), when it is another one.
    pub best: Option<Comparison>,
}

/// Evaluates runs' policies, remembering what it computed.
#[derive(Default)]
pub struct Evaluator {
    hand_coded: HashMap<(String, usize), Arc<Vec<EpisodeRun>>>,
    comparisons: HashMap<(String, u64, usize), Comparison>,
}

impl Learned {
    /// `robots run v5 80 % 0.0123/cycle, best v4 ..., hand-coded 95 % 0.0100/cycle (40 starts):
    /// worse`: the short form for the progress lines.
    pub fn short(&self) -> String {
        let d = &self.deployed;
        let best = self
            .best
            .as_ref()
            .map(|b| format!(", best {}", b.short()))
            .unwrap_or_default();
        format!(
            "robots run {}{best}, hand-coded {:.0} % {:.4}/cycle ({} starts): {}",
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
                "    {label:<22} success {:>5.1} %, cost per cycle {:.4}",
                100.0 * f.success_rate,
                f.cost_per_cycle
            )
        };
        let mut lines = vec![format!(
            "  what was learned ({} fresh starts, the same for every controller):",
            d.starts
        )];
        lines.push(row(format!("robots' policy v{}", d.version), &d.policy));
        if let Some(b) = &self.best {
            lines.push(row(format!("best policy v{}", b.version), &b.policy));
        }
        lines.push(row("hand-coded controller".into(), &d.hand_coded));
        lines.push(format!("  verdict: {}", d.verdict_line()));
        if let Some(b) = &self.best {
            lines.push(format!("  best:    {}", b.verdict_line()));
        }
        lines
    }
}

impl Evaluator {
    /// The robots' and the best policy of run `run_id` (task `task`) on `starts` starts; `None`
    /// while the run has no policy.
    pub async fn learned(
        &mut self,
        http: &reqwest::Client,
        base: &str,
        run_id: &str,
        task: &str,
        starts: usize,
    ) -> anyhow::Result<Option<Learned>> {
        let Some(deployed) = deployed_policy(http, base, run_id).await? else {
            return Ok(None);
        };
        let best = best_policy(http, base, run_id).await?;
        let spec = run_spec(http, base, run_id).await?;
        let deployed = self.compare(run_id, task, &spec, deployed, starts).await?;
        let best = match best {
            Some(doc) if doc.version != deployed.version => {
                Some(self.compare(run_id, task, &spec, doc, starts).await?)
            }
            _ => None,
        };
        Ok(Some(Learned { deployed, best }))
    }

    async fn compare(
        &mut self,
        run_id: &str,
        task: &str,
        spec: &TaskSpec,
        doc: PolicyDocument,
        starts: usize,
    ) -> anyhow::Result<Comparison> {
        let key = (run_id.to_string(), doc.version, starts);
        if let Some(c) = self.comparisons.get(&key) {
            return Ok(c.clone());
        }
        let hand_key = (task.to_string(), starts);
        let hand = match self.hand_coded.get(&hand_key) {
            Some(h) => h.clone(),
            None => {
                let task = task.to_string();
                let runs = tokio::task::spawn_blocking(move || {
                    let mut sim = robot_agent::tasks::for_evaluation(&task, false)?;
                    anyhow::Ok(hand_coded_runs(
                        sim.as_mut(),
                        &start_seeds(START_SEED, starts),
                    ))
                })
                .await??;
                let runs = Arc::new(runs);
                self.hand_coded.insert(hand_key, runs.clone());
                runs
            }
        };
        let (task, spec) = (task.to_string(), spec.clone());
        let comparison = tokio::task::spawn_blocking(move || {
            let mut policy = policy_from_document(&spec, None, &doc)
                .with_context(|| format!("policy v{} of the {task} run", doc.version))?;
            let mut sim = robot_agent::tasks::for_evaluation(&task, false)?;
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

/// The run's task spec, as the server validated it.
async fn run_spec(http: &reqwest::Client, base: &str, run_id: &str) -> anyhow::Result<TaskSpec> {
    let summary = crate::admin::summary(http, base, run_id).await?;
    serde_json::from_value(summary.spec).context("the run's spec")
}

#[cfg(test)]
mod tests {
    use super::*;
    use robot_agent::tasks::EpisodeMeasures;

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
            best: Some(Comparison::of(4, &runs(2, 0.03), &hand)),
        };
        let report = learned.report().join("\n");
        for figure in [
            "(10 fresh starts, the same for every controller)",
            "robots' policy v9      success 100.0 %, cost per cycle 0.0100",
            "best policy v4         success  20.0 %, cost per cycle 0.0300",
            "hand-coded controller  success  50.0 %, cost per cycle 0.0200",
            "verdict: v9 is better than the hand-coded controller: success +50.0 points",
            "best:    v4 is worse than the hand-coded controller: success -30.0 points",
        ] {
            assert!(report.contains(figure), "{figure:?} in\n{report}");
        }
        assert_eq!(
            learned.short(),
            "robots run v9 100 % 0.0100/cycle, best v4 20 % 0.0300/cycle, hand-coded 50 % 0.0200/cycle (10 starts): better"
        );
    }
}
