//! The promotion rule: from two sets of evaluation episodes, whether a challenger version is
//! better than the incumbent (the champion, or the baseline controller for a run's first
//! version), worse, close enough, or not yet distinguishable, with error rates that hold over
//! the whole trial however often the rule looks (`docs/deployment.md`, "The promotion rule").
//!
//! Two confidence sequences of a difference, challenger minus incumbent ([`super::sequences`]),
//! each at `alpha / 2` with `alpha = 1 − confidence`: of the mean cost per cycle and of the
//! success rate, each with its mixing scale tuned to be narrowest at the trial's budget
//! (`max_episodes`). By Bonferroni both hold at every look at once with probability at least
//! `1 − alpha` (asymptotically), and every claim below is read off them, with the cost margin
//! `m = COST_MARGIN × incumbent's mean cost per cycle`:
//!
//! | claim | cost per cycle (lower is better) | success (higher is better) |
//! |---|---|---|
//! | worse | low > 0 | high < 0 |
//! | better | high < 0 | low > 0 |
//! | not worse than the margin | high ≤ m | low ≥ −[`SUCCESS_MARGIN`] |
//! | no gain beyond the margin | low ≥ −m | high ≤ [`SUCCESS_MARGIN`] |
//!
//! The verdict, in order: below the minimum counts, wait; from `retire_episodes` challenger
//! episodes, **retire** when worse on either measure, and **retire** when no promotion is
//! within reach by `max_episodes` ([`super::outlook`]); wait below `min_episodes`; **promote**
//! when better on either; against the champion, **promote** (a newer version takes over) when
//! not worse than the margin on both; against the baseline, **retire** (futility) when there is
//! no gain beyond the margin on both; **retire** at `max_episodes`; else wait.

use serde::{Deserialize, Serialize};

use super::outlook::at_the_end;
use super::sequences::{Bounds, cost_sequence, success_sequence};
use crate::domain::Measured;
use qbatch_core::wire::DeploymentConfig;

/// The indifference margin of the cost per cycle, as a share of the incumbent's mean.
pub const COST_MARGIN: f64 = 0.05;

/// The indifference margin of the success rate, in probability.
pub const SUCCESS_MARGIN: f64 = 0.05;

/// The rule's verdict on a trial.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Verdict {
    /// The challenger takes over.
    Promote,
    /// The challenger is worse, shows no gain worth its trial, or ran out of episodes.
    Retire,
    /// Not enough evidence either way yet.
    Wait,
}

/// What the challenger is measured against, which sets what ends a trial of an equal one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Against {
    /// The deployed champion: a newer version not worse than the margins takes over.
    Champion,
    /// The baseline controller: a first version must be better, and is retired once it shows
    /// no gain beyond the margins.
    Baseline,
}

/// Why the verdict is what it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reason {
    /// A side has fewer episodes than the rule needs to decide.
    TooFew,
    /// The sequences allow both a gain and a loss beyond what the rule acts on.
    Undecided,
    /// Worse on cost per cycle or success.
    Worse,
    /// Better on cost per cycle or success, worse on neither.
    Better,
    /// Not worse than the margins on both, against the champion.
    NotWorse,
    /// No gain beyond the margins on both, against the baseline.
    NoGain,
    /// No promotion within reach by `max_episodes`, even in the favourable outlook of
    /// [`super::outlook`].
    OutOfReach,
    /// `max_episodes` without another verdict.
    OutOfEpisodes,
    /// A first version with nothing to compare it with, after `min_episodes`.
    Alone,
    /// Undecided after `min_episodes`, not ahead of the incumbent on its estimates, while a
    /// newer version waits ([`give_way`]).
    Superseded,
}

