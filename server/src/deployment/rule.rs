//! The promotion rule: from two sets of evaluation episodes, whether a challenger version is
//! clearly better than the incumbent (the champion, or the baseline controller for a run's
//! first version), clearly worse, or not yet distinguishable.
//!
//! Two one-sided tests, each at the configured confidence (default 95 %):
//! - **cost**: Welch's t-test on the per-episode mean cost per cycle (unequal variances,
//!   Welch–Satterthwaite degrees of freedom);
//! - **success**: the two-proportion z-test on the reported successes (pooled variance).
//!
//! With at least `min_episodes` evaluation episodes on each side, the challenger is
//! **retired** when either test says it is worse (already from `retire_episodes` challenger
//! episodes: failing fast costs only a skipped version), **promoted** when either says it is better
//! and neither says it is worse, retired as well when it has `max_episodes` without a verdict
//! (no gain worth a trial slot), and otherwise the trial **waits** for more episodes. The rule
//! is applied after every new evaluation episode; looking repeatedly makes the real chance of
//! promoting a version that is not better higher than the nominal 5 % of one look, which the
//! minimum and maximum episode counts bound (see `docs/deployment.md`).

use serde::{Deserialize, Serialize};
use statrs::distribution::{ContinuousCDF, Normal, StudentsT};

use qbatch_core::wire::{BaselineComparison, DeploymentConfig, Interval};

/// One evaluation episode: its mean cost per cycle and whether it succeeded (if reported).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// The episode's summed cost over its cycles.
    pub cost_per_cycle: f64,
    /// Whether it reached its goal, if the agent said.
    pub success: Option<bool>,
}

/// What a set of episodes measured.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Measured {
    /// Episodes.
    pub episodes: u64,
    /// Mean of the per-episode cost per cycle.
    pub mean_cost_per_cycle: f64,
    /// Sample variance of the per-episode cost per cycle (0 for fewer than 2 episodes).
    pub cost_variance: f64,
    /// Episodes that reported success or failure.
    pub reported: u64,
    /// Episodes that reported success.
    pub succeeded: u64,
}

impl Measured {
    /// Measures `samples`.
    pub fn of(samples: &[Sample]) -> Self {
        let n = samples.len();
        let mean = samples.iter().map(|s| s.cost_per_cycle).sum::<f64>() / n.max(1) as f64;
        let variance = if n < 2 {
            0.0
        } else {
            samples
                .iter()
                .map(|s| (s.cost_per_cycle - mean).powi(2))
                .sum::<f64>()
                / (n - 1) as f64
        };
        Self {
            episodes: n as u64,
            mean_cost_per_cycle: mean,
            cost_variance: variance,
            reported: samples.iter().filter(|s| s.success.is_some()).count() as u64,
            succeeded: samples.iter().filter(|s| s.success == Some(true)).count() as u64,
        }
    }

    /// Measures episodes from their sums: count, sum and sum of squares of the per-episode cost
    /// per cycle, reported and succeeded counts.
    pub fn from_sums(n: u64, cost: f64, cost_squared: f64, reported: u64, succeeded: u64) -> Self {
        let mean = if n == 0 { 0.0 } else { cost / n as f64 };
        let variance = if n < 2 {
            0.0
        } else {
            // Clamped at 0 against rounding.
            ((cost_squared - n as f64 * mean * mean) / (n - 1) as f64).max(0.0)
        };
        Self {
            episodes: n,
            mean_cost_per_cycle: mean,
            cost_variance: variance,
            reported,
            succeeded,
        }
    }

    /// Share of reported episodes that succeeded, if any reported.
    pub fn success_rate(&self) -> Option<f64> {
        (self.reported > 0).then(|| self.succeeded as f64 / self.reported as f64)
    }
}

/// The rule's verdict on a trial.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Verdict {
    /// The challenger is better with the stated confidence.
    Promote,
    /// The challenger is worse with the stated confidence, or ran out of episodes.
    Retire,
    /// Not enough evidence either way yet.
    Wait,
}

