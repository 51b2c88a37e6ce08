//! The demo's use of the server's API: create runs (admin token) and read their progress.

use serde::Deserialize;
use serde_json::json;

/// A run the demo created.
#[derive(Clone, Debug)]
pub struct CreatedRun {
    /// The task.
    pub task: String,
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
    /// Training iterations done.
    pub iterations: u64,
    /// Stored episodes.
    pub episodes: u64,
    /// The newest policy version.
    pub policy_version: Option<u64>,
    /// The run's spec (only `episodes_per_phase` is read).
    pub spec: serde_json::Value,
}

/// Creates a run of the built-in `task` with these spec overrides.
pub async fn create_run(
    http: &reqwest::Client,
    base: &str,
    admin_token: &str,
    task: &str,
    overrides: &serde_json::Map<String, serde_json::Value>,
) -> anyhow::Result<CreatedRun> {
    let mut body = json!({ "task": task, "name": format!("{task} (demo)") });
    body.as_object_mut()
        .expect("an object")
        .extend(overrides.clone());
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
        task: task.into(),
        episodes_per_phase: created.run.spec["episodes_per_phase"]
            .as_u64()
            .unwrap_or(10),
        id: created.id,
        agent_token: created.agent_token,
    })
}

/// `GET /api/runs/{id}`.
pub async fn summary(http: &reqwest::Client, base: &str, id: &str) -> anyhow::Result<Summary> {
    let response = http.get(format!("{base}/api/runs/{id}")).send().await?;
    let status = response.status();
    if !status.is_success() {
        anyhow::bail!("reading run {id}: {status}");
    }
    Ok(response.json().await?)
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
