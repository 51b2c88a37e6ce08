//! One throwaway PostgreSQL cluster: its own temporary directory, its own loopback port.

use std::fs::OpenOptions;
use std::io::Write;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::{Context, bail};

use crate::bindir;
use crate::owner::Owner;
use crate::run::run;
use crate::template::{self, SUPERUSER};
use crate::watchdog::Watchdog;

/// Attempts at a free port when another process takes the chosen one first.
const PORT_ATTEMPTS: usize = 8;

/// The port a system cluster listens on; never chosen.
const DEFAULT_PORT: u16 = 5432;

/// Settings appended to the cluster's `postgresql.conf`, besides `fsync` ([`Options`]).
/// `synchronous_commit` stays at its default (`on`), so a commit still returns only once its
/// WAL is written, and a server that sets it still sets something that matters.
/// `max_connections` leaves room for several server instances' pools.
const SETTINGS: &str = "\
max_connections = 200
";

/// How a cluster is started ([`PgCluster::start_with`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Options {
    /// Whether commits wait for their WAL to reach the disk (`fsync = on`). Off by default
    /// ([`PgCluster::start`]): the one durability shortcut, which only matters when the
    /// machine itself crashes, which no test does, while a killed or restarted PostgreSQL still
    /// keeps every committed transaction (its WAL is in the operating system's cache). On for
    /// benchmarks whose figures must include the flush, as SQLite's `synchronous=FULL` does.
    pub fsync: bool,
}

/// A PostgreSQL cluster in a temporary directory, listening only on 127.0.0.1 at a port of its
/// own and on a Unix socket inside that directory, with the superuser [`SUPERUSER`].
///
/// Dropping it stops the server (as `pg_ctl stop -m immediate` does) and removes the
/// directory; should the process end without dropping it (a kill, a `static`), its watchdog
/// does the same right after. The methods block (they run the cluster's own binaries).
#[derive(Debug)]
pub struct PgCluster {
    bindir: PathBuf,
    owner: Owner,
    dir: PathBuf,
    port: u16,
    options: Options,
    next_database: AtomicU64,
    _watchdog: Watchdog,
}

impl PgCluster {
    /// Creates a cluster in a fresh temporary directory (a copy of the process's one `initdb`)
    /// and starts it with `pg_ctl` at a free loopback port, trying another port when a process
    /// takes the chosen one first. Run as root, the server binaries run as the `postgres`
    /// system user, which then owns the directory. With `fsync = off` ([`Options`]).
    pub fn start() -> anyhow::Result<PgCluster> {
        Self::start_with(Options::default())
    }

    /// [`PgCluster::start`] with the given [`Options`].
    pub fn start_with(options: Options) -> anyhow::Result<PgCluster> {
        let bindir = bindir::find()?;
        let owner = Owner::detect()?;
        let temp = tempfile::Builder::new()
            .prefix("qbatch-pg-")
            .tempdir()
            .context("could not create the cluster's temporary directory")?;
        anyhow::ensure!(
            temp.path().to_str().is_some(),
            "the temporary directory {} is not a UTF-8 path (set TMPDIR to one that is)",
            temp.path().display()
        );
        let watchdog = Watchdog::spawn(temp.path())?;
        let dir = temp.keep();
        owner.give(&dir)?;
        let mut cluster = PgCluster {
            bindir,
            owner,
            dir,
            port: 0,
            options,
            next_database: AtomicU64::new(1),
            _watchdog: watchdog,
        };
        template::copy_to(&cluster.data_dir(), &cluster.bindir, cluster.owner)?;
        for _ in 0..PORT_ATTEMPTS {
            cluster.port = free_port()?;
            cluster.write_settings()?;
            let log_before = cluster.log().len();
            match cluster.start_again() {
                Ok(()) => return Ok(cluster),
                Err(_)
                    if cluster
                        .log_since(log_before)
                        .contains("Address already in use") =>
                {
                    continue;
                }
                Err(e) => return Err(e),
            }
        }
        bail!("no free loopback port after {PORT_ATTEMPTS} attempts")
    }

    /// The loopback port the cluster listens on.
    pub fn port(&self) -> u16 {
        self.port
    }

    /// The cluster's temporary directory (its data, its Unix socket, its log).
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The URL of database `database`: `postgres://qbatch@127.0.0.1:PORT/DATABASE`. Every
    /// cluster has a `postgres` database; others come from [`PgCluster::create_database`].
    pub fn url(&self, database: &str) -> String {
        format!("postgres://{SUPERUSER}@127.0.0.1:{}/{database}", self.port)
    }

    /// Creates the empty database `name` (lower-case letters, digits and `_`, starting with a
    /// letter or `_`, at most 63 bytes) with the cluster's `createdb`; returns its URL.
    pub fn create_database(&self, name: &str) -> anyhow::Result<String> {
        validate_database_name(name)?;
        let mut createdb = Command::new(self.bindir.join("createdb"));
        createdb
            .args(["--host", self.socket_dir()])
            .args(["--port", &self.port.to_string()])
            .args(["--username", SUPERUSER, name])
            .env("PGCONNECT_TIMEOUT", "10");
        run(createdb).with_context(|| format!("could not create database {name}"))?;
        Ok(self.url(name))
    }

