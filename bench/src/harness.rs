//! Servers to measure: the real [`server::Application`] in this process on a temporary SQLite
//! database (WAL, `synchronous=FULL`, exactly as the server opens it) or on a given PostgreSQL
//! database (several of them may share one), on its own runtime so the load generator's threads
//! and the server's are separate, or the `qbatch-server` binary as a child process (for memory
//! figures, which need a process of its own).

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use anyhow::{Context, bail};
use server::db::Target as Database;
use server::{Application, Settings};
use tokio::sync::oneshot;

use crate::load::Target;

/// The admin token the benchmark servers are started with.
pub const ADMIN_TOKEN: &str = "qbatch-bench-admin";

/// How an in-process server is configured.
#[derive(Debug, Clone, Copy)]
pub struct ServerOptions {
    /// Worker threads of the server's runtime.
    pub worker_threads: usize,
    /// Whether the background trainer runs (off: phases are started by [`LocalServer::trainer`]).
    pub trainer_enabled: bool,
    /// Threads each fit uses.
    pub fit_threads: usize,
    /// Requests per second per token: many robots share a run's agent token, so the
    /// benchmarks raise the per-token limit (default 500/s) out of the way.
    pub requests_per_second: f64,
    /// Fits that may run at the same time in this instance (the server's
    /// `--max-concurrent-fits`).
    pub max_concurrent_fits: usize,
}

impl Default for ServerOptions {
    fn default() -> Self {
        Self {
            worker_threads: 2,
            trainer_enabled: false,
            fit_threads: 1,
            requests_per_second: 1e9,
            max_concurrent_fits: 1,
        }
    }
}

/// The real server running in this process on a temporary database.
pub struct LocalServer {
    runtime: Option<tokio::runtime::Runtime>,
    stop: Option<oneshot::Sender<()>>,
    served: Option<tokio::task::JoinHandle<anyhow::Result<()>>>,
    trainer: server::trainer::Trainer,
    writer: server::writer::Writer,
    target: Target,
    database: Database,
    instance: String,
    _dir: Option<tempfile::TempDir>,
}

impl LocalServer {
    /// Starts a server on a fresh SQLite database in a temporary directory, on 127.0.0.1,
    /// port 0.
    pub fn start(options: ServerOptions) -> anyhow::Result<Self> {
        let dir = tempfile::tempdir().context("a temporary directory for the database")?;
        let database = Database::Sqlite(dir.path().join("bench.sqlite"));
        Self::start_on(database, Some(dir), "bench", options)
    }

    /// Starts a server on an existing database (migrated at start; created, for an SQLite
    /// file), as instance `instance`, on 127.0.0.1, port 0. Several servers may share one
    /// PostgreSQL database, each with its own instance name: they share its runs and hold
    /// its trainer leases under their names.
    pub fn start_shared(
        database: Database,
        instance: &str,
        options: ServerOptions,
    ) -> anyhow::Result<Self> {
        Self::start_on(database, None, instance, options)
    }

    fn start_on(
        database: Database,
        dir: Option<tempfile::TempDir>,
        instance: &str,
        options: ServerOptions,
    ) -> anyhow::Result<Self> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(options.worker_threads.max(1))
            .thread_name("server")
            .enable_all()
            .build()
            .context("the server's runtime")?;
        let mut settings = Settings::for_database(&database);
        settings.admin_token = ADMIN_TOKEN.into();
        settings.trainer_enabled = options.trainer_enabled;
        settings.fit_threads = options.fit_threads.max(1);
        settings.max_concurrent_fits = options.max_concurrent_fits.max(1);
        settings.instance = instance.to_string();
        settings.limits.requests_per_second = options.requests_per_second;
        settings.limits.request_burst = options.requests_per_second.max(1000.0);
        let app = runtime
            .block_on(Application::build(settings))
            .context("starting the server")?;
        let addr = app.local_addr();
        let trainer = app.trainer();
        let writer = app.writer();
        let (stop, stopped) = oneshot::channel::<()>();
        let served = runtime.spawn(app.run_until(async {
            let _ = stopped.await;
        }));
        Ok(Self {
            runtime: Some(runtime),
            stop: Some(stop),
            served: Some(served),
            trainer,
            writer,
            target: Target::loopback(addr)?,
            database,
            instance: instance.to_string(),
            _dir: dir,
        })
    }

    /// Where it listens.
    pub fn target(&self) -> &Target {
        &self.target
    }

    /// Its database.
    pub fn database(&self) -> &Database {
        &self.database
    }

    /// Its instance name (the holder of its trainer leases).
    pub fn instance(&self) -> &str {
        &self.instance
    }

    /// The server's trainer, to run a phase as the background job would.
    pub fn trainer(&self) -> server::trainer::Trainer {
        self.trainer.clone()
    }

    /// The writer's group-commit totals so far.
    pub fn writer_stats(&self) -> server::writer::GroupStats {
        self.writer.stats()
    }

    /// Runs a future on the server's runtime (the trainer's steps belong there).
    pub fn spawn<F>(&self, f: F) -> anyhow::Result<tokio::task::JoinHandle<F::Output>>
    where
        F: std::future::Future + Send + 'static,
        F::Output: Send + 'static,
    {
        Ok(self
            .runtime
            .as_ref()
            .context("the server has stopped")?
            .spawn(f))
    }

    /// Shuts the server down and waits for it (committing what is queued).
    pub fn stop(mut self) -> anyhow::Result<()> {
        self.shutdown()
    }

    fn shutdown(&mut self) -> anyhow::Result<()> {
        let (Some(runtime), Some(served)) = (self.runtime.take(), self.served.take()) else {
            return Ok(());
        };
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        let result =
            runtime.block_on(async { tokio::time::timeout(Duration::from_secs(30), served).await });
        runtime.shutdown_timeout(Duration::from_secs(5));
        match result {
            Ok(Ok(served)) => served,
            Ok(Err(e)) => bail!("the server task failed: {e}"),
            Err(_) => bail!("the server did not stop within 30 s"),
        }
    }
}

