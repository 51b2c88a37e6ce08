//! The `episodes` table (stored episodes) and the `open_episodes` / `open_steps` tables
//! (episodes being streamed over the WebSocket).

use std::collections::{HashMap, HashSet};

use anyhow::anyhow;
use sqlx::any::AnyRow;
use sqlx::{AnyConnection, AnyExecutor, Row};

use super::codec::{pack_f32, pack_u32, unpack_f32, unpack_u32};
use super::sql::{fetch_in, flag, id, now, optional_flag, stored, values, version};
use crate::domain::NewEpisode;
use qbatch_core::wire::{
    AgentName, EpisodeDetail, EpisodeId, EpisodeSummary, OpenEpisode, Purpose, RunId, Version,
};

/// What is known of a stored episode id.
#[derive(Debug, Clone)]
pub struct Known {
    /// The run it belongs to.
    pub run_id: RunId,
    /// Its index in that run.
    pub index: u64,
    /// Its content digest.
    pub digest: Vec<u8>,
    /// Its step count.
    pub steps: u64,
}

/// The stored episode with this id, if any (in any run).
pub async fn find(e: impl AnyExecutor<'_>, id: &EpisodeId) -> anyhow::Result<Option<Known>> {
    let row = sqlx::query("SELECT run_id, idx, digest, steps FROM episodes WHERE id = $1")
        .bind(id.as_str())
        .fetch_optional(e)
        .await?;
    row.as_ref().map(known).transpose()
}

/// The stored episodes among `ids` (in any run), by id: one query for a whole upload.
pub async fn find_many(
    e: impl AnyExecutor<'_>,
    ids: &[&str],
) -> anyhow::Result<HashMap<EpisodeId, Known>> {
    let select = "SELECT id, run_id, idx, digest, steps FROM episodes WHERE id";
    let rows = fetch_in(e, select, ids).await?;
    rows.iter().map(|r| Ok((id(r, "id")?, known(r)?))).collect()
}

fn known(r: &AnyRow) -> anyhow::Result<Known> {
    Ok(Known {
        run_id: id(r, "run_id")?,
        index: r.try_get::<i64, _>("idx")? as u64,
        digest: r.try_get("digest")?,
        steps: r.try_get::<i64, _>("steps")? as u64,
    })
}

/// Stores a validated episode at `index` of the run.
pub async fn insert(
    e: impl AnyExecutor<'_>,
    run_id: &RunId,
    index: u64,
    ep: &NewEpisode,
) -> anyhow::Result<()> {
    insert_many(e, &[(run_id, index, ep)]).await
}

/// Stores validated episodes, each with its run and index, with one statement (at most
/// [`EPISODES_PER_INSERT`]).
pub async fn insert_many(
    e: impl AnyExecutor<'_>,
    rows: &[(&RunId, u64, &NewEpisode)],
) -> anyhow::Result<()> {
    anyhow::ensure!(
        (1..=EPISODES_PER_INSERT).contains(&rows.len()),
        "{} episodes in one insert",
        rows.len()
    );
    let sql = format!(
        "INSERT INTO episodes (id, run_id, idx, digest, steps, state_dim, states, actions, costs,
             terminal, policy_version, success, trace, cost_sum, purpose, created_at) VALUES {}",
        values(rows.len(), 16, 1)
    );
    let traces = rows
        .iter()
        .map(|(_, _, ep)| ep.trace.as_ref().map(serde_json::to_string).transpose())
        .collect::<Result<Vec<_>, _>>()?;
    let created_at = now();
    let mut insert = sqlx::query(&sql);
    for (&(run_id, index, ep), trace) in rows.iter().zip(traces) {
        let cost_sum: f64 = ep.episode.costs().iter().map(|&c| f64::from(c)).sum();
        insert = insert
            .bind(ep.id.as_str())
            .bind(run_id.as_str())
            .bind(index as i64)
            .bind(&ep.digest[..])
            .bind(ep.episode.len() as i64)
            .bind(ep.episode.state_dim() as i64)
            .bind(pack_f32(ep.episode.states()))
            .bind(pack_u32(ep.episode.actions()))
            .bind(pack_f32(ep.episode.costs()))
            .bind(i64::from(ep.episode.terminal()))
            .bind(stored(ep.policy_version))
            .bind(ep.success.map(i64::from))
            .bind(trace)
            .bind(cost_sum)
            .bind(ep.purpose.as_str())
            .bind(created_at.clone());
    }
    insert.execute(e).await?;
    Ok(())
}

