//! The demo's use of the server's API: create runs (admin token) and read their progress.

use qbatch_core::presets::TaskName;
use qbatch_core::wire::{
    DeploymentConfig, DeploymentEvent, DeploymentEventList, DeploymentStatus, EpisodeList,
    EpisodeSummary, MetricEntry, MetricList, VersionList, VersionStats,
};
use serde::Deserialize;
use serde::de::DeserializeOwned;
use serde_json::json;

/// A run the demo created.
#[derive(Clone, Debug)]
pub struct CreatedRun {
    /// The task.
    pub task: TaskName,
    /// The run's id.
    pub id: String,
    /// Its agent token.
    pub agent_token: String,
    /// Episodes per training phase.
    pub episodes_per_phase: u64,
}

#[derive(Deserialize)]
struct Created {
    id: String,
    agent_token: String,
    run: Summary,
}

/// The part of a run summary the demo shows.
#[derive(Clone, Debug, Deserialize)]
pub struct Summary {
    /// The run's id.
    pub id: String,
    /// Training iterations done.
    pub iterations: u64,
    /// Stored episodes.
    pub episodes: u64,
    /// The newest policy version.
    pub policy_version: Option<u64>,
    /// The version the robots run greedily (the champion or a pinned version).
    #[serde(default)]
    pub deployed_version: Option<u64>,
    /// Champion, challenger, pin, settings and the champion against the quantised baseline.
    #[serde(default)]
    pub deployment: Option<DeploymentStatus>,
    /// The run's spec.
    pub spec: serde_json::Value,
}

/// What the demo asks of a new run besides its task.
#[derive(Clone, Debug)]
pub struct RunRequest<'a> {
    /// Spec overrides.
    pub overrides: &'a serde_json::Map<String, serde_json::Value>,
    /// The deployment settings.
    pub deployment: DeploymentConfig,
    /// The trainer's seed (default: the server draws one).
    pub seed: Option<u64>,
}

/// Creates a run of the built-in `task` as `request` says.
pub async fn create_run(
    http: &reqwest::Client,
    base: &str,
    admin_token: &str,
    task: TaskName,
    request: &RunRequest<'_>,
) -> anyhow::Result<CreatedRun> {
    let mut body = json!({
        "task": task.name(),
        "name": format!("{task} (demo)"),
        "deployment": request.deployment,
    });
    if let Some(seed) = request.seed {
        body["seed"] = seed.into();
    }
    body.as_object_mut()
        .expect("an object")
        .extend(request.overrides.clone());
    let response = http
        .post(format!("{base}/api/runs"))
        .bearer_auth(admin_token)
        .json(&body)
        .send()
        .await?;
    let status = response.status();
    if !status.is_success() {
        let text = response.text().await.unwrap_or_default();
        anyhow::bail!("creating the {task} run: {status}: {text}");
    }
    let created: Created = response.json().await?;
    Ok(CreatedRun {
        task,
        episodes_per_phase: created.run.spec["episodes_per_phase"]
            .as_u64()
            .unwrap_or(10),
        id: created.id,
        agent_token: created.agent_token,
    })
}

/// `GET /api/runs/{id}`.
pub async fn summary(http: &reqwest::Client, base: &str, id: &str) -> anyhow::Result<Summary> {
    get_json(http, &format!("{base}/api/runs/{id}")).await
}

/// A JSON answer of `GET url`; an error status is an error naming the URL.
async fn get_json<T: DeserializeOwned>(http: &reqwest::Client, url: &str) -> anyhow::Result<T> {
    let response = http.get(url).send().await?;
    let status = response.status();
    if !status.is_success() {
        anyhow::bail!("GET {url}: {status}");
    }
    Ok(response.json().await?)
}

/// Episodes per page of `GET /api/runs/{id}/episodes` (the server's maximum).
const EPISODE_PAGE: u32 = 1000;

/// Every stored episode of the run (all pages of `GET /api/runs/{id}/episodes`), oldest first.
pub async fn episodes(
    http: &reqwest::Client,
    base: &str,
    id: &str,
) -> anyhow::Result<Vec<EpisodeSummary>> {
    let mut all = Vec::new();
    let mut before: Option<u64> = None;
    loop {
        let mut url = format!("{base}/api/runs/{id}/episodes?limit={EPISODE_PAGE}");
        if let Some(b) = before {
            url.push_str(&format!("&before={b}"));
        }
        let page: EpisodeList = get_json(http, &url).await?;
        let (n, last) = (page.episodes.len(), page.episodes.last().map(|e| e.index));
        all.extend(page.episodes);
        match last {
            Some(i) if n == EPISODE_PAGE as usize && i > 0 => before = Some(i),
            _ => break,
        }
    }
    all.reverse();
    Ok(all)
}

/// `GET /api/runs/{id}/versions`: every version measured per purpose.
pub async fn versions(
    http: &reqwest::Client,
    base: &str,
    id: &str,
) -> anyhow::Result<Vec<VersionStats>> {
    let list: VersionList = get_json(http, &format!("{base}/api/runs/{id}/versions")).await?;
    Ok(list.versions)
}

/// `GET /api/runs/{id}/metrics`: one entry per training iteration.
pub async fn metrics(
    http: &reqwest::Client,
    base: &str,
    id: &str,
) -> anyhow::Result<Vec<MetricEntry>> {
    let list: MetricList = get_json(http, &format!("{base}/api/runs/{id}/metrics")).await?;
    Ok(list.metrics)
}

/// `GET /api/runs/{id}/deployment/events`, oldest first.
pub async fn deployment_events(
    http: &reqwest::Client,
    base: &str,
    id: &str,
) -> anyhow::Result<Vec<DeploymentEvent>> {
    let list: DeploymentEventList =
        get_json(http, &format!("{base}/api/runs/{id}/deployment/events")).await?;
    Ok(list.events)
}

#[derive(Deserialize)]
struct PolicyList {
    policies: Vec<PolicyItem>,
}

#[derive(Deserialize)]
struct PolicyItem {
    version: u64,
    created_at: String,
}

/// `GET /api/runs/{id}/policies`: (version, publication time in Unix ms) of every version.
pub async fn policies(
    http: &reqwest::Client,
    base: &str,
    id: &str,
) -> anyhow::Result<Vec<(u64, u64)>> {
    let response = http
        .get(format!("{base}/api/runs/{id}/policies"))
        .send()
        .await?;
    let status = response.status();
    if !status.is_success() {
        anyhow::bail!("reading the policies of run {id}: {status}");
    }
    let list: PolicyList = response.json().await?;
    Ok(list
        .policies
        .into_iter()
        .filter_map(|p| Some((p.version, crate::propagation::parse_utc_ms(&p.created_at)?)))
        .collect())
}
