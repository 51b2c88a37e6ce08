//! `/api/runs/{id}/episodes`: upload whole episodes (agent token), list and show them;
//! `/api/runs/{id}/export`: all of them, streamed as NDJSON.

use axum::body::Body;
use axum::extract::{FromRequest, Request, State};
use axum::http::{HeaderMap, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use futures::TryStreamExt;
use qbatch_core::FieldError;
use serde::Deserialize;
use tower_http::compression::CompressionLayer;
use utoipa::IntoParams;

use crate::db;
use crate::error::{ApiError, ApiJson, ApiPath, ApiQuery, ErrorBody, ErrorCode};
use crate::state::AppState;
use crate::telemetry::Route;
use crate::validation;
use qbatch_core::wire::{
    EpisodeDetail, EpisodeId, EpisodeList, RunId, StoredAs, UploadRequest, UploadResult,
};

/// Most episodes in one listing page.
pub const MAX_PAGE: u32 = 1000;

/// The routes of this module.
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/runs/{id}/episodes", get(list).post(upload))
        .route("/runs/{id}/episodes/{episode_id}", get(show))
        .route(
            "/runs/{id}/export",
            get(export).layer(CompressionLayer::new().gzip(true)),
        )
}

/// The media type of an export.
pub const NDJSON: &str = "application/x-ndjson";

/// Upload episodes (the run's agent token). Answered after the commit; idempotent per episode id.
#[utoipa::path(post, path = "/api/runs/{id}/episodes", tag = "episodes",
    params(("id" = String, Path, description = "run id")), request_body = UploadRequest,
    security(("agent" = [])),
    responses((status = 200, body = UploadResult), (status = 400, body = ErrorBody), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody),
        (status = 413, body = ErrorBody), (status = 503, body = ErrorBody), (status = 507, body = ErrorBody)))]
pub async fn upload(
    State(state): State<AppState>,
    headers: HeaderMap,
    ApiPath(id): ApiPath<RunId>,
    request: Request,
) -> Result<Json<UploadResult>, ApiError> {
    let access = state.agent(&headers, &id).await?;
    let ApiJson(body) = ApiJson::<UploadRequest>::from_request(request, &()).await?;
    let max = state.settings.limits.max_episodes_per_upload;
    if body.episodes.is_empty() {
        return Err(ApiError::field(
            ErrorCode::InvalidRequest,
            FieldError::new("episodes", "at least one episode is needed"),
        ));
    }
    if body.episodes.len() > max {
        return Err(ApiError::TooLarge(format!(
            "episodes: at most {max} per upload, got {}",
            body.episodes.len()
        )));
    }
    let valid = body
        .episodes
        .into_iter()
        .enumerate()
        .map(|(i, e)| validation::validate_upload(&access.spec, e, &format!("episodes[{i}]")))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| ApiError::field(ErrorCode::InvalidEpisode, e))?;
    let lengths: Vec<u64> = valid.iter().map(|e| e.episode.len() as u64).collect();
    let statuses = state
        .writer
        .store_episodes(id, valid)
        .await
        .map_err(|e| e.into_api(state.settings.limits.retry_after))?;
    // One status per episode, in the upload's order.
    let (stored, transitions) = statuses
        .iter()
        .zip(&lengths)
        .filter(|(s, _)| s.status == StoredAs::Stored)
        .fold((0, 0), |(n, t), (_, len)| (n + 1, t + len));
    state.telemetry.stored(Route::Http, stored, transitions);
    Ok(Json(UploadResult {
        stored,
        duplicates: statuses.len() as u64 - stored,
        episodes: statuses,
    }))
}

/// Paging of the episode listing.
#[derive(Debug, Deserialize, IntoParams)]
pub struct Page {
    /// Most episodes to return (default 50, at most 1000).
    pub limit: Option<u32>,
    /// Only episodes with an index below this one.
    pub before: Option<u64>,
}

/// The run's episodes, newest first.
#[utoipa::path(get, path = "/api/runs/{id}/episodes", tag = "episodes",
    params(("id" = String, Path, description = "run id"), Page),
    responses((status = 200, body = EpisodeList), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn list(
    State(state): State<AppState>,
    headers: HeaderMap,
    ApiPath(id): ApiPath<RunId>,
    ApiQuery(page): ApiQuery<Page>,
) -> Result<Json<EpisodeList>, ApiError> {
    state.reader(&headers).await?;
    state.spec(&id).await?;
    let limit = page.limit.unwrap_or(50);
    if limit == 0 || limit > MAX_PAGE {
        return Err(ApiError::field(
            ErrorCode::InvalidRequest,
            FieldError::new("limit", format!("must be in [1, {MAX_PAGE}], got {limit}")),
        ));
    }
    let episodes = db::episodes::list(&state.readers, &id, limit, page.before).await?;
    Ok(Json(EpisodeList { episodes }))
}

/// One stored episode in full.
#[utoipa::path(get, path = "/api/runs/{id}/episodes/{episode_id}", tag = "episodes",
    params(("id" = String, Path, description = "run id"), ("episode_id" = String, Path, description = "episode id")),
    responses((status = 200, body = EpisodeDetail), (status = 404, body = ErrorBody)))]
pub async fn show(
    State(state): State<AppState>,
    headers: HeaderMap,
    ApiPath((id, episode_id)): ApiPath<(RunId, EpisodeId)>,
) -> Result<Json<EpisodeDetail>, ApiError> {
    state.reader(&headers).await?;
    state.spec(&id).await?;
    let episode_id = uuid::Uuid::parse_str(episode_id.as_str())
        .map(EpisodeId::from)
        .map_err(|_| ApiError::NotFound(format!("no episode {episode_id}")))?;
    db::episodes::detail(&state.readers, &id, &episode_id)
        .await?
        .map(Json)
        .ok_or_else(|| ApiError::NotFound(format!("no episode {episode_id} in run {id}")))
}

/// Where an export starts.
#[derive(Debug, Deserialize, IntoParams)]
pub struct ExportFrom {
    /// Only episodes with an index above this one: the last index received, to resume.
    pub after: Option<u64>,
}

/// Every stored episode of the run in storage order, one JSON object per line (as
/// `GET .../episodes/{episode_id}` shows it), streamed from the database a page at a time;
/// gzip when the request accepts it.
#[utoipa::path(get, path = "/api/runs/{id}/export", tag = "episodes",
    params(("id" = String, Path, description = "run id"), ExportFrom),
    responses((status = 200, content_type = "application/x-ndjson", body = EpisodeDetail,
        description = "one EpisodeDetail per line"),
        (status = 400, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn export(
    State(state): State<AppState>,
    headers: HeaderMap,
    ApiPath(id): ApiPath<RunId>,
    ApiQuery(from): ApiQuery<ExportFrom>,
) -> Result<Response, ApiError> {
    state.reader(&headers).await?;
    state.spec(&id).await?;
    let run = id.clone();
    let lines = db::export::ndjson(state.readers.clone(), id, from.after).map_err(move |e| {
        // The status is sent: a failure can only cut the body short, which the client sees.
        tracing::warn!(run = %run, error = %format!("{e:#}"), "an export stopped");
        std::io::Error::other(format!("{e:#}"))
    });
    Ok(([(header::CONTENT_TYPE, NDJSON)], Body::from_stream(lines)).into_response())
}