/// The verdict and the figures that decided it (stored with promotion and retirement events).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Decision {
    /// What to do.
    pub verdict: Verdict,
    /// Why.
    pub reason: Reason,
    /// The challenger's evaluation episodes.
    pub challenger: Measured,
    /// The incumbent's (champion's or baseline's) episodes; `None` for a first version of a
    /// run without a baseline.
    pub incumbent: Option<Measured>,
    /// The confidence sequence of the challenger's mean cost per cycle minus the incumbent's
    /// (from 2 episodes a side).
    pub cost: Option<Bounds>,
    /// The confidence sequence of the challenger's success rate minus the incumbent's (with
    /// reports on both sides).
    pub success: Option<Bounds>,
    /// The confidence that both sequences hold over the whole trial.
    pub confidence: f64,
}

/// What the sequences show, claim by claim (see the module's table).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Claims {
    worse: bool,
    better: bool,
    not_worse: bool,
    no_gain: bool,
}

/// Judges a trial of `challenger` against `incumbent`.
pub fn judge(
    challenger: &Measured,
    incumbent: &Measured,
    against: Against,
    config: &DeploymentConfig,
) -> Decision {
    let alpha = (1.0 - config.confidence) / 2.0;
    let budget = config.max_episodes;
    let (cost, success) = sequences(challenger, incumbent, alpha, budget);
    let (verdict, reason) = match cost {
        Some(cost)
            if incumbent.episodes >= config.min_episodes
                && challenger.episodes >= config.retire_episodes =>
        {
            let margin = cost_margin(incumbent);
            let now = claims(cost, success, margin);
            let promotes = |c: &Claims| c.better || (against == Against::Champion && c.not_worse);
            let within_reach = promotes(&now)
                || at_the_end(challenger, incumbent, config.max_episodes).is_some_and(|(c, i)| {
                    match sequences(&c, &i, alpha, budget) {
                        (Some(cost), success) => promotes(&claims(cost, success, margin)),
                        (None, _) => true,
                    }
                });
            verdict(&now, within_reach, challenger.episodes, against, config)
        }
        _ => (Verdict::Wait, Reason::TooFew),
    };
    Decision {
        verdict,
        reason,
        challenger: *challenger,
        incumbent: Some(*incumbent),
        cost,
        success,
        confidence: config.confidence,
    }
}

/// Judges a run's first version when there is nothing to compare it with: promoted once it
/// has `min_episodes` evaluation episodes.
pub fn judge_alone(challenger: &Measured, config: &DeploymentConfig) -> Decision {
    let (verdict, reason) = if challenger.episodes >= config.min_episodes {
        (Verdict::Promote, Reason::Alone)
    } else {
        (Verdict::Wait, Reason::TooFew)
    };
    Decision {
        verdict,
        reason,
        challenger: *challenger,
        incumbent: None,
        cost: None,
        success: None,
        confidence: config.confidence,
    }
}

/// Ends an undecided trial in favour of a newer version: a challenger with `min_episodes`
/// and no verdict is retired unless its estimates are ahead of the incumbent's (cheaper per
/// cycle, and at least as successful where both report). It only ever retires, so it adds no
/// wrong promotion; it spends the trial's remaining episodes on the newer version instead of a
/// challenger that is, as far as can be seen, no better.
pub fn give_way(decision: Decision) -> Decision {
    let ahead = decision.incumbent.is_some_and(|i| {
        let c = &decision.challenger;
        let cheaper = c.mean_cost_per_cycle < i.mean_cost_per_cycle;
        let as_successful = match (c.success_rate(), i.success_rate()) {
            (Some(c), Some(i)) => c >= i,
            _ => true,
        };
        cheaper && as_successful
    });
    if decision.reason == Reason::Undecided && !ahead {
        Decision {
            verdict: Verdict::Retire,
            reason: Reason::Superseded,
            ..decision
        }
    } else {
        decision
    }
}

/// The cost margin in cost per cycle: [`COST_MARGIN`] of the incumbent's mean.
fn cost_margin(incumbent: &Measured) -> f64 {
    COST_MARGIN * incumbent.mean_cost_per_cycle.abs()
}

