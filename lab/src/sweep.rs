//! Seed sweeps: one learning experiment per seed, each seed's kept policy and the task's
//! hand-coded controller on the same fresh test starts, so a learning figure is never one
//! lucky seed.
//!
//! Per seed the experiment evaluates every iteration's greedy policy on the selection set (as
//! `learn` does) and keeps the best; the kept policy and the hand-coded controller then run
//! the same test starts. The dribble's selection and test sets are the 180° comparison turn.
//! `sweep.json` holds one entry per seed and the summary, `sweep.svg` the evaluation curve's
//! median and min–max band over the seeds with the hand-coded level as a line.

use std::path::Path;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use anyhow::Context;
use plotters::prelude::*;
use qbatch_core::UpdateRule;
use qbatch_core::presets::{Regime, TaskName};
use serde::Serialize;
use statrs::statistics::{Data, Median};

use crate::evaluation::{Evaluation, evaluate_hand_coded, evaluate_policy, start_seeds};
use crate::experiment::{self, ExperimentConfig};
use qbatch_sim::tasks;

/// The settings of a sweep.
#[derive(Clone, Debug)]
pub struct SweepConfig {
    /// The task.
    pub task: TaskName,
    /// The seeds, one experiment each.
    pub seeds: Vec<u64>,
    /// The preset regime the experiments learn with.
    pub regime: Regime,
    /// The update rule.
    pub rule: UpdateRule,
    /// Iterations per experiment.
    pub iterations: u32,
    /// Starts of the selection set every iteration is evaluated on (seed [`SELECTION_SEED`]).
    pub selection_starts: usize,
    /// Fresh test starts the kept policies and the hand-coded controller run.
    pub test_starts: usize,
    /// Seed of the test starts.
    pub test_seed: u64,
    /// Fit threads per experiment (results are deterministic per seed and thread count).
    pub threads: usize,
    /// Experiments run at once.
    pub jobs: usize,
    /// A JSON merge patch applied to every experiment's spec.
    pub spec_patch: Option<serde_json::Value>,
}

/// The seed of the selection set, as `learn`'s default evaluation seed.
pub const SELECTION_SEED: u64 = 1000;

/// Parses a seed list: `1-10`, `1,3,5` or a mix (`1-3,7`).
pub fn parse_seeds(text: &str) -> anyhow::Result<Vec<u64>> {
    let mut seeds = Vec::new();
    for part in text.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let bad = || format!("seeds: {part:?} is neither a seed nor a range like 1-10");
        match part.split_once('-') {
            Some((low, high)) => {
                let low: u64 = low.trim().parse().with_context(bad)?;
                let high: u64 = high.trim().parse().with_context(bad)?;
                anyhow::ensure!(low <= high, "seeds: the range {part:?} runs backwards");
                anyhow::ensure!(high - low < 10_000, "seeds: the range {part:?} is too long");
                seeds.extend(low..=high);
            }
            None => seeds.push(part.parse().with_context(bad)?),
        }
    }
    anyhow::ensure!(!seeds.is_empty(), "seeds: none given");
    let mut unique = seeds.clone();
    unique.sort_unstable();
    unique.dedup();
    anyhow::ensure!(unique.len() == seeds.len(), "seeds: a seed is given twice");
    Ok(seeds)
}

/// What a task's success level is and which goals a kept policy is checked against.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Level {
    /// The selection-set success rate that counts as success (rotate, cartpole, acrobot 0.95;
    /// dribble and pass: the hand-coded controller's on the same selection starts).
    pub success_rate: f64,
}

impl Level {
    /// The task's level, given the hand-coded controller's selection-set success rate.
    fn of(task: TaskName, hand_coded_success_rate: f64) -> Self {
        let success_rate = match task {
            TaskName::Rotate | TaskName::CartPole | TaskName::Acrobot => 0.95,
            TaskName::Dribble | TaskName::Pass => hand_coded_success_rate,
        };
        Self { success_rate }
    }
}

/// One iteration's evaluation on the selection set.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct CurvePoint {
    /// 1-based iteration.
    pub iteration: u32,
    /// Episodes collected so far.
    pub episodes: usize,
    /// Success rate of the iteration's greedy policy.
    pub success_rate: f64,
    /// Its mean cost per cycle.
    pub mean_cost_per_cycle: f64,
}

