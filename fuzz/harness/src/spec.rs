//! Target `task_spec`: a task spec as JSON (the `spec` of `POST /api/runs`), then
//! `TaskSpec::validate`.
//!
//! Properties of a spec that validates:
//! - it re-encodes to JSON that decodes to the same spec, which validates again;
//! - it keeps the limits of `qbatch_core::spec::limits` and the per-field rules, stated here
//!   independently;
//! - a policy learned for it can reach a robot: the document of a fresh network for the spec
//!   has finite input scaling and passes the agent's verifier for that spec.

use qbatch_core::spec::limits;
use qbatch_core::{FittedQ, PolicyDocument, TaskSpec};
use rand::SeedableRng;
use robot_agent::agent::policy_source::verify_policy;

use crate::{Verdict, all_finite};

/// Runs one input through spec decoding and validation and asserts its properties.
pub fn task_spec(data: &[u8]) -> Verdict {
    let Ok(spec) = serde_json::from_slice::<TaskSpec>(data) else {
        return Verdict::Refused;
    };
    if spec.validate().is_err() {
        return Verdict::Refused;
    }
    let json = serde_json::to_vec(&spec).expect("a valid spec encodes");
    let back: TaskSpec = serde_json::from_slice(&json).expect("a re-encoded spec decodes");
    assert_eq!(back, spec, "the re-encoded spec differs");
    assert_eq!(back.validate(), Ok(()));
    if let Err(rule) = keeps_the_rules(&spec) {
        panic!("a spec that breaks {rule} validated");
    }
    check_a_policy_can_reach_a_robot(&spec);
    Verdict::Accepted
}

/// A fresh network's document for a valid spec passes the agent's verifier.
fn check_a_policy_can_reach_a_robot(spec: &TaskSpec) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let learner = FittedQ::new(spec, Default::default());
    let network = learner.fresh_network(&mut rng);
    assert_eq!(network.first().sizes(), spec.layer_sizes().as_slice());
    let doc = PolicyDocument::from_network(spec, &network, 1);
    assert!(
        all_finite(&doc.input_scaling.offset) && all_finite(&doc.input_scaling.scale),
        "a valid spec has a non-finite input scaling: {:?}",
        doc.input_scaling
    );
    let bytes = serde_json::to_vec(&doc).expect("a document encodes");
    if let Err(refusal) = verify_policy(&bytes, spec, None, Some(&doc.content_hash)) {
        panic!("the policy of a valid spec is refused by the agent: {refusal}");
    }
}

/// The spec's rules, stated independently of `TaskSpec::validate`; names the broken one.
fn keeps_the_rules(spec: &TaskSpec) -> Result<(), &'static str> {
    let rule = |ok: bool, name: &'static str| if ok { Ok(()) } else { Err(name) };
    let within = |v: f32, low: f32, high: f32| v.is_finite() && v >= low && v <= high;
    rule(
        !spec.name.trim().is_empty() && spec.name.len() <= 64,
        "name",
    )?;
    let dims = spec.state_bounds.len();
    rule((1..=limits::MAX_STATE_DIM).contains(&dims), "state size")?;
    rule(
        spec.state_bounds
            .iter()
            .all(|b| b.low.is_finite() && b.high.is_finite() && b.low < b.high),
        "state bounds",
    )?;
    let features = spec.action_dim();
    rule(
        (1..=limits::MAX_ACTIONS).contains(&spec.actions.len()),
        "action count",
    )?;
    rule(
        (1..=limits::MAX_ACTION_FEATURES).contains(&features),
        "feature count",
    )?;
    rule(
        spec.actions
            .iter()
            .all(|a| a.len() == features && all_finite(a)),
        "actions",
    )?;
    let hidden = &spec.network.hidden;
    rule(
        (1..=limits::MAX_HIDDEN_LAYERS).contains(&hidden.len())
            && hidden
                .iter()
                .all(|h| (1..=limits::MAX_HIDDEN_UNITS).contains(h)),
        "hidden layers",
    )?;
    let scale = spec.network.init_scale;
    rule(
        scale.is_finite() && scale > 0.0 && scale <= 10.0,
        "init scale",
    )?;
    rule(within(spec.gamma, 0.0, 1.0), "gamma")?;
    rule(
        within(spec.exploration.epsilon, 0.0, 1.0),
        "exploration.epsilon",
    )?;
    rule((1..=limits::MAX_LOOPS).contains(&spec.loops), "loops")?;
    rule((1..=limits::MAX_EPOCHS).contains(&spec.epochs), "epochs")?;
    rule(
        (1..=limits::MAX_EPISODES_PER_PHASE).contains(&spec.episodes_per_phase),
        "episodes_per_phase",
    )?;
    rule(
        (1..=limits::MAX_EPISODE_STEPS).contains(&(spec.max_steps as usize)),
        "max_steps",
    )?;
    rule(
        (1..=limits::MAX_DECISION_CYCLES.min(spec.max_steps)).contains(&spec.decision_cycles),
        "decision_cycles",
    )?;
    rule(spec.hints.len() <= limits::MAX_HINTS, "hint count")?;
    rule(
        spec.hints.iter().all(|h| {
            h.state.len() == dims
                && all_finite(&h.state)
                && (1..=limits::MAX_HINT_REPEATS).contains(&h.repeat)
        }),
        "hints",
    )?;
    rule(
        spec.target_range
            .is_none_or(|r| r.low.is_finite() && r.high.is_finite() && r.low < r.high),
        "target_range",
    )?;
    rule(spec.rprop.validate().is_ok(), "rprop")?;
    let sizes = spec.layer_sizes();
    rule(
        sizes.len() == hidden.len() + 2 && sizes[0] == dims + features && sizes.last() == Some(&1),
        "layer sizes",
    )
}
