//! What the referee does next for a run: from its stored deployment and what its versions'
//! evaluation episodes measured, the trial to open or the rule's decision to apply. Pure; the
//! referee task (`tasks::referee`) reads the inputs and sends the action to the writer.

use super::rule::{Against, Verdict, give_way, judge, judge_alone};
use super::transition::Action;
use crate::domain::{Measured, Stored};
use qbatch_core::wire::Serving;

/// What a review needs besides the deployment.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Measurements {
    /// The challenger's evaluation episodes.
    pub challenger: Measured,
    /// The champion's evaluation episodes.
    pub champion: Option<Measured>,
    /// The run's baseline episodes.
    pub baseline: Measured,
    /// Whether the run has a baseline: some agent said its robot has one, or baseline
    /// episodes are stored.
    pub baseline_runs: bool,
}

/// The referee's next action for the run, if any.
///
/// With a trial open: against the champion when there is one; for a first version against
/// the baseline once it has `min_episodes` episodes, or alone when the run has no baseline
/// share or no baseline runs (promoted after `min_episodes`) or the baseline never got its
/// minimum by the time the challenger has `max_episodes`. An undecided challenger gives way
/// once a newer version is published ([`give_way`]). Without a trial: the newest version, when
/// it is newer than every version trialled so far. Nothing while pinned, or under newest
/// serving.
pub fn review(stored: &Stored, m: &Measurements) -> Option<Action> {
    let d = &stored.deployment;
    if d.config.serving == Serving::Newest || d.pinned.is_some() {
        return None;
    }
    let rule = &d.config;
    if d.challenger.is_some() {
        let baseline = d.config.baseline_share > 0.0 && m.baseline_runs;
        let decision = match m.champion {
            Some(champion) => judge(&m.challenger, &champion, Against::Champion, rule),
            None if baseline && m.baseline.episodes >= rule.min_episodes => {
                judge(&m.challenger, &m.baseline, Against::Baseline, rule)
            }
            None if baseline && m.challenger.episodes < rule.max_episodes => {
                return None;
            }
            None => judge_alone(&m.challenger, rule),
        };
        let decision = if d.newest > d.challenger {
            give_way(decision)
        } else {
            decision
        };
        return (decision.verdict != Verdict::Wait).then(|| Action::Judge(Box::new(decision)));
    }
    let newest = d.newest?;
    (newest > stored.last_trialled && Some(newest) > d.champion)
        .then_some(Action::StartTrial(newest))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::deployment::rule::Reason;
    use crate::domain::Sample;
    use crate::domain::deployment_record::synthetic;
    use qbatch_core::wire::Version;

    fn v(n: u64) -> Option<Version> {
        Some(Version::new(n))
    }

    fn episodes(n: usize, cost: f64, success: f64) -> Measured {
        let samples: Vec<Sample> = (0..n)
            .map(|i| Sample {
                cost_per_cycle: cost + 0.001 * ((i % 5) as f64 - 2.0),
                success: Some((i as f64 + 0.5) / (n as f64) < success),
            })
            .collect();
        Measured::of(&samples)
    }

    #[test]
    fn the_newest_version_goes_on_trial_when_it_is_new() {
        let m = Measurements::default();
        assert_eq!(
            review(&synthetic(None, None, v(1)), &m),
            Some(Action::StartTrial(Version::new(1)))
        );
        assert_eq!(review(&synthetic(v(3), None, v(3)), &m), None);
        let mut retired = synthetic(v(3), None, v(5));
        retired.last_trialled = Version::new(5);
        assert_eq!(review(&retired, &m), None, "5 was already trialled");
        assert_eq!(review(&synthetic(None, None, None), &m), None);
    }

    #[test]
    fn a_first_version_is_judged_against_the_baseline_once_it_has_its_minimum() {
        let s = synthetic(None, v(1), v(1));
        let thin = Measurements {
            challenger: episodes(30, 0.010, 0.9),
            champion: None,
            baseline: episodes(5, 0.020, 0.5),
            baseline_runs: true,
        };
        assert_eq!(review(&s, &thin), None, "the baseline has 5 episodes");
        let enough = Measurements {
            baseline: episodes(30, 0.020, 0.5),
            ..thin
        };
        let Some(Action::Judge(d)) = review(&s, &enough) else {
            panic!("no verdict")
        };
        assert_eq!(d.verdict, Verdict::Promote);
        assert!(d.incumbent.is_some());
    }

    #[test]
    fn a_run_without_a_baseline_promotes_its_first_version_after_the_minimum() {
        let mut s = synthetic(None, v(1), v(1));
        s.deployment.config.baseline_share = 0.0;
        let m = Measurements {
            challenger: episodes(20, 0.010, 0.9),
            ..Measurements::default()
        };
        let Some(Action::Judge(d)) = review(&s, &m) else {
            panic!("no verdict")
        };
        assert_eq!((d.verdict, d.incumbent), (Verdict::Promote, None));
    }

    #[test]
    fn an_undecided_challenger_gives_way_to_a_newer_version_unless_it_is_ahead() {
        // Equal on success, at a cost spread of 0.4: undecided after the minimum.
        let noisy = |n, mean| crate::domain::measured::synthetic(n, mean, 0.4 * mean, 1.0, 7);
        let level = Measurements {
            challenger: noisy(25, 0.0102),
            champion: Some(noisy(40, 0.010)),
            baseline: Measured::default(),
            baseline_runs: false,
        };
        // A budget at which a small gain could still be shown, so the outlook keeps it on.
        let long = |newest| {
            let mut s = synthetic(v(1), v(2), v(newest));
            s.deployment.config.max_episodes = 2000;
            s
        };
        let decide = |s: &Stored, m: &Measurements| match review(s, m) {
            Some(Action::Judge(d)) => Some((d.verdict, d.reason)),
            None => None,
            Some(other) => panic!("{other:?}"),
        };
        assert_eq!(decide(&long(2), &level), None, "none newer");
        assert_eq!(
            decide(&long(3), &level),
            Some((Verdict::Retire, Reason::Superseded))
        );
        let ahead = Measurements {
            challenger: noisy(25, 0.0090),
            ..level
        };
        assert_eq!(decide(&long(3), &ahead), None, "ahead runs on");
        let thin = Measurements {
            challenger: noisy(10, 0.0102),
            ..level
        };
        assert_eq!(decide(&long(3), &thin), None, "below the minimum");
    }

    #[test]
    fn without_a_baseline_a_first_version_is_judged_alone_whatever_the_share() {
        let s = synthetic(None, v(1), v(1));
        assert!(s.deployment.config.baseline_share > 0.0);
        let few = Measurements {
            challenger: episodes(19, 0.010, 0.9),
            ..Measurements::default()
        };
        assert_eq!(review(&s, &few), None, "19 of the 20 episodes");
        let enough = Measurements {
            challenger: episodes(20, 0.010, 0.9),
            ..few
        };
        let Some(Action::Judge(d)) = review(&s, &enough) else {
            panic!("no verdict")
        };
        assert_eq!((d.verdict, d.incumbent), (Verdict::Promote, None));
        // Where a baseline runs, the same version waits for its episodes.
        let waiting = Measurements {
            baseline_runs: true,
            ..enough
        };
        assert_eq!(review(&s, &waiting), None, "no baseline episodes yet");
    }

    #[test]
    fn a_worse_challenger_is_retired_and_a_pin_pauses_the_referee() {
        let s = synthetic(v(1), v(2), v(2));
        let m = Measurements {
            challenger: episodes(25, 0.030, 0.3),
            champion: Some(episodes(40, 0.010, 0.95)),
            baseline: Measured::default(),
            baseline_runs: false,
        };
        let Some(Action::Judge(d)) = review(&s, &m) else {
            panic!("no verdict")
        };
        assert_eq!(d.verdict, Verdict::Retire);
        let mut pinned = s;
        pinned.deployment.pinned = v(1);
        assert_eq!(review(&pinned, &m), None);
    }
}
