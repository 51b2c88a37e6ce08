//! One group: the commands taken from the queue together, applied in one write transaction
//! and committed once; only then is each sender answered.
//!
//! Consecutive streamed steps and uploads form a [`Part::Batch`] (applied by `bulk`), stored with shared
//! multi-row statements; every other command is a part of its own, run in its own savepoint
//! so a refused command does not undo the others. SQLite rolls the whole transaction back on
//! `SQLITE_FULL`, and a lost PostgreSQL connection ends it: after that every later part is
//! refused the same way, and the failed commit is reported as a full store or an unreachable
//! database.

use std::time::Instant;

use sqlx::AnyConnection;

use super::answers::{Answers, Effect, note};
use super::apply;
use super::bulk::{self, PendingUpload};
use super::command::{self, Command};
use super::error::WriteError;
use super::faults::WriterFaults;
use super::stats::{Counters, GroupStats};
use super::stream::{OpenEpisodes, StepRequest};
use crate::db::{self, tx};
use crate::hub::Hub;
use crate::relay;
use crate::telemetry::Telemetry;

/// Most commands committed in one transaction.
pub(super) const MAX_GROUP: usize = 512;

/// A part of a group, applied as one.
pub(super) enum Part {
    /// Consecutive streamed steps and uploads (the steps are applied first).
    Batch(Vec<StepRequest>, Vec<PendingUpload>),
    /// Any other command.
    One(Command),
}

/// Splits a group's commands, in order, into its parts.
pub(super) fn parts(commands: Vec<Command>) -> Vec<Part> {
    let mut parts = Vec::new();
    let (mut steps, mut uploads) = (Vec::new(), Vec::new());
    for command in commands {
        match command {
            Command::Step(step, reply) => steps.push((step, reply)),
            Command::StoreEpisodes(upload, reply) => uploads.push((upload, reply)),
            other => {
                if !steps.is_empty() || !uploads.is_empty() {
                    parts.push(Part::Batch(
                        std::mem::take(&mut steps),
                        std::mem::take(&mut uploads),
                    ));
                }
                parts.push(Part::One(other));
            }
        }
    }
    if !steps.is_empty() || !uploads.is_empty() {
        parts.push(Part::Batch(steps, uploads));
    }
    parts
}

/// An open transaction of the write connection and what it will answer.
pub(super) struct Group<'a> {
    conn: &'a mut AnyConnection,
    open: &'a mut OpenEpisodes,
    answers: Answers,
    effects: Vec<Effect>,
    /// Why the transaction is gone (a full store, a lost connection), if it is.
    gone: Option<WriteError>,
    carried: GroupStats,
    /// When the transaction was begun, just after the commands were taken off the queue.
    began: Instant,
}

impl<'a> Group<'a> {
    /// Opens the transaction for the commands counted in `carried`.
    pub(super) async fn begin(
        conn: &'a mut AnyConnection,
        open: &'a mut OpenEpisodes,
        carried: GroupStats,
    ) -> Result<Self, WriteError> {
        let began = Instant::now();
        if let Err(e) = tx::begin(conn).await {
            tracing::error!(error = %e, "cannot begin a write transaction");
            open.forget_all();
            return Err(WriteError::from_db(&e));
        }
        Ok(Self {
            conn,
            open,
            answers: Answers::default(),
            effects: Vec::new(),
            gone: None,
            carried,
            began,
        })
    }

    /// Applies one part inside the transaction; its answers wait for the commit.
    pub(super) async fn apply(&mut self, part: Part) {
        if let Some(reason) = &self.gone {
            return refuse(part, reason.clone());
        }
        let (conn, open, answers) = (&mut *self.conn, &mut *self.open, &mut self.answers);
        let outcome = match part {
            Part::Batch(steps, uploads) => bulk::apply(conn, open, steps, uploads, answers).await,
            Part::One(command) => apply::in_savepoint(conn, open, command, answers).await,
        };
        self.gone = outcome.gone;
        self.effects.extend(outcome.effects);
    }

    /// Commits: on success every answer and then every effect goes out; on failure the
    /// transaction is rolled back, everyone is answered with the failure, and it is returned.
    /// `telemetry` learns the outcome (a full store counts as a failure) before anyone is
    /// answered.
    pub(super) async fn commit(
        mut self,
        faults: &WriterFaults,
        hub: &Hub,
        counters: &Counters,
        telemetry: &Telemetry,
    ) -> Result<(), WriteError> {
        faults.before_commit(&mut self.answers).await;
        let commands = self.carried.commands as usize;
        let committed = match self.announce(hub).await {
            Ok(()) => tx::commit(self.conn).await,
            Err(e) => Err(e),
        };
        match committed {
            Ok(()) => {
                counters.add(&self.carried);
                let outcome = match &self.gone {
                    Some(reason) => Err(reason.to_string()),
                    None => Ok(()),
                };
                telemetry.write_group(commands, self.began.elapsed(), outcome);
                self.answers.send(None);
                for effect in self.effects {
                    effect.publish(hub);
                }
                Ok(())
            }
            Err(e) => {
                let err = match (WriteError::from_db(&e), self.gone.take()) {
                    (lost @ WriteError::Unreachable(_), _) => lost,
                    (_, Some(reason)) => reason,
                    (err, None) => err,
                };
                tracing::error!(error = %e, "commit failed; nothing in this group is acknowledged");
                let _ = tx::rollback(self.conn).await;
                self.open.forget_all();
                telemetry.write_group(commands, self.began.elapsed(), Err(err.to_string()));
                self.answers.send(Some(err.clone()));
                Err(err)
            }
        }
    }
}

