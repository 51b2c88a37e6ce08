//! The server's API tests on PostgreSQL: the same test files as `tests/api/`, each server over
//! a fresh database of one throwaway cluster per test process (`qbatch-pgtest`). Left out:
//! `storage` (SQLite's page cap stands in for a full disk) and `latency` (SQLite timings).

/// The engine of this binary's databases.
pub const ENGINE: server::db::Engine = server::db::Engine::Postgres;

#[path = "../api/agents.rs"]
mod agents;
mod database_restart;
#[path = "../api/deployment.rs"]
mod deployment;
#[path = "../api/episodes.rs"]
mod episodes;
#[path = "../api/events.rs"]
mod events;
#[path = "../api/export.rs"]
mod export;
#[cfg(any(feature = "failpoints", debug_assertions))]
#[path = "../api/faults.rs"]
mod faults;
#[path = "../api/health.rs"]
mod health;
#[path = "../api/helpers.rs"]
mod helpers;
#[path = "../api/import.rs"]
mod import;
mod instances;
#[path = "../api/malformed.rs"]
mod malformed;
#[path = "../api/policies.rs"]
mod policies;
#[path = "../api/replay.rs"]
mod replay;
#[path = "../api/restart.rs"]
mod restart;
#[path = "../api/runs.rs"]
mod runs;
#[path = "../api/tokens.rs"]
mod tokens;
#[path = "../api/trainer.rs"]
mod trainer;
#[path = "../api/ws.rs"]
mod ws;