/// The two sequences at `alpha` each, their mixing scales tuned to the trial's budget
/// ([`tuned_scale`]).
fn sequences(
    c: &Measured,
    i: &Measured,
    alpha: f64,
    budget: u64,
) -> (Option<Bounds>, Option<Bounds>) {
    let n = budget.max(c.episodes) as f64;
    let cost_at_budget = c.cost_variance / n + i.cost_variance / i.episodes.max(1) as f64;
    let spread = |m: &Measured| {
        let p = (m.succeeded as f64 + 1.0) / (m.reported as f64 + 2.0);
        p * (1.0 - p)
    };
    let success_at_budget = spread(c) / n + spread(i) / i.reported.max(1) as f64;
    (
        // A zero spread leaves no scale to mix over: a tiny one keeps the boundary finite.
        cost_sequence(c, i, alpha, tuned_scale(cost_at_budget, alpha).max(1e-12)),
        success_sequence(
            c,
            i,
            alpha,
            tuned_scale(success_at_budget, alpha).max(1e-12),
        ),
    )
}

/// The mixing scale `τ` at which the normal-mixture boundary is narrowest when the estimate's
/// variance is `variance`: the radius² is `V (1 + 1/x) (L + ln(1 + x))` with `x = τ²/V` and
/// `L = 2 ln(1/α)`, smallest where `x = L + ln(1 + x)` (three fixed-point steps, from `L`).
/// Tuned to the variance the difference would have at the trial's budget, the sequences are
/// narrowest where the trial must decide.
fn tuned_scale(variance: f64, alpha: f64) -> f64 {
    let l = 2.0 * (1.0 / alpha).ln();
    let x = (0..3).fold(l, |x, _| l + (1.0 + x).ln());
    (x * variance.max(0.0)).sqrt()
}

/// The claims the sequences support, with the cost margin `margin` in cost per cycle; without
/// success reports on a side, only cost decides.
fn claims(cost: Bounds, success: Option<Bounds>, margin: f64) -> Claims {
    let by_cost = Claims {
        worse: cost.low > 0.0,
        better: cost.high < 0.0,
        not_worse: cost.high <= margin,
        no_gain: cost.low >= -margin,
    };
    let Some(success) = success else {
        return by_cost;
    };
    Claims {
        worse: by_cost.worse || success.high < 0.0,
        better: by_cost.better || success.low > 0.0,
        not_worse: by_cost.not_worse && success.low >= -SUCCESS_MARGIN,
        no_gain: by_cost.no_gain && success.high <= SUCCESS_MARGIN,
    }
}

