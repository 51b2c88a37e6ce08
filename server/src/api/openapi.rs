//! `/api/openapi.json`: the OpenAPI document, generated from the handlers' annotations.

use axum::routing::get;
use axum::{Json, Router};
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};

use crate::state::AppState;

/// The API surface, as utoipa collects it from the handlers.
#[derive(OpenApi)]
#[openapi(
    info(title = "qbatch training server", description = "Runs, episode ingestion, policies and learning curves. See docs/protocol.md."),
    paths(
        super::health::health,
        super::runs::create, super::runs::list, super::runs::show, super::runs::rotate_token,
        super::episodes::upload, super::episodes::list, super::episodes::show,
        super::policies::newest, super::policies::list, super::policies::version,
        super::metrics::list,
        super::versions::list,
        super::deployment::assignment, super::deployment::events, super::deployment::pin,
        super::deployment::unpin, super::deployment::rollback,
        super::ws::upgrade,
        super::events::events,
        openapi_json,
    ),
    components(schemas(
        crate::error::ErrorBody, crate::wire::Health, crate::wire::CreateRun, crate::wire::RunCreated,
        crate::wire::RunSummary, crate::wire::RunList, crate::wire::TrainerStatus,
        crate::wire::EpisodeUpload, crate::wire::UploadRequest, crate::wire::UploadResult,
        crate::wire::EpisodeStatus, crate::wire::EpisodeSummary, crate::wire::EpisodeList,
        crate::wire::EpisodeDetail, crate::wire::MetricEntry, crate::wire::MetricList,
        crate::wire::VersionList, crate::wire::VersionStats, crate::wire::VersionPurposeStats,
        crate::wire::Purpose,
        crate::wire::PolicySummary, crate::wire::PolicyList, crate::wire::MetricEvent,
        crate::wire::PolicyEvent, super::runs::TokenRotated,
        crate::wire::AssignmentAnswer, crate::wire::Assignment, crate::wire::Role,
        crate::wire::Deployment, crate::wire::DeploymentConfig, crate::wire::Serving,
        crate::wire::DeploymentEvent, crate::wire::DeploymentEventList, crate::wire::EventKind,
        crate::wire::PinRequest, crate::wire::DeploymentStatus, crate::wire::BaselineComparison,
        crate::wire::Interval, crate::wire::AgentActivity,
    )),
    modifiers(&BearerTokens),
)]
pub struct ApiDoc;

struct BearerTokens;

impl Modify for BearerTokens {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        for name in ["admin", "agent"] {
            components.add_security_scheme(
                name,
                SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
            );
        }
    }
}

/// The routes of this module.
pub fn router() -> Router<AppState> {
    Router::new().route("/openapi.json", get(openapi_json))
}

/// This document.
#[utoipa::path(get, path = "/api/openapi.json", tag = "meta", responses((status = 200, description = "the OpenAPI 3.1 document")))]
pub async fn openapi_json() -> Json<utoipa::openapi::OpenApi> {
    Json(ApiDoc::openapi())
}
