//! Streamed episodes: `begin`, each step, and `end`.
//!
//! The writer is the only one to change `open_episodes` and `open_steps`, so once it has read
//! an open episode it can keep the episode's run and committed steps in memory
//! ([`OpenEpisodes`]): a streamed step is then checked without a query and stored with a share
//! of one multi-row INSERT, and `end` assembles the episode without reading its steps back.
//! What is kept describes the current transaction; when a transaction is not committed, the
//! writer forgets everything and reads again. With several instances on one PostgreSQL
//! database another instance's writer may have added steps since (the agent streamed there in
//! between), so a session's `hello` makes the writer forget that agent's open episodes
//! ([`OpenEpisodes::forget`]) before they are read for its resume point.

use std::collections::HashMap;

use sqlx::AnyConnection;

use super::command::{EndWrite, Reply, StepOutcome, StepWrite};
use super::error::{WriteError, db_err};
use super::store::{check_version, episode_count};
use crate::db::episodes::{self, Begun};
use crate::db::{deployments, runs};
use crate::validation;
use qbatch_core::FieldError;
use qbatch_core::wire::{AgentName, EpisodeId, EpisodeStatus, ErrorCode, RunId, StoredAs};

/// Most numbers kept in memory (4 bytes each; a step of a 5-dimensional state is 7): 16 MiB.
/// Past it the writer forgets every open episode (each is read again on its next message), so
/// abandoned streams cannot grow the writer's memory.
const MAX_KEPT_VALUES: usize = 4 << 20;

/// The open episodes the writer has read or begun, with their committed steps.
#[derive(Debug)]
pub(super) struct OpenEpisodes {
    by_id: HashMap<EpisodeId, Kept>,
    /// Numbers kept over all episodes.
    values: usize,
    limit: usize,
}

impl Default for OpenEpisodes {
    fn default() -> Self {
        Self {
            by_id: HashMap::new(),
            values: 0,
            limit: MAX_KEPT_VALUES,
        }
    }
}

/// An open episode's run and committed steps, flat.
#[derive(Debug)]
struct Kept {
    run_id: RunId,
    begun: Begun,
    states: Vec<f32>,
    actions: Vec<u32>,
    costs: Vec<f32>,
}

impl Kept {
    fn new(run_id: &RunId, begun: Begun) -> Self {
        Kept {
            run_id: run_id.clone(),
            begun,
            states: Vec::new(),
            actions: Vec::new(),
            costs: Vec::new(),
        }
    }

    fn read(run_id: &RunId, begun: Begun, rows: Vec<episodes::StepRow>) -> Self {
        let mut kept = Kept::new(run_id, begun);
        for (state, action, cost) in rows {
            kept.push(&state, action, cost);
        }
        kept
    }

    fn len(&self) -> u32 {
        self.actions.len() as u32
    }

    /// The numbers it holds.
    fn values(&self) -> usize {
        self.states.len() + self.actions.len() + self.costs.len()
    }

    fn push(&mut self, state: &[f32], action: u32, cost: f32) {
        self.states.extend_from_slice(state);
        self.actions.push(action);
        self.costs.push(cost);
    }

    /// Whether committed step `index` is exactly this one (bit for bit).
    fn holds(&self, index: u32, s: &StepWrite) -> bool {
        let i = index as usize;
        let dim = s.state.len();
        self.actions.get(i) == Some(&s.action)
            && self.costs.get(i).map(|c| c.to_bits()) == Some(s.cost.to_bits())
            && self.states.get(i * dim..(i + 1) * dim) == Some(&s.state[..])
    }
}

impl OpenEpisodes {
    /// Forgets everything (after a transaction that was not committed).
    pub(super) fn forget_all(&mut self) {
        self.by_id.clear();
        self.values = 0;
    }

    /// Forgets everything if more numbers than the limit are kept (between groups only:
    /// within one, what is kept includes rows of a batch not inserted yet).
    pub(super) fn trim(&mut self) {
        if self.values > self.limit {
            self.forget_all();
        }
    }

    fn keep(&mut self, id: &EpisodeId, kept: Kept) {
        self.values += kept.values();
        if let Some(old) = self.by_id.insert(id.clone(), kept) {
            self.values -= old.values();
        }
    }

    fn push(&mut self, id: &EpisodeId, s: &StepWrite) {
        if let Some(kept) = self.by_id.get_mut(id) {
            kept.push(&s.state, s.action, s.cost);
            self.values += s.state.len() + 2;
        }
    }