/// The verdict and the figures that decided it (stored with promotion and retirement events).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Decision {
    /// What to do.
    pub verdict: Verdict,
    /// The challenger's evaluation episodes.
    pub challenger: Measured,
    /// The incumbent's (champion's or baseline's) episodes; `None` for a first version of a
    /// run without a baseline.
    pub incumbent: Option<Measured>,
    /// One-sided p-value of "the challenger's cost per cycle is lower".
    pub p_lower_cost: Option<f64>,
    /// One-sided p-value of "the challenger's cost per cycle is higher".
    pub p_higher_cost: Option<f64>,
    /// One-sided p-value of "the challenger succeeds more often".
    pub p_more_success: Option<f64>,
    /// One-sided p-value of "the challenger succeeds less often".
    pub p_less_success: Option<f64>,
    /// The confidence of each test.
    pub confidence: f64,
}

/// Judges a trial of `challenger` against `incumbent`.
pub fn judge(challenger: &Measured, incumbent: &Measured, config: &DeploymentConfig) -> Decision {
    let alpha = 1.0 - config.confidence;
    let cost = welch_lower(challenger, incumbent);
    let success = proportion_higher(challenger, incumbent);
    let mut decision = Decision {
        verdict: Verdict::Wait,
        challenger: *challenger,
        incumbent: Some(*incumbent),
        p_lower_cost: cost,
        p_higher_cost: cost.map(|p| 1.0 - p),
        p_more_success: success,
        p_less_success: success.map(|p| 1.0 - p),
        confidence: config.confidence,
    };
    if incumbent.episodes < config.min_episodes || challenger.episodes < config.retire_episodes {
        return decision;
    }
    let clear = |p: Option<f64>| p.is_some_and(|p| p < alpha);
    let worse = clear(decision.p_higher_cost) || clear(decision.p_less_success);
    let better = clear(decision.p_lower_cost) || clear(decision.p_more_success);
    decision.verdict = if worse {
        Verdict::Retire
    } else if challenger.episodes < config.min_episodes {
        Verdict::Wait
    } else if better {
        Verdict::Promote
    } else if challenger.episodes >= config.max_episodes {
        Verdict::Retire
    } else {
        Verdict::Wait
    };
    decision
}

/// Judges a run's first version when there is nothing to compare it with: promoted once it
/// has `min_episodes` evaluation episodes.
pub fn judge_alone(challenger: &Measured, config: &DeploymentConfig) -> Decision {
    Decision {
        verdict: if challenger.episodes >= config.min_episodes {
            Verdict::Promote
        } else {
            Verdict::Wait
        },
        challenger: *challenger,
        incumbent: None,
        p_lower_cost: None,
        p_higher_cost: None,
        p_more_success: None,
        p_less_success: None,
        confidence: config.confidence,
    }
}

/// How much cheaper per cycle `this` is than `other`, with a two-sided interval at
/// `confidence`; `None` with fewer than 2 episodes on a side.
pub fn cost_advantage(this: &Measured, other: &Measured, confidence: f64) -> Option<Interval> {
    if this.episodes < 2 || other.episodes < 2 {
        return None;
    }
    let estimate = other.mean_cost_per_cycle - this.mean_cost_per_cycle;
    let (se, df) = welch_se_df(this, other);
    let half = if se == 0.0 {
        0.0
    } else {
        let t = StudentsT::new(0.0, 1.0, df).ok()?;
        t.inverse_cdf(0.5 + confidence / 2.0) * se
    };
    Some(Interval {
        estimate,
        low: estimate - half,
        high: estimate + half,
        confidence,
    })
}

/// How much more often `this` succeeds than `other`, with a two-sided normal (Wald)
/// interval at `confidence`; `None` without reports on a side.
pub fn success_advantage(this: &Measured, other: &Measured, confidence: f64) -> Option<Interval> {
    let (p, q) = (this.success_rate()?, other.success_rate()?);
    let se = (p * (1.0 - p) / this.reported as f64 + q * (1.0 - q) / other.reported as f64).sqrt();
    let z = Normal::new(0.0, 1.0)
        .ok()?
        .inverse_cdf(0.5 + confidence / 2.0);
    Some(Interval {
        estimate: p - q,
        low: p - q - z * se,
        high: p - q + z * se,
        confidence,
    })
}

