//! The real `qbatch-server` process for the end-to-end tests, on a fixed loopback address and
//! database, restartable; with `QBATCH_FAILPOINT` set where a test injects faults (a test build
//! honours failpoints, see `server::settings::FAILPOINTS_HONOURED`).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

use crate::api::Api;
use crate::{ChildGuard, TestPki, binaries, free_port, wait_ready_over};

/// The admin token every test server runs with.
pub const ADMIN: &str = "qbatch_admin_e2e_0f3c9a7d";

/// How to start a server.
#[derive(Clone, Debug, Default)]
pub struct ServerOptions {
    /// `QBATCH_FAILPOINT` set to this value.
    pub failpoint: Option<String>,
    /// Extra command-line arguments.
    pub args: Vec<String>,
    /// A database URL (`postgres://...`) instead of a fresh SQLite file.
    pub database: Option<String>,
    /// HTTPS with this certificate (`--tls-cert`, `--tls-key`); the test client trusts its CA.
    pub tls: Option<TestPki>,
}

/// The real `qbatch-server` on a fixed loopback address and database, restartable.
pub struct Server {
    bin: PathBuf,
    options: ServerOptions,
    /// The database file.
    pub db: PathBuf,
    /// The listening address.
    pub addr: SocketAddr,
    /// Where the database and the logs live (removed on drop).
    pub dir: tempfile::TempDir,
    starts: u32,
    child: Option<ChildGuard>,
}

impl Server {
    /// Starts a server on a fresh temporary database.
    pub fn start(options: ServerOptions) -> Self {
        Self::start_at(options, None)
    }

    /// Starts a server on the database file `db` (its logs still go to a temporary directory).
    pub fn start_with_db(options: ServerOptions, db: PathBuf) -> Self {
        Self::start_at(options, Some(db))
    }

    fn start_at(options: ServerOptions, db: Option<PathBuf>) -> Self {
        let bin = binaries().join("qbatch-server");
        let dir = tempfile::tempdir().expect("a temporary directory");
        let mut s = Self {
            bin,
            options,
            db: db.unwrap_or_else(|| dir.path().join("server.sqlite")),
            addr: SocketAddr::from(([127, 0, 0, 1], free_port())),
            dir,
            starts: 0,
            child: None,
        };
        s.restart();
        s
    }

    /// Starts the process again on the same address and database.
    pub fn restart(&mut self) {
        self.starts += 1;
        let log = self.dir.path().join(format!("server-{}.log", self.starts));
        let mut cmd = Command::new(&self.bin);
        match &self.options.database {
            Some(url) => cmd.arg("--db").arg(url),
            None => cmd.arg("--db").arg(&self.db),
        };
        cmd.arg("--bind")
            .arg(self.addr.to_string())
            .arg("--admin-token")
            .arg(ADMIN)
            .args(&self.options.args)
            .args(self.options.tls.iter().flat_map(TestPki::server_args))
            .env("RUST_LOG", "info");
        match &self.options.failpoint {
            Some(f) => cmd.env("QBATCH_FAILPOINT", f),
            None => cmd.env_remove("QBATCH_FAILPOINT"),
        };
        self.child = Some(ChildGuard::spawn("qbatch-server", &mut cmd, Some(&log)));
        let tls = self.options.tls.as_ref().map(TestPki::client_config);
        wait_ready_over(self.addr, Duration::from_secs(60), tls.as_ref());
    }

    /// SIGKILL, and reap.
    pub fn sigkill(&mut self) {
        if let Some(mut c) = self.child.take() {
            c.kill();
        }
    }

    /// SIGTERM and wait for a clean exit (SIGKILL after 20 s).
    pub fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            c.terminate();
            if c.wait_timeout(Duration::from_secs(20)).is_none() {
                c.kill();
            }
        }
    }

    /// Whether the process is still alive.
    pub fn is_running(&mut self) -> bool {
        self.child.as_mut().is_some_and(ChildGuard::is_running)
    }

    /// `http://<addr>`, or `https://<addr>` with TLS.
    pub fn base(&self) -> String {
        let scheme = if self.options.tls.is_some() {
            "https"
        } else {
            "http"
        };
        format!("{scheme}://{}", self.addr)
    }

    /// Every log the server wrote so far, concatenated.
    pub fn logs(&self) -> String {
        (1..=self.starts)
            .map(|i| {
                std::fs::read_to_string(self.dir.path().join(format!("server-{i}.log")))
                    .unwrap_or_default()
            })
            .collect()
    }

    /// An API client for this server.
    pub fn api(&self) -> Api {
        let mut http = reqwest::Client::builder();
        if let Some(pki) = &self.options.tls {
            http = http.use_preconfigured_tls(rustls::ClientConfig::clone(&pki.client_config()));
        }
        Api {
            http: http
                .timeout(Duration::from_secs(30))
                // A refused oversized body closes its connection: never reuse one.
                .pool_max_idle_per_host(0)
                .build()
                .expect("an HTTP client"),
            base: self.base(),
            addr: self.addr,
        }
    }
}