impl Drop for LocalServer {
    fn drop(&mut self) {
        if let Err(e) = self.shutdown() {
            eprintln!("stopping the benchmark server: {e:#}");
        }
    }
}

/// A `qbatch-server` child process on a temporary database; killed when dropped.
pub struct ChildServer {
    child: Child,
    target: Target,
    _dir: tempfile::TempDir,
}

impl ChildServer {
    /// Starts `binary` on 127.0.0.1 port 0 with `extra` arguments and waits for its
    /// "listening on" line.
    pub fn start(binary: &Path, extra: &[&str]) -> anyhow::Result<Self> {
        Self::start_on(binary, None, extra)
    }

    /// As [`ChildServer::start`], on the database `db` (a PostgreSQL URL, say) instead of a
    /// temporary SQLite file.
    pub fn start_on(binary: &Path, db: Option<&str>, extra: &[&str]) -> anyhow::Result<Self> {
        let dir = tempfile::tempdir().context("a temporary directory for the database")?;
        let db = db.map_or_else(
            || dir.path().join("bench.sqlite").into(),
            std::ffi::OsString::from,
        );
        let mut child = Command::new(binary)
            .arg("--db")
            .arg(&db)
            .args(["--bind", "127.0.0.1:0", "--admin-token", ADMIN_TOKEN])
            .args(extra)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .with_context(|| format!("starting {}", binary.display()))?;
        let stdout = child.stdout.take().context("the server's stdout")?;
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if let Some(addr) = line.strip_prefix("listening on http://") {
                    let _ = tx.send(addr.trim().to_string());
                }
            }
        });
        let addr = match rx.recv_timeout(Duration::from_secs(30)) {
            Ok(a) => a,
            Err(_) => {
                let _ = child.kill();
                let _ = child.wait();
                bail!(
                    "{} did not report its address within 30 s",
                    binary.display()
                );
            }
        };
        let addr: SocketAddr = addr.parse().with_context(|| format!("address {addr:?}"))?;
        Ok(Self {
            child,
            target: Target::loopback(addr)?,
            _dir: dir,
        })
    }

    /// Where it listens.
    pub fn target(&self) -> &Target {
        &self.target
    }

    /// Its process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }
}

impl Drop for ChildServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A sibling binary of the running one (`target/release/qbatch-server` next to
/// `target/release/qbatch-bench`), or an error saying how to build it.
pub fn sibling_binary(name: &str) -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("the path of this program")?;
    let mut dir = exe.parent().context("the directory of this program")?;
    // Test binaries live one level down, in `deps/`.
    if dir.ends_with("deps") {
        dir = dir.parent().unwrap_or(dir);
    }
    let path = dir.join(name);
    if !path.is_file() {
        bail!(
            "{} not found; build it first (cargo build --release -p {})",
            path.display(),
            if name == "qbatch-server" {
                "server"
            } else {
                name
            }
        );
    }
    Ok(path)
}

/// A client runtime for the load generator, separate from the server's.
pub fn client_runtime(threads: usize) -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(threads.max(1))
        .thread_name("load")
        .enable_all()
        .build()
        .context("the load generator's runtime")
}
