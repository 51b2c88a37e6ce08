//! `/api/runs`: create runs (admin), list and show them (open reads), rotate agent tokens.

use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use axum::routing::{get, post};
use axum::{Json, Router};
use qbatch_core::presets::{self, Regime};
use qbatch_core::{FieldError, TaskSpec, UpdateRule};
use rand::RngCore;
use serde::Serialize;
use utoipa::ToSchema;

use crate::auth;
use crate::db::{self, runs::NewRun};
use crate::error::{ApiError, ApiJson, ApiPath, ErrorBody, ErrorCode};
use crate::state::AppState;
use qbatch_core::wire::{CreateRun, RunCreated, RunId, RunList, RunSummary};

/// The routes of this module.
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/runs", post(create).get(list))
        .route("/runs/{id}", get(show))
        .route("/runs/{id}/token", post(rotate_token))
}

fn spec_error(field: &str, message: impl Into<String>) -> ApiError {
    invalid_spec(FieldError::new(field, message))
}

fn invalid_spec(e: FieldError) -> ApiError {
    ApiError::field(ErrorCode::InvalidSpec, e)
}

/// The spec a creation request describes, validated.
pub fn build_spec(req: &CreateRun) -> Result<TaskSpec, ApiError> {
    let mut spec = match (&req.task, &req.spec) {
        (Some(_), Some(_)) => return Err(spec_error("spec", "give either task or spec, not both")),
        (None, None) => {
            return Err(spec_error(
                "task",
                format!(
                    "one of {} (or a full spec) is required",
                    presets::NAMES.join(", ")
                ),
            ));
        }
        (None, Some(value)) => {
            if req.preset.is_some() {
                return Err(spec_error(
                    "preset",
                    "goes with task; a full spec names its own settings",
                ));
            }
            if let Some(key) = req.overrides.keys().next() {
                return Err(spec_error(key, "unknown field (overrides go with task)"));
            }
            serde_json::from_value::<TaskSpec>(value.clone())
                .map_err(|e| spec_error("spec", e.to_string()))?
        }
        (Some(task), None) => {
            let regime = match &req.preset {
                None => Regime::default(),
                Some(name) => Regime::from_name(name).ok_or_else(|| {
                    spec_error(
                        "preset",
                        format!("must be ensemble, paper or nfq2, got {name:?}"),
                    )
                })?,
            };
            let preset = presets::in_regime(task, regime).ok_or_else(|| {
                spec_error(
                    "task",
                    format!("must be one of {}, got {task:?}", presets::NAMES.join(", ")),
                )
            })?;
            preset.patched(&req.overrides).map_err(invalid_spec)?
        }
    };
    if let Some(rule) = &req.rule {
        spec.rule = UpdateRule::parse(rule).ok_or_else(|| {
            spec_error(
                "rule",
                format!("must be q-batch or q-learning, got {rule:?}"),
            )
        })?;
    }
    spec.validate().map_err(invalid_spec)?;
    Ok(spec)
}

/// Create a run (admin token). The agent token is shown only in this answer.
#[utoipa::path(post, path = "/api/runs", tag = "runs", request_body = CreateRun,
    security(("admin" = [])),
    responses((status = 201, body = RunCreated), (status = 400, body = ErrorBody), (status = 401, body = ErrorBody)))]
