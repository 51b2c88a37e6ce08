//! The `qbatch-lab` command line: parses the arguments and hands them to the subcommand.
//!
//! Each subcommand's module owns its arguments, the JSON it prints and its steps: [`learn`],
//! [`eval`], [`sweep`], [`compare_rules`], [`figures`], [`calibrate`].

mod calibrate;
mod compare_rules;
mod eval;
mod figures;
mod learn;
mod sweep;

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};
use qbatch_core::UpdateRule;
use qbatch_core::presets::Regime;
use serde::Serialize;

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
    /// NFQ2.0's recipe: a wide ReLU network trained on with Adam on minibatches.
    Nfq2,
}

impl From<PresetArg> for Regime {
    fn from(p: PresetArg) -> Self {
        match p {
            PresetArg::Paper => Regime::Paper,
            PresetArg::Ensemble => Regime::Ensemble,
            PresetArg::Nfq2 => Regime::Nfq2,
        }
    }
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Learns a task in-process; prints one JSON object per iteration.
    Learn(learn::LearnArgs),
    /// Evaluates a controller; prints one JSON object.
    Eval(eval::EvalArgs),
    /// Runs one experiment per seed and evaluates each seed's kept policy and the hand-coded
    /// controller on the same fresh starts; writes `sweep.json` and `sweep.svg`.
    Sweep(sweep::SweepArgs),
    /// Runs the paper's Fig. 7 protocol for both rules and writes CSV, SVG and a summary.
    CompareRules(compare_rules::CompareRulesArgs),
    /// Draws the learned-versus-hand-coded figures (paper Figs. 5, 9, 12) as SVG plus CSV.
    Figures(figures::FiguresArgs),
    /// Runs one of the hand-coded baselines' calibrations (`docs/simulator.md`) and prints its
    /// figures, one line per setting.
    Calibrate(calibrate::CalibrateArgs),
}

/// Parses a `--spec-patch` argument.
fn parse_patch(text: Option<&str>) -> anyhow::Result<Option<serde_json::Value>> {
    text.map(|t| serde_json::from_str(t).context("--spec-patch is not valid JSON"))
        .transpose()
}

/// A subcommand's printed object as one line of JSON. It goes through [`serde_json::Value`],
/// whose map orders keys, so every object (nested ones too) prints its keys in sorted order,
/// as the lab's lines always have.
fn json_line(value: &impl Serialize) -> serde_json::Result<String> {
    Ok(serde_json::to_value(value)?.to_string())
}

/// Runs the command line.
pub fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Learn(args) => learn::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Sweep(args) => sweep::run(args),
        Command::CompareRules(args) => compare_rules::run(args),
        Command::Figures(args) => figures::run(args),
        Command::Calibrate(args) => calibrate::run(args),
    }
}
