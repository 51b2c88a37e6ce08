//! The write connection's transactions: the writer's group is one `BEGIN IMMEDIATE`
//! transaction, and each of its commands runs inside a named SAVEPOINT of it.

use sqlx::SqliteConnection;

async fn exec(conn: &mut SqliteConnection, sql: &str) -> anyhow::Result<()> {
    sqlx::query(sql).execute(conn).await?;
    Ok(())
}

/// Starts a write transaction, taking the write lock now rather than at the first write.
pub async fn begin_immediate(conn: &mut SqliteConnection) -> anyhow::Result<()> {
    exec(conn, "BEGIN IMMEDIATE").await
}

/// Commits the transaction.
pub async fn commit(conn: &mut SqliteConnection) -> anyhow::Result<()> {
    exec(conn, "COMMIT").await
}

/// Rolls the whole transaction back.
pub async fn rollback(conn: &mut SqliteConnection) -> anyhow::Result<()> {
    exec(conn, "ROLLBACK").await
}

/// A savepoint of the transaction: what is done inside it can be undone alone.
#[derive(Debug, Clone, Copy)]
pub enum Savepoint {
    /// One command.
    Command,
    /// Several uploads stored with one set of statements.
    Uploads,
}

impl Savepoint {
    fn name(self) -> &'static str {
        match self {
            Self::Command => "command",
            Self::Uploads => "uploads",
        }
    }

    /// Opens the savepoint.
    pub async fn open(self, conn: &mut SqliteConnection) -> anyhow::Result<()> {
        exec(conn, &format!("SAVEPOINT {}", self.name())).await
    }

    /// Keeps what was done since it was opened, and closes it.
    pub async fn release(self, conn: &mut SqliteConnection) -> anyhow::Result<()> {
        exec(conn, &format!("RELEASE {}", self.name())).await
    }

    /// Undoes what was done since it was opened, and closes it.
    pub async fn undo(self, conn: &mut SqliteConnection) -> anyhow::Result<()> {
        exec(conn, &format!("ROLLBACK TO {}", self.name())).await?;
        self.release(conn).await
    }
}
