//! The calibration runs behind `docs/simulator.md`, as the `calibrate` command: the hand-coded
//! baselines' tuning sweeps (on seeds 1000 and up), the report of the chosen setting (on seeds 0
//! and up, the ones the task tests use) and the checks of what each task's action set can
//! reach. Each prints its figures, one line per setting; `--starts` runs fewer starts per
//! setting (the figures then differ from the documented ones).

use std::f32::consts::PI;
use std::io::{self, Write};
use std::ops::Range;

use clap::ValueEnum;

use crate::evaluation::start_seeds;
use qbatch_sim::controllers::{Dribbler, Receiver, RotationPd};
use qbatch_sim::physics::BallParams;
use qbatch_sim::tasks::Task;
use qbatch_sim::tasks::dribble::Dribble;
use qbatch_sim::tasks::pass::Pass;
use qbatch_sim::tasks::rotate::Rotate;
use qbatch_sim::tasks::runner::{EpisodeRun, Summary, hand_coded, summarise, with_rule};

/// One calibration run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Calibration {
    /// The rotation PD's gains (kp, kd) on seeds 1000..1100.
    RotationPd,
    /// The dribbler's acceleration margin, turn speed and ω step on the 180° turn.
    Dribbler,
    /// The pass receiver's back-off lead and lateral gain.
    Receiver,
    /// The chosen baselines on seeds 0 and up.
    Report,
    /// A scripted 180° turn over the dribble task's own six actions.
    DribbleReach,
    /// Staged open-loop plans over the pass task's actions, per start.
    PassReach,
    /// A scripted receiver over the pass task's actions, deciding from the observation.
    PassScripted,
}

/// Runs one calibration, writing its figures to `out`; `starts` caps the starts per setting
/// (`None`: the documented counts).
pub fn run(which: Calibration, starts: Option<u64>, out: &mut dyn Write) -> io::Result<()> {
    let count = |n: u64| starts.map_or(n, |s| s.min(n));
    let seeds = |first: u64, n: u64| first..first + count(n);
    let evaluation = start_seeds(7, count(200) as usize);
    match which {
        Calibration::RotationPd => rotation_pd(seeds(1000, 100), out),
        Calibration::Dribbler => dribbler(seeds(1000, 300), out),
        Calibration::Receiver => receiver(seeds(1000, 300), out),
        Calibration::Report => report(&seeds, out),
        Calibration::DribbleReach => dribble_reach(seeds(1000, 300), out),
        Calibration::PassReach => pass_reach(&evaluation, out),
        Calibration::PassScripted => {
            pass_scripted(&seeds(1000, 300).collect::<Vec<_>>(), &evaluation, out)
        }
    }
}

fn runs(task: &mut dyn Task, seeds: Range<u64>) -> (Vec<EpisodeRun>, Summary) {
    let runs: Vec<_> = seeds.map(|s| hand_coded(task, s, false)).collect();
    let summary = summarise(&runs);
    (runs, summary)
}

fn cost_per_episode(runs: &[EpisodeRun]) -> f64 {
    runs.iter().map(EpisodeRun::total_cost).sum::<f64>() / runs.len() as f64
}

fn rotation_pd(seeds: Range<u64>, out: &mut dyn Write) -> io::Result<()> {
    for kp in [4.0f32, 5.0, 6.0, 7.0, 8.0, 10.0] {
        for kd in [0.0f32, 0.1, 0.2, 0.3, 0.5, 0.7] {
            let mut task = Rotate::new();
            task.set_pd(RotationPd {
                kp,
                kd,
                max_omega: PI,
            });
            let (_, s) = runs(&mut task, seeds.clone());
            writeln!(
                out,
                "rotate kp {kp} kd {kd}: success {:.2} cost/cycle {:.5} settle {:.1}",
                s.success_rate,
                s.mean_cost_per_cycle,
                s.value("settle_cycles").unwrap_or(f64::NAN)
            )?;
        }
    }
    Ok(())
}