/// One seed's result.
#[derive(Clone, Debug, Serialize)]
pub struct SeedResult {
    /// The seed.
    pub seed: u64,
    /// The first iteration at the task's success level (`None`: never).
    pub first_success_iteration: Option<u32>,
    /// Episodes collected by then.
    pub first_success_episodes: Option<usize>,
    /// Of the iterations after the first success, the share still at the success level.
    pub hold_share: Option<f64>,
    /// Of the iterations after the first success, the share within 10 % of the best so far
    /// (success rate; cost per cycle for rotate).
    pub stability_share: Option<f64>,
    /// The iteration of the kept policy (best on the selection set).
    pub kept_iteration: u32,
    /// The kept policy on the test starts.
    pub kept: Evaluation,
    /// Whether the kept policy meets the task's goal against the hand-coded controller.
    pub meets_goal: bool,
    /// The selection-set curve.
    pub curve: Vec<CurvePoint>,
}

/// A sweep's figures.
#[derive(Clone, Debug, Serialize)]
pub struct Sweep {
    /// The task.
    pub task: TaskName,
    /// The regime's name.
    pub preset: &'static str,
    /// The update rule.
    pub rule: &'static str,
    /// Iterations per experiment.
    pub iterations: u32,
    /// Selection starts per iteration (seed [`SELECTION_SEED`]).
    pub selection_starts: usize,
    /// Test starts and their seed.
    pub test_starts: usize,
    /// Seed of the test starts.
    pub test_seed: u64,
    /// Fit threads per experiment.
    pub threads: usize,
    /// The spec patch, if any.
    pub spec_patch: Option<serde_json::Value>,
    /// The task's success level.
    pub level: Level,
    /// The task's goal, in words.
    pub goal: &'static str,
    /// The hand-coded controller on the selection starts.
    pub hand_coded_selection: Evaluation,
    /// The hand-coded controller on the test starts.
    pub hand_coded: Evaluation,
    /// One entry per seed, in the order given.
    pub seeds: Vec<SeedResult>,
    /// Seeds whose kept policy meets the goal.
    pub seeds_meeting_goal: usize,
    /// Median over seeds of the stability share (seeds that reached the level).
    pub median_stability_share: Option<f64>,
    /// Median over seeds of the hold share.
    pub median_hold_share: Option<f64>,
    /// Median over seeds of the kept policies' success rate on the test starts.
    pub median_kept_success_rate: f64,
    /// Median over seeds of the kept policies' mean cost per cycle on the test starts.
    pub median_kept_cost_per_cycle: f64,
}

/// The goal of each task, in words (`docs/results.md`).
fn goal(task: TaskName) -> &'static str {
    match task {
        TaskName::Rotate => {
            "≥ 95 % within 10 iterations, ≥ 90 % of later iterations still ≥ 95 %, kept cost per cycle ≤ 1.05 × hand-coded"
        }
        TaskName::Dribble => "kept 180° turn cycles ≤ 0.85 × hand-coded and ball lost ≤ hand-coded",
        TaskName::Pass => "kept receives more passes than hand-coded",
        TaskName::CartPole => {
            "kept balances ≥ 475 of the 500 steps on average (CartPole-v1's level)"
        }
        TaskName::Acrobot => "kept reaches the goal in ≤ 100 steps on average (Acrobot-v1's level)",
    }
}

fn measure(e: &Evaluation, name: &str) -> f64 {
    e.measures.get(name).copied().unwrap_or(f64::NAN)
}

/// Whether a seed meets its task's goal against the hand-coded controller.
fn meets_goal(task: TaskName, seed: &SeedResult, hand_coded: &Evaluation) -> bool {
    let kept = &seed.kept;
    match task {
        TaskName::Rotate => {
            seed.first_success_iteration.is_some_and(|i| i <= 10)
                && seed.hold_share.is_none_or(|s| s >= 0.9)
                && kept.mean_cost_per_cycle <= 1.05 * hand_coded.mean_cost_per_cycle
        }
        TaskName::Dribble => {
            measure(kept, "turn_cycles") <= 0.85 * measure(hand_coded, "turn_cycles")
                && measure(kept, "ball_lost") <= measure(hand_coded, "ball_lost")
        }
        TaskName::Pass => kept.success_rate > hand_coded.success_rate,
        TaskName::CartPole => measure(kept, "balanced_steps") >= 475.0,
        TaskName::Acrobot => measure(kept, "steps") <= 100.0,
    }
}

