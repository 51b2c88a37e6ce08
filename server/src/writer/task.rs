//! The writer task: takes the queued commands in groups, applies each, commits once, then
//! answers.

use std::sync::Arc;
use std::time::Duration;

use sqlx::SqliteConnection;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::deploy::deploy;
use super::store::{Upload, create_run, publish, store_episodes, store_uploads};
use super::stream::{OpenEpisodes, StepRequest, append_steps, begin, end_episode};
use super::{Change, Command, Counters, MAX_GROUP, Reply, WriteError, WriterFaults, group_stats};
use crate::db::{self, deployments, runs};
use crate::hub::{Hub, ServerEvent};
use crate::ingest::NewEpisode;
use crate::wire::{EpisodeStatus, MetricEvent, PolicyEvent};

/// Something to do once the transaction is committed.
enum Effect {
    RunChanged(String),
    WakeTrainer(String),
    Event(ServerEvent),
}

/// An answer waiting for the commit: given the commit's failure, if any, it sends.
type Finisher = Box<dyn FnOnce(Option<WriteError>) + Send>;

fn finisher<T: Send + 'static>(reply: Reply<T>, result: Result<T, WriteError>) -> Finisher {
    Box::new(move |commit_failure| {
        let _ = reply.send(match commit_failure {
            Some(e) => Err(e),
            None => result,
        });
    })
}

async fn exec(conn: &mut SqliteConnection, sql: &str) -> anyhow::Result<()> {
    sqlx::query(sql).execute(conn).await?;
    Ok(())
}

/// The task's body: runs until `stop` is cancelled or every handle is dropped.
pub(super) async fn run(
    mut conn: SqliteConnection,
    mut rx: mpsc::Receiver<Command>,
    hub: Hub,
    stop: CancellationToken,
    faults: WriterFaults,
    counters: Arc<Counters>,
) {
    let early_ack = faults.ack_before_commit;
    if early_ack {
        tracing::warn!("failpoint ack-before-commit is active: acknowledgements are NOT durable");
    }
    let mut open = OpenEpisodes::default();
    let mut closing = false;
    loop {
        let next = tokio::select! {
            c = rx.recv() => c,
            _ = stop.cancelled(), if !closing => {
                // Refuse new commands; what is queued is still received, committed and answered.
                rx.close();
                closing = true;
                continue;
            }
        };
        let Some(first) = next else { break };
        if let Some(stall) = faults.stall {
            tokio::time::sleep(stall).await;
        }
        let mut group = vec![first];
        while group.len() < MAX_GROUP {
            match rx.try_recv() {
                Ok(c) => group.push(c),
                Err(_) => break,
            }
        }
        let carried = group_stats(&group);
        let mut finishers: Vec<Finisher> = Vec::with_capacity(group.len());
        let mut effects = Vec::new();
        if let Err(e) = exec(&mut conn, "BEGIN IMMEDIATE").await {
            let err = WriteError::from_db(&e);
            tracing::error!(error = %e, "cannot begin a write transaction");
            for cmd in group {
                fail(cmd, err.clone());
            }
            open.forget_all();
            continue;
        }
        // SQLite rolls the whole transaction back on SQLITE_FULL: the rest of the group is
        // refused the same way, and the failed commit below is reported as a full store.
        let mut full = false;
        let mut steps = Vec::new();
        let mut uploads = Vec::new();
        for cmd in group {
            if full {
                fail(cmd, WriteError::StorageFull);
                continue;
            }
            let change = match cmd {
                Command::Step(step, reply) => {
                    steps.push((step, reply));
                    continue;
                }
                Command::Change(Change::StoreEpisodes(run_id, eps, reply)) => {
                    uploads.push((run_id, eps, reply));
                    continue;
                }
                Command::Change(change) => change,
            };
            full = flush(
                &mut conn,
                &mut open,
                (&mut steps, &mut uploads),
                &mut finishers,
                &mut effects,
            )
            .await;
            if full {
                fail_change(change, WriteError::StorageFull);
                fail_uploads(&mut uploads, WriteError::StorageFull);
                continue;
            }
            let (fin, err, fx) = apply(&mut conn, &mut open, change).await;
            finishers.push(fin);
            full = settle(err, fx, &mut effects);
        }
        if !full {
            full = flush(
                &mut conn,
                &mut open,
                (&mut steps, &mut uploads),
                &mut finishers,
                &mut effects,
            )
            .await;
        }
        fail_uploads(&mut uploads, WriteError::StorageFull);
        if early_ack {
            for f in finishers.drain(..) {
                f(None);
            }
            tokio::time::sleep(Duration::from_millis(250)).await;
        }
        match exec(&mut conn, "COMMIT").await {
            Ok(()) => {
                counters.add(&carried);
                for f in finishers {
                    f(None);
                }
                for fx in effects {
                    match fx {
                        Effect::RunChanged(id) => hub.run_changed(&id),
                        Effect::WakeTrainer(id) => hub.wake_trainer(&id),
                        Effect::Event(ev) => hub.send(ev),
                    }
                }
            }
            Err(e) => {
                let err = if full {
                    WriteError::StorageFull
                } else {
                    WriteError::from_db(&e)
                };
                tracing::error!(error = %e, "commit failed; nothing in this group is acknowledged");
                let _ = exec(&mut conn, "ROLLBACK").await;
                open.forget_all();
                for f in finishers {
                    f(Some(err.clone()));
                }
            }
        }
        open.trim();
    }
    db::close(conn).await;
    tracing::debug!("writer stopped");
}