impl Group<'_> {
    /// On PostgreSQL, queues the group's news for the other instances in its transaction.
    async fn announce(&mut self, hub: &Hub) -> anyhow::Result<()> {
        if db::Engine::of(self.conn) != db::Engine::Postgres || self.gone.is_some() {
            return Ok(());
        }
        relay::announce(self.conn, note(&self.effects, hub.instance())).await
    }
}

/// Answers every command of `part` with `e`.
pub(super) fn refuse(part: Part, e: WriteError) {
    match part {
        Part::Batch(steps, uploads) => {
            for (_, reply) in steps {
                command::refuse(reply, e.clone());
            }
            bulk::refuse_uploads(uploads, &e);
        }
        Part::One(command) => command.refuse(e),
    }
}

#[cfg(test)]
mod tests {
    use tokio::sync::oneshot;

    use super::*;
    use crate::db::episodes::{self, Begun};
    use crate::db::runs;
    use crate::writer::StepWrite;
    use crate::writer::command::{AgentKey, Origin, UploadWrite};
    use crate::writer::test_support::{episode, run};

    /// An upload of one episode to `run`.
    fn upload(run: &str) -> UploadWrite {
        UploadWrite {
            run_id: run.into(),
            episodes: vec![episode(7, 0.01)],
            origin: Origin::Upload,
        }
    }

    /// Agent `x` of run `a`.
    fn agent_x() -> AgentKey {
        AgentKey {
            run: "a".into(),
            agent: "x".into(),
        }
    }

    fn step(index: u32) -> StepWrite {
        StepWrite {
            run_id: "a".into(),
            episode_id: "ep".into(),
            index,
            state: vec![0.5, -0.25],
            action: 1,
            cost: 0.01,
        }
    }

    #[test]
    fn steps_and_uploads_in_a_row_form_one_batch_and_any_other_command_its_own_part() {
        let (r, _a) = oneshot::channel();
        let (s0, _b) = oneshot::channel();
        let (u, _c) = oneshot::channel();
        let (s1, _d) = oneshot::channel();
        let commands = vec![
            Command::Step(step(0), s0),
            Command::StoreEpisodes(upload("a"), u),
            Command::AgentSlot(agent_x(), r),
            Command::Step(step(1), s1),
        ];
        let shape: Vec<(usize, usize)> = parts(commands)
            .iter()
            .map(|p| match p {
                Part::Batch(steps, uploads) => (steps.len(), uploads.len()),
                Part::One(_) => (0, 0),
            })
            .collect();
        assert_eq!(shape, vec![(1, 1), (0, 0), (1, 0)]);
    }

    #[tokio::test]
    async fn a_group_answers_after_its_commit_and_a_refused_command_loses_none_of_the_others() {
        let dir = tempfile::tempdir().unwrap();
        let mut store = crate::db::open(&dir.path().join("t.sqlite"), None)
            .await
            .unwrap();
        let mut open = OpenEpisodes::default();
        let (create, created) = oneshot::channel();
        let (nowhere, to_nowhere) = oneshot::channel();
        let (begin, begun) = oneshot::channel();
        let (first, first_step) = oneshot::channel();
        let (gap, gap_step) = oneshot::channel();
        let (second, second_step) = oneshot::channel();
        let (slot, slotted) = oneshot::channel();
        let commands = vec![
            Command::CreateRun(Box::new(run("a")), create),
            Command::StoreEpisodes(upload("nowhere"), nowhere),
            Command::Begin {
                run_id: "a".into(),
                agent: "x".into(),
                episode_id: "ep".into(),
                begun: Begun::default(),
                reply: begin,
            },
            Command::Step(step(0), first),
            Command::Step(step(2), gap),
            Command::Step(step(1), second),
            Command::AgentSlot(agent_x(), slot),
        ];
        let counters = Counters::default();
        let carried = GroupStats::of(&commands);
        let mut group = Group::begin(&mut store.writer.conn, &mut open, carried)
            .await
            .unwrap();
        for part in parts(commands) {
            group.apply(part).await;
        }
        let mut created = created;
        assert!(
            created.try_recv().is_err(),
            "nothing is answered before the commit"
        );
        group
            .commit(
                &WriterFaults::default(),
                &Hub::new(),
                &counters,
                &Telemetry::new("test"),
            )
            .await
            .expect("the group commits");

        assert!(created.await.unwrap().is_ok());
        assert!(matches!(
            to_nowhere.await.unwrap(),
            Err(WriteError::UnknownRun)
        ));
        assert_eq!(begun.await.unwrap().unwrap(), 0);
        assert!(first_step.await.unwrap().is_ok());
        assert!(matches!(
            gap_step.await.unwrap(),
            Err(WriteError::Invalid { .. })
        ));
        assert!(second_step.await.unwrap().is_ok());
        assert_eq!(slotted.await.unwrap().unwrap(), 0);
        let read = counters.read();
        assert_eq!(
            (read.commits, read.commands, read.steps, read.episodes),
            (1, 7, 3, 1)
        );
        let readers = &store.readers;
        assert_eq!(
            runs::episode_count(readers, &"a".into()).await.unwrap(),
            Some(0)
        );
        assert_eq!(
            episodes::open_steps(readers, &"ep".into())
                .await
                .unwrap()
                .len(),
            2
        );
        assert_eq!(
            crate::db::deployments::find_slot(readers, &"a".into(), &"x".into())
                .await
                .unwrap(),
            Some(0)
        );
    }
}
