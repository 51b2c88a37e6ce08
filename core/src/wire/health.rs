//! `GET /healthz` (liveness) and `GET /readyz` (readiness).

use serde::{Deserialize, Serialize};

/// The answer of `GET /healthz`.
#[derive(Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Health {
    /// Always `ok` when the server answers.
    pub status: String,
    /// The server's version.
    pub version: String,
    /// The database engine: `sqlite` or `postgres`.
    pub database: String,
    /// The engine's version (the bundled SQLite library's, or the PostgreSQL server's).
    pub database_version: String,
    /// The bundled SQLite library's version, on SQLite.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sqlite_version: Option<String>,
}

/// The answer of `GET /readyz`: `200` with `{"ready": true}` when the instance can commit,
/// `503` with `ready: false` and the reason otherwise.
#[derive(Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Ready {
    /// Whether the instance can commit.
    pub ready: bool,
    /// Why not (`migrating: ...`, `database unreachable: ...`, `commit failed: ...`,
    /// `shutting down`); absent when ready.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}
