//! The learned-versus-hand-coded comparison figures of the paper (Figs. 5, 9 and 12), drawn
//! with plotters as SVG, with the numbers behind each as CSV.

use std::f32::consts::PI;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use qbatch_core::presets::TaskName;
use qbatch_core::{GreedyPolicy, PolicyDocument};

use crate::evaluation::start_seeds;
use qbatch_sim::tasks::runner::{self, EpisodeRun};
use qbatch_sim::tasks::{self, Task, TracePoint, dribble::Dribble};

/// Control cycles per second (33 ms cycles).
const CYCLES_PER_SECOND: f64 = 1.0 / 0.033;

/// The policies to compare with the hand-coded controllers; a missing one draws the baseline alone.
#[derive(Clone, Debug, Default)]
pub struct FigurePolicies {
    /// Rotation policy document.
    pub rotate: Option<PathBuf>,
    /// Dribbling policy document.
    pub dribble: Option<PathBuf>,
    /// Pass-receiving policy document.
    pub pass: Option<PathBuf>,
}

/// Writes `rotate.svg/.csv`, `dribble.svg/.csv` and `pass.svg/.csv` into `dir`; returns the files.
pub fn write_all(dir: &Path, policies: &FigurePolicies, seed: u64) -> anyhow::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut written = Vec::new();
    written.extend(rotation(dir, policies.rotate.as_deref(), seed)?);
    written.extend(dribbling(dir, policies.dribble.as_deref(), seed)?);
    written.extend(pass(dir, policies.pass.as_deref(), seed)?);
    Ok(written)
}

fn load_policy(task: &dyn Task, path: Option<&Path>) -> anyhow::Result<Option<GreedyPolicy>> {
    let Some(path) = path else { return Ok(None) };
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let doc = PolicyDocument::decode(&bytes)?;
    let policy = crate::evaluation::policy_from_document(task.spec(), None, &doc)
        .with_context(|| format!("{} is not a {} policy", path.display(), task.spec().name))?;
    Ok(Some(policy))
}

/// Runs both controllers from the same start; `None` for the learned one when no policy is given.
fn both(
    task: &mut dyn Task,
    policy: &mut Option<GreedyPolicy>,
    seed: u64,
) -> (Option<EpisodeRun>, EpisodeRun) {
    let hand = runner::hand_coded(task, seed, true);
    let learned = policy.as_mut().map(|p| runner::greedy(task, seed, p, true));
    (learned, hand)
}

const LEARNED: RGBColor = RGBColor(200, 60, 40);
const HAND: RGBColor = RGBColor(40, 90, 200);
const BALL: RGBColor = RGBColor(230, 150, 20);

/// Fig. 5: absolute orientation error over time, averaged over 10 trials.
fn rotation(dir: &Path, policy: Option<&Path>, seed: u64) -> anyhow::Result<Vec<PathBuf>> {
    let mut task = tasks::of(TaskName::Rotate);
    let mut policy = load_policy(task.as_ref(), policy)?;
    let seeds = start_seeds(seed, 10);
    let steps = task.spec().max_steps as usize + 1;
    let mut learned = vec![0.0f64; steps];
    let mut hand = vec![0.0f64; steps];
    for &s in &seeds {
        let (l, h) = both(task.as_mut(), &mut policy, s);
        for (acc, p) in hand.iter_mut().zip(&h.trace) {
            *acc += p.error as f64 / seeds.len() as f64;
        }
        if let Some(l) = l {
            for (acc, p) in learned.iter_mut().zip(&l.trace) {
                *acc += p.error as f64 / seeds.len() as f64;
            }
        }
    }
    let mut csv = String::from("cycle,time_s,hand_coded_abs_error_rad,learned_abs_error_rad\n");
    for k in 0..steps {
        let l = if policy.is_some() {
            learned[k].to_string()
        } else {
            String::new()
        };
        writeln!(
            csv,
            "{k},{:.3},{},{l}",
            k as f64 / CYCLES_PER_SECOND,
            hand[k]
        )?;
    }
    let csv_path = dir.join("rotate.csv");
    std::fs::write(&csv_path, csv)?;
    let svg_path = dir.join("rotate.svg");
    draw(&svg_path, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(
                "Rotate to a point: |orientation error|, mean of 10 trials",
                ("sans-serif", 20),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(
                0f64..(steps - 1) as f64 / CYCLES_PER_SECOND,
                0f64..PI as f64,
            )?;
        chart
            .configure_mesh()
            .x_desc("time (s)")
            .y_desc("|θe| (rad)")
            .draw()?;
        let series = |v: &[f64]| -> Vec<(f64, f64)> {
            v.iter()
                .enumerate()
                .map(|(k, e)| (k as f64 / CYCLES_PER_SECOND, *e))
                .collect()
        };
        labelled_line(&mut chart, series(&hand), HAND, "hand-coded PD")?;
        if policy.is_some() {
            labelled_line(&mut chart, series(&learned), LEARNED, "learned (Q-Batch)")?;
        }
        legend(&mut chart)
    })?;
    Ok(vec![svg_path, csv_path])
}