/// Most episodes [`insert_many`] takes (15 parameters each, far under SQLite's limit).
pub const EPISODES_PER_INSERT: usize = 64;

fn purpose(r: &AnyRow) -> anyhow::Result<Purpose> {
    let name: String = r.try_get("purpose")?;
    Purpose::parse(&name).ok_or_else(|| anyhow!("unknown stored purpose {name:?}"))
}

fn summary(r: &AnyRow) -> anyhow::Result<EpisodeSummary> {
    let steps = r.try_get::<i64, _>("steps")? as u64;
    let cost_sum: f64 = r.try_get("cost_sum")?;
    Ok(EpisodeSummary {
        id: id(r, "id")?,
        index: r.try_get::<i64, _>("idx")? as u64,
        steps,
        terminal: flag(r, "terminal")?,
        policy_version: version(r, "policy_version")?,
        purpose: purpose(r)?,
        mean_cost: cost_sum / steps.max(1) as f64,
        success: optional_flag(r, "success")?,
        created_at: r.try_get("created_at")?,
    })
}

/// Up to `limit` episodes of the run with an index below `before`, newest first.
pub async fn list(
    e: impl AnyExecutor<'_>,
    run_id: &RunId,
    limit: u32,
    before: Option<u64>,
) -> anyhow::Result<Vec<EpisodeSummary>> {
    let rows = sqlx::query(
        "SELECT id, idx, steps, terminal, policy_version, cost_sum, success, purpose, created_at
         FROM episodes WHERE run_id = $1 AND idx < $2 ORDER BY idx DESC LIMIT $3",
    )
    .bind(run_id.as_str())
    .bind(before.map_or(i64::MAX, |b| b.min(i64::MAX as u64) as i64))
    .bind(i64::from(limit))
    .fetch_all(e)
    .await?;
    rows.iter().map(summary).collect()
}

fn blob_f32(r: &AnyRow, col: &str) -> anyhow::Result<Vec<f32>> {
    unpack_f32(&r.try_get::<Vec<u8>, _>(col)?).ok_or_else(|| anyhow!("corrupt {col} blob"))
}

/// The full stored episode of the run with this id.
pub async fn detail(
    e: impl AnyExecutor<'_>,
    run_id: &RunId,
    id: &EpisodeId,
) -> anyhow::Result<Option<EpisodeDetail>> {
    let row = sqlx::query(&format!(
        "SELECT {FULL_COLUMNS} FROM episodes WHERE run_id = $1 AND id = $2"
    ))
    .bind(run_id.as_str())
    .bind(id.as_str())
    .fetch_optional(e)
    .await?;
    row.as_ref().map(full).transpose()
}

/// Up to `limit` full episodes of the run with an index above `after` (all, without it),
/// in storage order: one page of an export.
pub async fn page_after(
    e: impl AnyExecutor<'_>,
    run_id: &RunId,
    after: Option<u64>,
    limit: u32,
) -> anyhow::Result<Vec<EpisodeDetail>> {
    let rows = sqlx::query(&format!(
        "SELECT {FULL_COLUMNS} FROM episodes WHERE run_id = $1 AND idx > $2 ORDER BY idx LIMIT $3"
    ))
    .bind(run_id.as_str())
    .bind(after.map_or(-1, |a| a.min(i64::MAX as u64) as i64))
    .bind(i64::from(limit))
    .fetch_all(e)
    .await?;
    rows.iter().map(full).collect()
}

/// The content digests of the run's first `count` episodes, as stored at ingestion, in
/// storage order.
pub async fn stored_digests(
    e: impl AnyExecutor<'_>,
    run_id: &RunId,
    count: u64,
) -> anyhow::Result<Vec<Vec<u8>>> {
    let rows =
        sqlx::query("SELECT digest FROM episodes WHERE run_id = $1 AND idx < $2 ORDER BY idx")
            .bind(run_id.as_str())
            .bind(count as i64)
            .fetch_all(e)
            .await?;
    rows.iter().map(|r| Ok(r.try_get("digest")?)).collect()
}

/// The columns [`full`] reads.
const FULL_COLUMNS: &str = "id, idx, state_dim, states, actions, costs, terminal, \
    policy_version, success, trace, purpose";

