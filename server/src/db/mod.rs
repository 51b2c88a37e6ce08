//! The store, on SQLite (the embedded default: one file) or PostgreSQL (several server
//! instances on one database): one write connection (owned by [`crate::writer`]) and a pool of
//! readers, over sqlx's `Any` driver so that every statement is written once for both.
//!
//! What differs between the engines lives in [`sqlite`] and [`postgres`]: how a connection is
//! opened and made durable (SQLite: WAL with `synchronous=FULL`; PostgreSQL:
//! `synchronous_commit=on`), the migrations (`migrations/sqlite/`, `migrations/postgres/`,
//! applied at start), how a write transaction begins and locks rows, and the database's clock.
//! [`sql`] holds what keeps the shared statements portable.
//!
//! Layout: [`runs`], [`episodes`] (stored and open ones), [`policies`], [`metrics`],
//! [`versions`] (per-version measurements), [`deployments`] (champion, events, agent slots),
//! [`leases`] (which instance trains a run); [`tx`] the writer's transactions and savepoints;
//! [`codec`] packs f32/u32 arrays into little-endian BLOBs.

pub mod codec;
pub mod deployments;
pub mod episodes;
pub mod leases;
pub mod metrics;
pub mod policies;
pub mod postgres;
pub mod runs;
pub mod sql;
pub mod sqlite;
pub mod tx;
pub mod versions;

use std::fmt;
use std::path::{Path, PathBuf};

use sqlx::any::AnyRow;
use sqlx::{AnyConnection, AnyPool};
use sqlx::{AnyExecutor, Connection};

/// Where the store is: an SQLite file or a PostgreSQL database.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Target {
    /// An SQLite database file (created when missing).
    Sqlite(PathBuf),
    /// A `postgres://` or `postgresql://` URL.
    Postgres(String),
}

impl Target {
    /// Reads `--db`: a `postgres://`/`postgresql://` URL, an `sqlite://` URL, or a file path.
    pub fn parse(text: &str) -> Self {
        if text.starts_with("postgres://") || text.starts_with("postgresql://") {
            Self::Postgres(text.to_string())
        } else if let Some(path) = text.strip_prefix("sqlite://") {
            Self::Sqlite(PathBuf::from(path))
        } else {
            Self::Sqlite(PathBuf::from(text))
        }
    }

    /// The engine it names.
    pub fn engine(&self) -> Engine {
        match self {
            Self::Sqlite(_) => Engine::Sqlite,
            Self::Postgres(_) => Engine::Postgres,
        }
    }
}

/// Shown without a PostgreSQL password.
impl fmt::Display for Target {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Sqlite(path) => write!(f, "{}", path.display()),
            Self::Postgres(url) => f.write_str(&postgres::without_password(url)),
        }
    }
}

impl From<&Path> for Target {
    fn from(path: &Path) -> Self {
        Self::Sqlite(path.to_path_buf())
    }
}

impl From<&PathBuf> for Target {
    fn from(path: &PathBuf) -> Self {
        Self::Sqlite(path.clone())
    }
}

impl From<PathBuf> for Target {
    fn from(path: PathBuf) -> Self {
        Self::Sqlite(path)
    }
}

impl From<&Target> for Target {
    fn from(target: &Target) -> Self {
        target.clone()
    }
}

/// The database engine of a store.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Engine {
    /// Embedded SQLite.
    Sqlite,
    /// PostgreSQL.
    Postgres,
}

impl Engine {
    /// The engine behind a connection.
    pub fn of(conn: &AnyConnection) -> Self {
        if conn.backend_name() == "PostgreSQL" {
            Self::Postgres
        } else {
            Self::Sqlite
        }
    }

    /// Its name, as `/healthz` shows it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Sqlite => "sqlite",
            Self::Postgres => "postgres",
        }
    }
}

/// The write connection and where it leads, so that a lost PostgreSQL connection is opened again.
pub struct WriteConnection {
    /// The connection.
    pub conn: AnyConnection,
    target: Target,
}

impl WriteConnection {
    /// Replaces the connection with a new one to the same database.
    pub async fn reconnect(&mut self) -> anyhow::Result<()> {
        let conn = match &self.target {
            Target::Sqlite(path) => sqlite::connect_writer(path).await?,
            Target::Postgres(url) => postgres::connect_writer(url).await?,
        };
        self.conn = conn;
        Ok(())
    }

