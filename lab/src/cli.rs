//! The `qbatch-lab` command line: parses the arguments and runs the command.

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};
use qbatch_core::presets::Regime;
use qbatch_core::{PolicyDocument, UpdateRule};
use serde_json::json;

use crate::calibration::{self, Calibration};
use crate::compare::{self, CompareConfig};
use crate::evaluation::{
    evaluate_hand_coded, evaluate_policy, evaluate_quantised_baseline, policy_from_document,
    start_seeds,
};
use crate::experiment::{self, ExperimentConfig};
use crate::figures::{self, FigurePolicies};
use crate::sweep::{self, SweepConfig};
use qbatch_sim::tasks;

/// The qbatch research bench: in-process learning, evaluation, sweeps, the rule comparison,
/// figures and calibration on the simulated tasks.
#[derive(Debug, Parser)]
#[command(name = "qbatch-lab", version)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// An update rule on the command line.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum RuleArg {
    /// Q-Batch (paper Eq. 8).
    #[value(name = "q-batch")]
    QBatch,
    /// Batch Q-learning (paper Eq. 3).
    #[value(name = "q-learning")]
    QLearning,
}

impl From<RuleArg> for UpdateRule {
    fn from(r: RuleArg) -> Self {
        match r {
            RuleArg::QBatch => UpdateRule::QBatch,
            RuleArg::QLearning => UpdateRule::QLearning,
        }
    }
}

/// A training regime on the command line.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum PresetArg {
    /// The paper's settings: one network, fitted afresh per loop.
    Paper,
    /// The default: an ensemble of networks, greedy on their mean Q̂.
    Ensemble,
}

