//! The learning curves of a what-if: per phase the episodes read, the fit loss and, for the
//! simulated built-in tasks, the greedy evaluation of the phase's version on the simulator;
//! written as CSV and drawn together as SVG.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;
use plotters::prelude::*;
use qbatch_core::{GreedyPolicy, PolicyDocument};
use qbatch_lab::evaluation::{Evaluation, evaluate_policy, start_seeds};
use qbatch_lab::figures::{draw, labelled_line, legend};

/// One phase of a curve.
#[derive(Debug, Clone, PartialEq)]
pub struct CurvePoint {
    /// The iteration.
    pub phase: u64,
    /// Episodes the phase read.
    pub episodes: u64,
    /// Its last loop's fit error.
    pub fit_loss: Option<f64>,
    /// The greedy evaluation of the phase's version (the kept one after a divergence), on
    /// simulated tasks once evaluated.
    pub evaluation: Option<Evaluation>,
}

/// A learning curve and what it is.
#[derive(Debug, Clone, PartialEq)]
pub struct Curve {
    /// Its name in the figure's legend and the file's name (`original`, `alternative`).
    pub name: &'static str,
    /// What it ran under (`q-batch`, `q-learning, paper`).
    pub label: String,
    /// One point per phase.
    pub points: Vec<CurvePoint>,
}

/// The fixed set of fresh starts every version is evaluated on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EvalSet {
    /// Episodes per version.
    pub episodes: usize,
    /// The starts' seed.
    pub seed: u64,
}

/// Evaluates each point's version (`versions[i]` for point `i`; `None` before the first) on
/// the simulated task `task`, reusing the figures of a version kept by a diverged phase.
/// Nothing is evaluated when `task` is not a simulated task.
pub fn evaluate(
    curve: &mut Curve,
    task: &str,
    versions: &[Option<&PolicyDocument>],
    set: EvalSet,
) -> anyhow::Result<()> {
    let Some(mut sim) = qbatch_sim::tasks::by_name(task) else {
        return Ok(());
    };
    let seeds = start_seeds(set.seed, set.episodes);
    let mut last: Option<(String, Evaluation)> = None;
    for (point, doc) in curve.points.iter_mut().zip(versions) {
        let Some(doc) = doc else { continue };
        if let Some((hash, e)) = &last
            && *hash == doc.content_hash
        {
            point.evaluation = Some(e.clone());
            continue;
        }
        let mut policy = GreedyPolicy::from_document(doc)
            .with_context(|| format!("version {} of the {} curve", doc.version, curve.name))?;
        let e = evaluate_policy(sim.as_mut(), &mut policy, &seeds);
        point.evaluation = Some(e.clone());
        last = Some((doc.content_hash.clone(), e));
    }
    Ok(())
}

/// The curve as CSV: `phase,episodes,fit_loss,success_rate,mean_cost_per_cycle`, one row per
/// phase (empty fields where a figure is missing).
pub fn csv(curve: &Curve) -> String {
    let mut text = String::from("phase,episodes,fit_loss,success_rate,mean_cost_per_cycle\n");
    let field = |v: Option<f64>| v.map_or(String::new(), |v| v.to_string());
    for p in &curve.points {
        let e = p.evaluation.as_ref();
        let _ = writeln!(
            text,
            "{},{},{},{},{}",
            p.phase,
            p.episodes,
            field(p.fit_loss),
            field(e.map(|e| e.success_rate)),
            field(e.map(|e| e.mean_cost_per_cycle)),
        );
    }
    text
}

/// Writes `NAME.csv` of each curve and `curves.svg` with both into `dir`; returns the files.
pub fn write(
    dir: &Path,
    title: &str,
    curves: &[Curve; 2],
) -> anyhow::Result<Vec<std::path::PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut written = Vec::new();
    for curve in curves {
        let path = dir.join(format!("{}.csv", curve.name));
        std::fs::write(&path, csv(curve)).with_context(|| format!("writing {}", path.display()))?;
        written.push(path);
    }
    let svg = dir.join("curves.svg");
    figure(&svg, title, curves)?;
    written.push(svg);
    Ok(written)
}

const COLOURS: [RGBColor; 2] = [RGBColor(40, 90, 200), RGBColor(200, 60, 40)];

/// Fit loss per phase and, when evaluated, success rate and mean cost per cycle per phase,
/// one panel each, both curves in every panel.
fn figure(path: &Path, title: &str, curves: &[Curve; 2]) -> anyhow::Result<()> {
    type Figure = fn(&CurvePoint) -> Option<f64>;
    let mut panels: Vec<(&str, Figure)> = vec![("fit loss (last loop's MSE)", |p| p.fit_loss)];
    if curves
        .iter()
        .any(|c| c.points.iter().any(|p| p.evaluation.is_some()))
    {
        panels.push(("greedy success rate", |p| {
            p.evaluation.as_ref().map(|e| e.success_rate)
        }));
        panels.push(("greedy mean cost per cycle", |p| {
            p.evaluation.as_ref().map(|e| e.mean_cost_per_cycle)
        }));
    }
    let last_phase = curves
        .iter()
        .flat_map(|c| c.points.iter().map(|p| p.phase))
        .max()
        .unwrap_or(1)
        .max(1);
    draw(path, |root| {
        let (top, body) = root.split_vertically(36);
        top.titled(title, ("sans-serif", 20))?;
        for (area, (name, value)) in body.split_evenly((panels.len(), 1)).iter().zip(&panels) {
            let series: Vec<Vec<(f64, f64)>> = curves
                .iter()
                .map(|c| {
                    c.points
                        .iter()
                        .filter_map(|p| value(p).map(|v| (p.phase as f64, v)))
                        .collect()
                })
                .collect();
            let high = series
                .iter()
                .flatten()
                .map(|&(_, v)| v)
                .fold(0.0f64, f64::max);
            let high = if high > 0.0 { high * 1.05 } else { 1.0 };
            let mut chart = ChartBuilder::on(area)
                .margin(8)
                .x_label_area_size(30)
                .y_label_area_size(60)
                .build_cartesian_2d(1f64..last_phase as f64, 0f64..high)?;
            chart
                .configure_mesh()
                .x_desc("phase")
                .y_desc(*name)
                .draw()?;
            for ((curve, points), colour) in curves.iter().zip(series).zip(COLOURS) {
                let label = format!("{}: {}", curve.name, curve.label);
                labelled_line(&mut chart, points, colour, label)?;
            }
            legend(&mut chart)?;
        }
        Ok(())
    })
}
