//! The SQLite store: one write connection (owned by [`crate::writer`]) and a pool of readers.
//!
//! The journal is WAL with `synchronous=FULL`, both set explicitly (sqlx sets neither to these
//! values for us): a committed transaction survives a power cut, and readers never block the
//! writer. Schema changes are the plain SQL files in `migrations/`, applied at start.
//!
//! Layout: [`runs`], [`episodes`] (stored and open ones), [`policies`], [`metrics`],
//! [`versions`] (per-version measurements), [`deployments`] (champion, events, agent slots); [`tx`]
//! the writer's transactions and savepoints; [`codec`] packs f32/u32 arrays into little-endian
//! BLOBs.

pub mod codec;
pub mod deployments;
pub mod episodes;
pub mod metrics;
pub mod policies;
pub mod runs;
pub mod tx;
pub mod versions;

use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

use anyhow::Context;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::{ConnectOptions, Connection, SqliteConnection};

/// The embedded migrations.
pub static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations");

/// SQL for "now" as RFC 3339 with milliseconds, UTC.
pub const NOW: &str = "strftime('%Y-%m-%dT%H:%M:%fZ', 'now')";

/// The rows of `select` followed by ` IN (?, ?, ...)` with `ids` bound (no query for no ids):
/// the lookups made once for a batch.
pub(crate) async fn fetch_in(
    e: impl sqlx::SqliteExecutor<'_>,
    select: &str,
    ids: &[&str],
) -> anyhow::Result<Vec<sqlx::sqlite::SqliteRow>> {
    if ids.is_empty() {
        return Ok(Vec::new());
    }
    let mut query = sqlx::QueryBuilder::new(select);
    query.push(" IN (");
    let mut list = query.separated(", ");
    for id in ids {
        list.push_bind(*id);
    }
    query.push(")");
    Ok(query.build().fetch_all(e).await?)
}

/// The opened store.
pub struct Store {
    /// The single write connection; the writer task takes it.
    pub writer: SqliteConnection,
    /// Read-only connections for handlers and the trainer.
    pub readers: SqlitePool,
    /// The bundled SQLite library's version.
    pub sqlite_version: String,
}

fn options(path: &Path) -> anyhow::Result<SqliteConnectOptions> {
    let url = format!("sqlite://{}", path.display());
    Ok(SqliteConnectOptions::from_str(&url)
        .with_context(|| format!("database path {}", path.display()))?
        .journal_mode(SqliteJournalMode::Wal)
        .synchronous(SqliteSynchronous::Full)
        .foreign_keys(true)
        .busy_timeout(Duration::from_secs(10))
        .disable_statement_logging())
}

/// Opens (creating if needed) and migrates the database, then opens the readers.
///
/// An existing file is first checked, read-only, to be a qbatch database this build can use
/// ([`check_is_ours`]), so another program's database is never migrated or switched to WAL.
///
/// `max_pages` caps the file size (SQLite `max_page_count`), to test a full disk.
pub async fn open(path: &Path, max_pages: Option<u64>) -> anyhow::Result<Store> {
    if path.exists() {
        check_is_ours(path).await?;
    }
    let mut writer = options(path)?
        .create_if_missing(true)
        .connect()
        .await
        .with_context(|| format!("opening {}", path.display()))?;
    MIGRATOR
        .run(&mut writer)
        .await
        .context("applying migrations")?;
    // A crash mid-fit leaves "training" behind; nothing trains before the trainer starts.
    sqlx::query("UPDATE runs SET trainer_state = 'idle', trainer_detail = NULL WHERE trainer_state = 'training'")
        .execute(&mut writer)
        .await
        .context("resetting trainer states")?;
    if let Some(pages) = max_pages {
        sqlx::query(&format!("PRAGMA max_page_count = {pages}"))
            .execute(&mut writer)
            .await
            .context("setting max_page_count")?;
    }
    let sqlite_version: String = sqlx::query_scalar("SELECT sqlite_version()")
        .fetch_one(&mut writer)
        .await?;
    let readers = SqlitePoolOptions::new()
        .max_connections(4)
        .min_connections(1)
        .connect_with(options(path)?.read_only(true))
        .await
        .context("opening the read pool")?;
    Ok(Store {
        writer,
        readers,
        sqlite_version,
    })
}

/// The version of the first migration: every qbatch database has it applied.
fn first_migration() -> i64 {
    MIGRATOR.iter().map(|m| m.version).min().unwrap_or(0)
}