impl From<PresetArg> for Regime {
    fn from(p: PresetArg) -> Self {
        match p {
            PresetArg::Paper => Regime::Paper,
            PresetArg::Ensemble => Regime::Ensemble,
        }
    }
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Learns a task in-process; prints one JSON object per iteration.
    Learn {
        /// The task (rotate, dribble, pass, cartpole, acrobot).
        #[arg(long, default_value = "rotate")]
        task: String,
        /// The training regime of the task's preset.
        #[arg(long, value_enum, default_value = "ensemble")]
        preset: PresetArg,
        /// The update rule.
        #[arg(long, value_enum, default_value = "q-batch")]
        rule: RuleArg,
        /// Learning iterations.
        #[arg(long, default_value_t = 38)]
        iterations: u32,
        /// Seed of every random draw.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Episodes per iteration (default: the task's).
        #[arg(long)]
        episodes_per_phase: Option<u32>,
        /// Starts in the fixed evaluation set.
        #[arg(long, default_value_t = 100)]
        eval_episodes: usize,
        /// Seed of the evaluation set.
        #[arg(long, default_value_t = 1000)]
        eval_seed: u64,
        /// Threads per fit.
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Writes the best-evaluated policy document here.
        #[arg(long)]
        save_policy: Option<PathBuf>,
        /// A JSON merge patch applied to the task's spec (learner options only), e.g.
        /// '{"fit_start":"warm"}'.
        #[arg(long)]
        spec_patch: Option<String>,
        /// Dribble only: evaluate (and keep) each iteration's policy on the 180° comparison
        /// turn instead of random directions; the episodes it learns from are unchanged.
        #[arg(long)]
        eval_turn_180: bool,
    },
    /// Evaluates a controller; prints one JSON object.
    Eval {
        /// The task (rotate, dribble, pass, cartpole, acrobot).
        #[arg(long, default_value = "rotate")]
        task: String,
        /// `hand-coded`; `baseline` (the hand-coded controller quantised to the task's action
        /// set and held for its decision period, as the networked agent runs it); or the path
        /// of a policy document.
        #[arg(long, default_value = "hand-coded")]
        controller: String,
        /// Episodes (starts) to run.
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        /// Seed of the starts.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Dribble only: every episode is the 180° comparison turn instead of a random direction.
        #[arg(long)]
        turn_180: bool,
        /// The spec patch the policy was learned with (its network's shape is checked against
        /// it). The policy decides as often as it was learned to (its document's
        /// `decision_cycles`); a patch that names `decision_cycles` must agree with it.
        #[arg(long)]
        spec_patch: Option<String>,
    },
    /// Runs one experiment per seed and evaluates each seed's kept policy and the hand-coded
    /// controller on the same fresh starts; writes `sweep.json` and `sweep.svg`.
    Sweep {
        /// The task (rotate, dribble, pass, cartpole, acrobot; the dribble is selected and tested
        /// on 180° turns).
        #[arg(long, default_value = "rotate")]
        task: String,
        /// The seeds: a range (`1-10`), a list (`1,3,5`) or both.
        #[arg(long, default_value = "1-10")]
        seeds: String,
        /// The training regime of the task's preset.
        #[arg(long, value_enum, default_value = "ensemble")]
        preset: PresetArg,
        /// The update rule.
        #[arg(long, value_enum, default_value = "q-batch")]
        rule: RuleArg,
        /// Iterations per seed (default: the paper's, 38 for rotate and 34 otherwise).
        #[arg(long)]
        iterations: Option<u32>,
        /// Selection starts every iteration is evaluated on (seed 1000).
        #[arg(long, default_value_t = 100)]
        selection_starts: usize,
        /// Fresh test starts for the kept policies and the hand-coded controller.
        #[arg(long, default_value_t = 1000)]
        test_starts: usize,
        /// Seed of the test starts.
        #[arg(long, default_value_t = 7)]
        test_seed: u64,
        /// Fit threads per seed.
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Seeds learned at once (default: the cores over the threads per seed).
        #[arg(long)]
        jobs: Option<usize>,
        /// A JSON merge patch applied to every seed's spec (learner options only).
        #[arg(long)]
        spec_patch: Option<String>,
        /// Output directory.
        #[arg(long, default_value = "sweep")]
        out: PathBuf,
    },
    /// Runs the paper's Fig. 7 protocol for both rules and writes CSV, SVG and a summary.
    CompareRules {
        /// The task.
        #[arg(long, default_value = "rotate")]
        task: String,
        /// The training regime both rules learn under.
        #[arg(long, value_enum, default_value = "ensemble")]
        preset: PresetArg,
        /// Experiments per rule.
        #[arg(long, default_value_t = 10)]
        experiments: u32,
        /// Iterations per experiment (one episode, then one phase each).
        #[arg(long, default_value_t = 50)]
        iterations: u32,
        /// Base seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Evaluation starts per iteration.
        #[arg(long, default_value_t = 100)]
        eval_episodes: usize,
        /// Experiments run at once.
        #[arg(long, default_value_t = 2)]
        jobs: usize,
        /// Output directory.
        #[arg(long, default_value = "compare-rules")]
        out: PathBuf,
    },
    /// Draws the learned-versus-hand-coded figures (paper Figs. 5, 9, 12) as SVG plus CSV.
    Figures {
        /// Output directory.
        #[arg(long, default_value = "figures")]
        out: PathBuf,
        /// A rotation policy document (without one, only the baseline is drawn).
        #[arg(long)]
        rotate_policy: Option<PathBuf>,
        /// A dribbling policy document.
        #[arg(long)]
        dribble_policy: Option<PathBuf>,
        /// A pass-receiving policy document.
        #[arg(long)]
        pass_policy: Option<PathBuf>,
        /// Seed of the starts.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Runs one of the hand-coded baselines' calibrations (`docs/simulator.md`) and prints its
    /// figures, one line per setting.
    Calibrate {
        /// The calibration.
        #[arg(value_enum)]
        which: Calibration,
        /// At most this many starts per setting (default: the documented counts).
        #[arg(long)]
        starts: Option<u64>,
    },
}

/// Parses a `--spec-patch` argument.
fn parse_patch(text: Option<&str>) -> anyhow::Result<Option<serde_json::Value>> {
    text.map(|t| serde_json::from_str(t).context("--spec-patch is not valid JSON"))
        .transpose()
}

/// Runs the command line.
pub fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Learn {
            task,
            preset,
            rule,
            iterations,
            seed,
            episodes_per_phase,
            eval_episodes,
            eval_seed,
            threads,
            save_policy,
            spec_patch,
            eval_turn_180,
        } => {
            let config = ExperimentConfig {
                task,
                regime: preset.into(),
                rule: rule.into(),
                iterations,
                seed,
                episodes_per_phase,
                eval_episodes,
                eval_seed,
                eval_turn_180,
                threads,
                spec_patch: parse_patch(spec_patch.as_deref())?,
            };
            let stdout = std::io::stdout();
            let best = experiment::run(&config, |report| {
                let mut out = stdout.lock();
                let _ = writeln!(
                    out,
                    "{}",
                    serde_json::to_string(report).expect("serialisable")
                );
            })?;
            if let Some(best) = best {
                eprintln!(
                    "{}",
                    json!({
                        "best_iteration": best.iteration,
                        "best_success_rate": best.evaluation.success_rate,
                        "best_eval_mean_cost_per_cycle": best.evaluation.mean_cost_per_cycle,
                        "content_hash": best.document.content_hash,
                    })
                );
                if let Some(path) = save_policy {
                    std::fs::write(&path, serde_json::to_vec_pretty(&best.document)?)
                        .with_context(|| format!("writing {}", path.display()))?;
                }
            }
            Ok(())
        }
        Command::Eval {
            task,
            controller,
            episodes,
            seed,
            turn_180,
            spec_patch,
        } => {
            let mut sim = tasks::for_evaluation(&task, turn_180)?;
            let seeds = start_seeds(seed, episodes);
            let evaluation = if controller == "hand-coded" {
                evaluate_hand_coded(sim.as_mut(), &seeds)
            } else if controller == "baseline" {
                evaluate_quantised_baseline(sim.as_mut(), &seeds)
            } else {
                let bytes = std::fs::read(&controller)
                    .with_context(|| format!("reading the policy {controller}"))?;
                let doc = PolicyDocument::decode(&bytes)?;
                let patch = parse_patch(spec_patch.as_deref())?;
                let mut policy = policy_from_document(sim.spec(), patch.as_ref(), &doc)?;
                evaluate_policy(sim.as_mut(), &mut policy, &seeds)
            };
            let mut out = json!({
                "task": task,
                "controller": controller,
                "seed": seed,
                "turn_180": turn_180,
            });
            let fields = serde_json::to_value(&evaluation)?;
            out.as_object_mut()
                .expect("object")
                .extend(fields.as_object().expect("object").clone());
            println!("{out}");
            Ok(())
        }
        Command::Sweep {
            task,
            seeds,
            preset,
            rule,
            iterations,
            selection_starts,
            test_starts,
            test_seed,
            threads,
            jobs,
            spec_patch,
            out,
        } => {
            let cores = std::thread::available_parallelism().map_or(1, usize::from);
            let config = SweepConfig {
                iterations: iterations.unwrap_or(if task == "rotate" { 38 } else { 34 }),
                task,
                seeds: sweep::parse_seeds(&seeds)?,
                regime: preset.into(),
                rule: rule.into(),
                selection_starts,
                test_starts,
                test_seed,
                threads: threads.max(1),
                jobs: jobs.unwrap_or((cores / threads.max(1)).max(1)),
                spec_patch: parse_patch(spec_patch.as_deref())?,
            };
            let result = sweep::run(&config, |seed| {
                eprintln!(
                    "{}",
                    json!({
                        "seed": seed.seed,
                        "first_success_iteration": seed.first_success_iteration,
                        "stability_share": seed.stability_share,
                        "hold_share": seed.hold_share,
                        "kept_iteration": seed.kept_iteration,
                        "kept_success_rate": seed.kept.success_rate,
                        "kept_mean_cost_per_cycle": seed.kept.mean_cost_per_cycle,
                        "meets_goal": seed.meets_goal,
                    })
                );
            })?;
            sweep::write_outputs(&out, &result)?;
            println!(
                "{}",
                json!({
                    "out": out,
                    "task": result.task,
                    "preset": result.preset,
                    "rule": result.rule,
                    "seeds": result.seeds.len(),
                    "seeds_meeting_goal": result.seeds_meeting_goal,
                    "median_stability_share": result.median_stability_share,
                    "median_hold_share": result.median_hold_share,
                    "median_kept_success_rate": result.median_kept_success_rate,
                    "median_kept_cost_per_cycle": result.median_kept_cost_per_cycle,
                    "hand_coded_success_rate": result.hand_coded.success_rate,
                    "hand_coded_cost_per_cycle": result.hand_coded.mean_cost_per_cycle,
                })
            );
            Ok(())
        }
        Command::CompareRules {
            task,
            preset,
            experiments,
            iterations,
            seed,
            eval_episodes,
            jobs,
            out,
        } => {
            let config = CompareConfig {
                task,
                regime: preset.into(),
                experiments,
                iterations,
                seed,
                eval_episodes,
                jobs,
            };
            let rows = compare::run(&config)?;
            let summary = compare::summarize(&config, &rows);
            compare::write_outputs(&out, &rows, &summary)?;
            println!(
                "{}",
                json!({
                    "out": out,
                    "paired_difference_collected": summary.paired_difference_collected,
                    "paired_difference_evaluated": summary.paired_difference_evaluated,
                    "iterations_q_learning_better_collected": summary.iterations_q_learning_better_collected,
                    "iterations_q_learning_better_evaluated": summary.iterations_q_learning_better_evaluated,
                    "first_95": summary.first_95,
                })
            );
            Ok(())
        }
        Command::Figures {
            out,
            rotate_policy,
            dribble_policy,
            pass_policy,
            seed,
        } => {
            let policies = FigurePolicies {
                rotate: rotate_policy,
                dribble: dribble_policy,
                pass: pass_policy,
            };
            for path in figures::write_all(&out, &policies, seed)? {
                println!("{}", path.display());
            }
            Ok(())
        }
        Command::Calibrate { which, starts } => {
            calibration::run(which, starts, &mut std::io::stdout().lock())?;
            Ok(())
        }
    }
}