/// How a learning curve holds its first success.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Shares {
    /// The index of the first point at the success level (`None`: never).
    pub first: Option<usize>,
    /// Of the later points, the share still at the level.
    pub hold: Option<f64>,
    /// Of the later points, the share within 10 % of the best so far (success rate; cost per
    /// cycle for rotate).
    pub stability: Option<f64>,
}

/// The shares of the points after the first at `level` that hold it and that stay within
/// 10 % of the best so far; `None` when the level is never reached or nothing follows it.
pub fn shares(task: TaskName, curve: &[CurvePoint], level: f64) -> Shares {
    let Some(first) = curve.iter().position(|p| p.success_rate >= level) else {
        return Shares::default();
    };
    let later = &curve[first + 1..];
    if later.is_empty() {
        return Shares {
            first: Some(first),
            ..Shares::default()
        };
    }
    let held = later.iter().filter(|p| p.success_rate >= level).count();
    let mut best_rate = curve[..=first]
        .iter()
        .map(|p| p.success_rate)
        .fold(0.0, f64::max);
    let mut best_cost = curve[..=first]
        .iter()
        .map(|p| p.mean_cost_per_cycle)
        .fold(f64::INFINITY, f64::min);
    let mut stable = 0;
    for p in later {
        best_rate = best_rate.max(p.success_rate);
        best_cost = best_cost.min(p.mean_cost_per_cycle);
        let within = if task == TaskName::Rotate {
            p.mean_cost_per_cycle <= 1.1 * best_cost
        } else {
            p.success_rate >= 0.9 * best_rate
        };
        stable += usize::from(within);
    }
    let n = later.len() as f64;
    Shares {
        first: Some(first),
        hold: Some(held as f64 / n),
        stability: Some(stable as f64 / n),
    }
}

/// The median of the finite values (the mean of the middle two for an even count); `None`
/// when there are none.
fn median(values: impl IntoIterator<Item = f64>) -> Option<f64> {
    let finite: Vec<f64> = values.into_iter().filter(|x| x.is_finite()).collect();
    (!finite.is_empty()).then(|| Data::new(finite).median())
}

/// Runs the sweep: the hand-coded controller once, then one experiment per seed, `jobs` at once.
pub fn run(
    config: &SweepConfig,
    mut progress: impl FnMut(&SeedResult) + Send,
) -> anyhow::Result<Sweep> {
    anyhow::ensure!(
        config.selection_starts > 0,
        "the selection set needs at least one start"
    );
    anyhow::ensure!(
        config.test_starts > 0,
        "the test set needs at least one start"
    );
    let turn_180 = config.task == TaskName::Dribble;
    let selection = start_seeds(SELECTION_SEED, config.selection_starts);
    let test = start_seeds(config.test_seed, config.test_starts);
    let mut eval_task = tasks::for_evaluation(config.task, turn_180)?;
    let hand_coded_selection = evaluate_hand_coded(eval_task.as_mut(), &selection);
    let hand_coded = evaluate_hand_coded(eval_task.as_mut(), &test);
    let level = Level::of(config.task, hand_coded_selection.success_rate);
    let seeds = config
        .seeds
        .first()
        .context("a sweep needs at least one seed")?;
    let task = tasks::of(config.task);
    experiment::experiment_spec(task.as_ref(), &experiment_config(config, *seeds))?;

    let next = AtomicUsize::new(0);
    let results = Mutex::new(Vec::new());
    let failure = Mutex::new(None);
    let progress = Mutex::new(&mut progress);
    std::thread::scope(|scope| {
        for _ in 0..config.jobs.clamp(1, config.seeds.len()) {
            scope.spawn(|| {
                while let Some(&seed) = config.seeds.get(next.fetch_add(1, Ordering::Relaxed)) {
                    match run_seed(config, seed, level, &test, &hand_coded) {
                        Ok(result) => {
                            (progress.lock().unwrap())(&result);
                            results.lock().unwrap().push(result);
                        }
                        Err(err) => *failure.lock().unwrap() = Some(err),
                    }
                }
            });
        }
    });
    if let Some(err) = failure.into_inner().unwrap() {
        return Err(err);
    }
    let mut seeds = results.into_inner().unwrap();
    seeds.sort_by_key(|r| config.seeds.iter().position(|&s| s == r.seed));
    Ok(Sweep {
        task: config.task,
        preset: config.regime.name(),
        rule: config.rule.name(),
        iterations: config.iterations,
        selection_starts: config.selection_starts,
        test_starts: config.test_starts,
        test_seed: config.test_seed,
        threads: config.threads,
        spec_patch: config.spec_patch.clone(),
        level,
        goal: goal(config.task),
        seeds_meeting_goal: seeds.iter().filter(|s| s.meets_goal).count(),
        median_stability_share: median(seeds.iter().filter_map(|s| s.stability_share)),
        median_hold_share: median(seeds.iter().filter_map(|s| s.hold_share)),
        median_kept_success_rate: median(seeds.iter().map(|s| s.kept.success_rate))
            .unwrap_or(f64::NAN),
        median_kept_cost_per_cycle: median(seeds.iter().map(|s| s.kept.mean_cost_per_cycle))
            .unwrap_or(f64::NAN),
        hand_coded_selection,
        hand_coded,
        seeds,
    })
}

