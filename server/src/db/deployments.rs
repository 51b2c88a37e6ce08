//! Deployments: each run's champion, challenger and pin, its deployment events, its agents'
//! slots and what each agent said and asked for last, and the measurements the promotion rule
//! reads.

use sqlx::{AnyConnection, AnyExecutor, Row};

use super::sql::{id, now, optional_flag, stored, version};
use super::versions::MEASURED_COLUMNS;
use crate::domain::{EventDraft, Measured, Stored};
use qbatch_core::wire::{
    AgentActivity, AgentName, AgentState, Assignment, Deployment, DeploymentConfig,
    DeploymentEvent, EventKind, Purpose, Role, RunId, Version,
};

/// Adds a new run's deployment row (no champion yet).
pub async fn insert(
    e: impl AnyExecutor<'_>,
    run_id: &RunId,
    config: &DeploymentConfig,
) -> anyhow::Result<()> {
    sqlx::query("INSERT INTO deployments (run_id, config) VALUES ($1, $2)")
        .bind(run_id.as_str())
        .bind(serde_json::to_string(config)?)
        .execute(e)
        .await?;
    Ok(())
}

/// The run's deployment as stored, with its newest published version; `None` for no run.
pub async fn get(conn: &mut AnyConnection, run_id: &RunId) -> anyhow::Result<Option<Stored>> {
    let row = sqlx::query(
        "SELECT d.config, d.champion, d.challenger, d.pinned, d.last_trialled,
                (SELECT MAX(version) FROM policies WHERE run_id = d.run_id) AS newest,
                (SELECT COUNT(*) FROM deployment_events WHERE run_id = d.run_id) AS revision
         FROM deployments d WHERE d.run_id = $1",
    )
    .bind(run_id.as_str())
    .fetch_optional(&mut *conn)
    .await?;
    let Some(row) = row else { return Ok(None) };
    let config: String = row.try_get("config")?;
    Ok(Some(Stored {
        deployment: Deployment {
            revision: row.try_get::<i64, _>("revision")? as u64,
            champion: version(&row, "champion")?,
            challenger: version(&row, "challenger")?,
            pinned: version(&row, "pinned")?,
            newest: version(&row, "newest")?,
            config: serde_json::from_str(&config)?,
        },
        last_trialled: Version::new(row.try_get::<i64, _>("last_trialled")? as u64),
    }))
}

/// Writes the state of `stored` (its settings and newest version are not stored here).
pub async fn set(e: impl AnyExecutor<'_>, run_id: &RunId, state: &Stored) -> anyhow::Result<()> {
    let d = &state.deployment;
    sqlx::query(
        "UPDATE deployments SET champion = $1, challenger = $2, pinned = $3, last_trialled = $4
         WHERE run_id = $5",
    )
    .bind(stored(d.champion))
    .bind(stored(d.challenger))
    .bind(stored(d.pinned))
    .bind(state.last_trialled.get() as i64)
    .bind(run_id.as_str())
    .execute(e)
    .await?;
    Ok(())
}

const EVENT_COLUMNS: &str = "run_id, seq, kind, version, previous_champion, champion, actor,
    figures, episodes, created_at";

fn event(row: &sqlx::any::AnyRow) -> anyhow::Result<DeploymentEvent> {
    let kind: String = row.try_get("kind")?;
    let figures: Option<String> = row.try_get("figures")?;
    Ok(DeploymentEvent {
        run_id: id(row, "run_id")?,
        seq: row.try_get::<i64, _>("seq")? as u64,
        kind: EventKind::parse(&kind)
            .ok_or_else(|| anyhow::anyhow!("unknown stored event kind {kind:?}"))?,
        version: version(row, "version")?,
        previous_champion: version(row, "previous_champion")?,
        champion: version(row, "champion")?,
        actor: row.try_get("actor")?,
        figures: figures.map(|f| serde_json::from_str(&f)).transpose()?,
        episodes: row.try_get::<i64, _>("episodes")? as u64,
        time: row.try_get("created_at")?,
    })
}

/// Appends an event (numbered after the run's last one, with its stored episode count).
pub async fn append_event(
    conn: &mut AnyConnection,
    run_id: &RunId,
    draft: &EventDraft,
) -> anyhow::Result<DeploymentEvent> {
    let figures = draft
        .figures
        .as_ref()
        .map(serde_json::to_string)
        .transpose()?;
    let row = sqlx::query(&format!(
        "INSERT INTO deployment_events ({EVENT_COLUMNS})
         VALUES ($1, (SELECT COALESCE(MAX(seq), 0) + 1 FROM deployment_events WHERE run_id = $1),
                 $2, $3, $4, $5, $6, $7,
                 (SELECT episode_count FROM runs WHERE id = $1), $8)
         RETURNING {EVENT_COLUMNS}"
    ))
    .bind(run_id.as_str())
    .bind(draft.kind.as_str())
    .bind(stored(draft.version))
    .bind(stored(draft.previous_champion))
    .bind(stored(draft.champion))
    .bind(draft.actor)
    .bind(figures)
    .bind(now())
    .fetch_one(&mut *conn)
    .await?;
    event(&row)
}

