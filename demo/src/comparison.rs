//! A learned policy against the task's continuous hand-coded controller on the same starts: the figures,
//! 95 % intervals of the paired per-start differences, and a one-word verdict.

use qbatch_sim::tasks::runner::EpisodeRun;

/// The normal quantile of a two-sided 95 % interval (the starts number in the tens to hundreds,
/// where Student's t is within a few percent of it).
const Z95: f64 = 1.959_964;

/// A controller's figures over a set of starts.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Figures {
    /// Share of successful episodes.
    pub success_rate: f64,
    /// Mean over the starts of each episode's cost per control cycle.
    pub cost_per_cycle: f64,
}

/// The mean of paired differences and its 95 % interval.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Interval {
    /// The mean difference.
    pub mean: f64,
    /// The interval's lower end.
    pub low: f64,
    /// The interval's upper end.
    pub high: f64,
}

impl Interval {
    /// The mean of `diffs` ± 1.96 standard errors (sample standard deviation over √n).
    /// One difference or none give an unbounded interval: nothing is known yet.
    pub fn of(diffs: &[f64]) -> Self {
        let n = diffs.len() as f64;
        let mean = if diffs.is_empty() {
            0.0
        } else {
            diffs.iter().sum::<f64>() / n
        };
        if diffs.len() < 2 {
            return Self {
                mean,
                low: f64::NEG_INFINITY,
                high: f64::INFINITY,
            };
        }
        let variance = diffs.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / (n - 1.0);
        let half = Z95 * (variance / n).sqrt();
        Self {
            mean,
            low: mean - half,
            high: mean + half,
        }
    }

    /// Whether the whole interval is above zero.
    pub fn above_zero(&self) -> bool {
        self.low > 0.0
    }

    /// Whether the whole interval is below zero.
    pub fn below_zero(&self) -> bool {
        self.high < 0.0
    }
}

/// How a learned policy compares with the continuous hand-coded controller.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// Succeeds more often, or as often at a lower cost per cycle (95 % intervals).
    Better,
    /// No difference the starts can show.
    Level,
    /// Succeeds less often, or as often at a higher cost per cycle.
    Worse,
}

impl Verdict {
    /// Success decides first (it is the task's goal); with success level, cost per cycle does.
    pub fn of(success: &Interval, cost: &Interval) -> Self {
        if success.above_zero() {
            Self::Better
        } else if success.below_zero() {
            Self::Worse
        } else if cost.below_zero() {
            Self::Better
        } else if cost.above_zero() {
            Self::Worse
        } else {
            Self::Level
        }
    }

    /// `better`, `level` or `worse`.
    pub fn word(self) -> &'static str {
        match self {
            Self::Better => "better",
            Self::Level => "level",
            Self::Worse => "worse",
        }
    }
}

/// A policy version against the continuous hand-coded controller, start by start.
#[derive(Clone, Debug, PartialEq)]
pub struct Comparison {
    /// The policy version.
    pub version: u64,
    /// The starts both ran.
    pub starts: usize,
    /// The policy's figures.
    pub policy: Figures,
    /// The continuous hand-coded controller's figures.
    pub hand_coded: Figures,
    /// Policy minus hand-coded success (0 or 1 per start).
    pub success_diff: Interval,
    /// Policy minus hand-coded cost per cycle.
    pub cost_diff: Interval,
    /// The verdict from the two intervals.
    pub verdict: Verdict,
}

fn success(run: &EpisodeRun) -> f64 {
    if run.measures.success { 1.0 } else { 0.0 }
}

fn cost_per_cycle(run: &EpisodeRun) -> f64 {
    run.total_cost() / run.steps().max(1) as f64
}

fn figures(runs: &[EpisodeRun]) -> Figures {
    let n = runs.len().max(1) as f64;
    Figures {
        success_rate: runs.iter().map(success).sum::<f64>() / n,
        cost_per_cycle: runs.iter().map(cost_per_cycle).sum::<f64>() / n,
    }
}

impl Comparison {
    /// Pairs the episodes of `policy` and `hand_coded`, which ran the same starts in order.
    pub fn of(version: u64, policy: &[EpisodeRun], hand_coded: &[EpisodeRun]) -> Self {
        assert_eq!(policy.len(), hand_coded.len(), "paired episodes");
        let pairs = || policy.iter().zip(hand_coded);
        let success_diff = Interval::of(
            &pairs()
                .map(|(p, h)| success(p) - success(h))
                .collect::<Vec<_>>(),
        );
        let cost_diff = Interval::of(
            &pairs()
                .map(|(p, h)| cost_per_cycle(p) - cost_per_cycle(h))
                .collect::<Vec<_>>(),
        );
        Self {
            version,
            starts: policy.len(),
            policy: figures(policy),
            hand_coded: figures(hand_coded),
            verdict: Verdict::of(&success_diff, &cost_diff),
            success_diff,
            cost_diff,
        }
    }

