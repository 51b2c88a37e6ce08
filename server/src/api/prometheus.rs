//! `/metrics`: this instance's metrics in the Prometheus text format ([`crate::telemetry`]).

use std::time::Instant;

use axum::Router;
use axum::extract::{MatchedPath, Request, State};
use axum::http::{HeaderMap, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::get;

use crate::error::{ApiError, ErrorBody};
use crate::state::AppState;
use crate::telemetry::Telemetry;

/// The content type of the Prometheus text exposition format.
pub const CONTENT_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";

/// The routes of this module.
pub fn router() -> Router<AppState> {
    Router::new().route("/metrics", get(scrape))
}

/// Counters, gauges and histograms of ingestion, the writer, WebSocket sessions and the
/// trainer (read access: open unless `--private-reads`, then the admin token).
#[utoipa::path(get, path = "/metrics", tag = "health",
    responses((status = 200, description = "the Prometheus text exposition format", content_type = "text/plain"),
        (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)))]
pub async fn scrape(
    State(state): State<AppState>,
    headers: HeaderMap,
) -> Result<impl IntoResponse, ApiError> {
    state.reader(&headers).await?;
    let (depth, capacity) = state.writer.queued();
    let text = state
        .telemetry
        .render(depth, capacity, state.ready().is_ok());
    Ok(([(header::CONTENT_TYPE, CONTENT_TYPE)], text))
}

/// Middleware: times each request into [`crate::telemetry::HTTP_SECONDS`], labelled with its
/// route's template (`other` for the dashboard's files and unknown paths), so the label set
/// stays bounded. A WebSocket upgrade counts until its `101`.
pub async fn time_request(
    State(telemetry): State<Telemetry>,
    request: Request,
    next: Next,
) -> Response {
    let began = Instant::now();
    let method = request.method().clone();
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map_or("other", MatchedPath::as_str)
        .to_string();
    let response = next.run(request).await;
    telemetry.http_request(
        method.as_str(),
        &route,
        response.status().as_u16(),
        began.elapsed(),
    );
    response
}
