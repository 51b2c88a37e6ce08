//! The server's configuration: what `main` parses from flags and environment, and what tests
//! build directly.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

/// Everything [`crate::Application::build`] needs.
#[derive(Clone, Debug)]
pub struct Settings {
    /// The database: an SQLite file (created when missing) or a PostgreSQL URL.
    pub database: crate::db::Target,
    /// The address to listen on; port 0 picks a free port.
    pub bind: SocketAddr,
    /// The certificate and key to serve HTTPS with; `None`: plain HTTP.
    pub tls: Option<crate::tls::TlsFiles>,
    /// The admin token (creating runs). Kept only as a digest once the server is built.
    pub admin_token: String,
    /// A folder to serve the dashboard's files from instead of the copy embedded in the binary
    /// (for working on the dashboard without rebuilding); `None`: the embedded files.
    pub web_dir: Option<PathBuf>,
    /// Threads each fit may use for its batched passes; at least 1.
    pub fit_threads: usize,
    /// Fits that may run at the same time (across runs); at least 1.
    pub max_concurrent_fits: usize,
    /// Whether the trainer runs. Off only in tests that drive [`crate::trainer::Trainer::run_once`].
    pub trainer_enabled: bool,
    /// This instance's id, as it holds trainer leases and signs its notifications (unique per
    /// process by default).
    pub instance: String,
    /// How long a trainer lease holds unless renewed (renewed every third of it during a phase).
    pub lease_ttl: std::time::Duration,
    /// Whether reads (runs, metrics, policies, episodes, events) are open without a token.
    pub open_reads: bool,
    /// Limits on what clients may send.
    pub limits: Limits,
    /// Most pages the database may grow to (SQLite `max_page_count`); `None` for no limit.
    /// Used to test a full disk without filling one.
    pub max_db_pages: Option<u64>,
    /// Fault injection for the reliability tests; honoured only where
    /// [`FAILPOINTS_HONOURED`], ignored otherwise.
    pub failpoints: Failpoints,
}

/// Whether this build honours [`Failpoints`]: builds with debug assertions (the dev and test
/// profiles, which every test runs) and builds with the `failpoints` feature; never a default
/// release build, which is what runs robots. The test binaries therefore share one server build
/// with the fault tests instead of building a second one.
pub const FAILPOINTS_HONOURED: bool = cfg!(any(feature = "failpoints", debug_assertions));

/// Faults a test build can inject ([`FAILPOINTS_HONOURED`]; `main` reads `QBATCH_FAILPOINT`, a
/// comma-separated list of the names below).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Failpoints {
    /// `ack-before-commit`: the writer answers before it commits, and delays the commit, so a
    /// crash loses acknowledged data.
    pub ack_before_commit: bool,
    /// `trainer-nan-weight`, `trainer-nan-loss` or `trainer-inf-gradient`, each optionally
    /// `@N` (only the N-th fit of the process): a divergence injected into the trainer.
    pub trainer: Option<TrainerFault>,
    /// Shorthand kept for in-process tests: every fit gets a NaN weight, as
    /// `trainer: Some(TrainerFault { kind: NanWeight, only_fit: None })`.
    pub trainer_nan_weight: bool,
    /// `trainer-publish-delay-ms=N`: the trainer waits N ms after a fit, just before it asks
    /// the writer to commit the publication (a window to kill the server in).
    pub trainer_publish_delay: Option<Duration>,
    /// `writer-stall-ms=N`: the writer waits N ms before each transaction, so its queue fills.
    pub writer_stall: Option<Duration>,
}

/// How an injected trainer fault makes a fit diverge.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrainerFaultKind {
    /// `trainer-nan-weight`: the fitted network gets a NaN weight before the publish check.
    NanWeight,
    /// `trainer-nan-loss`: the phase's starting network gets a NaN weight, so the training
    /// targets and the fit's loss are NaN and the fit's own loss check stops it.
    NanLoss,
    /// `trainer-inf-gradient`: an output-layer weight of the starting network is +∞; the
    /// output saturates (the loss stays finite) and the back-propagated gradient is not finite,
    /// which the fit's gradient check catches. Reaches the fit only when it starts from that
    /// network (the spec's `fit_start: "warm"`).
    InfGradient,
}

/// A trainer fault and when it fires.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TrainerFault {
    /// What is injected.
    pub kind: TrainerFaultKind,
    /// Only the N-th fit this process runs (1-based); every fit when `None`.
    pub only_fit: Option<u64>,
}

impl TrainerFault {
    /// Whether the fault fires for the `fit`-th fit (1-based) of this process.
    pub fn fires_at(&self, fit: u64) -> bool {
        self.only_fit.is_none_or(|n| n == fit)
    }
}

