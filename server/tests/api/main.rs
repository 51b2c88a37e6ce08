//! The server's API tests: the real application on 127.0.0.1 port 0 with a temporary database,
//! driven over HTTP and WebSocket through [`helpers::TestApp`]. Quiet unless `TEST_LOG=1`.
//! `tests/api_postgres/` runs the same tests on PostgreSQL.

/// The engine of this binary's databases.
pub const ENGINE: server::db::Engine = server::db::Engine::Sqlite;

mod agents;
mod deployment;
mod episodes;
mod events;
mod export;
#[cfg(any(feature = "failpoints", debug_assertions))]
mod faults;
mod health;
mod helpers;
mod import;
mod latency;
mod malformed;
mod operations;
mod policies;
mod replay;
mod restart;
mod runs;
mod storage;
mod tokens;
mod trainer;
mod ws;