fn experiment_config(config: &SweepConfig, seed: u64) -> ExperimentConfig {
    ExperimentConfig {
        task: config.task,
        regime: config.regime,
        rule: config.rule,
        iterations: config.iterations,
        seed,
        episodes_per_phase: None,
        eval_episodes: config.selection_starts,
        eval_seed: SELECTION_SEED,
        eval_turn_180: config.task == TaskName::Dribble,
        threads: config.threads,
        spec_patch: config.spec_patch.clone(),
    }
}

fn run_seed(
    config: &SweepConfig,
    seed: u64,
    level: Level,
    test: &[u64],
    hand_coded: &Evaluation,
) -> anyhow::Result<SeedResult> {
    let mut curve = Vec::new();
    let best = experiment::run(&experiment_config(config, seed), |r| {
        curve.push(CurvePoint {
            iteration: r.iteration,
            episodes: r.episodes,
            success_rate: r.success_rate.unwrap_or(f64::NAN),
            mean_cost_per_cycle: r.eval_mean_cost_per_cycle.unwrap_or(f64::NAN),
        });
    })?
    .context("a sweep evaluates every iteration, so it keeps a policy")?;
    let mut task = tasks::for_evaluation(config.task, config.task == TaskName::Dribble)?;
    let mut policy = qbatch_core::GreedyPolicy::from_document(&best.document)?;
    let kept = evaluate_policy(task.as_mut(), &mut policy, test);
    let held = shares(config.task, &curve, level.success_rate);
    let mut result = SeedResult {
        seed,
        first_success_iteration: held.first.map(|i| curve[i].iteration),
        first_success_episodes: held.first.map(|i| curve[i].episodes),
        hold_share: held.hold,
        stability_share: held.stability,
        kept_iteration: best.iteration,
        kept,
        meets_goal: false,
        curve,
    };
    result.meets_goal = meets_goal(config.task, &result, hand_coded);
    Ok(result)
}

/// Writes `sweep.json` and `sweep.svg` into `dir`.
pub fn write_outputs(dir: &Path, sweep: &Sweep) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    std::fs::write(dir.join("sweep.json"), serde_json::to_string_pretty(sweep)?)?;
    plot(&dir.join("sweep.svg"), sweep).map_err(|e| anyhow::anyhow!("drawing the plot: {e}"))
}

/// Median, minimum and maximum over seeds of one measure, per iteration.
fn band(sweep: &Sweep, value: fn(&CurvePoint) -> f64) -> Vec<(f64, f64, f64, f64)> {
    (1..=sweep.iterations)
        .filter_map(|it| {
            let vs: Vec<f64> = sweep
                .seeds
                .iter()
                .filter_map(|s| s.curve.iter().find(|p| p.iteration == it))
                .map(value)
                .filter(|v| v.is_finite())
                .collect();
            let med = median(vs.iter().copied())?;
            let low = vs.iter().copied().fold(f64::INFINITY, f64::min);
            let high = vs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            Some((it as f64, med, low, high))
        })
        .collect()
}