fn fail(cmd: Command, e: WriteError) {
    match cmd {
        Command::Step(_, r) => drop(r.send(Err(e))),
        Command::Change(change) => fail_change(change, e),
    }
}

fn fail_change(change: Change, e: WriteError) {
    match change {
        Change::CreateRun(_, r) => drop(r.send(Err(e))),
        Change::StoreEpisodes(_, _, r) => drop(r.send(Err(e))),
        Change::Begin { reply, .. } => drop(reply.send(Err(e))),
        Change::End(_, r) => drop(r.send(Err(e))),
        Change::Publish(_, r) => drop(r.send(Err(e))),
        Change::TrainerState(_, _, _, r) => drop(r.send(Err(e))),
        Change::SetToken(_, _, r) => drop(r.send(Err(e))),
        Change::Deploy { reply, .. } => drop(reply.send(Err(e))),
        Change::AgentSlot(_, _, r) => drop(r.send(Err(e))),
    }
}

/// Applies the streamed steps collected so far (emptying `steps`) and queues their answers;
/// whether the store is full.
async fn apply_steps(
    conn: &mut SqliteConnection,
    open: &mut OpenEpisodes,
    steps: &mut Vec<StepRequest>,
    finishers: &mut Vec<Finisher>,
) -> bool {
    if steps.is_empty() {
        return false;
    }
    let (answers, full) = append_steps(conn, open, std::mem::take(steps)).await;
    finishers.extend(
        answers
            .into_iter()
            .map(|(reply, answer)| finisher(reply, answer)),
    );
    full
}

/// Keeps a change's after-commit effects if it succeeded; whether it found the store full.
fn settle(err: Option<WriteError>, fx: Vec<Effect>, effects: &mut Vec<Effect>) -> bool {
    match err {
        None => {
            effects.extend(fx);
            false
        }
        Some(WriteError::StorageFull) => true,
        Some(_) => false,
    }
}

/// Applies the streamed steps and then the uploads collected so far; whether the store is full.
async fn flush(
    conn: &mut SqliteConnection,
    open: &mut OpenEpisodes,
    (steps, uploads): (&mut Vec<StepRequest>, &mut Vec<PendingUpload>),
    finishers: &mut Vec<Finisher>,
    effects: &mut Vec<Effect>,
) -> bool {
    apply_steps(conn, open, steps, finishers).await
        || apply_uploads(conn, open, uploads, finishers, effects).await
}