fn dribbler(seeds: Range<u64>, out: &mut dyn Write) -> io::Result<()> {
    for margin in [0.6f32, 0.65, 0.7, 0.75, 0.8] {
        for turn_speed in [0.6f32, 1.0] {
            for omega_step in [0.2f32, 0.3, 0.4] {
                let mut task = Dribble::fixed_turn(PI);
                let nominal = BallParams::default();
                task.set_controller(Dribbler {
                    lateral_budget: nominal.lateral_accel_max * margin,
                    pull_budget: nominal.pull_accel_max * margin,
                    turn_speed,
                    omega_step,
                    ..Dribbler::default()
                });
                let (r, s) = runs(&mut task, seeds.clone());
                writeln!(
                    out,
                    "dribble margin {margin} turn_speed {turn_speed} omega_step {omega_step}: lost {:.3} turn_cycles {:.1} cost/episode {:.3}",
                    s.value("ball_lost").unwrap_or(f64::NAN),
                    s.value("turn_cycles").unwrap_or(f64::NAN),
                    cost_per_episode(&r)
                )?;
            }
        }
    }
    Ok(())
}

fn receiver(seeds: Range<u64>, out: &mut dyn Write) -> io::Result<()> {
    for lead in [0.3f32, 0.4, 0.5, 0.6] {
        for kp in [1.5f32, 2.0, 3.0, 4.0] {
            let mut task = Pass::new();
            task.set_receiver(Receiver {
                back_off_lead_s: lead,
                kp_lateral: kp,
                ..Receiver::default()
            });
            let (r, s) = runs(&mut task, seeds.clone());
            let truncated = r.iter().filter(|e| !e.terminal).count() as f64 / r.len() as f64;
            writeln!(
                out,
                "pass lead {lead} kp {kp}: received {:.3} lost {:.3} truncated {truncated:.3} displacement {:.2} cost/cycle {:.4}",
                s.success_rate,
                s.value("lost").unwrap_or(f64::NAN),
                s.value("displacement_m").unwrap_or(f64::NAN),
                s.mean_cost_per_cycle
            )?;
        }
    }
    Ok(())
}

fn report(seeds: &dyn Fn(u64, u64) -> Range<u64>, out: &mut dyn Write) -> io::Result<()> {
    let settings: [(&str, Box<dyn Task>, u64); 6] = [
        ("rotate PD", Box::new(Rotate::new()), 100),
        ("dribble 180°", Box::new(Dribble::fixed_turn(PI)), 300),
        ("dribble random", Box::new(Dribble::new()), 300),
        ("pass", Box::new(Pass::new()), 300),
        ("pass", Box::new(Pass::new()), 1000),
        ("dribble 180°", Box::new(Dribble::fixed_turn(PI)), 1000),
    ];
    for (name, mut task, count) in settings {
        let range = seeds(0, count);
        let (_, s) = runs(task.as_mut(), range.clone());
        writeln!(out, "{name}, seeds {range:?}: {s:?}")?;
    }
    Ok(())
}

/// How fast a 180° turn can be with the dribble task's own action set: a scripted policy over
/// the six actions (not a baseline; a check that the goal "0.85 × the hand-coded cycles" is
/// within the action set's reach on this simulator).
fn dribble_reach(seeds: Range<u64>, out: &mut dyn Write) -> io::Result<()> {
    for (slow, orbit_until) in [
        (1.6f32, 0.6f32),
        (1.8, 0.6),
        (2.0, 0.6),
        (1.8, 0.3),
        (1.8, 1.0),
    ] {
        let mut task = Dribble::fixed_turn(PI);
        let runs: Vec<_> = seeds
            .clone()
            .map(|seed| {
                with_rule(&mut task, seed, |t| {
                    let obs = t.observation();
                    let (e, vy) = (obs[0], obs[2]);
                    // Straight once on heading; ⟨0, 2, 2⟩ near the end of the turn or while fast;
                    // then swing around the ball with ⟨1, 1, 3⟩.
                    let action = if e < 0.15 {
                        0
                    } else if e < orbit_until || vy > slow {
                        1
                    } else {
                        4
                    };
                    t.action_control(action)
                })
            })
            .collect();
        let s = summarise(&runs);
        writeln!(
            out,
            "scripted slow {slow} orbit_until {orbit_until}: lost {:.3} turn_cycles {:.1}",
            s.value("ball_lost").unwrap_or(f64::NAN),
            s.value("turn_cycles").unwrap_or(f64::NAN)
        )?;
    }
    Ok(())
}

