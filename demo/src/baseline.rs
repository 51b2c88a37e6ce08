//! The champion against the quantised baseline (the robots' own controller through the action
//! set, `docs/deployment.md`, "Two references") as the server measured them on the robots' own
//! episodes (`deployment.champion_vs_baseline` of the run summary).

use qbatch_core::wire::{BaselineComparison, Interval, Serving};

use crate::admin::Summary;

fn rate(x: Option<f64>) -> String {
    x.map_or("not reported".into(), |x| format!("{:.1} %", 100.0 * x))
}

fn interval(i: &Interval, scale: f64, digits: usize) -> String {
    format!(
        "{:+.digits$} ({:.0} % interval {:+.digits$} to {:+.digits$})",
        scale * i.estimate,
        100.0 * i.confidence,
        scale * i.low,
        scale * i.high,
    )
}

/// The report's lines: each side's episodes and success, the cost advantage and the success
/// difference with their intervals, and the verdict.
pub fn lines(summary: &Summary) -> Vec<String> {
    let Some(status) = &summary.deployment else {
        return vec![
            "  champion against the quantised baseline: the server reports no deployment".into(),
        ];
    };
    if status.deployment.config.serving == Serving::Newest {
        return vec!["  champion against the quantised baseline: none (newest serving)".into()];
    }
    let champion = summary
        .deployed_version
        .map_or("the champion".into(), |v| format!("champion v{v}"));
    let Some(c) = &status.champion_vs_baseline else {
        return vec![format!(
            "  {champion} against the quantised baseline: not measured yet (each needs 2 episodes)"
        )];
    };
    comparison_lines(&champion, c)
}

fn comparison_lines(champion: &str, c: &BaselineComparison) -> Vec<String> {
    let cost = c
        .cost_advantage
        .as_ref()
        .map_or("-".into(), |i| interval(i, 1.0, 4));
    let success = c
        .success_difference
        .as_ref()
        .map_or("-".into(), |i| interval(i, 100.0, 1));
    vec![
        format!("  {champion} against the quantised baseline (the robots' episodes):"),
        format!(
            "    champion {:>6} evaluation episodes, success {}",
            c.champion_episodes,
            rate(c.champion_success)
        ),
        format!(
            "    baseline {:>6} baseline episodes,   success {}",
            c.baseline_episodes,
            rate(c.baseline_success)
        ),
        format!("    cost advantage per cycle (baseline minus champion) {cost}"),
        format!("    success difference (champion minus baseline, points) {success}"),
        format!("    verdict: {}", c.verdict),
    ]
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use qbatch_core::wire::{Deployment, DeploymentConfig, DeploymentStatus, Version};

    /// A summary of a run serving `serving` with `deployed` and `vs`.
    pub(crate) fn summary(
        serving: Serving,
        deployed: Option<u64>,
        vs: Option<BaselineComparison>,
    ) -> Summary {
        Summary {
            id: "r".into(),
            iterations: 3,
            episodes: 40,
            policy_version: Some(3),
            deployed_version: deployed,
            deployment: Some(DeploymentStatus {
                deployment: Deployment {
                    revision: 0,
                    champion: deployed.map(Version::new),
                    challenger: None,
                    pinned: None,
                    newest: Some(Version::new(3)),
                    config: DeploymentConfig {
                        serving,
                        ..DeploymentConfig::default()
                    },
                },
                champion_vs_baseline: vs,
                agents: Vec::new(),
            }),
            spec: serde_json::Value::Null,
        }
    }

    #[test]
    fn the_champions_figures_stand_against_the_baselines() {
        let vs = BaselineComparison {
            champion_episodes: 412,
            baseline_episodes: 61,
            champion_success: Some(0.971),
            baseline_success: Some(0.885),
            cost_advantage: Some(Interval {
                estimate: 0.0012,
                low: 0.0004,
                high: 0.002,
                confidence: 0.95,
            }),
            success_difference: Some(Interval {
                estimate: 0.086,
                low: 0.01,
                high: 0.162,
                confidence: 0.95,
            }),
            verdict: "better".into(),
        };
        let got = lines(&summary(Serving::Champion, Some(7), Some(vs))).join("\n");
        for want in [
            "  champion v7 against the quantised baseline (the robots' episodes):",
            "    champion    412 evaluation episodes, success 97.1 %",
            "    baseline     61 baseline episodes,   success 88.5 %",
            "cost advantage per cycle (baseline minus champion) +0.0012 (95 % interval +0.0004 to +0.0020)",
            "success difference (champion minus baseline, points) +8.6 (95 % interval +1.0 to +16.2)",
            "    verdict: better",
        ] {
            assert!(got.contains(want), "{want:?} in\n{got}");
        }
    }

    #[test]
    fn missing_figures_say_why() {
        assert_eq!(
            lines(&summary(Serving::Champion, None, None)),
            [
                "  the champion against the quantised baseline: not measured yet (each needs 2 episodes)"
            ]
        );
        assert_eq!(
            lines(&summary(Serving::Newest, None, None)),
            ["  champion against the quantised baseline: none (newest serving)"]
        );
        let mut bare = summary(Serving::Champion, None, None);
        bare.deployment = None;
        assert!(lines(&bare)[0].contains("no deployment"));
    }
}