/// A stored episode in full, from a row of [`FULL_COLUMNS`].
fn full(r: &AnyRow) -> anyhow::Result<EpisodeDetail> {
    let index = r.try_get::<i64, _>("idx")? as u64;
    let dim = r.try_get::<i64, _>("state_dim")? as usize;
    let states = blob_f32(r, "states")?;
    let trace: Option<String> = r.try_get("trace")?;
    Ok(EpisodeDetail {
        id: super::sql::id(r, "id")?,
        index,
        states: states.chunks(dim.max(1)).map(<[f32]>::to_vec).collect(),
        actions: unpack_u32(&r.try_get::<Vec<u8>, _>("actions")?)
            .ok_or_else(|| anyhow!("corrupt actions blob of stored episode {index}"))?,
        costs: blob_f32(r, "costs")?,
        terminal: flag(r, "terminal")?,
        policy_version: version(r, "policy_version")?,
        success: optional_flag(r, "success")?,
        trace: trace.map(|t| serde_json::from_str(&t)).transpose()?,
        purpose: purpose(r)?,
    })
}

/// A stored episode as recorded: one step per control cycle.
#[derive(Debug, Clone, PartialEq)]
pub struct Recorded {
    /// Its index in the run.
    pub index: u64,
    /// `steps + 1` states, flattened.
    pub states: Vec<f32>,
    /// One action per cycle.
    pub actions: Vec<u32>,
    /// One cost per cycle.
    pub costs: Vec<f32>,
    /// Whether it ended in a terminal state.
    pub terminal: bool,
}

/// The run's first `count` stored episodes, as recorded, in storage order.
pub async fn load_recorded(
    e: impl AnyExecutor<'_>,
    run_id: &RunId,
    count: u64,
) -> anyhow::Result<Vec<Recorded>> {
    let rows = sqlx::query(
        "SELECT idx, states, actions, costs, terminal FROM episodes
         WHERE run_id = $1 AND idx < $2 ORDER BY idx",
    )
    .bind(run_id.as_str())
    .bind(count as i64)
    .fetch_all(e)
    .await?;
    rows.iter()
        .map(|r| {
            let index = r.try_get::<i64, _>("idx")? as u64;
            Ok(Recorded {
                index,
                states: blob_f32(r, "states")?,
                actions: unpack_u32(&r.try_get::<Vec<u8>, _>("actions")?)
                    .ok_or_else(|| anyhow!("corrupt actions blob of stored episode {index}"))?,
                costs: blob_f32(r, "costs")?,
                terminal: flag(r, "terminal")?,
            })
        })
        .collect()
}

/// What the episodes collected with one policy version (or none) in an index range measured.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Collected {
    /// Episodes.
    pub episodes: u64,
    /// Their transitions.
    pub steps: u64,
    /// The sum of their costs.
    pub cost_sum: f64,
    /// Episodes that reported success or failure.
    pub reported: u64,
    /// Episodes that reported success.
    pub succeeded: u64,
}

impl Collected {
    /// Mean cost per cycle, if any episodes.
    pub fn mean_cost_per_cycle(&self) -> Option<f64> {
        (self.steps > 0).then(|| self.cost_sum / self.steps as f64)
    }

    /// Share of reported episodes that succeeded, if any reported.
    pub fn success_rate(&self) -> Option<f64> {
        (self.reported > 0).then(|| self.succeeded as f64 / self.reported as f64)
    }
}

/// Measures the run's episodes with index in `[from, to)` produced by `version`.
pub async fn collected_with(
    e: impl AnyExecutor<'_>,
    run_id: &RunId,
    from: u64,
    to: u64,
    version: Option<Version>,
) -> anyhow::Result<Collected> {
    let r = sqlx::query(
        "SELECT COUNT(*) AS n, CAST(COALESCE(SUM(steps), 0) AS BIGINT) AS steps,
                COALESCE(SUM(cost_sum), 0.0) AS cost, COUNT(success) AS reported,
                CAST(COALESCE(SUM(success), 0) AS BIGINT) AS succeeded
         FROM episodes
         WHERE run_id = $1 AND idx >= $2 AND idx < $3 AND policy_version IS NOT DISTINCT FROM $4",
    )
    .bind(run_id.as_str())
    .bind(from as i64)
    .bind(to as i64)
    .bind(stored(version))
    .fetch_one(e)
    .await?;
    Ok(Collected {
        episodes: r.try_get::<i64, _>("n")? as u64,
        steps: r.try_get::<i64, _>("steps")? as u64,
        cost_sum: r.try_get("cost")?,
        reported: r.try_get::<i64, _>("reported")? as u64,
        succeeded: r.try_get::<i64, _>("succeeded")? as u64,
    })
}

