//! `/api/runs/{id}/assignment` and `/api/runs/{id}/deployment/...`: what each agent runs, the
//! deployment's events, and the admin controls (pin, unpin, rollback).

use std::time::Duration;

use axum::extract::State;
use axum::http::HeaderMap;
use axum::routing::{get, post};
use axum::{Json, Router};
use qbatch_core::FieldError;
use serde::Deserialize;
use sqlx::AnyPool;
use utoipa::IntoParams;

use crate::db;
use crate::deployment::transition::Action;
use crate::domain::Stored;
use crate::error::{ApiError, ApiJson, ApiPath, ApiQuery, ErrorBody, ErrorCode};
use crate::state::AppState;
use crate::validation::valid_agent_name;
use crate::writer::{AgentKey, Sighting, Writer};
use qbatch_core::wire::{
    AgentName, AssignmentAnswer, DeploymentEvent, DeploymentEventList, PinRequest, RunId,
};

/// The routes of this module.
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/runs/{id}/assignment", get(assignment))
        .route("/runs/{id}/deployment/events", get(events))
        .route("/runs/{id}/deployment/pin", post(pin))
        .route("/runs/{id}/deployment/unpin", post(unpin))
        .route("/runs/{id}/deployment/rollback", post(rollback))
}

/// Who asks for an assignment, and for which of its episodes.
#[derive(Debug, Deserialize, IntoParams)]
pub struct AssignmentQuery {
    /// The agent's name (as in the WebSocket `hello`), 1 to 64 printable characters.
    #[param(value_type = String)]
    pub agent: AgentName,
    /// The agent's episode counter (from 0) to assign.
    pub episode: Option<u64>,
    /// Whether the agent's robot has a baseline controller (`true` or `false`): without one,
    /// its baseline episodes are assigned exploration, and a run none of whose agents says
    /// `true` judges its first version alone.
    pub baseline: Option<bool>,
}

/// The agent's slot (given on its first call), the run's deployment and, for `episode=K`, the
/// assignment of the agent's episode K (the run's agent token). Records the agent as seen,
/// with what it asked.
#[utoipa::path(get, path = "/api/runs/{id}/assignment", tag = "deployment",
    params(("id" = String, Path, description = "run id"), AssignmentQuery),
    security(("agent" = [])),
    responses((status = 200, body = AssignmentAnswer), (status = 400, body = ErrorBody),
        (status = 401, body = ErrorBody), (status = 403, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 503, body = ErrorBody)))]
pub async fn assignment(
    State(state): State<AppState>,
    headers: HeaderMap,
    ApiPath(id): ApiPath<RunId>,
    ApiQuery(query): ApiQuery<AssignmentQuery>,
) -> Result<Json<AssignmentAnswer>, ApiError> {
    state.agent(&headers, &id).await?;
    if !valid_agent_name(query.agent.as_str()) {
        return Err(ApiError::field(
            ErrorCode::InvalidRequest,
            FieldError::new("agent", "must be 1 to 64 printable characters"),
        ));
    }
    let sighting = Sighting {
        key: AgentKey {
            run: id,
            agent: query.agent.clone(),
        },
        has_baseline: query.baseline,
        episode: query.episode,
    };
    let seen = state
        .writer
        .agent_seen(sighting)
        .await
        .map_err(|e| e.into_api(state.settings.limits.retry_after))?;
    Ok(Json(AssignmentAnswer {
        agent: query.agent,
        slot: seen.slot,
        deployment: seen.stored.deployment,
        episode: query.episode,
        assignment: seen.assignment,
    }))
}

