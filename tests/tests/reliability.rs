//! Reliability and security tests against the real `qbatch-server` binary on loopback.
//!
//! - [`malformed`]: the malformed input corpus and every limit at and one past the limit.
//! - [`crash`]: SIGKILL during concurrent HTTP and WebSocket ingest loses and duplicates
//!   nothing acknowledged; with the `ack-before-commit` failpoint the same harness sees a loss.
//! - [`auth`]: the route × identity matrix generated from the served OpenAPI document, and no
//!   token in the database files or the logs.
//! - [`trainer`]: a non-finite weight is never published.
//! - [`disk_full`]: a full database refuses with `507` and `Retry-After`, then recovers.
//! - [`policy_verifier`]: thousands of mutated policy documents are refused by the agent.
//!
//! Every test prints its seed; `QBATCH_TEST_SEED=<seed>` replays it. See `docs/reliability.md`.

#[path = "reliability/auth.rs"]
mod auth;
#[path = "reliability/crash.rs"]
mod crash;
#[path = "reliability/disk_full.rs"]
mod disk_full;
#[path = "reliability/malformed.rs"]
mod malformed;
#[path = "reliability/policy_verifier.rs"]
mod policy_verifier;
#[path = "reliability/support.rs"]
mod support;
#[path = "reliability/trainer.rs"]
mod trainer;
