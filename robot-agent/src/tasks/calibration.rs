//! The calibration runs behind `docs/simulator.md`: the hand-coded baselines' tuning sweeps
//! (on seeds 1000 and up) and the report of the chosen setting (on seeds 0 and up, the ones the
//! calibration tests use). Ignored by default; run with
//! `cargo test -p robot-agent --release --lib calibration -- --ignored --nocapture`.

use std::f32::consts::PI;

use super::Task;
use super::dribble::Dribble;
use super::pass::Pass;
use super::rotate::Rotate;
use super::runner::{EpisodeRun, Summary, hand_coded, summarise};
use crate::controllers::{Dribbler, Receiver, RotationPd};
use crate::sim::BallParams;

fn runs(task: &mut dyn Task, seeds: std::ops::Range<u64>) -> (Vec<EpisodeRun>, Summary) {
    let runs: Vec<_> = seeds.map(|s| hand_coded(task, s, false)).collect();
    let summary = summarise(&runs);
    (runs, summary)
}

fn cost_per_episode(runs: &[EpisodeRun]) -> f64 {
    runs.iter().map(EpisodeRun::total_cost).sum::<f64>() / runs.len() as f64
}

#[test]
#[ignore]
fn calibration_sweep_rotation_pd() {
    for kp in [4.0f32, 5.0, 6.0, 7.0, 8.0, 10.0] {
        for kd in [0.0f32, 0.1, 0.2, 0.3, 0.5, 0.7] {
            let mut task = Rotate::new();
            task.set_pd(RotationPd {
                kp,
                kd,
                max_omega: PI,
            });
            let (_, s) = runs(&mut task, 1000..1100);
            println!(
                "rotate kp {kp} kd {kd}: success {:.2} cost/cycle {:.5} settle {:.1}",
                s.success_rate,
                s.mean_cost_per_cycle,
                s.value("settle_cycles").unwrap_or(f64::NAN)
            );
        }
    }
}

#[test]
#[ignore]
fn calibration_sweep_dribbler() {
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
                let (r, s) = runs(&mut task, 1000..1300);
                println!(
                    "dribble margin {margin} turn_speed {turn_speed} omega_step {omega_step}: lost {:.3} turn_cycles {:.1} cost/episode {:.3}",
                    s.value("ball_lost").unwrap_or(f64::NAN),
                    s.value("turn_cycles").unwrap_or(f64::NAN),
                    cost_per_episode(&r)
                );
            }
        }
    }
}

#[test]
#[ignore]
fn calibration_sweep_receiver() {
    for lead in [0.3f32, 0.4, 0.5, 0.6] {
        for kp in [1.5f32, 2.0, 3.0, 4.0] {
            let mut task = Pass::new();
            task.set_receiver(Receiver {
                back_off_lead_s: lead,
                kp_lateral: kp,
                ..Receiver::default()
            });
            let (r, s) = runs(&mut task, 1000..1300);
            let truncated = r.iter().filter(|e| !e.terminal).count() as f64 / r.len() as f64;
            println!(
                "pass lead {lead} kp {kp}: received {:.3} lost {:.3} truncated {truncated:.3} displacement {:.2} cost/cycle {:.4}",
                s.success_rate,
                s.value("lost").unwrap_or(f64::NAN),
                s.value("displacement_m").unwrap_or(f64::NAN),
                s.mean_cost_per_cycle
            );
        }
    }
}

#[test]
#[ignore]
fn calibration_report() {
    let (_, s) = runs(&mut Rotate::new(), 0..100);
    println!("rotate PD, seeds 0..100: {s:?}");
    let (_, s) = runs(&mut Dribble::fixed_turn(PI), 0..300);
    println!("dribble 180°, seeds 0..300: {s:?}");
    let (_, s) = runs(&mut Dribble::new(), 0..300);
    println!("dribble random, seeds 0..300: {s:?}");
    let (_, s) = runs(&mut Pass::new(), 0..300);
    println!("pass, seeds 0..300: {s:?}");
    let (_, s) = runs(&mut Pass::new(), 0..1000);
    println!("pass, seeds 0..1000: {s:?}");
    let (_, s) = runs(&mut Dribble::fixed_turn(PI), 0..1000);
    println!("dribble 180°, seeds 0..1000: {s:?}");
}

