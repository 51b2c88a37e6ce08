//! The writes that are not streaming: uploaded episodes and published iterations, and the
//! lookups they share with the streamed ones.

use std::collections::{HashMap, HashSet};

use sqlx::AnyConnection;

use super::command::{Origin, Publication, UploadWrite};
use super::error::{WriteError, db_err};
use crate::db::{deployments, episodes, leases, metrics, policies, runs, tx};
use crate::domain::NewEpisode;
use qbatch_core::FieldError;
use qbatch_core::wire::{
    EpisodeId, EpisodeStatus, ErrorCode, MetricEntry, RunId, StoredAs, Version,
};

/// Inserts a run with its deployment row.
pub(super) async fn create_run(
    conn: &mut AnyConnection,
    run: &runs::NewRun,
) -> Result<(), WriteError> {
    runs::insert(&mut *conn, run).await.map_err(db_err)?;
    deployments::insert(&mut *conn, &run.id, &run.deployment)
        .await
        .map_err(db_err)
}

/// The run's stored episode count, its row locked until the transaction ends;
/// [`WriteError::UnknownRun`] if there is no such run.
pub(super) async fn episode_count(
    conn: &mut AnyConnection,
    run_id: &RunId,
) -> Result<u64, WriteError> {
    tx::lock_runs(&mut *conn, &[run_id.as_str()])
        .await
        .map_err(db_err)?;
    runs::episode_count(conn, run_id)
        .await
        .map_err(db_err)?
        .ok_or(WriteError::UnknownRun)
}

/// Refuses a policy version the run has not published.
pub(super) async fn check_version(
    conn: &mut AnyConnection,
    run_id: &RunId,
    version: Option<Version>,
    field: &str,
) -> Result<(), WriteError> {
    let Some(v) = version else { return Ok(()) };
    let latest = policies::latest_version(&mut *conn, run_id)
        .await
        .map_err(db_err)?;
    version_check(v, latest, field)
}

/// Refuses version `v` when the run's newest published version is `latest`.
fn version_check(v: Version, latest: Option<Version>, field: &str) -> Result<(), WriteError> {
    if v.get() == 0 || latest.is_none_or(|l| v > l) {
        return Err(WriteError::invalid(
            ErrorCode::InvalidEpisode,
            FieldError::new(
                field,
                format!(
                    "no policy version {v} in this run (newest: {})",
                    latest.map_or("none".into(), |l| l.to_string())
                ),
            ),
        ));
    }
    Ok(())
}

/// Stores uploaded episodes in order; answers each one's status (stored or duplicate).
pub(super) async fn store_episodes(
    conn: &mut AnyConnection,
    upload: &UploadWrite,
) -> Result<Vec<EpisodeStatus>, WriteError> {
    let mut answers = store_uploads(conn, &[upload]).await?;
    answers
        .pop()
        .unwrap_or_else(|| Err(WriteError::Failed("an upload went unanswered".into())))
}

/// Stores several uploads, each all or none, with one set of lookups and multi-row inserts
/// for all of them; answers each upload's statuses or its refusal. `Err` is a database failure,
/// after which the caller must roll the whole batch back.
///
/// Everything is checked before anything is written: which ids are stored, which are being
/// streamed, each run's count and newest policy version are read once for the batch, and each
/// upload is checked in order against them (an accepted upload's episodes count for the ones
/// after it). A statement costs about as much as an episode's row, so lookups per episode, or
/// per upload when uploads are small, would cost more than the inserts.
pub(super) async fn store_uploads(
    conn: &mut AnyConnection,
    uploads: &[&UploadWrite],
) -> Result<Vec<Result<Vec<EpisodeStatus>, WriteError>>, WriteError> {
    let mut seen = look_up(conn, uploads).await?;
    let mut answers = Vec::with_capacity(uploads.len());
    let mut rows: Vec<(&RunId, u64, &NewEpisode)> = Vec::new();
    for upload in uploads {
        let run_id = &upload.run_id;
        match seen.plan(run_id, &upload.episodes, upload.origin) {
            Ok((statuses, new)) => {
                rows.extend(new.into_iter().map(|(index, ep)| (run_id, index, ep)));
                answers.push(Ok(statuses));
            }
            Err(e) => answers.push(Err(e)),
        }
    }
    for chunk in rows.chunks(episodes::EPISODES_PER_INSERT) {
        episodes::insert_many(&mut *conn, chunk)
            .await
            .map_err(db_err)?;
    }
    let mut added: HashMap<&RunId, (u64, u64)> = HashMap::new();
    for &(run_id, _, ep) in &rows {
        let count = added.entry(run_id).or_default();
        count.0 += 1;
        count.1 += ep.episode.len() as u64;
    }
    for (run_id, (stored, transitions)) in added {
        runs::add_counts(&mut *conn, run_id, stored, transitions)
            .await
            .map_err(db_err)?;
    }
    Ok(answers)
}

