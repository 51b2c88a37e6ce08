//! The qbatch training server: durable episode ingestion, the background fitted-Q trainer,
//! versioned policies and the dashboard's API.
//!
//! [`Application::build`] binds the listener (port 0 picks a free port), opens the store
//! (answering `/healthz` and `/readyz` meanwhile) and starts the writer and the trainer;
//! [`Application::run_until`] serves until a shutdown future completes, then finishes
//! in-flight commits. `main.rs` is a thin command line over it,
//! and the tests start the same application in-process.
//!
//! Layout, in layers from the bottom (`docs/architecture.md`, "Layers inside the server": a
//! module imports only from below, or from a leaf of its own layer; `tests/layers.rs` checks):
//! - [`domain`]: what the store keeps: validated episodes and their content digests,
//!   deployment measurements, the stored deployment and its events.
//! - [`deployment`]: the pure rules of which version the robots run (promotion rule,
//!   transitions, the referee's next action).
//! - [`cli`]: how the command lines report a failure; [`tls`]: HTTPS on the server's own
//!   listener (`--tls-cert`, `--tls-key`); [`readiness`]: whether this instance can commit;
//!   [`telemetry`]: the Prometheus metrics; [`hub`]: events for the dashboard (SSE), policy
//!   pushes for agents and trainer wake-ups; [`relay`]: the note that carries a commit's news
//!   to the other instances of one PostgreSQL database.
//! - [`db`]: the store on SQLite (WAL, `synchronous=FULL`) or PostgreSQL, one module per table group.
//! - [`error`]: the one API error type and its JSON envelope; [`auth`]: bearer tokens (SHA-256
//!   digests, constant-time) and per-token rate limits; [`validation`]: the checks of incoming
//!   episodes; [`settings`]: the configuration.
//! - [`writer`]: the single writer task with group commit.
//! - [`handles`]: what the server's parts share; [`trainer`]: one background training job per run.
//! - [`replay`]: a run's training re-run offline from its record (`qbatch-server replay`),
//!   its hashes checked, or under another rule or regime.
//! - [`tasks`]: the long-running loops (the deployment referee, the relay listener, the
//!   run-summary ticker, the readiness watch).
//! - [`state`]: the handlers' shared state and access checks; [`api`]: the routes, one module
//!   per resource; their JSON types are [`qbatch_core::wire`] (the robot agent uses the same
//!   ones; the `openapi` feature derives their schemas).
//! - [`startup`]: what the server answers while its store opens; this file: [`Application`].

pub mod api;
pub mod auth;
pub mod cli;
pub mod db;
pub mod deployment;
pub mod domain;
pub mod error;
pub mod handles;
pub mod hub;
pub mod readiness;
pub mod relay;
pub mod replay;
pub mod settings;
pub mod startup;
pub mod state;
pub mod tasks;
pub mod telemetry;
pub mod tls;
pub mod trainer;
pub mod validation;
pub mod writer;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;

use anyhow::Context;
use axum::serve::ListenerExt;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;

pub use settings::{Limits, Settings};
use state::AppState;
use telemetry::Telemetry;

/// A built server, listening but not yet serving.
pub struct Application {
    listener: TcpListener,
    /// The TLS configuration, when the server speaks HTTPS.
    tls: Option<Arc<rustls::ServerConfig>>,
    state: AppState,
    writer_task: tokio::task::JoinHandle<()>,
    writer_stop: CancellationToken,
}

/// A server whose listener is bound but whose store is not open yet ([`Application::bind`]).
pub struct Starting {
    listener: TcpListener,
    tls: Option<Arc<rustls::ServerConfig>>,
    settings: Settings,
    telemetry: Telemetry,
    /// The engine, and its version as far as known before the store opens.
    database: (db::Engine, Arc<str>),
}

impl Application {
    /// Binds the listener, opens and migrates the database (answering `/healthz` and
    /// `/readyz` meanwhile), starts the writer and the trainer: [`Application::bind`], then
    /// [`Starting::open`].
    pub async fn build(settings: Settings) -> anyhow::Result<Self> {
        Self::bind(settings).await?.open().await
    }

    /// Reads the TLS files, if any, and binds the listener (port 0 picks a free port);
    /// nothing is served until [`Starting::open`].
    pub async fn bind(settings: Settings) -> anyhow::Result<Starting> {
        if settings.admin_token.trim().is_empty() {
            anyhow::bail!("an admin token is required");
        }
        let tls = settings.tls.as_ref().map(tls::TlsFiles::load).transpose()?;
        let listener = match TcpListener::bind(settings.bind).await {
            Ok(listener) => listener,
            Err(e) if e.kind() == std::io::ErrorKind::AddrInUse => anyhow::bail!(
                "{} is already in use (another qbatch-server or demo?): pass --bind 127.0.0.1:0 for any free port, or --bind with another port",
                settings.bind
            ),
            Err(e) => return Err(e).with_context(|| format!("binding {}", settings.bind)),
        };
        let engine = settings.database.engine();
        let version = match engine {
            db::Engine::Sqlite => db::sqlite::bundled_version().await?,
            db::Engine::Postgres => "unknown until connected".into(),
        };
        Ok(Starting {
            listener,
            tls,
            telemetry: Telemetry::new(&settings.instance),
            settings,
            database: (engine, version.into()),
        })
    }
}