    /// Forgets these episodes (each is read again on its next message).
    pub(super) fn forget(&mut self, ids: &[EpisodeId]) {
        for id in ids {
            self.take(id);
        }
    }

    fn take(&mut self, id: &EpisodeId) -> Option<Kept> {
        let kept = self.by_id.remove(id)?;
        self.values -= kept.values();
        Some(kept)
    }
}

fn stored_elsewhere() -> WriteError {
    WriteError::conflict("episode", "the episode is stored in another run")
}

fn open_elsewhere() -> WriteError {
    WriteError::conflict("episode", "the episode is open in another run")
}

fn not_open() -> WriteError {
    WriteError::invalid(
        ErrorCode::InvalidMessage,
        FieldError::new("episode", "not open; send begin first"),
    )
}

async fn committed_steps(
    conn: &mut AnyConnection,
    episode_id: &EpisodeId,
    found: episodes::OpenRow,
) -> Result<Kept, WriteError> {
    let rows = episodes::open_steps(&mut *conn, episode_id)
        .await
        .map_err(db_err)?;
    Ok(Kept::read(&found.run_id, found.begun, rows))
}

/// Opens a streamed episode, or finds it open or stored; answers its committed step count.
/// The agent counts as seen now.
pub(super) async fn begin(
    conn: &mut AnyConnection,
    open: &mut OpenEpisodes,
    run_id: &RunId,
    agent: &AgentName,
    episode_id: &EpisodeId,
    begun: Begun,
) -> Result<u32, WriteError> {
    episode_count(conn, run_id).await?;
    deployments::touch(&mut *conn, run_id, agent)
        .await
        .map_err(db_err)?;
    if let Some(known) = episodes::find(&mut *conn, episode_id)
        .await
        .map_err(db_err)?
    {
        if known.run_id != *run_id {
            return Err(stored_elsewhere());
        }
        return Ok(known.steps as u32);
    }
    if let Some(found) = episodes::open_find(&mut *conn, episode_id)
        .await
        .map_err(db_err)?
    {
        if found.run_id != *run_id {
            return Err(open_elsewhere());
        }
        if found.begun.policy_version != begun.policy_version {
            return Err(WriteError::conflict(
                "policy_version",
                "the episode was begun with another policy version",
            ));
        }
        if found.begun.purpose != begun.purpose {
            return Err(WriteError::conflict(
                "purpose",
                "the episode was begun with another purpose",
            ));
        }
        let kept = committed_steps(conn, episode_id, found).await?;
        let steps = kept.len();
        open.keep(episode_id, kept);
        return Ok(steps);
    }
    check_version(conn, run_id, begun.policy_version, "policy_version").await?;
    episodes::open_insert(&mut *conn, episode_id, run_id, agent, begun)
        .await
        .map_err(db_err)?;
    open.keep(episode_id, Kept::new(run_id, begun));
    Ok(0)
}

/// Where a step's episode is, when the writer does not keep it.
enum Found {
    /// Stored whole, at this index of its run.
    Stored(u64),
    /// Open, with its committed steps.
    Open(Kept),
}

async fn look_up(
    conn: &mut AnyConnection,
    episode_id: &EpisodeId,
    run_id: &RunId,
) -> Result<Found, WriteError> {
    if let Some(known) = episodes::find(&mut *conn, episode_id)
        .await
        .map_err(db_err)?
    {
        if known.run_id != *run_id {
            return Err(stored_elsewhere());
        }
        return Ok(Found::Stored(known.index));
    }
    let Some(found) = episodes::open_find(&mut *conn, episode_id)
        .await
        .map_err(db_err)?
    else {
        return Err(not_open());
    };
    if found.run_id != *run_id {
        return Err(open_elsewhere());
    }
    Ok(Found::Open(committed_steps(conn, episode_id, found).await?))
}

/// A streamed step and where its answer goes.
pub(super) type StepRequest = (StepWrite, Reply<StepOutcome>);