/// One panel of the plot: the measure's name, how to read it off a point, the hand-coded level.
type Panel = (&'static str, fn(&CurvePoint) -> f64, f64);

fn plot(path: &Path, sweep: &Sweep) -> Result<(), Box<dyn std::error::Error>> {
    let root = SVGBackend::new(path, (960, 900)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((2, 1));
    let colour = RGBColor(40, 90, 200);
    let hand = RGBColor(200, 60, 40);
    let measures: [Panel; 2] = [
        (
            "success rate",
            |p| p.success_rate,
            sweep.hand_coded_selection.success_rate,
        ),
        (
            "mean cost per cycle",
            |p| p.mean_cost_per_cycle,
            sweep.hand_coded_selection.mean_cost_per_cycle,
        ),
    ];
    for (area, (name, value, hand_level)) in panels.iter().zip(measures) {
        let points = band(sweep, value);
        let top = points
            .iter()
            .map(|p| p.3)
            .chain([hand_level])
            .fold(0.0f64, f64::max)
            .max(1e-3)
            * 1.05;
        let mut chart = ChartBuilder::on(area)
            .caption(
                format!(
                    "{} ({} preset, {}): {name} on the selection starts, {} seeds",
                    sweep.task,
                    sweep.preset,
                    sweep.rule,
                    sweep.seeds.len()
                ),
                ("sans-serif", 20),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(1f64..sweep.iterations.max(2) as f64, 0f64..top)?;
        chart
            .configure_mesh()
            .x_desc("iteration")
            .y_desc(name)
            .draw()?;
        let upper = points.iter().map(|p| (p.0, p.3));
        let lower = points.iter().rev().map(|p| (p.0, p.2));
        chart.draw_series(std::iter::once(Polygon::new(
            upper.chain(lower).collect::<Vec<_>>(),
            colour.mix(0.15),
        )))?;
        chart
            .draw_series(LineSeries::new(
                points.iter().map(|p| (p.0, p.1)),
                colour.stroke_width(2),
            ))?
            .label("learned: median, min–max band over seeds")
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
            });
        chart
            .draw_series(LineSeries::new(
                [
                    (1.0, hand_level),
                    (sweep.iterations.max(2) as f64, hand_level),
                ],
                hand.stroke_width(2),
            ))?
            .label("continuous hand-coded controller")
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], hand.stroke_width(2))
            });
        chart
            .configure_series_labels()
            .border_style(BLACK)
            .background_style(WHITE.mix(0.8))
            .draw()?;
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn point(iteration: u32, success_rate: f64, cost: f64) -> CurvePoint {
        CurvePoint {
            iteration,
            episodes: iteration as usize * 10,
            success_rate,
            mean_cost_per_cycle: cost,
        }
    }

    #[test]
    fn seed_lists_take_ranges_and_lists_and_refuse_nonsense() {
        assert_eq!(parse_seeds("1-4").unwrap(), vec![1, 2, 3, 4]);
        assert_eq!(parse_seeds("1-2, 7,9").unwrap(), vec![1, 2, 7, 9]);
        for bad in ["", "3-1", "a", "1,1", "1-x"] {
            assert!(parse_seeds(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn shares_count_the_iterations_after_the_first_success() {
        // First at 95 %: iteration 2. Later: 96 (held, within), 50 (neither), 95 (held, within).
        let curve = [
            point(1, 0.4, 0.010),
            point(2, 0.95, 0.005),
            point(3, 0.96, 0.0052),
            point(4, 0.5, 0.009),
            point(5, 0.95, 0.0054),
        ];
        let held = shares(TaskName::Pass, &curve, 0.95);
        assert_eq!(held.first, Some(1));
        assert!((held.hold.unwrap() - 2.0 / 3.0).abs() < 1e-12);
        assert!((held.stability.unwrap() - 2.0 / 3.0).abs() < 1e-12);
        // Rotate judges stability by cost: 0.0052 and 0.0054 are within 10 % of 0.005, 0.009 not.
        let held = shares(TaskName::Rotate, &curve, 0.95);
        assert!((held.stability.unwrap() - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(shares(TaskName::Pass, &curve[..1], 0.95), Shares::default());
        // A drop below 90 % of the best so far counts against stability, not only the level.
        let pass = [
            point(1, 0.5, 0.0),
            point(2, 0.6, 0.0),
            point(3, 0.53, 0.0),
            point(4, 0.55, 0.0),
        ];
        let held = shares(TaskName::Pass, &pass, 0.5);
        assert!(
            (held.stability.unwrap() - 2.0 / 3.0).abs() < 1e-12,
            "{held:?}"
        );
    }

    #[test]
    fn the_median_ignores_non_finite_values() {
        assert_eq!(median([3.0, 1.0, f64::NAN, 2.0]), Some(2.0));
        assert_eq!(median([4.0, 1.0]), Some(2.5));
        assert_eq!(median([f64::NAN]), None);
    }
}
