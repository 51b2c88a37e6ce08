//! qbatch-core: the learning library shared by the server and the robot agent.
//!
//! Neural Fitted Q iteration with the Q-Batch update rule (Cunha et al., "Batch Reinforcement
//! Learning for Robotic Soccer Using the Q-Batch Update-Rule"), in cost form. Pure and
//! synchronous: no I/O, no async; deterministic given a seed (and a thread count).
//!
//! Layout:
//! - [`spec`]: task specs (state bounds, actions, network, γ, rule, K, E, hints), validated once;
//!   [`spec_patch`]: a spec with some of its fields changed ([`TaskSpec::patched`]);
//!   [`presets`]: the paper's three tasks as data, under the paper's regime or the project's.
//! - [`episode`]: stored episodes, validated against a spec; [`rows`]: their states as read
//!   from JSON, flat.
//! - [`mlp`], [`activation`]: the Q-network; [`q_function`]: one network or an ensemble whose
//!   mean is Q̂; [`kernel`]: the fast batched f32 passes;
//!   [`linalg`]: the f64 faer reference they are checked against.
//! - [`rprop`]: full-batch iRprop⁻; [`adam`]: Adam on minibatches; [`fit`]: one E-epoch fit
//!   with either.
//! - [`targets`]: the update rules (batch Q-learning, Q-Batch); [`successor_values`]: the
//!   batched `V(s')` and the targets of a phase; [`fitted_q`]: one phase of K loops.
//! - [`scaling`]: input scaling; [`greedy`]: the argmin policy with ε-greedy exploration;
//!   [`decisions`]: decisions held for several cycles and the episodes folded to them;
//!   [`action_values`]: every action's Q̂ of one state in one vector pass (the decision path).
//! - [`policy`]: the versioned, hashed policy document that travels to the robots.
//! - [`wire`]: the JSON protocol between the server and the agents (uploads, runs, policies,
//!   WebSocket messages, events, errors); `openapi` feature: their OpenAPI schemas.

pub mod action_values;
pub mod activation;
pub mod adam;
pub mod decisions;
pub mod episode;
pub mod field_error;
pub mod fit;
pub mod fitted_q;
pub mod greedy;
pub mod kernel;
pub mod linalg;
pub mod mlp;
pub mod policy;
pub mod presets;
pub mod q_function;
pub mod rows;
pub mod rprop;
pub mod scaling;
pub mod spec;
pub mod spec_patch;
pub mod successor_values;
pub mod targets;
pub mod wire;

pub use activation::Activation;
pub use episode::Episode;
pub use field_error::FieldError;
pub use fitted_q::{FitOptions, FittedQ, PhaseOutcome};
pub use greedy::GreedyPolicy;
pub use mlp::Mlp;
pub use policy::{PolicyDocument, PolicyError};
pub use q_function::QFunction;
pub use rows::Rows;
pub use spec::TaskSpec;
pub use targets::UpdateRule;