/// Whether `champion` beats `baseline`: `better` when an interval (cost advantage or success
/// advantage) lies above 0 and none below, `worse` when one lies below, else `level`; `None`
/// with fewer than 2 episodes on a side.
pub fn versus_baseline(
    champion: &Measured,
    baseline: &Measured,
    confidence: f64,
) -> Option<BaselineComparison> {
    if champion.episodes < 2 || baseline.episodes < 2 {
        return None;
    }
    let cost = cost_advantage(champion, baseline, confidence);
    let success = success_advantage(champion, baseline, confidence);
    let intervals = [cost, success];
    let above = intervals.iter().flatten().any(|i| i.low > 0.0);
    let below = intervals.iter().flatten().any(|i| i.high < 0.0);
    Some(BaselineComparison {
        champion_episodes: champion.episodes,
        baseline_episodes: baseline.episodes,
        champion_success: champion.success_rate(),
        baseline_success: baseline.success_rate(),
        cost_advantage: cost,
        success_difference: success,
        verdict: if below {
            "worse"
        } else if above {
            "better"
        } else {
            "level"
        }
        .into(),
    })
}

/// The standard error of the difference of means and its Welch–Satterthwaite degrees of
/// freedom.
fn welch_se_df(a: &Measured, b: &Measured) -> (f64, f64) {
    let va = a.cost_variance / a.episodes as f64;
    let vb = b.cost_variance / b.episodes as f64;
    let se = (va + vb).sqrt();
    let df = if va + vb == 0.0 {
        f64::INFINITY
    } else {
        (va + vb).powi(2)
            / (va.powi(2) / (a.episodes - 1) as f64 + vb.powi(2) / (b.episodes - 1) as f64)
    };
    (se, df)
}

/// One-sided p-value of "`c` has the lower mean cost per cycle" (Welch's t-test).
fn welch_lower(c: &Measured, i: &Measured) -> Option<f64> {
    if c.episodes < 2 || i.episodes < 2 {
        return None;
    }
    let diff = c.mean_cost_per_cycle - i.mean_cost_per_cycle;
    let (se, df) = welch_se_df(c, i);
    if se == 0.0 {
        // Every episode cost the same on both sides: the sign of the difference is certain.
        return Some(if diff < 0.0 {
            0.0
        } else if diff > 0.0 {
            1.0
        } else {
            0.5
        });
    }
    let t = diff / se;
    if df.is_infinite() {
        return Some(Normal::standard().cdf(t));
    }
    Some(StudentsT::new(0.0, 1.0, df).ok()?.cdf(t))
}

