//! The server's configuration: what `main` parses from flags and environment, and what tests
//! build directly.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

/// Everything [`crate::Application::build`] needs.
#[derive(Clone, Debug)]
pub struct Settings {
    /// The SQLite database file (created when missing).
    pub database: PathBuf,
    /// The address to listen on; port 0 picks a free port.
    pub bind: SocketAddr,
    /// The admin token (creating runs). Kept only as a digest once the server is built.
    pub admin_token: String,
    /// The dashboard's static files (`index.html` and assets).
    pub web_dir: PathBuf,
    /// Threads each fit may use for its batched passes; at least 1.
    pub fit_threads: usize,
    /// Fits that may run at the same time (across runs); at least 1.
    pub max_concurrent_fits: usize,
    /// Whether the trainer runs. Off only in tests that drive [`crate::trainer::Trainer::run_once`].
    pub trainer_enabled: bool,
    /// Whether reads (runs, metrics, policies, episodes, events) are open without a token.
    pub open_reads: bool,
    /// Limits on what clients may send.
    pub limits: Limits,
    /// Most pages the database may grow to (SQLite `max_page_count`); `None` for no limit.
    /// Used to test a full disk without filling one.
    pub max_db_pages: Option<u64>,
    /// Fault injection for the reliability tests; honoured only in builds with the
    /// `failpoints` feature, ignored otherwise.
    pub failpoints: Failpoints,
}

/// Faults a test build can inject (feature `failpoints`; `main` reads `QBATCH_FAILPOINT`, a
/// comma-separated list of the names below).
#[derive(Clone, Copy, Debug, Default)]
pub struct Failpoints {
    /// `ack-before-commit`: the writer answers before it commits, and delays the commit, so a
    /// crash loses acknowledged data.
    pub ack_before_commit: bool,
    /// `trainer-nan-weight`: every fitted network gets a NaN weight before it is published.
    pub trainer_nan_weight: bool,
}

impl Failpoints {
    /// Parses `ack-before-commit,trainer-nan-weight`; unknown names are an error.
    pub fn parse(list: &str) -> Result<Self, String> {
        let mut f = Self::default();
        for name in list.split(',').map(str::trim).filter(|n| !n.is_empty()) {
            match name {
                "ack-before-commit" => f.ack_before_commit = true,
                "trainer-nan-weight" => f.trainer_nan_weight = true,
                other => return Err(format!("unknown failpoint {other:?}")),
            }
        }
        Ok(f)
    }

    /// The faults to inject: none unless built with the `failpoints` feature.
    pub fn active(self) -> Self {
        if cfg!(feature = "failpoints") {
            self
        } else {
            Self::default()
        }
    }
}

/// Size, count and rate limits; every one is tested at the limit and one past it.
#[derive(Clone, Copy, Debug)]
pub struct Limits {
    /// Most bytes in one HTTP request body.
    pub max_body_bytes: usize,
    /// Most episodes in one upload.
    pub max_episodes_per_upload: usize,
    /// Most bytes in one WebSocket message.
    pub max_ws_message_bytes: usize,
    /// Write requests that may wait for the writer before new ones get `503`.
    pub write_queue: usize,
    /// Requests per second allowed per token (a token bucket refilled at this rate).
    pub requests_per_second: f64,
    /// Requests a token may send in one burst.
    pub request_burst: f64,
    /// How long a client is told to wait (`Retry-After`) when refused for load or space.
    pub retry_after: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_body_bytes: 8 * 1024 * 1024,
            max_episodes_per_upload: 256,
            max_ws_message_bytes: 1024 * 1024,
            write_queue: 1024,
            requests_per_second: 500.0,
            request_burst: 1000.0,
            retry_after: Duration::from_secs(1),
        }
    }
}

impl Settings {
    /// Defaults for a database file, on loopback port 0: what tests start from.
    pub fn for_database(database: impl Into<PathBuf>) -> Self {
        Self {
            database: database.into(),
            bind: SocketAddr::from(([127, 0, 0, 1], 0)),
            admin_token: String::new(),
            web_dir: PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../web")),
            fit_threads: 1,
            max_concurrent_fits: 1,
            trainer_enabled: true,
            open_reads: true,
            limits: Limits::default(),
            max_db_pages: None,
            failpoints: Failpoints::default(),
        }
    }
}