/// Whether the pass task's own action set can receive each pass at all: for every start, the
/// staged plans below (open-loop in the action indices, which the task applies in the ball
/// frame, so a plan still follows the ball), each run on a clone of the started task, so every
/// plan meets the same ball and the same noise. Reports the share of starts some plan
/// receives (an upper bound for a receiver that knew the start's future, within these plans),
/// the best single plan for all starts, and the hand-coded receiver on the same starts.
fn pass_reach(seeds: &[u64], out: &mut dyn Write) -> io::Result<()> {
    // Actions: 0 ⟨0, 0⟩, 1 ⟨0, 1⟩, 2 ⟨1, 0⟩, 3 ⟨1, 1⟩, 4 ⟨0, 0.5⟩, 5 ⟨1, 0.5⟩.
    /// Onto the path with `lateral` for `d1` decisions of 4 cycles, wait until decision `d2`,
    /// then back off with `back` to the end (also while holding the ball).
    #[derive(Clone, Copy, Debug)]
    struct Plan {
        lateral: usize,
        d1: usize,
        d2: usize,
        back: usize,
    }
    fn receives(start: &Pass, plan: &Plan) -> bool {
        let mut t = start.clone();
        for k in 0..t.spec().max_steps as usize {
            let action = match k / 4 {
                j if j < plan.d1 => plan.lateral,
                j if j < plan.d2 => 0,
                _ => plan.back,
            };
            let control = t.action_control(action);
            if t.step(control).terminal {
                break;
            }
        }
        t.measures().success
    }
    let mut plans = Vec::new();
    for lateral in [1, 4] {
        for d1 in 0..=25 {
            for d2 in d1..=25 {
                for back in [2, 5, 3] {
                    plans.push(Plan {
                        lateral,
                        d1,
                        d2,
                        back,
                    });
                }
            }
        }
    }
    let mut per_plan = vec![0usize; plans.len()];
    let (mut hand, mut any, mut rescued) = (0, 0, 0);
    for &seed in seeds {
        let mut start = Pass::new();
        let hand_coded_receives = hand_coded(&mut start, seed, false).measures.success;
        start.reset(seed);
        let mut some = false;
        for (p, plan) in plans.iter().enumerate() {
            if receives(&start, plan) {
                per_plan[p] += 1;
                some = true;
            }
        }
        hand += usize::from(hand_coded_receives);
        any += usize::from(some);
        rescued += usize::from(some && !hand_coded_receives);
    }
    let (best, count) = per_plan
        .iter()
        .enumerate()
        .max_by_key(|&(_, c)| *c)
        .expect("plans");
    let pct = |k: usize| 100.0 * k as f64 / seeds.len() as f64;
    writeln!(
        out,
        "pass, {} starts of seed 7: hand-coded receives {:.1} %; some staged plan receives {:.1} % \
         ({rescued} of the starts the hand-coded receiver misses); the best single plan {:?} {:.1} %",
        seeds.len(),
        pct(hand),
        pct(any),
        plans[best],
        pct(*count)
    )?;
    Ok(())
}