/// A chart of two f64 axes on an SVG figure.
pub type Chart<'a, 'b> =
    ChartContext<'a, SVGBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// Draws a line of `points` in `colour`, with its `label` in the legend.
pub fn labelled_line(
    chart: &mut Chart<'_, '_>,
    points: Vec<(f64, f64)>,
    colour: RGBColor,
    label: impl Into<String>,
) -> Result<(), Box<dyn std::error::Error>> {
    chart
        .draw_series(LineSeries::new(points, colour.stroke_width(2)))?
        .label(label)
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2)));
    Ok(())
}

/// Draws the legend of the chart's labelled lines in a framed box.
pub fn legend<'a, 'b: 'a>(chart: &mut Chart<'a, 'b>) -> Result<(), Box<dyn std::error::Error>> {
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .draw()?;
    Ok(())
}

/// Fig. 9: the robot's path during a 180° turn, a square every second.
fn dribbling(dir: &Path, policy: Option<&Path>, seed: u64) -> anyhow::Result<Vec<PathBuf>> {
    let mut task = Dribble::fixed_turn(PI);
    let mut policy = load_policy(&task, policy)?;
    let (learned, hand) = both(&mut task, &mut policy, start_seeds(seed, 1)[0]);
    let runs = labelled(learned, hand);
    write_paths_csv(&dir.join("dribble.csv"), &runs)?;
    let svg_path = dir.join("dribble.svg");
    draw_paths(
        &svg_path,
        "Dribbling: robot path in a 180° turn (square every second)",
        &runs,
        CYCLES_PER_SECOND.round() as usize,
        false,
    )?;
    Ok(vec![svg_path, dir.join("dribble.csv")])
}

/// Fig. 12: robot and ball paths in a reception, marks every third of a second, the ball
/// drawn filled while engaged.
fn pass(dir: &Path, policy: Option<&Path>, seed: u64) -> anyhow::Result<Vec<PathBuf>> {
    let mut task = tasks::of(TaskName::Pass);
    let mut policy = load_policy(task.as_ref(), policy)?;
    let (learned, hand) = both(task.as_mut(), &mut policy, start_seeds(seed, 1)[0]);
    let runs = labelled(learned, hand);
    write_paths_csv(&dir.join("pass.csv"), &runs)?;
    let svg_path = dir.join("pass.svg");
    draw_paths(
        &svg_path,
        "Receiving a pass: robot (squares) and ball (circles, filled while engaged), every 1/3 s",
        &runs,
        (CYCLES_PER_SECOND / 3.0).round() as usize,
        true,
    )?;
    Ok(vec![svg_path, dir.join("pass.csv")])
}

fn labelled(
    learned: Option<EpisodeRun>,
    hand: EpisodeRun,
) -> Vec<(&'static str, RGBColor, Vec<TracePoint>)> {
    let mut runs = vec![("hand-coded", HAND, hand.trace)];
    if let Some(l) = learned {
        runs.push(("learned", LEARNED, l.trace));
    }
    runs
}

fn write_paths_csv(path: &Path, runs: &[(&str, RGBColor, Vec<TracePoint>)]) -> anyhow::Result<()> {
    let mut csv =
        String::from("controller,cycle,time_s,robot_x,robot_y,robot_theta,ball_x,ball_y,engaged\n");
    for (name, _, trace) in runs {
        for (k, p) in trace.iter().enumerate() {
            writeln!(
                csv,
                "{name},{k},{:.3},{},{},{},{},{},{}",
                k as f64 / CYCLES_PER_SECOND,
                p.robot_x,
                p.robot_y,
                p.robot_theta,
                p.ball_x,
                p.ball_y,
                u8::from(p.engaged)
            )?;
        }
    }
    std::fs::write(path, csv)?;
    Ok(())
}

