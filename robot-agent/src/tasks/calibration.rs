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
                super::runner::run(&mut task, seed, false, |t| {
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