impl Starting {
    /// The address the server listens on.
    pub fn local_addr(&self) -> SocketAddr {
        self.listener
            .local_addr()
            .expect("a bound listener has an address")
    }

    /// Opens and migrates the database while answering `/healthz`, `/readyz` (not ready:
    /// migrating) and `503` to anything else ([`startup`]); then starts the writer and the
    /// trainer.
    pub async fn open(self) -> anyhow::Result<Application> {
        let Self {
            listener,
            tls,
            settings,
            telemetry,
            database,
        } = self;
        let opening = db::open(&settings.database, settings.max_db_pages);
        let (listener, store) = startup::serve_while(
            listener,
            tls.clone(),
            database,
            telemetry.readiness().clone(),
            opening,
        )
        .await;
        let store = store?;
        telemetry.readiness().opened();
        tracing::info!(
            engine = store.engine.name(),
            version = %store.version,
            database = %settings.database,
            "store open"
        );
        let hub = hub::Hub::for_instance(settings.instance.clone());
        let writer_stop = CancellationToken::new();
        let (writer, writer_task) = writer::Writer::start_with_faults(
            store.writer,
            settings.limits.write_queue,
            hub.clone(),
            writer_stop.clone(),
            writer::WriterFaults::from(settings.failpoints.active()),
            telemetry.clone(),
        );
        let handles = handles::Handles {
            readers: store.readers,
            engine: store.engine,
            writer,
            hub,
            cancel: CancellationToken::new(),
            tracker: TaskTracker::new(),
            telemetry,
        };
        let trainer = trainer::Trainer::new(handles.clone(), (&settings).into());
        let state = AppState::new(handles, settings, trainer, store.version.into());
        for id in db::runs::ids(&state.readers).await? {
            state.trainer.start_job(&id);
            state.hub.review(&id);
        }
        if let db::Target::Postgres(url) = &state.settings.database {
            tokio::spawn(tasks::relay_listener::listen(
                url.clone(),
                state.hub.clone(),
                state.trainer.clone(),
                state.cancel.clone(),
            ));
        }
        tokio::spawn(tasks::referee::run(
            state.readers.clone(),
            state.writer.clone(),
            state.hub.clone(),
            state.cancel.clone(),
        ));
        tokio::spawn(tasks::run_summaries::run(
            state.hub.clone(),
            state.readers.clone(),
            state.cancel.clone(),
        ));
        let readers = state.readers.clone();
        tokio::spawn(tasks::readiness_watch::watch(
            state.telemetry.readiness().clone(),
            move || {
                let readers = readers.clone();
                async move { db::ping(&readers).await }
            },
            tasks::readiness_watch::PING_PERIOD,
            state.cancel.clone(),
        ));
        tokio::spawn(state.telemetry.clone().upkeep(state.cancel.clone()));
        Ok(Application {
            listener,
            tls,
            state,
            writer_task,
            writer_stop,
        })
    }
}

impl Application {
    /// The address the server listens on.
    pub fn local_addr(&self) -> SocketAddr {
        self.listener
            .local_addr()
            .expect("a bound listener has an address")
    }

    /// The server's base URL: `https://ADDRESS` with TLS, else `http://ADDRESS`.
    pub fn base_url(&self) -> String {
        let scheme = if self.tls.is_some() { "https" } else { "http" };
        format!("{scheme}://{}", self.local_addr())
    }

    /// The trainer, for tests that drive it step by step.
    pub fn trainer(&self) -> trainer::Trainer {
        self.state.trainer.clone()
    }

    /// The writer, for benchmarks that read its group-commit totals ([`writer::Writer::stats`]).
    pub fn writer(&self) -> writer::Writer {
        self.state.writer.clone()
    }

    /// The database engine's version.
    pub fn database_version(&self) -> &str {
        &self.state.database_version
    }

    /// Serves until `shutdown` completes; then stops the trainer jobs and WebSocket sessions,
    /// lets in-flight requests finish, and waits for the writer to commit what was queued.
    pub async fn run_until(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> anyhow::Result<()> {
        let Self {
            listener,
            tls,
            state,
            writer_task,
            writer_stop,
        } = self;
        let cancel = state.cancel.clone();
        let tracker = state.tracker.clone();
        let readers = state.readers.clone();
        let app = api::router(state);
        let stop = cancel.clone();
        tokio::spawn(async move {
            shutdown.await;
            stop.cancel();
        });
        tracing::info!(address = %listener.local_addr()?, "serving");
        // Acknowledgements are small writes: send each at once instead of waiting for more.
        let listener = listener.tap_io(|tcp| {
            if let Err(e) = tcp.set_nodelay(true) {
                tracing::warn!(error = %e, "cannot set TCP_NODELAY");
            }
        });
        let served = tls::serve(listener, tls, app, cancel.clone().cancelled_owned()).await;
        cancel.cancel();
        tracker.close();
        tracker.wait().await;
        // Nothing submits any more: the writer commits and answers its queue, then stops.
        writer_stop.cancel();
        if let Err(e) = writer_task.await {
            tracing::error!(error = %e, "the writer task failed");
        }
        readers.close().await;
        tracing::info!("stopped");
        served.context("serving")
    }
}

/// Resolves on Ctrl-C or SIGTERM: the shutdown future for [`Application::run_until`].
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending().await,
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = terminate => {}
    }
    tracing::info!("shutdown requested");
}