/// What a step needs once validated.
enum StepCheck {
    /// Answered without a write.
    Answered(Result<StepOutcome, WriteError>),
    /// The next step of its episode: to insert.
    Insert,
    /// A resend of the batch's new row at this index: stored if that row is.
    SameAs(usize),
}
/// Appends consecutive streamed steps: each is checked against its episode's committed count
/// (a resend of a committed step is compared, a later index is refused as a gap), then the new
/// ones are inserted with one statement per [`episodes::STEPS_PER_INSERT`]. Needs no
/// savepoint: a failed INSERT changes nothing. Answers each step (to send after the commit)
/// and whether the store is full.
pub(super) async fn append_steps(
    conn: &mut AnyConnection,
    open: &mut OpenEpisodes,
    steps: Vec<StepRequest>,
) -> (
    Vec<(Reply<StepOutcome>, Result<StepOutcome, WriteError>)>,
    bool,
) {
    let mut checks = Vec::with_capacity(steps.len());
    let mut new_rows: Vec<usize> = Vec::new();
    for (i, (s, _)) in steps.iter().enumerate() {
        let check = match check_step(conn, open, s, &steps, &new_rows).await {
            Ok(StepCheck::Insert) => {
                new_rows.push(i);
                StepCheck::Insert
            }
            Ok(v) => v,
            Err(e) => StepCheck::Answered(Err(e)),
        };
        checks.push(check);
    }
    let mut refusal = None;
    for chunk in new_rows.chunks(episodes::STEPS_PER_INSERT) {
        let rows: Vec<episodes::NewStep> = chunk
            .iter()
            .map(|&i| {
                let s = &steps[i].0;
                (&s.episode_id, s.index, &s.state[..], s.action, s.cost)
            })
            .collect();
        if let Err(e) = episodes::open_steps_insert(&mut *conn, &rows).await {
            refusal = Some((chunk[0], db_err(e)));
            break;
        }
    }
    if refusal.is_some() {
        // The counts include rows that were not inserted.
        open.forget_all();
    }
    let full = matches!(refusal, Some((_, WriteError::StorageFull)));
    let answers = steps
        .into_iter()
        .zip(checks)
        .enumerate()
        .map(|(i, ((_, reply), check))| {
            let inserted = |row: usize| match &refusal {
                Some((first_refused, e)) if row >= *first_refused => Err(e.clone()),
                _ => Ok(()),
            };
            let answer = match check {
                StepCheck::Answered(a) => a,
                StepCheck::Insert => inserted(i).map(|()| StepOutcome::Stored),
                StepCheck::SameAs(row) => inserted(row).map(|()| StepOutcome::Duplicate),
            };
            (reply, answer)
        })
        .collect();
    (answers, full)
}

/// Checks one step of a batch against what is committed and the batch's earlier new rows
/// (`new_rows`, indices into `batch`); keeps it in `open` if it is to be inserted.
async fn check_step(
    conn: &mut AnyConnection,
    open: &mut OpenEpisodes,
    s: &StepWrite,
    batch: &[StepRequest],
    new_rows: &[usize],
) -> Result<StepCheck, WriteError> {
    if !open.by_id.contains_key(&s.episode_id) {
        match look_up(conn, &s.episode_id, &s.run_id).await? {
            Found::Stored(_) => return Ok(StepCheck::Answered(Ok(StepOutcome::EpisodeStored))),
            Found::Open(kept) => open.keep(&s.episode_id, kept),
        }
    }
    let Some(kept) = open.by_id.get(&s.episode_id) else {
        return Err(not_open());
    };
    if kept.run_id != s.run_id {
        return Err(open_elsewhere());
    }
    let committed = kept.len();
    if s.index < committed {
        if !kept.holds(s.index, s) {
            return Err(WriteError::conflict(
                "index",
                format!(
                    "index: step {} is committed with different content",
                    s.index
                ),
            ));
        }
        let in_batch = new_rows.iter().copied().find(|&j| {
            let b = &batch[j].0;
            b.episode_id == s.episode_id && b.index == s.index
        });
        return Ok(in_batch.map_or(
            StepCheck::Answered(Ok(StepOutcome::Duplicate)),
            StepCheck::SameAs,
        ));
    }
    if s.index > committed {
        return Err(WriteError::invalid(
            ErrorCode::InvalidMessage,
            FieldError::new(
                "index",
                format!(
                    "step {} would leave a gap; {committed} steps are committed",
                    s.index
                ),
            ),
        ));
    }
    open.push(&s.episode_id, s);
    Ok(StepCheck::Insert)
}

