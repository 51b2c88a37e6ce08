//! Which version the robots run: the promotion rule ([`rule`]), the deployment state and its
//! transitions ([`state`]), the referee that applies the rule as evaluation episodes arrive
//! ([`referee`]) and each agent's assignment ([`assignment`]).

pub mod rule;