// ---- open (streamed) episodes ------------------------------------------------------------

/// What a streamed episode was begun with.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Begun {
    /// The version choosing its actions.
    pub policy_version: Option<Version>,
    /// Why it is run.
    pub purpose: Purpose,
}

/// An open episode's row.
#[derive(Debug, Clone)]
pub struct OpenRow {
    /// The run.
    pub run_id: RunId,
    /// What it was begun with.
    pub begun: Begun,
}

fn begun(r: &AnyRow) -> anyhow::Result<Begun> {
    Ok(Begun {
        policy_version: version(r, "policy_version")?,
        purpose: purpose(r)?,
    })
}

/// The open episode with this id.
pub async fn open_find(e: impl AnyExecutor<'_>, id: &EpisodeId) -> anyhow::Result<Option<OpenRow>> {
    let row =
        sqlx::query("SELECT run_id, policy_version, purpose FROM open_episodes WHERE id = $1")
            .bind(id.as_str())
            .fetch_optional(e)
            .await?;
    row.map(|r| {
        Ok(OpenRow {
            run_id: super::sql::id(&r, "run_id")?,
            begun: begun(&r)?,
        })
    })
    .transpose()
}

/// The ids among `ids` of episodes being streamed: one query for a whole upload.
pub async fn open_ids(e: impl AnyExecutor<'_>, ids: &[&str]) -> anyhow::Result<HashSet<EpisodeId>> {
    let rows = fetch_in(e, "SELECT id FROM open_episodes WHERE id", ids).await?;
    rows.iter().map(|r| Ok(id(r, "id")?)).collect()
}

/// Opens an episode.
pub async fn open_insert(
    e: impl AnyExecutor<'_>,
    id: &EpisodeId,
    run_id: &RunId,
    agent: &AgentName,
    begun: Begun,
) -> anyhow::Result<()> {
    sqlx::query(
        "INSERT INTO open_episodes (id, run_id, agent, policy_version, purpose, created_at)
         VALUES ($1, $2, $3, $4, $5, $6)",
    )
    .bind(id.as_str())
    .bind(run_id.as_str())
    .bind(agent.as_str())
    .bind(stored(begun.policy_version))
    .bind(begun.purpose.as_str())
    .bind(now())
    .execute(e)
    .await?;
    Ok(())
}

/// One committed step: state, action, cost.
pub type StepRow = (Vec<f32>, u32, f32);

fn step_row(r: &AnyRow) -> anyhow::Result<StepRow> {
    Ok((
        blob_f32(r, "state")?,
        r.try_get::<i64, _>("action")? as u32,
        r.try_get::<f64, _>("cost")? as f32,
    ))
}

/// A streamed step to append: episode, index, state, action, cost.
pub type NewStep<'a> = (&'a EpisodeId, u32, &'a [f32], u32, f32);

