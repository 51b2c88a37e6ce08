//! How two measured versions compare: intervals of the cost and success advantages, and the
//! champion against the quantised baseline (the robot's own controller through the action set).

use statrs::distribution::{ContinuousCDF, Normal, StudentsT};

use super::measured::Measured;
use qbatch_core::wire::{BaselineComparison, Interval};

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
pub fn welch_se_df(a: &Measured, b: &Measured) -> (f64, f64) {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::measured::synthetic as episodes;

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
}