/// A scripted receiver over the pass task's six actions that decides from the learner's own
/// observation ⟨‖v_ball‖, px, |py|, vx, vy toward the path, cycles engaged⟩: toward the path
/// at 1 or 0.5 m/s while further than `fast` or `slow` from it, backing off once the contact
/// is `lead` seconds away, `held` while engaged. Not a baseline: a check of how well a policy
/// in the learner's hypothesis space can receive. Swept on seeds 1000 and up, the best
/// settings then run on the 200 evaluation starts of seed 7.
fn pass_scripted(sweep: &[u64], eval: &[u64], out: &mut dyn Write) -> io::Result<()> {
    #[derive(Clone, Copy, Debug)]
    struct Script {
        lead: f32,
        fast: f32,
        slow: f32,
        held: usize,
    }
    fn action(s: &Script, obs: &[f32]) -> usize {
        let (speed, px, py, vx, eng) = (obs[0], obs[1], obs[2], obs[3], obs[5]);
        if eng > 0.0 {
            return s.held;
        }
        let time_to_contact = (px - 0.36).max(0.0) / (speed - vx).max(1e-3);
        let back = px > 0.0 && time_to_contact <= s.lead;
        let lateral = if py > s.fast {
            2
        } else if py > s.slow {
            1
        } else {
            0
        };
        // ⟨0, 0⟩ ⟨0, 0.5⟩ ⟨0, 1⟩ and ⟨1, 0⟩ ⟨1, 0.5⟩ ⟨1, 1⟩ as indices.
        [[0, 4, 1], [2, 5, 3]][usize::from(back)][lateral]
    }
    fn received(s: &Script, seeds: &[u64]) -> f64 {
        let mut task = Pass::new();
        let hits = seeds
            .iter()
            .filter(|&&seed| {
                with_rule(&mut task, seed, |t| {
                    let a = action(s, &t.observation());
                    t.action_control(a)
                })
                .measures
                .success
            })
            .count();
        hits as f64 / seeds.len() as f64
    }
    let mut results = Vec::new();
    for lead in [0.4f32, 0.6, 0.8, 1.0, 1.5, 2.0, 3.0, f32::INFINITY] {
        for fast in [0.1f32, 0.2, 0.3] {
            for slow in [0.01f32, 0.02, 0.04] {
                for held in [0, 2, 5] {
                    let s = Script {
                        lead,
                        fast,
                        slow,
                        held,
                    };
                    results.push((received(&s, sweep), s));
                }
            }
        }
    }
    results.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut hand = Pass::new();
    let hand_rate = eval
        .iter()
        .filter(|&&seed| hand_coded(&mut hand, seed, false).measures.success)
        .count() as f64
        / eval.len() as f64;
    writeln!(
        out,
        "hand-coded on the {} starts of seed 7: {:.1} %",
        eval.len(),
        100.0 * hand_rate
    )?;
    for (rate, s) in results.iter().take(5) {
        writeln!(
            out,
            "scripted {s:?}: {:.1} % of seeds {}..{}, {:.1} % of the {} starts of seed 7",
            100.0 * rate,
            sweep.first().copied().unwrap_or_default(),
            sweep.last().map_or(0, |l| l + 1),
            100.0 * received(s, eval),
            eval.len()
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lines(which: Calibration, starts: u64) -> Vec<String> {
        let mut out = Vec::new();
        run(which, Some(starts), &mut out).unwrap();
        String::from_utf8(out)
            .unwrap()
            .lines()
            .map(str::to_owned)
            .collect()
    }

    /// The number after `label` in a line, e.g. `success 0.50`.
    fn figure(line: &str, label: &str) -> f64 {
        let rest = &line[line
            .find(label)
            .unwrap_or_else(|| panic!("{label} in {line}"))
            + label.len()..];
        rest.split_whitespace()
            .next()
            .unwrap()
            .trim_end_matches([',', '%'])
            .parse()
            .unwrap()
    }

    #[test]
    fn each_sweep_prints_one_line_per_setting_with_its_figures() {
        let rotate = lines(Calibration::RotationPd, 2);
        assert_eq!(rotate.len(), 6 * 6);
        for line in &rotate {
            assert!(line.starts_with("rotate kp "), "{line}");
            assert!((0.0..=1.0).contains(&figure(line, "success ")), "{line}");
            assert!(figure(line, "cost/cycle ") >= 0.0, "{line}");
        }
        let dribble = lines(Calibration::Dribbler, 1);
        assert_eq!(dribble.len(), 5 * 2 * 3);
        assert!(
            dribble
                .iter()
                .all(|l| (0.0..=1.0).contains(&figure(l, "lost ")))
        );
        let pass = lines(Calibration::Receiver, 1);
        assert_eq!(pass.len(), 4 * 4);
        assert!(
            pass.iter()
                .all(|l| (0.0..=1.0).contains(&figure(l, "received ")))
        );
        let reach = lines(Calibration::DribbleReach, 1);
        assert_eq!(reach.len(), 5);
        assert!(reach.iter().all(|l| l.starts_with("scripted slow ")));
    }

    #[test]
    fn the_report_and_the_reach_checks_name_the_starts_they_ran() {
        let report = lines(Calibration::Report, 3);
        assert_eq!(report.len(), 6);
        assert!(
            report[0].starts_with("rotate PD, seeds 0..3: Summary { episodes: 3,"),
            "{}",
            report[0]
        );
        let reach = lines(Calibration::PassReach, 2);
        assert_eq!(reach.len(), 1);
        assert!(
            reach[0].starts_with("pass, 2 starts of seed 7: hand-coded receives "),
            "{}",
            reach[0]
        );
        assert!((0.0..=100.0).contains(&figure(&reach[0], "some staged plan receives ")));
        let scripted = lines(Calibration::PassScripted, 1);
        assert_eq!(scripted.len(), 1 + 5);
        assert!(
            scripted[0].starts_with("hand-coded on the 1 starts of seed 7: "),
            "{}",
            scripted[0]
        );
        assert!(
            scripted[1..]
                .iter()
                .all(|l| l.contains("% of seeds 1000..1001, ")),
            "{scripted:?}"
        );
    }
}