/// The agent's slot (given now on its first call) and the run's stored deployment.
pub async fn slot_and_deployment(
    readers: &AnyPool,
    writer: &Writer,
    run_id: &RunId,
    agent: &AgentName,
    retry_after: Duration,
) -> Result<(u32, Stored), ApiError> {
    let slot = match db::deployments::find_slot(readers, run_id, agent).await? {
        Some(slot) => slot,
        None => writer
            .agent_slot(run_id.clone(), agent.clone())
            .await
            .map_err(|e| e.into_api(retry_after))?,
    };
    let mut conn = readers.acquire().await.map_err(anyhow::Error::from)?;
    let stored = db::deployments::get(&mut conn, run_id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("no run {run_id}")))?;
    Ok((slot, stored))
}

/// The run's deployment events, oldest first.
#[utoipa::path(get, path = "/api/runs/{id}/deployment/events", tag = "deployment",
    params(("id" = String, Path, description = "run id")),
    responses((status = 200, body = DeploymentEventList), (status = 404, body = ErrorBody)))]
pub async fn events(
    State(state): State<AppState>,
    headers: HeaderMap,
    ApiPath(id): ApiPath<RunId>,
) -> Result<Json<DeploymentEventList>, ApiError> {
    state.run_reader(&headers, &id).await?;
    state.spec(&id).await?;
    Ok(Json(DeploymentEventList {
        events: db::deployments::events(&state.readers, &id).await?,
    }))
}

/// Applies an admin's action (the caller checked the admin token) and answers its event.
async fn admin_action(
    state: &AppState,
    run_id: RunId,
    action: Action,
) -> Result<Json<DeploymentEvent>, ApiError> {
    state.spec(&run_id).await?;
    let retry_after = state.settings.limits.retry_after;
    let event = state
        .writer
        .deploy(run_id, None, action)
        .await
        .map_err(|e| e.into_api(retry_after))?;
    event
        .map(Json)
        .ok_or_else(|| ApiError::Internal(anyhow::anyhow!("an admin action was not applied")))
}

/// Pin a published version: every agent runs it greedily and promotion pauses (admin token).
#[utoipa::path(post, path = "/api/runs/{id}/deployment/pin", tag = "deployment",
    params(("id" = String, Path, description = "run id")), request_body = PinRequest,
    security(("admin" = [])),
    responses((status = 200, body = DeploymentEvent), (status = 400, body = ErrorBody),
        (status = 401, body = ErrorBody), (status = 403, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn pin(
    State(state): State<AppState>,
    headers: HeaderMap,
    ApiPath(id): ApiPath<RunId>,
    request: axum::extract::Request,
) -> Result<Json<DeploymentEvent>, ApiError> {
    state.admin(&headers).await?;
    let ApiJson(body) =
        <ApiJson<PinRequest> as axum::extract::FromRequest<()>>::from_request(request, &()).await?;
    admin_action(&state, id, Action::Pin(body.version)).await
}

/// Remove the pin: the champion runs again and promotion resumes (admin token; `409` when
/// nothing is pinned).
#[utoipa::path(post, path = "/api/runs/{id}/deployment/unpin", tag = "deployment",
    params(("id" = String, Path, description = "run id")), security(("admin" = [])),
    responses((status = 200, body = DeploymentEvent), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)))]
pub async fn unpin(
    State(state): State<AppState>,
    headers: HeaderMap,
    ApiPath(id): ApiPath<RunId>,
) -> Result<Json<DeploymentEvent>, ApiError> {
    state.admin(&headers).await?;
    admin_action(&state, id, Action::Unpin).await
}

/// Make the previous champion the champion again (admin token; `409` without one).
#[utoipa::path(post, path = "/api/runs/{id}/deployment/rollback", tag = "deployment",
    params(("id" = String, Path, description = "run id")), security(("admin" = [])),
    responses((status = 200, body = DeploymentEvent), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)))]
pub async fn rollback(
    State(state): State<AppState>,
    headers: HeaderMap,
    ApiPath(id): ApiPath<RunId>,
) -> Result<Json<DeploymentEvent>, ApiError> {
    state.admin(&headers).await?;
    admin_action(&state, id, Action::Rollback).await
}