/// An accepted upload: its statuses, and its new episodes with their indices.
type Accepted<'e> = (Vec<EpisodeStatus>, Vec<(u64, &'e NewEpisode)>);

/// What a batch of uploads is checked against.
struct Seen {
    /// Each run's next episode index; absent: no such run.
    next: HashMap<RunId, u64>,
    /// Stored episodes by id, including those accepted earlier in the batch.
    known: HashMap<EpisodeId, episodes::Known>,
    /// Ids of episodes being streamed.
    streamed: HashSet<EpisodeId>,
    /// Each run's newest policy version (read only for runs whose uploads name one).
    latest: HashMap<RunId, Option<Version>>,
}

async fn look_up(conn: &mut AnyConnection, uploads: &[&UploadWrite]) -> Result<Seen, WriteError> {
    let mut run_ids: Vec<&str> = uploads.iter().map(|u| u.run_id.as_str()).collect();
    run_ids.sort_unstable();
    run_ids.dedup();
    let ids: Vec<&str> = uploads
        .iter()
        .flat_map(|u| u.episodes.iter().map(|e| e.id.as_str()))
        .collect();
    tx::lock_runs(&mut *conn, &run_ids).await.map_err(db_err)?;
    let next = runs::episode_counts(&mut *conn, &run_ids)
        .await
        .map_err(db_err)?;
    let known = episodes::find_many(&mut *conn, &ids)
        .await
        .map_err(db_err)?;
    let streamed = episodes::open_ids(&mut *conn, &ids).await.map_err(db_err)?;
    let mut latest = HashMap::new();
    for upload in uploads {
        let (run_id, eps) = (&upload.run_id, &upload.episodes);
        if !latest.contains_key(run_id) && eps.iter().any(|e| e.policy_version.is_some()) {
            let v = policies::latest_version(&mut *conn, run_id)
                .await
                .map_err(db_err)?;
            latest.insert(run_id.clone(), v);
        }
    }
    Ok(Seen {
        next,
        known,
        streamed,
        latest,
    })
}

impl Seen {
    /// Checks one upload; when it is accepted, answers its statuses and its new episodes with
    /// their indices, and counts them as stored for the uploads after it.
    fn plan<'e>(
        &mut self,
        run_id: &RunId,
        eps: &'e [NewEpisode],
        origin: Origin,
    ) -> Result<Accepted<'e>, WriteError> {
        let first = *self.next.get(run_id).ok_or(WriteError::UnknownRun)?;
        let mut statuses = Vec::with_capacity(eps.len());
        let mut new: Vec<(u64, &NewEpisode)> = Vec::with_capacity(eps.len());
        // Ids accepted earlier in this upload: a repeat is a duplicate of the first.
        let mut accepted: HashMap<&str, (u64, &[u8; 32])> = HashMap::new();
        for (i, ep) in eps.iter().enumerate() {
            let field = format!("{}.id", origin.name(i));
            let earlier = accepted
                .get(ep.id.as_str())
                .map(|&(index, digest)| (run_id, index, &digest[..]));
            let stored = self
                .known
                .get(&ep.id)
                .map(|k| (&k.run_id, k.index, k.digest.as_slice()));
            if let Some((known_run, index, digest)) = earlier.or(stored) {
                if known_run != run_id {
                    return Err(WriteError::conflict(
                        field.clone(),
                        format!("{field}: episode {} is stored in another run", ep.id),
                    ));
                }
                if digest != ep.digest {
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
                    status: StoredAs::Duplicate,
                    index,
                });
                continue;
            }
            if self.streamed.contains(&ep.id) {
                return Err(WriteError::conflict(
                    field.clone(),
                    format!(
                        "{field}: episode {} is being streamed over the WebSocket",
                        ep.id
                    ),
                ));
            }
            if let Some(v) = ep.policy_version {
                let latest = self.latest.get(run_id).copied().flatten();
                let field = format!("{}.policy_version", origin.name(i));
                version_check(v, latest, &field)?;
            }
            let index = first + new.len() as u64;
            accepted.insert(ep.id.as_str(), (index, &ep.digest));
            statuses.push(EpisodeStatus {
                id: ep.id.clone(),
                status: StoredAs::Stored,
                index,
            });
            new.push((index, ep));
        }
        self.next.insert(run_id.clone(), first + new.len() as u64);
        for &(index, ep) in &new {
            let known = episodes::Known {
                run_id: run_id.clone(),
                index,
                digest: ep.digest.to_vec(),
                steps: ep.episode.len() as u64,
            };
            self.known.insert(ep.id.clone(), known);
        }
        Ok((statuses, new))
    }
}

