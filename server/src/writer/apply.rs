//! What each command does inside its own savepoint, and what it leaves to do once the
//! transaction is committed.

use sqlx::AnyConnection;

use super::agents::seen;
use super::answers::{Answers, Effect, Outcome, upload_effects};
use super::command::Command;
use super::deploy::deploy;
use super::error::{WriteError, db_err};
use super::store::{create_run, publish, store_episodes};
use super::stream::{OpenEpisodes, abandon, append_steps, begin, end_episode};
use crate::db::tx::Savepoint;
use crate::db::{deployments, leases, runs};
use crate::hub::ServerEvent;
use qbatch_core::wire::{MetricEvent, PolicyEvent, StoredAs};

/// Runs one command in a savepoint, rolled back if it fails; its answer waits in `answers`.
/// The outcome's effects are the command's if it succeeded.
pub(super) async fn in_savepoint(
    conn: &mut AnyConnection,
    open: &mut OpenEpisodes,
    command: Command,
    answers: &mut Answers,
) -> Outcome {
    if let Err(e) = Savepoint::Command.open(conn).await {
        let err = WriteError::from_db(&e);
        let gone = err.ends_transaction().then(|| err.clone());
        command.refuse(err);
        return Outcome {
            gone,
            effects: Vec::new(),
        };
    }
    let (err, effects) = run(conn, open, command, answers).await;
    let end = match err {
        None => Savepoint::Command.release(conn).await,
        Some(_) => Savepoint::Command.undo(conn).await,
    };
    if let Err(e) = end {
        // The transaction is broken; the commit will fail and answer everyone with an error.
        tracing::error!(error = %e, "savepoint failed");
    }
    match err {
        None => Outcome {
            gone: None,
            effects,
        },
        Some(e) => Outcome {
            gone: e.ends_transaction().then_some(e),
            effects: Vec::new(),
        },
    }
}

/// Keeps `result` for `reply`; its error, if any.
fn answer<T: Send + 'static>(
    answers: &mut Answers,
    reply: super::command::Reply<T>,
    result: Result<T, WriteError>,
) -> Option<WriteError> {
    let err = result.as_ref().err().cloned();
    answers.push(reply, result);
    err
}

/// Runs one command; its error, if it failed, and its effects.
async fn run(
    conn: &mut AnyConnection,
    open: &mut OpenEpisodes,
    command: Command,
    answers: &mut Answers,
) -> (Option<WriteError>, Vec<Effect>) {
    let mut fx = Vec::new();
    let err = match command {
        Command::CreateRun(run, r) => {
            let res = create_run(conn, &run).await;
            fx.push(Effect::RunChanged(run.id.clone()));
            answer(answers, r, res)
        }
        Command::StoreEpisodes(upload, r) => {
            let res = store_episodes(conn, &upload).await;
            upload_effects(upload.run_id, &res, &mut fx);
            answer(answers, r, res)
        }
        Command::Begin {
            run_id,
            agent,
            episode_id,
            begun,
            reply,
        } => {
            let res = begin(conn, open, &run_id, &agent, &episode_id, begun).await;
            answer(answers, reply, res)
        }
        Command::Step(step, r) => {
            // Steps come in batches; one on its own is a batch of one.
            let (mut stepped, _) = append_steps(conn, open, vec![(step, r)]).await;
            let (reply, res) = stepped.remove(0);
            answer(answers, reply, res)
        }
        Command::End(end, r) => {
            let res = end_episode(conn, open, &end).await;
            if res.as_ref().is_ok_and(|s| s.status == StoredAs::Stored) {
                fx.push(Effect::RunChanged(end.run_id.clone()));
                fx.push(Effect::WakeTrainer(end.run_id.clone()));
            }
            answer(answers, r, res)
        }
        Command::Abandon(key, r) => {
            let res = abandon(conn, open, &key.run, &key.episode).await;
            answer(answers, r, res)
        }
        Command::Publish(p, r) => {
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
            answer(answers, r, res)
        }
        Command::TrainerState {
            run_id,
            state,
            detail,
            reply,
        } => {
            let res = runs::set_trainer_state(&mut *conn, &run_id, state, detail.as_deref())
                .await
                .map_err(db_err);
            fx.push(Effect::RunChanged(run_id));
            answer(answers, reply, res)
        }
        Command::SetToken {
            run_id,
            digest,
            reply,
        } => {
            let res = runs::set_token_digest(&mut *conn, &run_id, &digest)
                .await
                .map_err(db_err);
            answer(answers, reply, res)
        }
        Command::Deploy {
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
            answer(answers, reply, res)
        }
        Command::AgentSlot(key, r) => {
            let res = deployments::slot(conn, &key.run, &key.agent)
                .await
                .map_err(db_err);
            answer(answers, r, res)
        }
        Command::AgentSeen(sighting, r) => {
            let res = seen(conn, &sighting).await;
            if res.is_ok() {
                fx.push(Effect::RunChanged(sighting.key.run));
            }
            answer(answers, r, res)
        }
        Command::ClaimLease {
            run_id,
            lease,
            reply,
        } => {
            let res = leases::claim(conn, &run_id, &lease.holder, lease.ttl)
                .await
                .map_err(db_err);
            answer(answers, reply, res)
        }
        Command::Forget(ids, r) => {
            open.forget(&ids);
            answer(answers, r, Ok(()))
        }
        Command::ReleaseLease(key, r) => {
            let res = leases::release(&mut *conn, &key.run, &key.holder)
                .await
                .map_err(db_err);
            answer(answers, r, res)
        }
    };
    (err, fx)
}