    /// `v12 96.0 % 0.0123/cycle`: the policy's figures, short, for the progress lines.
    pub fn short(&self) -> String {
        format!(
            "v{} {:.0} % {:.4}/cycle",
            self.version,
            100.0 * self.policy.success_rate,
            self.policy.cost_per_cycle
        )
    }

    /// The one-line verdict with both intervals, e.g. `v12 is better than the continuous
    /// hand-coded controller: success +4.0 points (95 % interval +1.2 to +6.8), cost per cycle -0.0017
    /// (-0.0023 to -0.0011), 200 paired starts`.
    pub fn verdict_line(&self) -> String {
        let than = match self.verdict {
            Verdict::Level => "level with",
            Verdict::Better => "better than",
            Verdict::Worse => "worse than",
        };
        let s = self.success_diff;
        let c = self.cost_diff;
        format!(
            "v{} is {than} the continuous hand-coded controller: success {:+.1} points (95 % interval {:+.1} to {:+.1}), cost per cycle {:+.4} ({:+.4} to {:+.4}), {} paired starts",
            self.version,
            100.0 * s.mean,
            100.0 * s.low,
            100.0 * s.high,
            c.mean,
            c.low,
            c.high,
            self.starts
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use qbatch_sim::tasks::EpisodeMeasures;

    fn run(success: bool, cost_per_cycle: f32, steps: usize) -> EpisodeRun {
        EpisodeRun {
            costs: vec![cost_per_cycle; steps],
            terminal: success,
            measures: EpisodeMeasures {
                success,
                values: Vec::new(),
            },
            trace: Vec::new(),
        }
    }

    #[test]
    fn the_interval_is_the_mean_plus_minus_two_standard_errors() {
        // Mean 2, sample variance 2.5, standard error sqrt(2.5 / 5).
        let i = Interval::of(&[0.0, 1.0, 2.0, 3.0, 4.0]);
        let half = Z95 * (2.5f64 / 5.0).sqrt();
        assert!((i.mean - 2.0).abs() < 1e-12);
        assert!((i.low - (2.0 - half)).abs() < 1e-12 && (i.high - (2.0 + half)).abs() < 1e-12);
        assert!(i.above_zero() && !i.below_zero());
        let one = Interval::of(&[1.0]);
        assert!(
            !one.above_zero() && !one.below_zero(),
            "one start shows nothing"
        );
    }

    #[test]
    fn success_decides_first_then_cost() {
        let up = Interval {
            mean: 0.1,
            low: 0.05,
            high: 0.15,
        };
        let down = Interval {
            mean: -0.1,
            low: -0.15,
            high: -0.05,
        };
        let zero = Interval {
            mean: 0.0,
            low: -0.02,
            high: 0.02,
        };
        assert_eq!(
            Verdict::of(&up, &up),
            Verdict::Better,
            "more success wins over more cost"
        );
        assert_eq!(Verdict::of(&down, &down), Verdict::Worse);
        assert_eq!(
            Verdict::of(&zero, &down),
            Verdict::Better,
            "as successful, cheaper"
        );
        assert_eq!(
            Verdict::of(&zero, &up),
            Verdict::Worse,
            "as successful, dearer"
        );
        assert_eq!(Verdict::of(&zero, &zero), Verdict::Level);
    }

    #[test]
    fn paired_starts_give_figures_intervals_and_the_verdict() {
        // The policy succeeds on every start at cost 0.01 per cycle; the baseline on half of
        // them at 0.02.
        let policy: Vec<_> = (0..40).map(|_| run(true, 0.01, 100)).collect();
        let hand: Vec<_> = (0..40).map(|i| run(i % 2 == 0, 0.02, 50)).collect();
        let c = Comparison::of(7, &policy, &hand);
        assert_eq!(c.starts, 40);
        assert_eq!(c.policy.success_rate, 1.0);
        assert_eq!(c.hand_coded.success_rate, 0.5);
        assert!((c.policy.cost_per_cycle - 0.01).abs() < 1e-6);
        assert!((c.cost_diff.mean + 0.01).abs() < 1e-6);
        assert!((c.success_diff.mean - 0.5).abs() < 1e-12 && c.success_diff.above_zero());
        assert_eq!(c.verdict, Verdict::Better);
        let line = c.verdict_line();
        assert!(line.starts_with("v7 is better than the continuous hand-coded controller: success +50.0 points (95 % interval +34.3 to +65.7), cost per cycle -0.0100"), "{line}");
        assert!(line.ends_with("40 paired starts"), "{line}");
        assert_eq!(c.short(), "v7 100 % 0.0100/cycle");

        let same = Comparison::of(3, &hand, &hand);
        assert_eq!(same.verdict, Verdict::Level);
        assert!(same.verdict_line().starts_with(
            "v3 is level with the continuous hand-coded controller: success +0.0 points"
        ));
    }
}
