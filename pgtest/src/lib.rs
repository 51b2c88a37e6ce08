//! Throwaway PostgreSQL clusters for the tests and benchmarks of every crate.
//!
//! [`PgCluster::start`] makes a cluster in a fresh temporary directory with the machine's own
//! PostgreSQL binaries and starts it with `pg_ctl`, listening only on 127.0.0.1 at a free port
//! and on a Unix socket inside that directory: never a system service, never port 5432. The
//! first start in a process runs `initdb` (about 2 s); later ones copy its result (about 0.4 s).
//! Each test can start its own cluster, or share one per test process through [`shared`] and
//! create a database per test ([`PgCluster::fresh_database`]).
//!
//! Nothing is left running: dropping a cluster stops it and removes its directory, and a
//! watchdog process does the same when the test process ends without dropping it (a panic that
//! aborts, SIGKILL, the never-dropped [`shared`] cluster).
//!
//! When no PostgreSQL binaries are found, [`PgCluster::start`] fails with a message naming
//! Debian's `postgresql` package and `scripts/setup-postgres`; tests are never skipped.
//!
//! Layout:
//! - `cluster`: [`PgCluster`], one cluster: start, databases, stop and start again.
//! - `bindir`: where the server binaries are (`pg_config --bindir`, `/usr/lib/postgresql/*/bin`).
//! - `owner`: which user runs them (the `postgres` system user when this process is root).
//! - `template`: one `initdb` per process, copied for each cluster.
//! - `run`: running a binary to its end, its stderr in the error.
//! - `watchdog`: the process that cleans up however the test process ends.
//!
//! The `qbatch-pgtest` binary holds a cluster for manual work: it prints a database URL and
//! keeps the cluster until its standard input closes or it is stopped.

mod bindir;
mod cluster;
mod owner;
mod run;
mod template;
mod watchdog;

use std::sync::OnceLock;

pub use cluster::{Options, PgCluster};
pub use template::SUPERUSER;

/// The process-wide cluster, started on first use and stopped (by its watchdog) when the
/// process ends, however it ends. Tests that share it take a database each
/// ([`PgCluster::fresh_database`]). A start that failed fails every call, with its reason.
pub fn shared() -> anyhow::Result<&'static PgCluster> {
    static SHARED: OnceLock<Result<PgCluster, String>> = OnceLock::new();
    SHARED
        .get_or_init(|| PgCluster::start().map_err(|e| format!("{e:#}")))
        .as_ref()
        .map_err(|e| anyhow::anyhow!("the shared PostgreSQL cluster did not start: {e}"))
}