/// After an upload that stored something: the run changed and its trainer has new episodes.
fn upload_effects(
    run_id: String,
    answer: &Result<Vec<EpisodeStatus>, WriteError>,
    effects: &mut Vec<Effect>,
) {
    if answer
        .as_ref()
        .is_ok_and(|s| s.iter().any(|e| e.status == "stored"))
    {
        effects.push(Effect::RunChanged(run_id.clone()));
        effects.push(Effect::WakeTrainer(run_id));
    }
}

/// An upload waiting in the group: its run, its episodes and who waits for the answer.
type PendingUpload = (String, Vec<NewEpisode>, Reply<Vec<EpisodeStatus>>);

fn fail_uploads(uploads: &mut Vec<PendingUpload>, e: WriteError) {
    for (_, _, reply) in uploads.drain(..) {
        let _ = reply.send(Err(e.clone()));
    }
}

/// Applies the uploads collected so far (emptying `uploads`) in one savepoint with one set of
/// lookups and multi-row inserts ([`store_uploads`]), and queues their answers; whether the store
/// is full. When the batch fails in the database it is rolled back and each upload is applied
/// on its own, so one upload's failure is never another's.
async fn apply_uploads(
    conn: &mut SqliteConnection,
    open: &mut OpenEpisodes,
    uploads: &mut Vec<PendingUpload>,
    finishers: &mut Vec<Finisher>,
    effects: &mut Vec<Effect>,
) -> bool {
    let mut pending = std::mem::take(uploads);
    if pending.is_empty() {
        return false;
    }
    if pending.len() > 1 && exec(conn, "SAVEPOINT uploads").await.is_ok() {
        let batch: Vec<Upload<'_>> = pending
            .iter()
            .map(|(run_id, eps, _)| (run_id.as_str(), eps.as_slice()))
            .collect();
        let answers = store_uploads(conn, &batch).await;
        let released = match &answers {
            Ok(_) => exec(conn, "RELEASE uploads").await.is_ok(),
            Err(_) => false,
        };
        // SQLITE_FULL rolls the whole transaction back: nothing more may run in this group,
        // since a new savepoint would open a new transaction without the group's earlier
        // changes, and the commit would then acknowledge them.
        if let Err(WriteError::StorageFull) = answers {
            fail_uploads(&mut pending, WriteError::StorageFull);
            return true;
        }
        if let (Ok(answers), true) = (answers, released) {
            for ((run_id, _, reply), answer) in pending.into_iter().zip(answers) {
                upload_effects(run_id, &answer, effects);
                finishers.push(finisher(reply, answer));
            }
            return false;
        }
        let rolled_back = match exec(conn, "ROLLBACK TO uploads").await {
            Ok(()) => exec(conn, "RELEASE uploads").await.is_ok(),
            Err(_) => false,
        };
        if !rolled_back {
            // The transaction is gone: refuse the uploads and the rest of the group, as for a
            // full store (the commit then fails and answers everyone with an error).
            tracing::error!("the upload batch could not be rolled back; refusing the group");
            fail_uploads(&mut pending, WriteError::StorageFull);
            return true;
        }
    }
    let mut full = false;
    for (run_id, eps, reply) in pending {
        if full {
            let _ = reply.send(Err(WriteError::StorageFull));
            continue;
        }
        let (fin, err, fx) = apply(conn, open, Change::StoreEpisodes(run_id, eps, reply)).await;
        finishers.push(fin);
        full = settle(err, fx, effects);
    }
    full
}

