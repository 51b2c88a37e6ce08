use crate::helpers::{TestApp, json_of};

#[tokio::test]
async fn healthz_reports_the_database_engine_and_its_version() {
    let app = TestApp::spawn().await;
    let v = json_of(app.health().await, 200).await;
    assert_eq!(v["status"], "ok");
    assert_eq!(v["database"], crate::ENGINE.name(), "{v}");
    let version = v["database_version"].as_str().unwrap();
    match crate::ENGINE {
        server::db::Engine::Sqlite => {
            assert!(version.starts_with("3."), "{v}");
            assert_eq!(v["sqlite_version"], version, "{v}");
        }
        server::db::Engine::Postgres => {
            assert!(version.starts_with("15") || version.starts_with("1"), "{v}");
            assert!(v.get("sqlite_version").is_none(), "{v}");
        }
    }
}

#[tokio::test]
async fn the_openapi_document_lists_every_route() {
    let app = TestApp::spawn().await;
    let doc = json_of(
        app.client
            .get(format!("{}/api/openapi.json", app.base))
            .send()
            .await
            .unwrap(),
        200,
    )
    .await;
    let paths = doc["paths"].as_object().expect("paths");
    for p in [
        "/healthz",
        "/readyz",
        "/metrics",
        "/api/runs",
        "/api/runs/{id}",
        "/api/runs/{id}/token",
        "/api/runs/{id}/episodes",
        "/api/runs/{id}/episodes/{episode_id}",
        "/api/runs/{id}/export",
        "/api/runs/{id}/import",
        "/api/runs/{id}/ws",
        "/api/runs/{id}/policy",
        "/api/runs/{id}/policies",
        "/api/runs/{id}/policies/{version}",
        "/api/runs/{id}/metrics",
        "/api/events",
        "/api/openapi.json",
    ] {
        assert!(
            paths.contains_key(p),
            "{p} is missing from the OpenAPI document"
        );
    }
}

#[tokio::test]
async fn unknown_api_routes_get_the_json_envelope_and_static_files_a_404_without_index() {
    let app = TestApp::spawn().await;
    let r = app
        .client
        .get(format!("{}/api/nothing", app.base))
        .send()
        .await
        .unwrap();
    crate::helpers::assert_error(r, 404, "not_found").await;
    let r = app
        .client
        .get(format!("{}/", app.base))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
}
