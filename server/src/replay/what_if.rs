//! The what-if: the run's stored episodes replayed under another rule, regime or spec patch,
//! with the learning curve of the original (its stored iterations and versions) beside the
//! alternative's.

use std::io::Write;
use std::path::Path;

use anyhow::anyhow;
use qbatch_core::presets::{Regime, TaskName};
use qbatch_core::{PolicyDocument, TaskSpec, UpdateRule};

use super::check::describe;
use super::curve::{self, Curve, CurvePoint, EvalSet};
use super::phases::{ReplayPlan, replay};
use super::record::TrainingRecord;

/// What the alternative changes in the run's spec, applied in this order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Alternative {
    /// The built-in regime's learner settings (its network's ensemble size and fit).
    pub preset: Option<Regime>,
    /// A spec patch ([`qbatch_sim::tasks::patched_spec`]: the state size and actions stay).
    pub patch: Option<serde_json::Value>,
    /// The update rule.
    pub rule: Option<UpdateRule>,
}

impl Alternative {
    /// Whether it changes nothing asked for (a plain replay then checks the hashes).
    pub fn is_empty(&self) -> bool {
        *self == Self::default()
    }

    /// The run's spec with the alternative's changes, validated.
    pub fn apply(&self, spec: &TaskSpec) -> anyhow::Result<TaskSpec> {
        let mut spec = spec.clone();
        if let Some(regime) = self.preset {
            let task = TaskName::from_name(&spec.name)
                .ok_or_else(|| anyhow!("--preset needs a built-in task, not {}", spec.name))?;
            let learner = regime.apply(task.paper_spec());
            spec.network = learner.network;
            spec.optimizer = learner.optimizer;
            spec.epochs = learner.epochs;
            spec.fit_start = learner.fit_start;
        }
        if let Some(patch) = &self.patch {
            spec = qbatch_sim::tasks::patched_spec(&spec, patch)?;
        }
        if let Some(rule) = self.rule {
            spec.rule = rule;
        }
        spec.validate()
            .map_err(|e| anyhow!("the alternative spec is not valid: {e}"))?;
        Ok(spec)
    }

    /// What it runs under, for the figure's legend: the rule, and the regime or patch asked for.
    pub fn label(&self, spec: &TaskSpec) -> String {
        let mut parts = vec![spec.rule.name().to_string()];
        parts.extend(self.preset.map(|r| format!("{} regime", r.name())));
        parts.extend(self.patch.as_ref().map(|p| format!("patch {p}")));
        parts.join(", ")
    }
}

/// Replays the run's episodes under `alternative`, one line per phase on `out`; evaluates the
/// versions of both curves on the simulator when the task is simulated, writes both curves to
/// `dir` when given, and ends with a summary of both curves' last phase.
pub fn what_if(
    record: &TrainingRecord,
    alternative: &Alternative,
    fallback_threads: usize,
    set: EvalSet,
    dir: Option<&Path>,
    out: &mut impl Write,
) -> anyhow::Result<()> {
    let plan = ReplayPlan {
        spec: alternative.apply(&record.spec)?,
        fallback_threads,
    };
    let mut alt = Curve {
        name: "alternative",
        label: alternative.label(&plan.spec),
        points: Vec::new(),
    };
    let mut alt_versions: Vec<Option<PolicyDocument>> = Vec::new();
    let mut kept: Option<PolicyDocument> = None;
    replay(record, &plan, |phase| {
        let stored = record
            .iterations
            .iter()
            .find(|i| i.entry.iteration == phase.iteration)
            .and_then(|i| i.entry.fit_loss);
        let version = match (&phase.published, phase.version) {
            (Some(_), Some(v)) => format!("version {v}"),
            (None, Some(v)) => format!("diverged, kept version {v}"),
            _ => "diverged, no version".into(),
        };
        writeln!(
            out,
            "iteration {}: {}: fit loss {} (original {}), {version}",
            phase.iteration,
            describe(phase),
            loss(phase.fit_loss),
            loss(stored)
        )?;
        if let Some(doc) = &phase.published {
            kept = Some(doc.clone());
        }
        alt_versions.push(kept.clone());
        alt.points.push(CurvePoint {
            phase: phase.iteration,
            episodes: phase.upto,
            fit_loss: phase.fit_loss,
            evaluation: None,
        });
        Ok(true)
    })?;
    let mut original = Curve {
        name: "original",
        label: record.spec.rule.name().to_string(),
        points: Vec::new(),
    };
    let mut original_versions = Vec::new();
    for it in &record.iterations {
        original.points.push(CurvePoint {
            phase: it.entry.iteration,
            episodes: it.entry.episodes,
            fit_loss: it.entry.fit_loss,
            evaluation: None,
        });
        let doc = it
            .entry
            .policy_version
            .map(|v| record.version(v))
            .transpose()?;
        original_versions.push(doc.map(|v| &v.document));
    }
    let alt_refs: Vec<Option<&PolicyDocument>> = alt_versions.iter().map(Option::as_ref).collect();
    curve::evaluate(&mut original, &record.spec.name, &original_versions, set)?;
    curve::evaluate(&mut alt, &record.spec.name, &alt_refs, set)?;
    for c in [&original, &alt] {
        writeln!(out, "{}", summary(c))?;
    }
    if let Some(dir) = dir {
        let title = format!(
            "run {} ({}): {} against {}",
            record.run_id, record.spec.name, original.label, alt.label
        );
        for path in curve::write(dir, &title, &[original, alt])? {
            writeln!(out, "wrote {}", path.display())?;
        }
    }
    Ok(())
}

/// A curve's last phase, as the summary shows it.
fn summary(c: &Curve) -> String {
    let Some(last) = c.points.last() else {
        return format!("{} ({}): no iterations", c.name, c.label);
    };
    let eval = last.evaluation.as_ref().map_or(String::new(), |e| {
        format!(
            ", greedy success {:.2}, mean cost per cycle {:.4} over {} starts",
            e.success_rate, e.mean_cost_per_cycle, e.episodes
        )
    });
    format!(
        "{} ({}): phase {}, fit loss {}{eval}",
        c.name,
        c.label,
        last.phase,
        loss(last.fit_loss)
    )
}

fn loss(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.5}"))
}