/// Appends steps with one statement (at most [`STEPS_PER_INSERT`]).
pub async fn open_steps_insert(
    e: impl AnyExecutor<'_>,
    steps: &[NewStep<'_>],
) -> anyhow::Result<()> {
    anyhow::ensure!(
        (1..=STEPS_PER_INSERT).contains(&steps.len()),
        "{} steps in one insert",
        steps.len()
    );
    let sql = format!(
        "INSERT INTO open_steps (episode_id, step, state, action, cost) VALUES {}",
        values(steps.len(), 5, 1)
    );
    let mut insert = sqlx::query(&sql);
    for &(id, index, state, action, cost) in steps {
        insert = insert
            .bind(id.as_str())
            .bind(i64::from(index))
            .bind(pack_f32(state))
            .bind(i64::from(action))
            .bind(f64::from(cost));
    }
    insert.execute(e).await?;
    Ok(())
}

/// Most steps [`open_steps_insert`] takes (5 parameters each, far under SQLite's limit).
pub const STEPS_PER_INSERT: usize = 200;

/// Every committed step of an open episode, in order.
pub async fn open_steps(e: impl AnyExecutor<'_>, id: &EpisodeId) -> anyhow::Result<Vec<StepRow>> {
    let rows = sqlx::query(
        "SELECT state, action, cost FROM open_steps WHERE episode_id = $1 ORDER BY step",
    )
    .bind(id.as_str())
    .fetch_all(e)
    .await?;
    rows.iter().map(step_row).collect()
}

/// Deletes an open episode and its steps.
pub async fn open_delete(conn: &mut AnyConnection, id: &EpisodeId) -> anyhow::Result<()> {
    sqlx::query("DELETE FROM open_steps WHERE episode_id = $1")
        .bind(id.as_str())
        .execute(&mut *conn)
        .await?;
    sqlx::query("DELETE FROM open_episodes WHERE id = $1")
        .bind(id.as_str())
        .execute(&mut *conn)
        .await?;
    Ok(())
}

/// The agent's open episodes in the run, with their committed step counts.
pub async fn open_for_agent(
    e: impl AnyExecutor<'_>,
    run_id: &RunId,
    agent: &AgentName,
) -> anyhow::Result<Vec<OpenEpisode>> {
    let rows = sqlx::query(
        "SELECT o.id, o.policy_version, o.purpose,
                (SELECT COUNT(*) FROM open_steps s WHERE s.episode_id = o.id) AS steps
         FROM open_episodes o WHERE o.run_id = $1 AND o.agent = $2 ORDER BY o.created_at, o.id",
    )
    .bind(run_id.as_str())
    .bind(agent.as_str())
    .fetch_all(e)
    .await?;
    rows.iter()
        .map(|r| {
            let begun = begun(r)?;
            Ok(OpenEpisode {
                episode: id(r, "id")?,
                committed_steps: r.try_get::<i64, _>("steps")? as u32,
                policy_version: begun.policy_version,
                purpose: begun.purpose,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::db::runs::{NewRun, insert as insert_run};
    use crate::validation::{Draft, States, validate};
    use qbatch_core::{TaskSpec, presets};

    /// An explore episode of flat states, without version, outcome or trace.
    fn draft(
        id: EpisodeId,
        states: Vec<f32>,
        actions: Vec<u32>,
        costs: Vec<f32>,
        terminal: bool,
    ) -> Draft {
        Draft {
            id,
            states: States::Flat(states),
            actions,
            costs,
            terminal,
            policy_version: None,
            success: None,
            trace: None,
            purpose: Purpose::Explore,
        }
    }

    /// A fresh store in a temporary directory (removed when it is dropped) with one run `id`.
    async fn store_with_run(spec: &TaskSpec, id: &RunId) -> (tempfile::TempDir, crate::db::Store) {
        let dir = tempfile::tempdir().unwrap();
        let mut store = crate::db::open(&dir.path().join("t.sqlite"), None)
            .await
            .unwrap();
        let run = NewRun {
            id: id.clone(),
            name: id.to_string(),
            spec: spec.clone(),
            seed: 1,
            token_digest: [0; 32],
            deployment: Default::default(),
        };
        insert_run(&mut store.writer.conn, &run).await.unwrap();
        (dir, store)
    }

    #[tokio::test]
    async fn twenty_thousand_transitions_load_back_in_storage_order() {
        let spec = presets::rotate();
        let run = RunId::from("run");
        let (_dir, mut store) = store_with_run(&spec, &run).await;
        // 286 rotation episodes of 70 steps: 20,020 transitions.
        sqlx::query("BEGIN")
            .execute(&mut store.writer.conn)
            .await
            .unwrap();
        for i in 0..286u32 {
            let states: Vec<f32> = (0..71 * 2)
                .map(|k| (k as f32 * 0.01 + i as f32).sin())
                .collect();
            let actions: Vec<u32> = (0..70).map(|k| (k + i) % 3).collect();
            let ep = draft(
                format!("e{i}").into(),
                states,
                actions,
                vec![0.01; 70],
                false,
            );
            let ep = validate(&spec, ep, "").unwrap();
            insert(&mut store.writer.conn, &run, u64::from(i), &ep)
                .await
                .unwrap();
        }
        sqlx::query("COMMIT")
            .execute(&mut store.writer.conn)
            .await
            .unwrap();

        // How long this takes is measured by `qbatch-bench phase --source sqlite`.
        let loaded = load_recorded(&store.readers, &run, 286).await.unwrap();
        assert_eq!(
            loaded.iter().map(|r| r.actions.len()).sum::<usize>(),
            20_020
        );
        assert_eq!(loaded[5].index, 5);
        assert_eq!(loaded[5].actions[0], 5 % 3);
        assert_eq!(loaded[5].states.len(), 71 * 2);
        assert_eq!(
            loaded[285].states[0],
            (285.0f32).sin(),
            "the last episode, first state"
        );
        assert_eq!(
            load_recorded(&store.readers, &run, 3).await.unwrap().len(),
            3
        );
    }
}
