//! Running whole episodes of a task with some controller, and summarising them. The loop is
//! the one every caller uses: `reset(seed)`, then `control → step` until a terminal state or
//! the spec's `max_steps`.

use super::{Control, EpisodeMeasures, Task, TracePoint};

/// One finished episode.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeRun {
    /// The cost of every transition, in order.
    pub costs: Vec<f32>,
    /// Whether the episode ended in a terminal state (else it was truncated).
    pub terminal: bool,
    /// The task's measures of the episode.
    pub measures: EpisodeMeasures,
    /// The start point then one point per cycle (empty unless asked for).
    pub trace: Vec<TracePoint>,
}

impl EpisodeRun {
    /// The number of control cycles run.
    pub fn steps(&self) -> usize {
        self.costs.len()
    }

    /// The summed cost.
    pub fn total_cost(&self) -> f64 {
        self.costs.iter().map(|&c| f64::from(c)).sum()
    }
}

/// Runs one episode from `seed`, asking `controller` for the set-point every cycle.
pub fn run(
    task: &mut dyn Task,
    seed: u64,
    record_trace: bool,
    mut controller: impl FnMut(&mut dyn Task) -> Control,
) -> EpisodeRun {
    task.reset(seed);
    let max_steps = task.spec().max_steps as usize;
    let mut trace = Vec::new();
    if record_trace {
        trace.push(task.trace_point());
    }
    let mut costs = Vec::with_capacity(max_steps);
    let mut terminal = false;
    while costs.len() < max_steps && !terminal {
        let control = controller(task);
        let result = task.step(control);
        costs.push(result.cost);
        terminal = result.terminal;
        if record_trace {
            trace.push(task.trace_point());
        }
    }
    EpisodeRun {
        costs,
        terminal,
        measures: task.measures(),
        trace,
    }
}

/// Runs one episode from `seed` with the task's hand-coded controller.
pub fn hand_coded(task: &mut dyn Task, seed: u64, record_trace: bool) -> EpisodeRun {
    run(task, seed, record_trace, |t| t.hand_coded_control())
}

/// Averages over a set of episodes.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Summary {
    /// Episodes summarised.
    pub episodes: usize,
    /// Share of successful episodes.
    pub success_rate: f64,
    /// Summed cost over summed cycles.
    pub mean_cost_per_cycle: f64,
    /// Mean of each named measure over the episodes, in the task's order.
    pub values: Vec<(&'static str, f64)>,
}

impl Summary {
    /// The mean of the measure with this name, if the task reports it.
    pub fn value(&self, name: &str) -> Option<f64> {
        self.values
            .iter()
            .find(|(n, _)| *n == name)
            .map(|&(_, v)| v)
    }
}

/// Summarises finished episodes.
pub fn summarise(runs: &[EpisodeRun]) -> Summary {
    if runs.is_empty() {
        return Summary::default();
    }
    let n = runs.len() as f64;
    let cycles: usize = runs.iter().map(EpisodeRun::steps).sum();
    let cost: f64 = runs.iter().map(EpisodeRun::total_cost).sum();
    let mut values: Vec<(&'static str, f64)> = runs[0]
        .measures
        .values
        .iter()
        .map(|&(k, _)| (k, 0.0))
        .collect();
    for r in runs {
        for (name, sum) in &mut values {
            if let Some(&(_, v)) = r.measures.values.iter().find(|(k, _)| k == name) {
                *sum += v / n;
            }
        }
    }
    Summary {
        episodes: runs.len(),
        success_rate: runs.iter().filter(|r| r.measures.success).count() as f64 / n,
        mean_cost_per_cycle: if cycles == 0 {
            0.0
        } else {
            cost / cycles as f64
        },
        values,
    }
}

/// Runs the hand-coded controller from every seed and summarises.
pub fn evaluate(task: &mut dyn Task, seeds: impl IntoIterator<Item = u64>) -> Summary {
    let runs: Vec<_> = seeds
        .into_iter()
        .map(|s| hand_coded(task, s, false))
        .collect();
    summarise(&runs)
}