/// One-sided p-value of "`c` succeeds more often" (pooled two-proportion z-test); `None`
/// without reports on a side.
fn proportion_higher(c: &Measured, i: &Measured) -> Option<f64> {
    if c.reported == 0 || i.reported == 0 {
        return None;
    }
    let (pc, pi) = (
        c.succeeded as f64 / c.reported as f64,
        i.succeeded as f64 / i.reported as f64,
    );
    let pooled = (c.succeeded + i.succeeded) as f64 / (c.reported + i.reported) as f64;
    let se = (pooled * (1.0 - pooled) * (1.0 / c.reported as f64 + 1.0 / i.reported as f64)).sqrt();
    if se == 0.0 {
        // All succeeded or all failed on both sides: no difference.
        return Some(0.5);
    }
    Some(1.0 - Normal::standard().cdf((pc - pi) / se))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal as Gaussian};

    /// `n` synthetic episodes: costs per cycle drawn from N(mean, sd²), successes at `rate`
    /// (deterministically spread), from `seed`.
    fn episodes(n: usize, mean: f64, sd: f64, rate: f64, seed: u64) -> Measured {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noise = Gaussian::new(mean, sd).unwrap();
        let samples: Vec<Sample> = (0..n)
            .map(|k| Sample {
                cost_per_cycle: noise.sample(&mut rng),
                success: Some(((k + 1) as f64 * rate).floor() > (k as f64 * rate).floor()),
            })
            .collect();
        Measured::of(&samples)
    }

    #[test]
    fn measuring_gives_the_mean_the_sample_variance_and_the_success_counts() {
        let s = |c, ok| Sample {
            cost_per_cycle: c,
            success: ok,
        };
        let m = Measured::of(&[s(1.0, Some(true)), s(2.0, Some(false)), s(3.0, None)]);
        // Mean 2; variance ((1-2)² + 0 + (3-2)²) / (3 - 1) = 1.
        assert_eq!(m.episodes, 3);
        assert!((m.mean_cost_per_cycle - 2.0).abs() < 1e-12);
        assert!((m.cost_variance - 1.0).abs() < 1e-12);
        assert_eq!((m.reported, m.succeeded), (2, 1));
        assert_eq!(m.success_rate(), Some(0.5));
    }

    #[test]
    fn welch_matches_a_hand_computed_t_statistic() {
        // a: n 10, mean 1.0, var 0.04; b: n 10, mean 1.2, var 0.09.
        // se = sqrt(0.004 + 0.009) = 0.114018; t = -0.2 / se = -1.754116;
        // df = 0.013² / (0.004²/9 + 0.009²/9) = 16.0473; one-sided P(T < t) = 0.04927 (R:
        // pt(-1.754116, 16.0473)).
        let a = Measured {
            episodes: 10,
            mean_cost_per_cycle: 1.0,
            cost_variance: 0.04,
            reported: 0,
            succeeded: 0,
        };
        let b = Measured {
            mean_cost_per_cycle: 1.2,
            cost_variance: 0.09,
            ..a
        };
        let p = welch_lower(&a, &b).unwrap();
        assert!((p - 0.04927).abs() < 2e-4, "p = {p}");
        assert!((welch_lower(&b, &a).unwrap() - (1.0 - p)).abs() < 1e-12);
    }

    #[test]
    fn a_clearly_better_challenger_is_promoted_at_95_percent() {
        let config = DeploymentConfig::default();
        let champion = episodes(30, 0.020, 0.004, 0.70, 1);
        let challenger = episodes(30, 0.015, 0.004, 0.95, 2);
        let d = judge(&challenger, &champion, &config);
        assert_eq!(d.verdict, Verdict::Promote, "{d:?}");
        assert!(d.p_lower_cost.unwrap() < 0.05 && d.confidence == 0.95);
    }

    #[test]
    fn a_clearly_worse_challenger_is_retired() {
        let config = DeploymentConfig::default();
        let champion = episodes(30, 0.015, 0.004, 0.95, 3);
        let worse_cost = episodes(30, 0.020, 0.004, 0.95, 4);
        assert_eq!(
            judge(&worse_cost, &champion, &config).verdict,
            Verdict::Retire
        );
        // Cheaper per cycle but failing far more often: worse on one test is enough.
        let fails = episodes(30, 0.013, 0.004, 0.40, 5);
        let d = judge(&fails, &champion, &config);
        assert_eq!(d.verdict, Verdict::Retire, "{d:?}");
        assert!(d.p_less_success.unwrap() < 0.05);
    }

    #[test]
    fn a_clearly_worse_challenger_is_retired_early_but_promotion_waits_for_the_minimum() {
        let config = DeploymentConfig::default();
        let champion = episodes(60, 0.010, 0.002, 0.95, 31);
        let bad = episodes(6, 0.030, 0.002, 0.2, 32);
        assert_eq!(judge(&bad, &champion, &config).verdict, Verdict::Retire);
        let five = episodes(5, 0.030, 0.002, 0.2, 33);
        assert_eq!(
            judge(&five, &champion, &config).verdict,
            Verdict::Wait,
            "below retire_episodes"
        );
        let good = episodes(6, 0.005, 0.002, 1.0, 34);
        assert_eq!(
            judge(&good, &champion, &config).verdict,
            Verdict::Wait,
            "a promotion needs min_episodes"
        );
    }

    #[test]
    fn thin_evidence_waits() {
        let config = DeploymentConfig::default();
        // Clearly better, but only 5 episodes: below the minimum.
        let champion = episodes(30, 0.020, 0.004, 0.70, 6);
        let few = episodes(5, 0.010, 0.004, 1.0, 7);
        assert_eq!(judge(&few, &champion, &config).verdict, Verdict::Wait);
        // Enough episodes, but the same controller measured twice: no verdict yet.
        let same = episodes(30, 0.020, 0.004, 0.70, 8);
        assert_eq!(judge(&same, &champion, &config).verdict, Verdict::Wait);
    }

    #[test]
    fn a_trial_without_a_verdict_ends_at_the_maximum() {
        let config = DeploymentConfig::default();
        let champion = episodes(100, 0.020, 0.004, 0.70, 9);
        let same = episodes(100, 0.020, 0.004, 0.70, 9);
        assert_eq!(judge(&same, &champion, &config).verdict, Verdict::Retire);
    }

    #[test]
    fn equal_controllers_are_promoted_by_one_look_about_five_percent_of_the_time() {
        // The false-promotion rate of a single look at n = 30 against n = 30, over 400
        // synthetic trials of identical controllers: near 2 × 5 % at most (two tests).
        let config = DeploymentConfig::default();
        let promoted = (0..400u64)
            .filter(|&k| {
                let a = episodes(30, 0.02, 0.004, 0.8, 1000 + 2 * k);
                let b = episodes(30, 0.02, 0.004, 0.8, 1001 + 2 * k);
                judge(&a, &b, &config).verdict == Verdict::Promote
            })
            .count();
        assert!(
            (4..=40).contains(&promoted),
            "{promoted} of 400 identical trials promoted"
        );
    }

    #[test]
    fn a_first_version_without_a_baseline_is_promoted_after_the_minimum() {
        let config = DeploymentConfig::default();
        assert_eq!(
            judge_alone(&episodes(19, 0.02, 0.004, 0.5, 10), &config).verdict,
            Verdict::Wait
        );
        assert_eq!(
            judge_alone(&episodes(20, 0.02, 0.004, 0.5, 10), &config).verdict,
            Verdict::Promote
        );
    }

    #[test]
    fn the_cost_advantage_interval_covers_the_difference_and_shrinks_with_episodes() {
        let baseline_few = episodes(20, 0.020, 0.004, 0.7, 11);
        let champion_few = episodes(20, 0.015, 0.004, 0.9, 12);
        let few = cost_advantage(&champion_few, &baseline_few, 0.95).unwrap();
        let baseline_many = episodes(500, 0.020, 0.004, 0.7, 13);
        let champion_many = episodes(500, 0.015, 0.004, 0.9, 14);
        let many = cost_advantage(&champion_many, &baseline_many, 0.95).unwrap();
        assert!(many.low < 0.005 && 0.005 < many.high, "{many:?}");
        assert!(many.high - many.low < few.high - few.low);
        assert!(few.estimate > 0.0 && few.low < few.estimate && few.estimate < few.high);
    }

    #[test]
    fn the_champion_against_the_baseline_says_better_worse_or_level() {
        let baseline = episodes(200, 0.020, 0.004, 0.7, 21);
        let better = versus_baseline(&episodes(200, 0.015, 0.004, 0.9, 22), &baseline, 0.95);
        let better = better.unwrap();
        assert_eq!(better.verdict, "better");
        let success = better.success_difference.unwrap();
        assert!(success.low > 0.0 && success.estimate < 0.3, "{success:?}");
        let worse = versus_baseline(&episodes(200, 0.030, 0.004, 0.4, 23), &baseline, 0.95);
        assert_eq!(worse.unwrap().verdict, "worse");
        let level = versus_baseline(&episodes(200, 0.020, 0.004, 0.7, 24), &baseline, 0.95);
        assert_eq!(level.unwrap().verdict, "level");
        assert!(versus_baseline(&episodes(1, 0.01, 0.0, 1.0, 25), &baseline, 0.95).is_none());
    }

    #[test]
    fn measuring_from_sums_matches_measuring_the_samples() {
        let samples: Vec<Sample> = [0.3, 0.1, 0.7, 0.4]
            .iter()
            .enumerate()
            .map(|(i, &c)| Sample {
                cost_per_cycle: c,
                success: (i != 2).then_some(i % 2 == 0),
            })
            .collect();
        let direct = Measured::of(&samples);
        let sum: f64 = samples.iter().map(|s| s.cost_per_cycle).sum();
        let sq: f64 = samples.iter().map(|s| s.cost_per_cycle.powi(2)).sum();
        let from = Measured::from_sums(4, sum, sq, 3, 1);
        assert_eq!(from.episodes, direct.episodes);
        assert!((from.mean_cost_per_cycle - direct.mean_cost_per_cycle).abs() < 1e-12);
        assert!((from.cost_variance - direct.cost_variance).abs() < 1e-12);
        assert_eq!(
            (from.reported, from.succeeded),
            (direct.reported, direct.succeeded)
        );
    }
}
