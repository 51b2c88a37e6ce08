//! The HTTP surface: one module per resource, merged here.
//!
//! | route | module | access |
//! |---|---|---|
//! | `GET /healthz`, `GET /readyz` | [`health`] | open |
//! | `GET /metrics` | [`prometheus`] | open reads |
//! | `POST /api/runs`, `GET /api/runs`, `GET /api/runs/{id}`, `POST /api/runs/{id}/token` | [`runs`] | admin to write, open reads |
//! | `POST /api/runs/{id}/episodes`, `GET .../episodes`, `GET .../episodes/{episode_id}` | [`episodes`] | run's agent to write |
//! | `POST /api/runs/{id}/import` | [`import`]: episodes as the export writes them | admin |
//! | `GET /api/runs/{id}/ws` | [`ws`] | run's agent |
//! | `GET /api/runs/{id}/policy`, `GET .../policies`, `GET .../policies/{version}` | [`policies`] | open reads |
//! | `GET /api/runs/{id}/metrics` | [`metrics`] | open reads |
//! | `GET /api/runs/{id}/versions` | [`versions`] | open reads |
//! | `GET /api/runs/{id}/assignment` | [`deployment`] | run's agent |
//! | `GET /api/runs/{id}/deployment/events` | [`deployment`] | open reads |
//! | `POST /api/runs/{id}/deployment/pin`, `.../unpin`, `.../rollback` | [`deployment`] | admin |
//! | `GET /api/events` | [`events`] | open reads |
//! | `GET /api/openapi.json` | [`openapi`] | open |
//! | everything else | [`web`]: the dashboard's files (embedded, or `--web-dir`) | open |

pub mod deployment;
pub mod episodes;
pub mod events;
pub mod health;
pub mod import;
pub mod metrics;
pub mod openapi;
pub mod policies;
pub mod prometheus;
pub mod runs;
pub mod versions;
pub mod web;
pub mod ws;

use axum::Router;
use axum::extract::DefaultBodyLimit;
use tower_http::trace::TraceLayer;

use crate::error::ApiError;
use crate::state::AppState;

/// The whole application router.
pub fn router(state: AppState) -> Router {
    let api = Router::new()
        .merge(runs::router())
        .merge(episodes::router())
        .merge(import::router())
        .merge(policies::router())
        .merge(metrics::router())
        .merge(versions::router())
        .merge(deployment::router())
        .merge(ws::router())
        .merge(events::router())
        .merge(openapi::router())
        .fallback(api_not_found);
    let body_limit = state.settings.limits.max_body_bytes;
    let telemetry = state.telemetry.clone();
    Router::new()
        .merge(health::router())
        .merge(prometheus::router())
        .nest("/api", api)
        .fallback(web::serve)
        .layer(DefaultBodyLimit::max(body_limit))
        .layer(axum::middleware::from_fn_with_state(
            telemetry,
            prometheus::time_request,
        ))
        .layer(TraceLayer::new_for_http())
        .with_state(state)
}

async fn api_not_found() -> ApiError {
    ApiError::NotFound("no such API route".into())
}
