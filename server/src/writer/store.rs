//! The writes that are not streaming: uploaded episodes and published iterations, and the
//! lookups they share with the streamed ones.

use sqlx::SqliteConnection;

use super::{Publication, WriteError};
use crate::db::{episodes, metrics, policies, runs};
use crate::ingest::NewEpisode;
use crate::wire::{EpisodeStatus, MetricEntry};

/// A database failure as the writer reports it.
pub(super) fn db_err(e: anyhow::Error) -> WriteError {
    WriteError::from_db(&e)
}

/// The run's stored episode count; [`WriteError::UnknownRun`] if there is no such run.
pub(super) async fn episode_count(
    conn: &mut SqliteConnection,
    run_id: &str,
) -> Result<u64, WriteError> {
    let n: Option<i64> = sqlx::query_scalar("SELECT episode_count FROM runs WHERE id = ?")
        .bind(run_id)
        .fetch_optional(&mut *conn)
        .await
        .map_err(|e| db_err(e.into()))?;
    n.map(|n| n as u64).ok_or(WriteError::UnknownRun)
}

/// Refuses a policy version the run has not published.
pub(super) async fn check_version(
    conn: &mut SqliteConnection,
    run_id: &str,
    version: Option<u64>,
    field: &str,
) -> Result<(), WriteError> {
    let Some(v) = version else { return Ok(()) };
    let latest = policies::latest_version(&mut *conn, run_id)
        .await
        .map_err(db_err)?;
    version_check(v, latest, field)
}

/// Refuses version `v` when the run's newest published version is `latest`.
fn version_check(v: u64, latest: Option<u64>, field: &str) -> Result<(), WriteError> {
    if v == 0 || latest.is_none_or(|l| v > l) {
        return Err(WriteError::invalid(
            "invalid_episode",
            field,
            format!(
                "{field}: no policy version {v} in this run (newest: {})",
                latest.map_or("none".into(), |l| l.to_string())
            ),
        ));
    }
    Ok(())
}

/// Stores uploaded episodes in order; answers each one's status (stored or duplicate).
///
/// The lookups are made once for the whole upload (which ids are stored, which are being
/// streamed, the newest policy version) and the new episodes are inserted in multi-row
/// statements: a statement costs about as much as an episode's row, so per-episode lookups
/// would cost more than the inserts.
pub(super) async fn store_episodes(
    conn: &mut SqliteConnection,
    run_id: &str,
    eps: Vec<NewEpisode>,
) -> Result<Vec<EpisodeStatus>, WriteError> {
    let first = episode_count(conn, run_id).await?;
    let ids: Vec<&str> = eps.iter().map(|e| e.id.as_str()).collect();
    let mut known = episodes::find_many(&mut *conn, &ids)
        .await
        .map_err(db_err)?;
    let streamed = episodes::open_ids(&mut *conn, &ids).await.map_err(db_err)?;
    let latest = if eps.iter().any(|e| e.policy_version.is_some()) {
        policies::latest_version(&mut *conn, run_id)
            .await
            .map_err(db_err)?
    } else {
        None
    };
    let mut statuses = Vec::with_capacity(eps.len());
    let mut new = Vec::with_capacity(eps.len());
    for (i, ep) in eps.iter().enumerate() {
        let field = format!("episodes[{i}].id");
        if let Some(known) = known.get(&ep.id) {
            if known.run_id != run_id {
                return Err(WriteError::conflict(
                    field.clone(),
                    format!("{field}: episode {} is stored in another run", ep.id),
                ));
            }
            if known.digest != ep.digest {
                return Err(WriteError::conflict(
                    field.clone(),
                    format!(
                        "{field}: episode {} is stored with different content",
                        ep.id
                    ),
                ));
            }
            statuses.push(EpisodeStatus {
                id: ep.id.clone(),
                status: "duplicate".into(),
                index: known.index,
            });
            continue;
        }
        if streamed.contains(&ep.id) {
            return Err(WriteError::conflict(
                field.clone(),
                format!(
                    "{field}: episode {} is being streamed over the WebSocket",
                    ep.id
                ),
            ));
        }
        if let Some(v) = ep.policy_version {
            version_check(v, latest, &format!("episodes[{i}].policy_version"))?;
        }
        let index = first + new.len() as u64;
        // A repeat of this id later in the same upload is a duplicate of this one.
        known.insert(
            ep.id.clone(),
            episodes::Known {
                run_id: run_id.to_string(),
                index,
                digest: ep.digest.to_vec(),
                steps: ep.episode.len() as u64,
            },
        );
        statuses.push(EpisodeStatus {
            id: ep.id.clone(),
            status: "stored".into(),
            index,
        });
        new.push(ep);
    }
    for (k, chunk) in new.chunks(episodes::EPISODES_PER_INSERT).enumerate() {
        let at = first + (k * episodes::EPISODES_PER_INSERT) as u64;
        episodes::insert_many(&mut *conn, run_id, at, chunk)
            .await
            .map_err(db_err)?;
    }
    if !new.is_empty() {
        let transitions = new.iter().map(|e| e.episode.len() as u64).sum();
        runs::add_counts(&mut *conn, run_id, new.len() as u64, transitions)
            .await
            .map_err(db_err)?;
    }
    Ok(statuses)
}

/// Records an iteration and, if it has one, inserts its policy version.
pub(super) async fn publish(
    conn: &mut SqliteConnection,
    p: &Publication,
) -> Result<MetricEntry, WriteError> {
    let done = metrics::count(&mut *conn, &p.run_id)
        .await
        .map_err(db_err)?;
    if p.metric.iteration != done + 1 {
        return Err(WriteError::Failed(format!(
            "iteration {} recorded after {done}",
            p.metric.iteration
        )));
    }
    if let Some((hash, document)) = &p.policy {
        let latest = policies::latest_version(&mut *conn, &p.run_id)
            .await
            .map_err(db_err)?
            .unwrap_or(0);
        let version = p.metric.policy_version.unwrap_or(0);
        if version != latest + 1 {
            return Err(WriteError::Failed(format!(
                "policy version {version} published after {latest}"
            )));
        }
        policies::insert(
            &mut *conn,
            &p.run_id,
            version,
            hash,
            document,
            p.metric.iteration,
        )
        .await
        .map_err(db_err)?;
    }
    let time = metrics::insert(&mut *conn, &p.run_id, &p.metric)
        .await
        .map_err(db_err)?;
    runs::set_trained_episodes(&mut *conn, &p.run_id, p.trained_episodes)
        .await
        .map_err(db_err)?;
    runs::set_trainer_state(
        &mut *conn,
        &p.run_id,
        p.trainer_state,
        p.trainer_detail.as_deref(),
    )
    .await
    .map_err(db_err)?;
    Ok(MetricEntry {
        time,
        ..p.metric.clone()
    })
}