/// The run's events, oldest first.
pub async fn events(
    e: impl AnyExecutor<'_>,
    run_id: &RunId,
) -> anyhow::Result<Vec<DeploymentEvent>> {
    let rows = sqlx::query(&format!(
        "SELECT {EVENT_COLUMNS} FROM deployment_events WHERE run_id = $1 ORDER BY seq"
    ))
    .bind(run_id.as_str())
    .fetch_all(e)
    .await?;
    rows.iter().map(event).collect()
}

/// The champions in the order they took over, with rollbacks undone: the last is the
/// champion, the one before it the version a rollback restores.
pub async fn champion_history(
    e: impl AnyExecutor<'_>,
    run_id: &RunId,
) -> anyhow::Result<Vec<Version>> {
    let rows = sqlx::query(
        "SELECT kind, champion FROM deployment_events
         WHERE run_id = $1 AND kind IN ('promote', 'rollback') ORDER BY seq",
    )
    .bind(run_id.as_str())
    .fetch_all(e)
    .await?;
    let mut history = Vec::new();
    for r in &rows {
        match r.try_get::<String, _>("kind")?.as_str() {
            "promote" => history.extend(version(r, "champion")?),
            _ => {
                history.pop();
            }
        }
    }
    Ok(history)
}

/// The agent's slot, if it has one.
pub async fn find_slot(
    e: impl AnyExecutor<'_>,
    run_id: &RunId,
    agent: &AgentName,
) -> anyhow::Result<Option<u32>> {
    let slot: Option<i64> =
        sqlx::query_scalar("SELECT slot FROM agent_slots WHERE run_id = $1 AND agent = $2")
            .bind(run_id.as_str())
            .bind(agent.as_str())
            .fetch_optional(e)
            .await?;
    Ok(slot.map(|s| s as u32))
}

/// The agent's slot, given now (the next free number) if it has none.
///
/// Another server instance may take the same free number at the same moment: the insert then
/// does nothing, and the next attempt counts that instance's committed slot.
pub async fn slot(
    conn: &mut AnyConnection,
    run_id: &RunId,
    agent: &AgentName,
) -> anyhow::Result<u32> {
    for _ in 0..3 {
        give_slot(&mut *conn, run_id, agent).await?;
        if let Some(slot) = find_slot(&mut *conn, run_id, agent).await? {
            return Ok(slot);
        }
    }
    anyhow::bail!("the slot of agent {agent} was not stored")
}

async fn give_slot(
    conn: &mut AnyConnection,
    run_id: &RunId,
    agent: &AgentName,
) -> anyhow::Result<()> {
    sqlx::query(
        "INSERT INTO agent_slots (run_id, agent, slot)
         VALUES ($1, $2, (SELECT COUNT(*) FROM agent_slots WHERE run_id = $1))
         ON CONFLICT DO NOTHING",
    )
    .bind(run_id.as_str())
    .bind(agent.as_str())
    .execute(&mut *conn)
    .await?;
    Ok(())
}

/// Notes that the agent (which has a slot) was seen now, with whether its robot has a
/// baseline controller when it says (an unsaid value keeps the one said before); answers
/// what is known of its baseline after that.
pub async fn note_seen(
    e: impl AnyExecutor<'_>,
    run_id: &RunId,
    agent: &AgentName,
    has_baseline: Option<bool>,
) -> anyhow::Result<Option<bool>> {
    let row = sqlx::query(
        "UPDATE agent_slots SET has_baseline = COALESCE($3, has_baseline), last_seen = $4
         WHERE run_id = $1 AND agent = $2
         RETURNING has_baseline",
    )
    .bind(run_id.as_str())
    .bind(agent.as_str())
    .bind(has_baseline.map(i64::from))
    .bind(now())
    .fetch_optional(e)
    .await?;
    let Some(row) = row else {
        anyhow::bail!("agent {agent} of run {run_id} has no slot")
    };
    Ok(optional_flag(&row, "has_baseline")?)
}