pub async fn create(
    State(state): State<AppState>,
    headers: HeaderMap,
    request: axum::extract::Request,
) -> Result<(StatusCode, Json<RunCreated>), ApiError> {
    state.admin(&headers).await?;
    let ApiJson(req) =
        <ApiJson<CreateRun> as axum::extract::FromRequest<()>>::from_request(request, &()).await?;
    let spec = build_spec(&req)?;
    let name = req.name.clone().unwrap_or_else(|| spec.name.clone());
    if name.trim().is_empty() || name.chars().count() > 128 {
        return Err(ApiError::field(
            ErrorCode::InvalidRequest,
            FieldError::new("name", "must be 1 to 128 characters"),
        ));
    }
    let deployment = req.deployment.unwrap_or_default();
    deployment
        .validate()
        .map_err(|e| ApiError::field(ErrorCode::InvalidRequest, e.within("deployment")))?;
    let token = auth::generate("qbatch_agent_");
    let run = NewRun {
        id: uuid::Uuid::new_v4().into(),
        name,
        spec,
        seed: req.seed.unwrap_or_else(|| rand::rng().next_u64()),
        token_digest: auth::digest(&token),
        deployment,
    };
    let id = run.id.clone();
    state
        .writer
        .create_run(run)
        .await
        .map_err(|e| e.into_api(state.settings.limits.retry_after))?;
    state.trainer.start_job(&id);
    let mut conn = state.readers.acquire().await.map_err(anyhow::Error::from)?;
    let run = db::runs::summary(&mut conn, &id)
        .await?
        .ok_or_else(|| anyhow::anyhow!("run {id} missing after its commit"))?;
    tracing::info!(run = %id, task = %run.task, "run created");
    Ok((
        StatusCode::CREATED,
        Json(RunCreated {
            id,
            agent_token: token,
            run,
        }),
    ))
}

/// Every run, oldest first.
#[utoipa::path(get, path = "/api/runs", tag = "runs", responses((status = 200, body = RunList)))]
pub async fn list(
    State(state): State<AppState>,
    headers: HeaderMap,
) -> Result<Json<RunList>, ApiError> {
    state.reader(&headers).await?;
    let mut conn = state.readers.acquire().await.map_err(anyhow::Error::from)?;
    let mut runs = Vec::new();
    for id in db::runs::ids(&mut *conn).await? {
        if let Some(s) = db::runs::summary(&mut conn, &id).await? {
            runs.push(s);
        }
    }
    Ok(Json(RunList { runs }))
}

/// One run with its counts, versions and trainer state.
#[utoipa::path(get, path = "/api/runs/{id}", tag = "runs", params(("id" = String, Path, description = "run id")),
    responses((status = 200, body = RunSummary), (status = 404, body = ErrorBody)))]
pub async fn show(
    State(state): State<AppState>,
    headers: HeaderMap,
    ApiPath(id): ApiPath<RunId>,
) -> Result<Json<RunSummary>, ApiError> {
    state.run_reader(&headers, &id).await?;
    state.spec(&id).await?;
    let mut conn = state.readers.acquire().await.map_err(anyhow::Error::from)?;
    db::runs::summary(&mut conn, &id)
        .await?
        .map(Json)
        .ok_or_else(|| ApiError::NotFound(format!("no run {id}")))
}

/// A new agent token for a run.
#[derive(Debug, Serialize, serde::Deserialize, ToSchema)]
pub struct TokenRotated {
    /// The new token; the old one is revoked.
    pub agent_token: String,
}

/// Replace the run's agent token (admin token); the old token stops working at once.
#[utoipa::path(post, path = "/api/runs/{id}/token", tag = "runs", params(("id" = String, Path, description = "run id")),
    security(("admin" = [])),
    responses((status = 200, body = TokenRotated), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn rotate_token(
    State(state): State<AppState>,
    headers: HeaderMap,
    ApiPath(id): ApiPath<RunId>,
) -> Result<Json<TokenRotated>, ApiError> {
    state.admin(&headers).await?;
    state.spec(&id).await?;
    let token = auth::generate("qbatch_agent_");
    let found = state
        .writer
        .set_token(id.clone(), auth::digest(&token))
        .await
        .map_err(|e| e.into_api(state.settings.limits.retry_after))?;
    if !found {
        return Err(ApiError::NotFound(format!("no run {id}")));
    }
    tracing::info!(run = %id, "agent token rotated");
    Ok(Json(TokenRotated { agent_token: token }))
}
