//! Reliability and security tests against the real `qbatch-server` binary on loopback.
//!
//! - [`agent_crash`]: a `robot-agent run` SIGKILLed 10 times; every episode it wrote to its
//!   outbox is stored exactly once with its content.
//! - [`malformed`]: the malformed input corpus and every limit at and one past the limit.
//! - [`crash`]: SIGKILL during concurrent HTTP and WebSocket ingest loses and duplicates
//!   nothing acknowledged; with the `ack-before-commit` failpoint the same harness sees a loss.
//! - [`network`]: agents behind a fault proxy (resets, cut uploads, tiny fragments) lose and
//!   duplicate nothing and resume a WebSocket stream from the committed step.
//! - [`auth`]: the route × identity matrix generated from the served OpenAPI document, and no
//!   token in the database files or the logs.
//! - [`trainer`]: injected divergences (NaN weight, NaN loss, infinite gradient) never publish
//!   and training goes on from the last good weights; kills during fits and just before the
//!   publish commit leave versions without gaps.
//! - [`disk_full`]: a full database refuses with `507` and `Retry-After`, then recovers.
//! - [`policy_verifier`]: thousands of mutated policy documents are refused by the agent.
//! - [`policy_cycle`]: a running agent fed a stream of bad policies keeps the old one and its
//!   33 ms cycle.
//! - [`instances`]: two instances on one PostgreSQL database: SIGKILL of either under 50
//!   uploaders loses nothing acknowledged; SIGKILL of a run's lease holder mid-phase moves the
//!   run to the other, versions gapless.
//! - [`limits`]: the write queue bound (`503`) and the per-token burst (`429`) at and past
//!   their limits.
//!
//! Every test prints its seed; `QBATCH_TEST_SEED=<seed>` replays it. See `docs/reliability.md`.

#[path = "reliability/agent_crash.rs"]
mod agent_crash;
#[path = "reliability/auth.rs"]
mod auth;
#[path = "reliability/crash.rs"]
mod crash;
#[path = "reliability/disk_full.rs"]
mod disk_full;
#[path = "reliability/instances.rs"]
mod instances;
#[path = "reliability/limits.rs"]
mod limits;
#[path = "reliability/malformed.rs"]
mod malformed;
#[path = "reliability/network.rs"]
mod network;
#[path = "reliability/policy_cycle.rs"]
mod policy_cycle;
#[path = "reliability/policy_verifier.rs"]
mod policy_verifier;
#[path = "reliability/support.rs"]
mod support;
#[path = "reliability/trainer.rs"]
mod trainer;