fn draw_paths(
    path: &Path,
    title: &str,
    runs: &[(&str, RGBColor, Vec<TracePoint>)],
    mark_every: usize,
    with_ball: bool,
) -> anyhow::Result<()> {
    let points = runs.iter().flat_map(|(_, _, t)| {
        t.iter().flat_map(move |p| {
            let mut v = vec![(p.robot_x as f64, p.robot_y as f64)];
            if with_ball {
                v.push((p.ball_x as f64, p.ball_y as f64));
            }
            v
        })
    });
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (x, y) in points {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    // Equal scales on both axes, with a margin.
    let span = (x1 - x0).max(y1 - y0).max(0.5) * 0.55 + 0.2;
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    draw(path, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(cx - span..cx + span, cy - span..cy + span)?;
        chart
            .configure_mesh()
            .x_desc("x (m)")
            .y_desc("y (m)")
            .draw()?;
        for (name, colour, trace) in runs {
            let colour = *colour;
            let robot: Vec<(f64, f64)> = trace
                .iter()
                .map(|p| (p.robot_x as f64, p.robot_y as f64))
                .collect();
            chart
                .draw_series(LineSeries::new(robot.clone(), colour.stroke_width(2)))?
                .label(format!("{name}: robot"))
                .legend(move |(x, y)| {
                    Rectangle::new([(x + 6, y - 4), (x + 14, y + 4)], colour.filled())
                });
            chart.draw_series(robot.iter().step_by(mark_every).map(|&(x, y)| {
                EmptyElement::at((x, y)) + Rectangle::new([(-4, -4), (4, 4)], colour.filled())
            }))?;
            if with_ball {
                let ball: Vec<(f64, f64)> = trace
                    .iter()
                    .map(|p| (p.ball_x as f64, p.ball_y as f64))
                    .collect();
                chart.draw_series(LineSeries::new(ball, BALL.mix(0.6).stroke_width(1)))?;
                chart.draw_series(trace.iter().step_by(mark_every).map(|p| {
                    let style = if p.engaged {
                        BALL.filled()
                    } else {
                        colour.stroke_width(1)
                    };
                    EmptyElement::at((p.ball_x as f64, p.ball_y as f64))
                        + Circle::new((0, 0), 4, style)
                }))?;
            }
        }
        legend(&mut chart)
    })
}

/// Draws one 900 × 700 SVG figure at `path` on a white background with `body`.
pub fn draw(
    path: &Path,
    body: impl FnOnce(
        &DrawingArea<SVGBackend<'_>, plotters::coord::Shift>,
    ) -> Result<(), Box<dyn std::error::Error>>,
) -> anyhow::Result<()> {
    let root = SVGBackend::new(path, (900, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
    body(&root).map_err(|e| anyhow::anyhow!("drawing {}: {e}", path.display()))?;
    root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_figure_command_writes_every_file() {
        let dir = tempfile::tempdir().unwrap();
        let files = write_all(dir.path(), &FigurePolicies::default(), 3).unwrap();
        for name in [
            "rotate.svg",
            "rotate.csv",
            "dribble.svg",
            "dribble.csv",
            "pass.svg",
            "pass.csv",
        ] {
            let path = dir.path().join(name);
            assert!(files.contains(&path), "{name} not reported");
            let text = std::fs::read_to_string(&path).unwrap();
            assert!(text.lines().count() > 5, "{name} is nearly empty");
        }
        let svg = std::fs::read_to_string(dir.path().join("pass.svg")).unwrap();
        assert!(svg.contains("<svg") && svg.contains("hand-coded"));
    }

    #[test]
    fn learned_policies_are_drawn_beside_the_baselines() {
        use qbatch_core::FittedQ;
        use rand::SeedableRng;
        use rand_chacha::ChaCha8Rng;
        let dir = tempfile::tempdir().unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut path_of = |name: &str| {
            let spec = qbatch_core::presets::by_name(name).unwrap();
            let net = FittedQ::new(&spec, Default::default()).fresh_network(&mut rng);
            let path = dir.path().join(format!("{name}.policy.json"));
            let doc = PolicyDocument::from_network(&spec, &net, 1);
            std::fs::write(&path, serde_json::to_vec(&doc).unwrap()).unwrap();
            Some(path)
        };
        let policies = FigurePolicies {
            rotate: path_of("rotate"),
            dribble: path_of("dribble"),
            pass: path_of("pass"),
        };
        let out = dir.path().join("figures");
        write_all(&out, &policies, 3).unwrap();
        let csv = std::fs::read_to_string(out.join("dribble.csv")).unwrap();
        assert!(csv.lines().any(|l| l.starts_with("learned,")));
        let rotate = std::fs::read_to_string(out.join("rotate.csv")).unwrap();
        let row: Vec<&str> = rotate.lines().nth(1).unwrap().split(',').collect();
        assert!(!row[3].is_empty(), "the learned column is filled");
    }
}
