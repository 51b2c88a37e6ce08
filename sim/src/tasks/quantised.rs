//! The hand-coded controller through a task's own action set: the baseline a simulated robot
//! offers the networked agent, and the lab's `eval --controller baseline`.

use std::iter::repeat_n;

use super::{Control, Task};

/// The hand-coded controller through a task's action set, choosing one of the set's actions
/// at each decision (`docs/deviations.md`, "The baseline on the learning curve"):
///
/// - On a task with a model of its failure ([`Task::predict_plan`]: dribble), the lookahead of
///   the hand-coded dribbler's strategy, "turn as fast as the grip allows": the action whose
///   best plan of two decisions (this action held for one decision, then any action for the
///   next) keeps the ball and ends nearest the target heading. The nearest set-point of
///   the continuous controller jumps in speed and turn rate at every switch and loses the ball.
/// - Otherwise, or when no plan keeps clear, the action whose set-point is nearest to the
///   controller's. Linear velocities are scaled by the set's largest linear speed and the
///   angular velocity by its largest turn rate, so both kinds of axis weigh alike (an axis no
///   action moves on is left out). The turn rate the chosen action missed is carried to the
///   next decision (error diffusion), so a gentle turn, which no action of the set makes, is
///   made by turning every few decisions instead of never.
#[derive(Clone, Copy, Debug, Default)]
pub struct QuantisedHandCoded {
    carried_omega: f32,
}

impl QuantisedHandCoded {
    /// Forgets the carried turn rate (at each episode start).
    pub fn reset(&mut self) {
        self.carried_omega = 0.0;
    }

    /// The action for the decision that starts now.
    pub fn choose(&mut self, task: &mut dyn Task) -> usize {
        let controls: Vec<Control> = (0..task.spec().actions.len())
            .map(|i| task.action_control(i))
            .collect();
        match lookahead(&*task, &controls) {
            Some(index) => index,
            None => self.nearest(task, &controls),
        }
    }

    /// The action whose set-point is nearest to the hand-coded controller's plus the carried
    /// turn rate; carries the turn rate it missed.
    fn nearest(&mut self, task: &mut dyn Task, controls: &[Control]) -> usize {
        let wanted = task.hand_coded_control();
        let target = Control {
            omega: wanted.omega + self.carried_omega,
            ..wanted
        };
        let linear = controls
            .iter()
            .map(|c| c.vx.hypot(c.vy))
            .fold(0.0f32, f32::max);
        let angular = controls
            .iter()
            .map(|c| c.omega.abs())
            .fold(0.0f32, f32::max);
        let scaled = |d: f32, scale: f32| if scale > 1e-6 { d / scale } else { 0.0 };
        let distance = |c: &Control| {
            let lin = scaled((c.vx - target.vx).hypot(c.vy - target.vy), linear);
            let ang = scaled(c.omega - target.omega, angular);
            lin * lin + ang * ang
        };
        let (index, chosen) = controls
            .iter()
            .enumerate()
            .min_by(|a, b| distance(a.1).total_cmp(&distance(b.1)))
            .map_or((0, Control::default()), |(i, c)| (i, *c));
        self.carried_omega = (target.omega - chosen.omega).clamp(-angular, angular);
        index
    }
}