fn millis(name: &str, value: &str) -> Result<Duration, String> {
    value
        .parse::<u64>()
        .ok()
        .filter(|ms| *ms <= 600_000)
        .map(Duration::from_millis)
        .ok_or_else(|| {
            format!("failpoint {name}: a number of milliseconds up to 600000, got {value:?}")
        })
}

impl Failpoints {
    /// The trainer fault in effect (`trainer`, else the `trainer_nan_weight` shorthand).
    pub fn trainer_fault(&self) -> Option<TrainerFault> {
        self.trainer
            .or(self.trainer_nan_weight.then_some(TrainerFault {
                kind: TrainerFaultKind::NanWeight,
                only_fit: None,
            }))
    }

    /// Parses e.g. `ack-before-commit`, `trainer-nan-loss@2,writer-stall-ms=500`; unknown
    /// names and bad values are an error.
    pub fn parse(list: &str) -> Result<Self, String> {
        let mut f = Self::default();
        for item in list.split(',').map(str::trim).filter(|n| !n.is_empty()) {
            let (name, at) = match item.split_once('@') {
                Some((n, at)) => {
                    let at = at.parse::<u64>().ok().filter(|n| *n >= 1).ok_or_else(|| {
                        format!("failpoint {n}: @N needs a fit number N >= 1, got {at:?}")
                    })?;
                    (n, Some(at))
                }
                None => (item, None),
            };
            let kind = match name {
                "trainer-nan-weight" => Some(TrainerFaultKind::NanWeight),
                "trainer-nan-loss" => Some(TrainerFaultKind::NanLoss),
                "trainer-inf-gradient" => Some(TrainerFaultKind::InfGradient),
                _ => None,
            };
            if let Some(kind) = kind {
                if f.trainer.is_some() {
                    return Err("only one trainer failpoint at a time".into());
                }
                f.trainer = Some(TrainerFault { kind, only_fit: at });
                continue;
            }
            if at.is_some() {
                return Err(format!("failpoint {name:?} takes no @N"));
            }
            match name.split_once('=') {
                None if name == "ack-before-commit" => f.ack_before_commit = true,
                Some(("writer-stall-ms", v)) => {
                    f.writer_stall = Some(millis("writer-stall-ms", v)?)
                }
                Some(("trainer-publish-delay-ms", v)) => {
                    f.trainer_publish_delay = Some(millis("trainer-publish-delay-ms", v)?)
                }
                _ => return Err(format!("unknown failpoint {name:?}")),
            }
        }
        Ok(f)
    }

    /// The faults to inject: none unless [`FAILPOINTS_HONOURED`].
    pub fn active(self) -> Self {
        if FAILPOINTS_HONOURED {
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
    pub fn for_database(database: impl Into<crate::db::Target>) -> Self {
        Self {
            database: database.into(),
            bind: SocketAddr::from(([127, 0, 0, 1], 0)),
            tls: None,
            admin_token: String::new(),
            web_dir: None,
            fit_threads: 1,
            max_concurrent_fits: 1,
            trainer_enabled: true,
            instance: uuid::Uuid::new_v4().to_string(),
            lease_ttl: std::time::Duration::from_secs(10),
            open_reads: true,
            limits: Limits::default(),
            max_db_pages: None,
            failpoints: Failpoints::default(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failpoints_parse_with_counts_and_durations() {
        let f =
            Failpoints::parse("ack-before-commit, trainer-nan-loss@2,writer-stall-ms=250").unwrap();
        assert!(f.ack_before_commit);
        let t = f.trainer.unwrap();
        assert_eq!(t.kind, TrainerFaultKind::NanLoss);
        assert!(!t.fires_at(1) && t.fires_at(2) && !t.fires_at(3));
        assert_eq!(f.writer_stall, Some(Duration::from_millis(250)));
        let every = Failpoints::parse("trainer-inf-gradient")
            .unwrap()
            .trainer
            .unwrap();
        assert!(every.fires_at(1) && every.fires_at(9));
        assert_eq!(
            Failpoints::parse("trainer-publish-delay-ms=3000")
                .unwrap()
                .trainer_publish_delay,
            Some(Duration::from_secs(3))
        );
        assert_eq!(Failpoints::parse("").unwrap(), Failpoints::default());
    }

    #[test]
    fn bad_failpoints_are_refused_with_the_reason() {
        for (list, needle) in [
            ("nope", "unknown failpoint"),
            ("trainer-nan-weight@0", "N >= 1"),
            ("trainer-nan-weight@x", "N >= 1"),
            ("writer-stall-ms=-1", "milliseconds"),
            ("writer-stall-ms=999999999", "milliseconds"),
            ("ack-before-commit@2", "no @N"),
            (
                "trainer-nan-weight,trainer-nan-loss",
                "one trainer failpoint",
            ),
        ] {
            let e = Failpoints::parse(list).unwrap_err();
            assert!(e.contains(needle), "{list}: {e}");
        }
    }
}
