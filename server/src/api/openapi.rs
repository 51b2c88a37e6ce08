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
        super::health::health, super::health::ready, super::prometheus::scrape,
        super::runs::create, super::runs::list, super::runs::show, super::runs::rotate_token,
        super::episodes::upload, super::episodes::list, super::episodes::show,
        super::episodes::export, super::import::import,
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
        crate::error::ErrorBody, qbatch_core::wire::Health, qbatch_core::wire::Ready, qbatch_core::wire::CreateRun, qbatch_core::wire::RunCreated,
        qbatch_core::wire::RunSummary, qbatch_core::wire::RunList, qbatch_core::wire::TrainerStatus,
        qbatch_core::wire::BestVersion, qbatch_core::wire::BestBasis,
        qbatch_core::wire::EpisodeUpload, qbatch_core::wire::UploadRequest, qbatch_core::wire::UploadResult,
        qbatch_core::wire::ImportResult,
        qbatch_core::wire::EpisodeStatus, qbatch_core::wire::EpisodeSummary, qbatch_core::wire::EpisodeList,
        qbatch_core::wire::EpisodeDetail, qbatch_core::wire::MetricEntry, qbatch_core::wire::MetricList,
        qbatch_core::wire::VersionList, qbatch_core::wire::VersionStats, qbatch_core::wire::VersionPurposeStats,
        qbatch_core::wire::Purpose, qbatch_core::wire::StoredAs,
        qbatch_core::wire::PolicySummary, qbatch_core::wire::PolicyList, qbatch_core::wire::MetricEvent,
        qbatch_core::wire::PolicyEvent, super::runs::TokenRotated,
        qbatch_core::wire::AssignmentAnswer, qbatch_core::wire::Assignment, qbatch_core::wire::Role,
        qbatch_core::wire::Deployment, qbatch_core::wire::DeploymentConfig, qbatch_core::wire::Serving,
        qbatch_core::wire::DeploymentEvent, qbatch_core::wire::DeploymentEventList, qbatch_core::wire::EventKind,
        qbatch_core::wire::PinRequest, qbatch_core::wire::DeploymentStatus, qbatch_core::wire::BaselineComparison,
        qbatch_core::wire::Interval, qbatch_core::wire::AgentActivity, qbatch_core::wire::AgentState,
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