/// Runs one change in a savepoint, rolled back if it fails; returns its answer to come, its
/// error if it failed, and what to do after the commit.
async fn apply(
    conn: &mut SqliteConnection,
    open: &mut OpenEpisodes,
    change: Change,
) -> (Finisher, Option<WriteError>, Vec<Effect>) {
    if let Err(e) = exec(conn, "SAVEPOINT command").await {
        let err = WriteError::from_db(&e);
        let answer = err.clone();
        let fin: Finisher = Box::new(move |_| fail_change(change, answer));
        return (fin, Some(err), Vec::new());
    }
    let mut fx = Vec::new();
    let (err, fin) = match change {
        Change::CreateRun(run, r) => {
            let res = create_run(conn, &run).await;
            fx.push(Effect::RunChanged(run.id.clone()));
            (res.as_ref().err().cloned(), finisher(r, res))
        }
        Change::StoreEpisodes(run_id, eps, r) => {
            let res = store_episodes(conn, &run_id, &eps).await;
            upload_effects(run_id, &res, &mut fx);
            (res.as_ref().err().cloned(), finisher(r, res))
        }
        Change::Begin {
            run_id,
            agent,
            episode_id,
            begun,
            reply,
        } => {
            let res = begin(conn, open, &run_id, &agent, &episode_id, begun).await;
            (res.as_ref().err().cloned(), finisher(reply, res))
        }
        Change::End(end, r) => {
            let res = end_episode(conn, open, &end).await;
            if res.as_ref().is_ok_and(|s| s.status == "stored") {
                fx.push(Effect::RunChanged(end.run_id.clone()));
                fx.push(Effect::WakeTrainer(end.run_id.clone()));
            }
            (res.as_ref().err().cloned(), finisher(r, res))
        }
        Change::Publish(p, r) => {
            let res = publish(conn, &p).await;
            if let Ok(metric) = &res {
                fx.push(Effect::RunChanged(p.run_id.clone()));
                fx.push(Effect::Event(ServerEvent::Metric(Box::new(MetricEvent {
                    run_id: p.run_id.clone(),
                    metric: metric.clone(),
                }))));
                if let (Some((hash, _)), Some(version)) = (&p.policy, p.metric.policy_version) {
                    fx.push(Effect::Event(ServerEvent::Policy(PolicyEvent {
                        run_id: p.run_id.clone(),
                        version,
                        content_hash: hash.clone(),
                    })));
                }
            }
            (res.as_ref().err().cloned(), finisher(r, res))
        }
        Change::TrainerState(run_id, state, detail, r) => {
            let res = runs::set_trainer_state(&mut *conn, &run_id, state, detail.as_deref())
                .await
                .map_err(|e| WriteError::from_db(&e));
            fx.push(Effect::RunChanged(run_id));
            (res.as_ref().err().cloned(), finisher(r, res))
        }
        Change::SetToken(run_id, digest, r) => {
            let res = runs::set_token_digest(&mut *conn, &run_id, &digest)
                .await
                .map_err(|e| WriteError::from_db(&e));
            (res.as_ref().err().cloned(), finisher(r, res))
        }
        Change::Deploy {
            run_id,
            expected,
            action,
            reply,
        } => {
            let res = deploy(conn, &run_id, expected.as_ref(), &action).await;
            if let Ok(Some(event)) = &res {
                fx.push(Effect::RunChanged(run_id));
                fx.push(Effect::Event(ServerEvent::Deployment(Box::new(
                    event.clone(),
                ))));
            }
            (res.as_ref().err().cloned(), finisher(reply, res))
        }
        Change::AgentSlot(run_id, agent, r) => {
            let res = deployments::slot(conn, &run_id, &agent)
                .await
                .map_err(|e| WriteError::from_db(&e));
            (res.as_ref().err().cloned(), finisher(r, res))
        }
    };
    let end = if err.is_none() {
        exec(conn, "RELEASE command").await
    } else {
        match exec(conn, "ROLLBACK TO command").await {
            Ok(()) => exec(conn, "RELEASE command").await,
            Err(e) => Err(e),
        }
    };
    if let Err(e) = end {
        // The transaction is broken; the commit will fail and answer everyone with an error.
        tracing::error!(error = %e, "savepoint failed");
    }
    (fin, err, fx)
}