/// Drops a streamed episode of `run_id` that will never end, with its steps; nothing to do
/// when it is not open (stored, dropped before, or never begun).
pub(super) async fn abandon(
    conn: &mut AnyConnection,
    open: &mut OpenEpisodes,
    run_id: &RunId,
    episode_id: &EpisodeId,
) -> Result<(), WriteError> {
    // Forgetting is always safe: what is kept is read again from the tables when needed.
    open.take(episode_id);
    let Some(found) = episodes::open_find(&mut *conn, episode_id)
        .await
        .map_err(db_err)?
    else {
        return Ok(());
    };
    if found.run_id != *run_id {
        return Err(open_elsewhere());
    }
    episodes::open_delete(conn, episode_id)
        .await
        .map_err(db_err)
}

/// Closes a streamed episode into a stored one (or answers the stored one for a resend).
pub(super) async fn end_episode(
    conn: &mut AnyConnection,
    open: &mut OpenEpisodes,
    e: &EndWrite,
) -> Result<EpisodeStatus, WriteError> {
    // Taken out even if the end is refused: forgetting is always safe.
    let kept = match open.take(&e.episode_id) {
        Some(kept) => kept,
        None => match look_up(conn, &e.episode_id, &e.run_id).await? {
            Found::Stored(index) => {
                return Ok(EpisodeStatus {
                    id: e.episode_id.clone(),
                    status: StoredAs::Duplicate,
                    index,
                });
            }
            Found::Open(kept) => kept,
        },
    };
    if kept.run_id != e.run_id {
        return Err(open_elsewhere());
    }
    let Kept {
        mut states,
        actions,
        costs,
        begun,
        ..
    } = kept;
    states.extend(&e.final_state);
    let draft = validation::Draft {
        id: e.episode_id.clone(),
        states: validation::States::Flat(states),
        actions,
        costs,
        terminal: e.terminal,
        policy_version: begun.policy_version,
        success: e.success,
        trace: e.trace.clone(),
        purpose: begun.purpose,
    };
    let new = validation::validate(&e.spec, draft, "").map_err(WriteError::refused)?;
    let index = episode_count(conn, &e.run_id).await?;
    episodes::insert(&mut *conn, &e.run_id, index, &new)
        .await
        .map_err(db_err)?;
    episodes::open_delete(conn, &e.episode_id)
        .await
        .map_err(db_err)?;
    runs::add_counts(&mut *conn, &e.run_id, 1, new.episode.len() as u64)
        .await
        .map_err(db_err)?;
    Ok(EpisodeStatus {
        id: e.episode_id.clone(),
        status: StoredAs::Stored,
        index,
    })
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use qbatch_core::presets;
    use tokio_util::sync::CancellationToken;

    use super::*;
    use crate::db::runs::NewRun;
    use crate::hub::Hub;
    use crate::writer::Writer;
    use crate::writer::test_support::stalled_writer_with_run;

    fn step(index: u32, cost: f32) -> StepWrite {
        StepWrite {
            run_id: "run".into(),
            episode_id: "ep".into(),
            index,
            state: vec![0.5, -0.25],
            action: 1,
            cost,
        }
    }

    async fn append(w: &Writer, s: StepWrite) -> Result<StepOutcome, WriteError> {
        w.step(s).await?.await
    }

    async fn started(
        path: &std::path::Path,
    ) -> (Writer, CancellationToken, tokio::task::JoinHandle<()>) {
        let store = crate::db::open(path, None).await.unwrap();
        let stop = CancellationToken::new();
        let (w, task) = Writer::start(store.writer, 8, Hub::new(), stop.clone(), false);
        (w, stop, task)
    }

    #[tokio::test]
    async fn a_stream_resumes_at_the_committed_step_in_a_new_writer_and_ends_whole() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.sqlite");
        let spec = presets::rotate();
        let (w, stop, task) = started(&path).await;
        w.create_run(NewRun {
            id: "run".into(),
            name: "r".into(),
            spec: spec.clone(),
            seed: 1,
            token_digest: [0; 32],
            deployment: Default::default(),
        })
        .await
        .unwrap();
        assert_eq!(
            w.begin("run".into(), "a".into(), "ep".into(), Begun::default())
                .await
                .unwrap()
                .await
                .unwrap(),
            0
        );
        for i in 0..3 {
            assert_eq!(
                append(&w, step(i, 0.01)).await.unwrap(),
                StepOutcome::Stored
            );
        }
        assert_eq!(
            append(&w, step(1, 0.01)).await.unwrap(),
            StepOutcome::Duplicate
        );
        assert!(matches!(
            append(&w, step(1, 0.02)).await,
            Err(WriteError::Conflict { .. })
        ));
        assert!(matches!(
            append(&w, step(4, 0.01)).await,
            Err(WriteError::Invalid { .. })
        ));
        let mut other_run = step(3, 0.01);
        other_run.run_id = "elsewhere".into();
        assert!(matches!(
            append(&w, other_run).await,
            Err(WriteError::Conflict { .. })
        ));
        stop.cancel();
        task.await.unwrap();

        // A new writer remembers nothing: the first step looks the episode up.
        let (w, stop, task) = started(&path).await;
        assert!(matches!(
            append(&w, step(4, 0.01)).await,
            Err(WriteError::Invalid { .. })
        ));
        assert_eq!(
            append(&w, step(2, 0.01)).await.unwrap(),
            StepOutcome::Duplicate
        );
        assert_eq!(
            append(&w, step(3, 0.01)).await.unwrap(),
            StepOutcome::Stored
        );
        let status = w
            .end(EndWrite {
                run_id: "run".into(),
                spec: Arc::new(spec),
                episode_id: "ep".into(),
                final_state: vec![0.0, 0.0],
                terminal: true,
                success: Some(true),
                trace: None,
            })
            .await
            .unwrap()
            .await
            .unwrap();
        assert_eq!((status.status, status.index), (StoredAs::Stored, 0));
        assert_eq!(
            append(&w, step(4, 0.01)).await.unwrap(),
            StepOutcome::EpisodeStored
        );
        stop.cancel();
        task.await.unwrap();

        let store = crate::db::open(&path, None).await.unwrap();
        let stored = episodes::find(&store.readers, &"ep".into())
            .await
            .unwrap()
            .unwrap();
        assert_eq!(stored.steps, 4);
    }

    #[tokio::test]
    async fn steps_queued_together_are_checked_against_each_other_in_one_batch() {
        let dir = tempfile::tempdir().unwrap();
        let (w, stop, task) = stalled_writer_with_run(&dir.path().join("t.sqlite")).await;
        w.begin("run".into(), "a".into(), "ep".into(), Begun::default())
            .await
            .unwrap()
            .await
            .unwrap();
        let sent = [
            step(0, 0.01),
            step(1, 0.01),
            step(1, 0.01),
            step(1, 0.5),
            step(3, 0.01),
            step(2, 0.01),
        ];
        let mut answers = Vec::new();
        for s in sent {
            answers.push(w.step(s).await.unwrap());
        }
        let mut outcomes = Vec::new();
        for a in answers {
            outcomes.push(a.await);
        }
        let before = w.stats();
        assert!(matches!(outcomes[0], Ok(StepOutcome::Stored)));
        assert!(matches!(outcomes[1], Ok(StepOutcome::Stored)));
        assert!(matches!(outcomes[2], Ok(StepOutcome::Duplicate)));
        assert!(matches!(outcomes[3], Err(WriteError::Conflict { .. })));
        assert!(matches!(outcomes[4], Err(WriteError::Invalid { .. })));
        assert!(matches!(outcomes[5], Ok(StepOutcome::Stored)));
        assert_eq!(before.commits, 3, "run, begin, then the six steps together");
        stop.cancel();
        task.await.unwrap();
        let store = crate::db::open(&dir.path().join("t.sqlite"), None)
            .await
            .unwrap();
        let stored = episodes::open_steps(&store.readers, &"ep".into())
            .await
            .unwrap();
        assert_eq!(stored.len(), 3);
        assert!(stored.iter().all(|(_, _, cost)| *cost == 0.01));
    }

    #[test]
    fn past_its_limit_the_writer_forgets_every_open_episode() {
        // Steps of a 2-dimensional state: 4 numbers each.
        let mut open = OpenEpisodes {
            limit: 12,
            ..OpenEpisodes::default()
        };
        let kept = |steps: u32| {
            let mut k = Kept::new(&"run".into(), Begun::default());
            for i in 0..steps {
                k.push(&[0.0, 1.0], i, 0.01);
            }
            k
        };
        open.keep(&"a".into(), kept(1));
        open.keep(&"b".into(), kept(2));
        open.keep(&"b".into(), kept(2));
        open.trim();
        assert_eq!(
            (open.by_id.len(), open.values),
            (2, 12),
            "replacing is not growth"
        );
        open.push(&"a".into(), &step(1, 0.01));
        assert_eq!(open.take(&"b".into()).map(|k| k.len()), Some(2));
        assert_eq!(open.values, 8);
        open.keep(&"c".into(), kept(2));
        open.trim();
        assert!(open.by_id.is_empty());
        assert_eq!(open.values, 0);
    }
}