/// Records the assignment the agent asked for, of its episode `episode`.
pub async fn note_assigned(
    e: impl AnyExecutor<'_>,
    run_id: &RunId,
    agent: &AgentName,
    episode: u64,
    assignment: &Assignment,
) -> anyhow::Result<()> {
    sqlx::query(
        "UPDATE agent_slots SET assigned_episode = $3, assigned_version = $4,
                assigned_purpose = $5, assigned_role = $6
         WHERE run_id = $1 AND agent = $2",
    )
    .bind(run_id.as_str())
    .bind(agent.as_str())
    // The counter bit for bit: a u64 past i64::MAX reads back as itself.
    .bind(episode as i64)
    .bind(stored(assignment.version))
    .bind(assignment.purpose.as_str())
    .bind(assignment.role.as_str())
    .execute(e)
    .await?;
    Ok(())
}

/// Notes that the agent, if it has a slot, was seen now (a streamed `begin`).
pub async fn touch(
    e: impl AnyExecutor<'_>,
    run_id: &RunId,
    agent: &AgentName,
) -> anyhow::Result<()> {
    sqlx::query("UPDATE agent_slots SET last_seen = $3 WHERE run_id = $1 AND agent = $2")
        .bind(run_id.as_str())
        .bind(agent.as_str())
        .bind(now())
        .execute(e)
        .await?;
    Ok(())
}

/// Whether some agent of the run said that its robot has a baseline controller.
pub async fn baseline_declared(e: impl AnyExecutor<'_>, run_id: &RunId) -> anyhow::Result<bool> {
    let declared: Option<i64> = sqlx::query_scalar(
        "SELECT 1 FROM agent_slots WHERE run_id = $1 AND has_baseline = 1 LIMIT 1",
    )
    .bind(run_id.as_str())
    .fetch_optional(e)
    .await?;
    Ok(declared.is_some())
}

/// What the run's episodes of `purpose` measured (of `version` only, when given).
pub async fn measured(
    e: impl AnyExecutor<'_>,
    run_id: &RunId,
    version: Option<Version>,
    purpose: Purpose,
) -> anyhow::Result<Measured> {
    let row = sqlx::query(&format!(
        "SELECT {MEASURED_COLUMNS} FROM episodes e
         WHERE e.run_id = $1 AND e.purpose = $2 AND ($3 IS NULL OR e.policy_version = $3)"
    ))
    .bind(run_id.as_str())
    .bind(purpose.as_str())
    .bind(stored(version))
    .fetch_one(e)
    .await?;
    super::versions::measured(&row)
}

/// The run's agents (by slot) with what each is doing: the episode it is streaming, else the
/// last assignment it asked for.
pub async fn agents(e: impl AnyExecutor<'_>, run_id: &RunId) -> anyhow::Result<Vec<AgentActivity>> {
    let rows = sqlx::query(
        "SELECT s.agent, s.slot, s.has_baseline, s.assigned_episode, s.assigned_version,
                s.assigned_purpose, s.assigned_role, s.last_seen,
                o.policy_version, o.purpose
         FROM agent_slots s
         LEFT JOIN open_episodes o ON o.id = (
             SELECT id FROM open_episodes
             WHERE run_id = s.run_id AND agent = s.agent
             ORDER BY created_at DESC, id DESC LIMIT 1)
         WHERE s.run_id = $1
         ORDER BY s.slot",
    )
    .bind(run_id.as_str())
    .fetch_all(e)
    .await?;
    rows.iter().map(activity).collect()
}

fn activity(r: &sqlx::any::AnyRow) -> anyhow::Result<AgentActivity> {
    let streamed: Option<String> = r.try_get("purpose")?;
    let assigned: Option<String> = r.try_get("assigned_purpose")?;
    let role: Option<String> = r.try_get("assigned_role")?;
    let episode: Option<i64> = r.try_get("assigned_episode")?;
    let (state, version, purpose) = match (&streamed, &assigned) {
        (Some(p), _) => (
            AgentState::Streaming,
            version(r, "policy_version")?,
            Some(p),
        ),
        (None, Some(p)) => (
            AgentState::Assigned,
            version(r, "assigned_version")?,
            Some(p),
        ),
        (None, None) => (AgentState::Idle, None, None),
    };
    Ok(AgentActivity {
        agent: id(r, "agent")?,
        slot: r.try_get::<i64, _>("slot")? as u32,
        state,
        version,
        purpose: purpose.and_then(|p| Purpose::parse(p)),
        role: role.as_deref().and_then(Role::parse),
        episode: episode.map(|k| k as u64),
        has_baseline: optional_flag(r, "has_baseline")?,
        last_seen: r.try_get("last_seen")?,
    })
}