/// The action whose best two-decision plan keeps clear of the task's failure and ends nearest
/// its goal, by the task's model; `None` when the task has no model or no plan keeps clear.
fn lookahead(task: &dyn Task, controls: &[Control]) -> Option<usize> {
    task.predict_plan(&[])?;
    let cycles = task.spec().decision_cycles as usize;
    let best_after = |first: Control| {
        controls
            .iter()
            .filter_map(|&next| {
                let plan: Vec<Control> = repeat_n(first, cycles)
                    .chain(repeat_n(next, cycles))
                    .collect();
                task.predict_plan(&plan)
                    .filter(|outcome| !outcome.fails)
                    .map(|outcome| outcome.error)
            })
            .min_by(f32::total_cmp)
    };
    controls
        .iter()
        .enumerate()
        .filter_map(|(i, &first)| best_after(first).map(|error| (i, error)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(i, _)| i)
}

#[cfg(test)]
mod tests {
    use std::f32::consts::PI;

    use qbatch_core::TaskSpec;

    use super::*;
    use crate::tasks::dribble::Dribble;
    use crate::tasks::{self, EpisodeMeasures, PlanOutcome, StepResult, TracePoint};

    /// A task that hides its model: the baseline falls back to the nearest set-point.
    struct WithoutModel(Dribble);

    impl Task for WithoutModel {
        fn spec(&self) -> &TaskSpec {
            self.0.spec()
        }
        fn reset(&mut self, seed: u64) {
            self.0.reset(seed);
        }
        fn observation(&self) -> Vec<f32> {
            self.0.observation()
        }
        fn action_control(&self, index: usize) -> Control {
            self.0.action_control(index)
        }
        fn hand_coded_control(&mut self) -> Control {
            self.0.hand_coded_control()
        }
        fn step(&mut self, control: Control) -> StepResult {
            self.0.step(control)
        }
        fn measures(&self) -> EpisodeMeasures {
            self.0.measures()
        }
        fn trace_point(&self) -> TracePoint {
            self.0.trace_point()
        }
    }

    /// Runs one episode of the baseline from `seed`, holding each decision for the spec's
    /// cycles; returns every action chosen and the cycles run.
    fn baseline_episode(task: &mut dyn Task, seed: u64) -> (Vec<usize>, usize) {
        let cycles = task.spec().decision_cycles as usize;
        let mut baseline = QuantisedHandCoded::default();
        task.reset(seed);
        let (mut actions, mut action) = (Vec::new(), 0);
        for cycle in 0..task.spec().max_steps as usize {
            if cycle % cycles == 0 {
                action = baseline.choose(task);
                actions.push(action);
            }
            if task.step(task.action_control(action)).terminal {
                return (actions, cycle + 1);
            }
        }
        (actions, task.spec().max_steps as usize)
    }

    #[test]
    fn the_baseline_never_picks_an_action_outside_the_set() {
        for name in tasks::TASK_NAMES {
            let mut task = tasks::by_name(name).unwrap();
            let n = task.spec().actions.len();
            for seed in 0..4 {
                let (actions, _) = baseline_episode(task.as_mut(), seed);
                assert!(actions.iter().all(|&a| a < n), "{name}: {actions:?}");
            }
        }
    }

    #[test]
    fn on_a_recorded_dribble_start_the_lookahead_keeps_the_ball_the_nearest_set_point_lost() {
        // Seed 5 of the random directions: the nearest set-point loses the ball in 12 cycles.
        let seed = 5;
        let mut nearest = WithoutModel(Dribble::new());
        let (_, cycles) = baseline_episode(&mut nearest, seed);
        assert_eq!(nearest.measures().values[2], ("ball_lost", 1.0));
        assert!(cycles < 20, "lost after {cycles} cycles");
        let mut lookahead = Dribble::new();
        let (actions, cycles) = baseline_episode(&mut lookahead, seed);
        let measures = lookahead.measures();
        assert_eq!(cycles, 100, "{actions:?}");
        assert!(measures.success, "{measures:?}");
    }

    #[test]
    fn the_dribble_model_foresees_a_sharp_turn_at_speed_losing_the_ball() {
        let mut task = Dribble::fixed_turn(PI);
        task.reset(1);
        let sharp = Control {
            vx: 0.0,
            vy: 2.5,
            omega: 3.0,
        };
        let straight = Control {
            omega: 0.0,
            ..sharp
        };
        let fails = |plan: &[Control]| task.predict_plan(plan).map(|o| o.fails);
        assert_eq!(fails(&[sharp; 10]), Some(true));
        assert_eq!(fails(&[straight; 10]), Some(false));
        let ahead: Option<PlanOutcome> = task.predict_plan(&[straight; 10]);
        assert!(
            ahead.is_some_and(|o| (o.error - PI).abs() < 0.05),
            "{ahead:?}"
        );
    }

    #[test]
    fn only_dribble_has_a_model_so_the_other_baselines_are_the_nearest_set_point() {
        for name in tasks::TASK_NAMES {
            let task = tasks::by_name(name).unwrap();
            assert_eq!(
                task.predict_plan(&[]).is_some(),
                name == "dribble",
                "{name}"
            );
        }
    }
}