/// Records an iteration and, if it has one, inserts its policy version.
pub(super) async fn publish(
    conn: &mut AnyConnection,
    p: &Publication,
) -> Result<MetricEntry, WriteError> {
    if let Some(lease) = &p.lease {
        let held = leases::claim(&mut *conn, &p.run_id, &lease.holder, lease.ttl)
            .await
            .map_err(db_err)?;
        if !held {
            return Err(WriteError::LeaseHeld);
        }
    }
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
            .map_or(0, Version::get);
        let version = p.metric.policy_version.map_or(0, Version::get);
        if version != latest + 1 {
            return Err(WriteError::Failed(format!(
                "policy version {version} published after {latest}"
            )));
        }
        policies::insert(
            &mut *conn,
            &p.run_id,
            Version::new(version),
            hash,
            document,
            p.metric.iteration,
        )
        .await
        .map_err(db_err)?;
    }
    let time = metrics::insert(&mut *conn, &p.run_id, &p.metric, p.kernel)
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::writer::test_support::{episode, stalled_writer_with_run};

    #[tokio::test]
    async fn uploads_queued_together_are_stored_in_one_batch_each_all_or_none() {
        let dir = tempfile::tempdir().unwrap();
        let (w, stop, task) = stalled_writer_with_run(&dir.path().join("t.sqlite")).await;
        let uploads = [
            ("run", vec![episode(1, 0.01), episode(2, 0.01)]),
            // A repeat of an episode accepted just before, in the same batch: a duplicate.
            ("run", vec![episode(3, 0.01), episode(1, 0.01)]),
            // Episode 2 with other content: the whole upload is refused, episode 4 too.
            ("run", vec![episode(4, 0.01), episode(2, 0.5)]),
            ("nowhere", vec![episode(5, 0.01)]),
            ("run", vec![episode(6, 0.01), episode(6, 0.01)]),
        ];
        // Queued in order (each is sent at its first poll), then answered together.
        let answers = futures::future::join_all(
            uploads
                .into_iter()
                .map(|(run, eps)| w.store_episodes(run.into(), eps)),
        )
        .await;
        let statuses = |k: usize| -> Vec<(StoredAs, u64)> {
            let a: &Vec<EpisodeStatus> = answers[k].as_ref().unwrap();
            a.iter().map(|s| (s.status, s.index)).collect()
        };
        let stored = |i| (StoredAs::Stored, i);
        let duplicate = |i| (StoredAs::Duplicate, i);
        assert_eq!(statuses(0), vec![stored(0), stored(1)]);
        assert_eq!(statuses(1), vec![stored(2), duplicate(0)]);
        assert!(matches!(answers[2], Err(WriteError::Conflict { .. })));
        assert!(matches!(answers[3], Err(WriteError::UnknownRun)));
        assert_eq!(statuses(4), vec![stored(3), duplicate(3)]);
        stop.cancel();
        task.await.unwrap();

        let store = crate::db::open(&dir.path().join("t.sqlite"), None)
            .await
            .unwrap();
        let mut conn = store.readers.acquire().await.unwrap();
        assert_eq!(episode_count(&mut conn, &"run".into()).await.unwrap(), 4);
        let ids: Vec<String> = (1..=6)
            .map(|k| uuid::Uuid::from_u128(k).to_string())
            .collect();
        let ids: Vec<&str> = ids.iter().map(String::as_str).collect();
        let found = episodes::find_many(&mut *conn, &ids).await.unwrap();
        let mut indices: Vec<(u64, &str)> =
            found.iter().map(|(id, k)| (k.index, id.as_str())).collect();
        indices.sort();
        assert_eq!(
            indices,
            vec![(0, ids[0]), (1, ids[1]), (2, ids[2]), (3, ids[5])],
            "episodes 4 and 5 were not stored"
        );
    }
}
