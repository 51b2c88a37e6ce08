//! `/healthz`: liveness, with the database engine and its version.

use axum::extract::State;
use axum::routing::get;
use axum::{Json, Router};

use crate::error::ApiError;
use crate::state::AppState;
use qbatch_core::wire::Health;

/// The routes of this module.
pub fn router() -> Router<AppState> {
    Router::new().route("/healthz", get(health))
}

/// `ok` when the server answers and the database reads.
#[utoipa::path(get, path = "/healthz", tag = "health", responses((status = 200, body = Health)))]
pub async fn health(State(state): State<AppState>) -> Result<Json<Health>, ApiError> {
    crate::db::ping(&state.readers).await?;
    Ok(Json(Health {
        status: "ok".into(),
        version: env!("CARGO_PKG_VERSION").into(),
        database: state.engine.name().into(),
        database_version: state.database_version.to_string(),
        sqlite_version: (state.engine == crate::db::Engine::Sqlite)
            .then(|| state.database_version.to_string()),
    }))
}