    /// Closes the connection cleanly (checkpointing SQLite's WAL).
    pub async fn close(self) {
        if let Err(e) = self.conn.close().await {
            tracing::warn!(error = %e, "closing the write connection");
        }
    }
}

/// The opened store.
pub struct Store {
    /// The single write connection; the writer task takes it.
    pub writer: WriteConnection,
    /// Connections for handlers and the trainer (read-only on SQLite).
    pub readers: AnyPool,
    /// Its engine.
    pub engine: Engine,
    /// The engine's version (the bundled SQLite library's, or the PostgreSQL server's).
    pub version: String,
}

/// Opens (creating if needed) and migrates the database, then opens the readers.
///
/// An existing database is first checked to be a qbatch database this build can use
/// ([`check_is_ours`]), so another program's database is never migrated.
///
/// `max_pages` caps an SQLite file's size (`max_page_count`), to test a full disk.
pub async fn open(target: impl Into<Target>, max_pages: Option<u64>) -> anyhow::Result<Store> {
    let target = target.into();
    let (writer, readers, version) = match &target {
        Target::Sqlite(path) => sqlite::open(path, max_pages).await?,
        Target::Postgres(url) => postgres::open(url).await?,
    };
    Ok(Store {
        writer: WriteConnection {
            conn: writer,
            target: target.clone(),
        },
        readers,
        engine: target.engine(),
        version,
    })
}

/// Connection options for `url` over the `Any` driver. sqlx's drivers are installed first (once
/// per process), so a connection made from these options works whichever entry point asked.
fn any_options(url: &str) -> Result<sqlx::any::AnyConnectOptions, sqlx::Error> {
    sqlx::any::install_default_drivers();
    url.parse()
}

/// The version of the first migration of `migrator`: every qbatch database has it applied.
fn first_migration(migrator: &sqlx::migrate::Migrator) -> i64 {
    migrator.iter().map(|m| m.version).min().unwrap_or(0)
}

/// Refuses, with a message that says what to do, a database of another program (tables but
/// not qbatch's first migration) or a qbatch database with migrations newer than this build
/// knows. `tables` are the database's table names, `applied` its applied migration versions;
/// `kind` names the engine's databases in the message ("an SQLite database").
fn check_schema(
    shown: &str,
    kind: &str,
    fix: &str,
    migrator: &sqlx::migrate::Migrator,
    tables: &[String],
    applied: &[i64],
) -> anyhow::Result<()> {
    if tables.is_empty() {
        return Ok(());
    }
    if !applied.contains(&first_migration(migrator)) {
        anyhow::bail!(
            "{shown} is {kind} of another program, not a qbatch database (it has tables but not qbatch's schema); {fix}"
        );
    }
    let known = migrator.iter().map(|m| m.version).max().unwrap_or(0);
    if let Some(newer) = applied.iter().copied().filter(|v| *v > known).max() {
        anyhow::bail!(
            "{shown} was written by a newer qbatch (schema version {newer}; this build knows up to {known}): run a newer qbatch-server on it, or pass --db with another database"
        );
    }
    Ok(())
}

pub use sqlite::check_is_ours;

/// The rows of `select` followed by ` IN ($1, $2, ...)` with `ids` bound (no query for no
/// ids): the lookups made once for a batch.
pub(crate) async fn fetch_in(
    e: impl AnyExecutor<'_>,
    select: &str,
    ids: &[&str],
) -> anyhow::Result<Vec<AnyRow>> {
    fetch_in_then(e, select, ids, "").await
}

/// [`fetch_in`] with `tail` after the list (an `ORDER BY`, a `FOR UPDATE`).
pub(crate) async fn fetch_in_then(
    e: impl AnyExecutor<'_>,
    select: &str,
    ids: &[&str],
    tail: &str,
) -> anyhow::Result<Vec<AnyRow>> {
    if ids.is_empty() {
        return Ok(Vec::new());
    }
    let sql = format!("{select} IN {}{tail}", sql::values(1, ids.len(), 1));
    let mut query = sqlx::query(&sql);
    for id in ids {
        query = query.bind(*id);
    }
    Ok(query.fetch_all(e).await?)
}

/// Whether the database answers a trivial query.
pub async fn ping(e: impl AnyExecutor<'_>) -> anyhow::Result<()> {
    let _: i64 = sqlx::query_scalar("SELECT CAST(1 AS BIGINT)")
        .fetch_one(e)
        .await?;
    Ok(())
}
