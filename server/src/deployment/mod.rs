//! Which version the robots run: the promotion rule ([`rule`]), the deployment's transitions
//! and their events ([`transition`]), and the referee that applies the rule as evaluation
//! episodes arrive ([`referee`]). Each agent's assignment is the shared library's
//! [`qbatch_core::wire::assign`] of the stored deployment.

pub mod referee;
pub mod rule;
pub mod transition;