/// The verdict from the claims, once both sides have their minimum for a retirement.
fn verdict(
    claims: &Claims,
    within_reach: bool,
    episodes: u64,
    against: Against,
    config: &DeploymentConfig,
) -> (Verdict, Reason) {
    if claims.worse {
        (Verdict::Retire, Reason::Worse)
    } else if !within_reach && episodes < config.max_episodes {
        (Verdict::Retire, Reason::OutOfReach)
    } else if episodes < config.min_episodes {
        (Verdict::Wait, Reason::TooFew)
    } else if claims.better {
        (Verdict::Promote, Reason::Better)
    } else if against == Against::Champion && claims.not_worse {
        (Verdict::Promote, Reason::NotWorse)
    } else if against == Against::Baseline && claims.no_gain {
        (Verdict::Retire, Reason::NoGain)
    } else if episodes >= config.max_episodes {
        (Verdict::Retire, Reason::OutOfEpisodes)
    } else {
        (Verdict::Wait, Reason::Undecided)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::measured::synthetic as episodes;

    fn bounds(low: f64, high: f64) -> Bounds {
        Bounds { low, high }
    }

    #[test]
    fn the_claims_read_the_sequences_as_the_table_says() {
        // Cost margin 0.001 (5 % of an incumbent at 0.02); success margin 5 points.
        let cost = |low, high| claims(bounds(low, high), None, 0.001);
        assert!(cost(0.0001, 0.003).worse && !cost(0.0, 0.003).worse);
        assert!(cost(-0.003, -0.0001).better && !cost(-0.003, 0.0).better);
        assert!(cost(-0.002, 0.001).not_worse && !cost(-0.002, 0.0011).not_worse);
        assert!(cost(-0.001, 0.002).no_gain && !cost(-0.0011, 0.002).no_gain);
        // Success: both measures must agree on the margins.
        let both =
            |c: (f64, f64), s: (f64, f64)| claims(bounds(c.0, c.1), Some(bounds(s.0, s.1)), 0.001);
        let (close, even) = ((-0.0005, 0.0005), (-0.0005, 0.0005));
        assert!(both(close, (-0.2, -0.01)).worse && !both(close, (-0.2, 0.0)).worse);
        assert!(both(even, (0.01, 0.2)).better && !both(even, (0.0, 0.2)).better);
        assert!(both(close, (-0.05, 0.1)).not_worse && !both(close, (-0.06, 0.1)).not_worse);
        assert!(
            !both((-0.0005, 0.002), (-0.01, 0.01)).not_worse,
            "the cost is not within the margin"
        );
        assert!(both(even, (-0.1, 0.05)).no_gain && !both(even, (-0.1, 0.06)).no_gain);
        assert!(
            !both((-0.002, 0.0005), (-0.01, 0.01)).no_gain,
            "the cost may be lower by more than the margin"
        );
    }

    #[test]
    fn the_verdict_follows_the_claims_in_order() {
        let config = DeploymentConfig::default();
        let claims = |worse, better, not_worse, no_gain| Claims {
            worse,
            better,
            not_worse,
            no_gain,
        };
        let v = |c: Claims, n, against, reach| verdict(&c, reach, n, against, &config).1;
        use Against::{Baseline, Champion};
        assert_eq!(
            v(claims(true, true, true, true), 6, Champion, true),
            Reason::Worse
        );
        assert_eq!(
            v(claims(false, true, true, true), 19, Champion, true),
            Reason::TooFew
        );
        assert_eq!(
            v(claims(false, true, true, true), 20, Baseline, true),
            Reason::Better
        );
        assert_eq!(
            v(claims(false, false, true, true), 20, Champion, true),
            Reason::NotWorse
        );
        assert_eq!(
            v(claims(false, false, true, false), 20, Baseline, true),
            Reason::Undecided
        );
        assert_eq!(
            v(claims(false, false, true, true), 20, Baseline, true),
            Reason::NoGain
        );
        assert_eq!(
            v(claims(false, false, false, true), 20, Champion, true),
            Reason::Undecided
        );
        assert_eq!(
            v(claims(false, true, true, true), 6, Champion, false),
            Reason::OutOfReach
        );
        assert_eq!(
            v(claims(false, false, false, false), 100, Champion, true),
            Reason::OutOfEpisodes
        );
    }

    #[test]
    fn a_clearly_better_challenger_is_promoted_with_the_sequence_below_zero() {
        let config = DeploymentConfig::default();
        let baseline = episodes(30, 0.020, 0.004, 0.70, 1);
        let challenger = episodes(30, 0.010, 0.004, 0.95, 2);
        let d = judge(&challenger, &baseline, Against::Baseline, &config);
        assert_eq!(
            (d.verdict, d.reason),
            (Verdict::Promote, Reason::Better),
            "{d:?}"
        );
        assert!(d.cost.unwrap().high < 0.0 && d.confidence == 0.95, "{d:?}");
    }

    #[test]
    fn a_clearly_worse_challenger_is_retired_early_but_promotion_waits_for_the_minimum() {
        let config = DeploymentConfig::default();
        let champion = episodes(60, 0.010, 0.002, 0.95, 31);
        let bad = episodes(6, 0.030, 0.002, 0.2, 32);
        let d = judge(&bad, &champion, Against::Champion, &config);
        assert_eq!(
            (d.verdict, d.reason),
            (Verdict::Retire, Reason::Worse),
            "{d:?}"
        );
        let five = episodes(5, 0.030, 0.002, 0.2, 33);
        assert_eq!(
            judge(&five, &champion, Against::Champion, &config).reason,
            Reason::TooFew,
            "below retire_episodes"
        );
        let good = episodes(6, 0.005, 0.002, 1.0, 34);
        assert_eq!(
            judge(&good, &champion, Against::Champion, &config).reason,
            Reason::TooFew,
            "a promotion needs min_episodes"
        );
    }

    #[test]
    fn an_equal_version_takes_over_from_the_champion_but_not_from_the_baseline() {
        // A cost spread of 5 % of the mean: 60 episodes pin the difference within 5 %.
        let config = DeploymentConfig::default();
        let unreported = |m: Measured| Measured {
            reported: 0,
            succeeded: 0,
            ..m
        };
        let incumbent = unreported(episodes(100, 0.020, 0.001, 0.9, 41));
        let equal = unreported(episodes(60, 0.020, 0.001, 0.9, 42));
        let d = judge(&equal, &incumbent, Against::Champion, &config);
        assert_eq!(
            (d.verdict, d.reason),
            (Verdict::Promote, Reason::NotWorse),
            "{d:?}"
        );
        // Against the baseline it must be better, which is out of reach by max_episodes.
        let d = judge(&equal, &incumbent, Against::Baseline, &config);
        assert_eq!(
            (d.verdict, d.reason),
            (Verdict::Retire, Reason::OutOfReach),
            "{d:?}"
        );
        // With successes reported, 60 episodes cannot rule out a loss of 5 points.
        let reported = episodes(60, 0.020, 0.001, 0.9, 42);
        let champion = episodes(100, 0.020, 0.001, 0.9, 41);
        let d = judge(&reported, &champion, Against::Champion, &config);
        assert_ne!(d.verdict, Verdict::Promote, "{d:?}");
    }

    #[test]
    fn an_undecided_trial_waits_while_a_promotion_is_within_reach_and_ends_at_the_maximum() {
        let config = DeploymentConfig::default();
        let unreported = |m: Measured| Measured {
            reported: 0,
            succeeded: 0,
            ..m
        };
        // 10 % cheaper than the baseline after 30 episodes: not yet shown, but within reach by
        // 100.
        let champion = unreported(episodes(40, 0.020, 0.004, 0.85, 6));
        let cheaper = unreported(episodes(30, 0.018, 0.004, 0.85, 7));
        let d = judge(&cheaper, &champion, Against::Baseline, &config);
        assert_eq!(
            (d.verdict, d.reason),
            (Verdict::Wait, Reason::Undecided),
            "{d:?}"
        );
        // The same controller at CV 0.4 after 30 episodes: no promotion within reach.
        let same = episodes(30, 0.020, 0.008, 0.85, 7);
        let d = judge(
            &same,
            &episodes(40, 0.020, 0.008, 0.85, 6),
            Against::Champion,
            &config,
        );
        assert_eq!(
            (d.verdict, d.reason),
            (Verdict::Retire, Reason::OutOfReach),
            "{d:?}"
        );
        let long = episodes(100, 0.020, 0.008, 0.85, 8);
        let d = judge(&long, &champion, Against::Champion, &config);
        assert_eq!(
            (d.verdict, d.reason),
            (Verdict::Retire, Reason::OutOfEpisodes),
            "{d:?}"
        );
    }

    #[test]
    fn a_first_version_without_a_baseline_is_promoted_after_the_minimum() {
        let config = DeploymentConfig::default();
        assert_eq!(
            judge_alone(&episodes(19, 0.02, 0.004, 0.5, 10), &config).verdict,
            Verdict::Wait
        );
        let d = judge_alone(&episodes(20, 0.02, 0.004, 0.5, 10), &config);
        assert_eq!((d.verdict, d.reason), (Verdict::Promote, Reason::Alone));
    }
}