/// Refuses, with a message that says what to do, an existing file that is not an SQLite
/// database, an SQLite database of another program, or a qbatch database with migrations newer
/// than this build knows. Opens the file read-only and changes nothing.
pub async fn check_is_ours(path: &Path) -> anyhow::Result<()> {
    let shown = path.display();
    let fix = "pass --db with a new file name or an existing qbatch database";
    let mut probe = SqliteConnectOptions::new()
        .filename(path)
        .read_only(true)
        .disable_statement_logging()
        .connect()
        .await
        .with_context(|| format!("opening {shown}"))?;
    let tables: Result<Vec<String>, sqlx::Error> = sqlx::query_scalar(
        "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%'",
    )
    .fetch_all(&mut probe)
    .await;
    let tables = match tables {
        Ok(t) => t,
        Err(sqlx::Error::Database(e)) if e.code().as_deref() == Some("26") => {
            anyhow::bail!("{shown} is not a qbatch database (not an SQLite file at all); {fix}")
        }
        Err(e) => return Err(e).with_context(|| format!("reading {shown}")),
    };
    if tables.is_empty() {
        return Ok(());
    }
    let applied: Vec<i64> = if tables.iter().any(|t| t == "_sqlx_migrations") {
        sqlx::query_scalar("SELECT version FROM _sqlx_migrations WHERE success")
            .fetch_all(&mut probe)
            .await
            .with_context(|| format!("reading the schema version of {shown}"))?
    } else {
        Vec::new()
    };
    probe.close().await.ok();
    if !applied.contains(&first_migration()) {
        anyhow::bail!(
            "{shown} is an SQLite database of another program, not a qbatch database (it has tables but not qbatch's schema); {fix}"
        );
    }
    let known = MIGRATOR.iter().map(|m| m.version).max().unwrap_or(0);
    if let Some(newer) = applied.iter().copied().filter(|v| *v > known).max() {
        anyhow::bail!(
            "{shown} was written by a newer qbatch (schema version {newer}; this build knows up to {known}): run a newer qbatch-server on it, or pass --db with another file"
        );
    }
    Ok(())
}

/// The bundled SQLite library's version, from an in-memory database (no store needed).
pub async fn sqlite_version() -> anyhow::Result<String> {
    let mut conn = SqliteConnectOptions::from_str("sqlite::memory:")?
        .connect()
        .await?;
    Ok(sqlx::query_scalar("SELECT sqlite_version()")
        .fetch_one(&mut conn)
        .await?)
}

/// Whether the database answers a trivial query.
pub async fn ping(e: impl sqlx::SqliteExecutor<'_>) -> anyhow::Result<()> {
    let _: i64 = sqlx::query_scalar("SELECT 1").fetch_one(e).await?;
    Ok(())
}

/// The pragmas that matter for durability, as the connection reports them.
pub async fn durability(conn: &mut SqliteConnection) -> anyhow::Result<(String, i64)> {
    let mode: String = sqlx::query_scalar("PRAGMA journal_mode")
        .fetch_one(&mut *conn)
        .await?;
    let sync: i64 = sqlx::query_scalar("PRAGMA synchronous")
        .fetch_one(&mut *conn)
        .await?;
    Ok((mode, sync))
}

/// Runs `PRAGMA integrity_check` and returns its first line (`ok` when sound).
pub async fn integrity_check(conn: &mut SqliteConnection) -> anyhow::Result<String> {
    Ok(sqlx::query_scalar("PRAGMA integrity_check")
        .fetch_one(conn)
        .await?)
}

/// Closes the write connection cleanly (checkpointing the WAL).
pub async fn close(writer: SqliteConnection) {
    if let Err(e) = writer.close().await {
        tracing::warn!(error = %e, "closing the write connection");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn the_store_runs_in_wal_with_full_sync() {
        let dir = tempfile::tempdir().unwrap();
        let mut store = open(&dir.path().join("t.sqlite"), None).await.unwrap();
        let (mode, sync) = durability(&mut store.writer).await.unwrap();
        assert_eq!(mode, "wal");
        assert_eq!(sync, 2, "synchronous=FULL is 2");
        assert!(store.sqlite_version.starts_with('3'));
        assert_eq!(integrity_check(&mut store.writer).await.unwrap(), "ok");
    }

    #[tokio::test]
    async fn open_steps_move_to_a_clustered_table_with_their_rows() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.sqlite");
        let mut conn = options(&path)
            .unwrap()
            .create_if_missing(true)
            .connect()
            .await
            .unwrap();
        sqlx::raw_sql(include_str!("../../../migrations/20261213000001_init.sql"))
            .execute(&mut conn)
            .await
            .unwrap();
        sqlx::raw_sql(
            "INSERT INTO runs (id, name, task, rule, spec, seed, agent_token_sha256, created_at)
                 VALUES ('r', 'r', 'rotate', 'q-batch', '{}', 1, x'00', 'now');
             INSERT INTO open_episodes (id, run_id, agent, created_at) VALUES ('e', 'r', 'a', 'now');
             INSERT INTO open_steps VALUES ('e', 0, x'0000803f', 1, 0.5), ('e', 1, x'00000040', 2, 0.25);",
        )
        .execute(&mut conn)
        .await
        .unwrap();
        sqlx::raw_sql(include_str!(
            "../../../migrations/20261213000002_open_steps_without_rowid.sql"
        ))
        .execute(&mut conn)
        .await
        .unwrap();
        let table: String =
            sqlx::query_scalar("SELECT sql FROM sqlite_master WHERE name = 'open_steps'")
                .fetch_one(&mut conn)
                .await
                .unwrap();
        assert!(table.ends_with("WITHOUT ROWID"), "{table}");
        let rows: Vec<(String, i64, Vec<u8>, i64, f64)> = sqlx::query_as(
            "SELECT episode_id, step, state, action, cost FROM open_steps ORDER BY step",
        )
        .fetch_all(&mut conn)
        .await
        .unwrap();
        assert_eq!(
            rows,
            [
                ("e".into(), 0, vec![0, 0, 0x80, 0x3f], 1, 0.5),
                ("e".into(), 1, vec![0, 0, 0, 0x40], 2, 0.25)
            ]
        );
        sqlx::query("DELETE FROM open_episodes")
            .execute(&mut conn)
            .await
            .unwrap();
        let left: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM open_steps")
            .fetch_one(&mut conn)
            .await
            .unwrap();
        assert_eq!(left, 0, "deleting the episode still cascades to its steps");
    }
}