    /// Creates a database of a name not used before in this cluster (`db_1`, `db_2`, ...):
    /// one per test on a shared cluster. Returns its URL.
    pub fn fresh_database(&self) -> anyhow::Result<String> {
        let n = self.next_database.fetch_add(1, Ordering::Relaxed);
        self.create_database(&format!("db_{n}"))
    }

    /// Stops the server the clean way (`pg_ctl stop -m fast`: sessions are ended, then a
    /// checkpoint).
    pub fn stop_fast(&self) -> anyhow::Result<()> {
        self.pg_ctl_stop("fast")
    }

    /// Stops the server as a crash would (`pg_ctl stop -m immediate`: no checkpoint; the next
    /// start replays the WAL).
    pub fn kill_immediate(&self) -> anyhow::Result<()> {
        self.pg_ctl_stop("immediate")
    }

    /// Starts the stopped server again, on the same directory and port; fails if another
    /// process took the port meanwhile.
    pub fn start_again(&self) -> anyhow::Result<()> {
        let mut pg_ctl = self.pg_ctl("start");
        pg_ctl.arg("--log").arg(self.dir.join("log"));
        run(pg_ctl).with_context(|| {
            format!(
                "PostgreSQL did not start on 127.0.0.1:{}; its log ends with:\n{}",
                self.port,
                tail(&self.log(), 20)
            )
        })
    }

    /// [`PgCluster::stop_fast`], then [`PgCluster::start_again`].
    pub fn restart(&self) -> anyhow::Result<()> {
        self.stop_fast()?;
        self.start_again()
    }

    /// Writes the settings of this cluster, its port included, where `postgresql.conf`
    /// includes them.
    fn write_settings(&self) -> anyhow::Result<()> {
        let data = self.data_dir();
        let quoted_dir = self.socket_dir().replace('\'', "''");
        let settings = format!(
            "# Written by qbatch-pgtest.\n\
             listen_addresses = '127.0.0.1'\n\
             port = {}\n\
             unix_socket_directories = '{quoted_dir}'\n\
             fsync = {}\n\
             {SETTINGS}",
            self.port,
            if self.options.fsync { "on" } else { "off" }
        );
        std::fs::write(data.join("qbatch.conf"), settings)
            .context("could not write the cluster's settings")?;
        let conf = data.join("postgresql.conf");
        let include = "include 'qbatch.conf'\n";
        if !std::fs::read_to_string(&conf)?.contains(include) {
            OpenOptions::new()
                .append(true)
                .open(&conf)?
                .write_all(include.as_bytes())?;
        }
        Ok(())
    }

    fn pg_ctl_stop(&self, mode: &str) -> anyhow::Result<()> {
        let mut pg_ctl = self.pg_ctl("stop");
        pg_ctl.args(["--mode", mode]);
        run(pg_ctl).with_context(|| format!("pg_ctl stop -m {mode} failed"))
    }

    /// `pg_ctl ACTION` on this cluster's data, as its owner, waiting (30 s at most) for it.
    fn pg_ctl(&self, action: &str) -> Command {
        let mut pg_ctl = self.owner.command(&self.bindir.join("pg_ctl"));
        pg_ctl
            .arg(action)
            .arg("--pgdata")
            .arg(self.data_dir())
            .args(["--wait", "--timeout=30", "--silent"])
            .current_dir(&self.dir);
        pg_ctl
    }

    fn data_dir(&self) -> PathBuf {
        self.dir.join("data")
    }

    fn socket_dir(&self) -> &str {
        self.dir
            .to_str()
            .expect("a UTF-8 path, checked by PgCluster::start")
    }

    fn log(&self) -> String {
        std::fs::read_to_string(self.dir.join("log")).unwrap_or_default()
    }

    /// What the server logged after the log's first `len` bytes.
    fn log_since(&self, len: usize) -> String {
        self.log().get(len..).unwrap_or_default().to_owned()
    }
}

/// A loopback port that was free a moment ago (never PostgreSQL's default port).
fn free_port() -> anyhow::Result<u16> {
    loop {
        let port = TcpListener::bind("127.0.0.1:0")
            .and_then(|listener| listener.local_addr())
            .context("could not find a free loopback port")?
            .port();
        if port != DEFAULT_PORT {
            return Ok(port);
        }
    }
}

fn validate_database_name(name: &str) -> anyhow::Result<()> {
    let mut chars = name.chars();
    let first_ok = chars
        .next()
        .is_some_and(|c| c.is_ascii_lowercase() || c == '_');
    let rest_ok = chars.all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_');
    if !(first_ok && rest_ok && name.len() <= 63) {
        bail!(
            "database name {name:?}: use lower-case letters, digits and `_`, starting with a \
             letter or `_`, at most 63 bytes"
        );
    }
    Ok(())
}

fn tail(text: &str, lines: usize) -> String {
    let all: Vec<&str> = text.lines().collect();
    all[all.len().saturating_sub(lines)..].join("\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn database_names_are_plain_identifiers() {
        for good in ["db_1", "_x", "runs", &"a".repeat(63)] {
            assert!(validate_database_name(good).is_ok(), "{good}");
        }
        for bad in ["", "1db", "Runs", "a-b", "a b", "x;drop", &"a".repeat(64)] {
            assert!(validate_database_name(bad).is_err(), "{bad:?}");
        }
    }
}
