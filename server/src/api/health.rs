//! `/healthz`: liveness (the process serves), with the database engine and its version; `/readyz`:
//! readiness (this instance can commit, [`crate::readiness`]), for load balancers.
//!
//! Both answer from the moment the listener is bound, while the store still opens
//! ([`crate::startup`]), and never need a token.

use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};

use crate::db::Engine;
use crate::state::AppState;
use qbatch_core::wire::{Health, Ready};

/// The routes of this module.
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/healthz", get(health))
        .route("/readyz", get(ready))
}

/// The liveness answer, with the engine and its version.
pub fn alive(engine: Engine, version: &str) -> Json<Health> {
    Json(Health {
        status: "ok".into(),
        version: env!("CARGO_PKG_VERSION").into(),
        database: engine.name().into(),
        database_version: version.into(),
        sqlite_version: (engine == Engine::Sqlite).then(|| version.into()),
    })
}

/// The readiness answer: `200 {"ready": true}`, or `503` with the reason.
pub fn readiness(check: Result<(), String>) -> Response {
    match check {
        Ok(()) => Json(Ready {
            ready: true,
            reason: None,
        })
        .into_response(),
        Err(reason) => (
            StatusCode::SERVICE_UNAVAILABLE,
            Json(Ready {
                ready: false,
                reason: Some(reason),
            }),
        )
            .into_response(),
    }
}

/// `ok` while the process serves, whatever the database's state (`/readyz` says that).
#[utoipa::path(get, path = "/healthz", tag = "health", responses((status = 200, body = Health)))]
pub async fn health(State(state): State<AppState>) -> Json<Health> {
    alive(state.engine, &state.database_version)
}

/// Whether this instance can commit: not while the store opens, the database does not answer,
/// a commit has just failed, or the server shuts down.
#[utoipa::path(get, path = "/readyz", tag = "health",
    responses((status = 200, body = Ready), (status = 503, body = Ready)))]
pub async fn ready(State(state): State<AppState>) -> Response {
    readiness(state.ready())
}