/// How fast a 180° turn can be with the dribble task's own action set: a scripted policy over
/// the six actions (not a baseline; a check that the goal "0.85 × the hand-coded cycles" is
/// within the action set's reach on this simulator).
#[test]
#[ignore]
fn calibration_action_set_reach() {
    for (slow, orbit_until) in [
        (1.6f32, 0.6f32),
        (1.8, 0.6),
        (2.0, 0.6),
        (1.8, 0.3),
        (1.8, 1.0),
    ] {
        let mut task = Dribble::fixed_turn(PI);
        let runs: Vec<_> = (1000..1300)
            .map(|seed| {
                super::runner::with_rule(&mut task, seed, |t| {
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
        println!(
            "scripted slow {slow} orbit_until {orbit_until}: lost {:.3} turn_cycles {:.1}",
            s.value("ball_lost").unwrap_or(f64::NAN),
            s.value("turn_cycles").unwrap_or(f64::NAN)
        );
    }
}

/// Whether the pass task's own action set can receive each pass at all: for every start, the
/// staged plans below (open-loop in the action indices, which the task applies in the ball
/// frame, so a plan still follows the ball), each run on a clone of the started task, so every
/// plan meets the same ball and the same noise. Reports the share of starts some plan
/// receives (an upper bound for a receiver that knew the start's future, within these plans),
/// the best single plan for all starts, and the hand-coded receiver on the same starts.
#[test]
#[ignore]
fn calibration_pass_action_set_reach() {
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
    let seeds = crate::evaluation::start_seeds(7, 200);
    let mut per_plan = vec![0usize; plans.len()];
    let (mut hand, mut any, mut rescued) = (0, 0, 0);
    for &seed in &seeds {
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
    println!(
        "pass, 200 starts of seed 7: hand-coded receives {:.1} %; some staged plan receives {:.1} % \
         ({rescued} of the starts the hand-coded receiver misses); the best single plan {:?} {:.1} %",
        pct(hand),
        pct(any),
        plans[best],
        pct(*count)
    );
}

/// A scripted receiver over the pass task's six actions that decides from the learner's own
/// observation ⟨‖v_ball‖, px, |py|, vx, vy toward the path, cycles engaged⟩: toward the path
/// at 1 or 0.5 m/s while further than `fast` or `slow` from it, backing off once the contact
/// is `lead` seconds away, `held` while engaged. Not a baseline: a check of how well a policy
/// in the learner's hypothesis space can receive. Swept on seeds 1000 and up, the best
/// settings then run on the 200 evaluation starts of seed 7.
#[test]
#[ignore]
fn calibration_pass_scripted_receiver() {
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
                super::runner::with_rule(&mut task, seed, |t| {
                    let a = action(s, &t.observation());
                    t.action_control(a)
                })
                .measures
                .success
            })
            .count();
        hits as f64 / seeds.len() as f64
    }
    let sweep: Vec<u64> = (1000..1300).collect();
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
                    results.push((received(&s, &sweep), s));
                }
            }
        }
    }
    results.sort_by(|a, b| b.0.total_cmp(&a.0));
    let eval = crate::evaluation::start_seeds(7, 200);
    let mut hand = Pass::new();
    let hand_rate = eval
        .iter()
        .filter(|&&seed| hand_coded(&mut hand, seed, false).measures.success)
        .count() as f64
        / eval.len() as f64;
    println!(
        "hand-coded on the 200 starts of seed 7: {:.1} %",
        100.0 * hand_rate
    );
    for (rate, s) in results.iter().take(5) {
        println!(
            "scripted {s:?}: {:.1} % of seeds 1000..1300, {:.1} % of the 200 starts of seed 7",
            100.0 * rate,
            100.0 * received(s, &eval)
        );
    }
}
