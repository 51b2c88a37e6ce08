-- The qbatch store on PostgreSQL: the same tables, columns and rules as the SQLite schema
-- (migrations/sqlite/, up to 20261218000001_trainer_leases.sql), written once as it stands
-- now. Applied at server start (sqlx::migrate!); never edit an applied migration, add a new
-- one to both folders.
--
-- Types: BIGINT for every integer (flags are 0/1 as on SQLite, so both engines decode alike),
-- DOUBLE PRECISION for SQLite's REAL, BYTEA for BLOB, TEXT times in RFC 3339 UTC.

-- A run: one learning experiment with its task spec, trainer RNG seed and agent token digest.
CREATE TABLE runs (
    id                 TEXT PRIMARY KEY NOT NULL,
    name               TEXT NOT NULL,
    task               TEXT NOT NULL,
    rule               TEXT NOT NULL,
    spec               TEXT NOT NULL,
    seed               BIGINT NOT NULL,
    agent_token_sha256 BYTEA NOT NULL UNIQUE,
    created_at         TEXT NOT NULL,
    episode_count      BIGINT NOT NULL DEFAULT 0,
    transition_count   BIGINT NOT NULL DEFAULT 0,
    trained_episodes   BIGINT NOT NULL DEFAULT 0,
    trainer_state      TEXT NOT NULL DEFAULT 'idle' CHECK (trainer_state IN ('idle', 'training', 'error')),
    trainer_detail     TEXT
);

-- Stored (complete) episodes; the agent-chosen id is the idempotency key.
CREATE TABLE episodes (
    id             TEXT PRIMARY KEY NOT NULL,
    run_id         TEXT NOT NULL REFERENCES runs (id),
    idx            BIGINT NOT NULL,
    digest         BYTEA NOT NULL,
    steps          BIGINT NOT NULL CHECK (steps >= 1),
    state_dim      BIGINT NOT NULL CHECK (state_dim >= 1),
    states         BYTEA NOT NULL,
    actions        BYTEA NOT NULL,
    costs          BYTEA NOT NULL,
    terminal       BIGINT NOT NULL CHECK (terminal IN (0, 1)),
    policy_version BIGINT,
    success        BIGINT CHECK (success IN (0, 1)),
    trace          TEXT,
    cost_sum       DOUBLE PRECISION NOT NULL,
    created_at     TEXT NOT NULL,
    purpose        TEXT NOT NULL DEFAULT 'explore'
        CHECK (purpose IN ('explore', 'evaluate', 'baseline')),
    UNIQUE (run_id, idx)
);
CREATE INDEX episodes_by_version ON episodes (run_id, policy_version);
CREATE INDEX episodes_by_version_purpose ON episodes (run_id, policy_version, purpose);

-- Episodes being streamed over the WebSocket, and their committed steps.
CREATE TABLE open_episodes (
    id             TEXT PRIMARY KEY NOT NULL,
    run_id         TEXT NOT NULL REFERENCES runs (id),
    agent          TEXT NOT NULL,
    policy_version BIGINT,
    created_at     TEXT NOT NULL,
    purpose        TEXT NOT NULL DEFAULT 'explore'
        CHECK (purpose IN ('explore', 'evaluate', 'baseline'))
);
CREATE INDEX open_episodes_by_agent ON open_episodes (run_id, agent);

CREATE TABLE open_steps (
    episode_id TEXT NOT NULL REFERENCES open_episodes (id) ON DELETE CASCADE,
    step       BIGINT NOT NULL CHECK (step >= 0),
    state      BYTEA NOT NULL,
    action     BIGINT NOT NULL CHECK (action >= 0),
    cost       DOUBLE PRECISION NOT NULL,
    PRIMARY KEY (episode_id, step)
);

-- Published policy versions: immutable rows, numbered per run from 1.
CREATE TABLE policies (
    run_id       TEXT NOT NULL REFERENCES runs (id),
    version      BIGINT NOT NULL CHECK (version >= 1),
    content_hash TEXT NOT NULL,
    document     TEXT NOT NULL,
    iteration    BIGINT NOT NULL,
    created_at   TEXT NOT NULL,
    PRIMARY KEY (run_id, version)
);

CREATE FUNCTION qbatch_refuse_change() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    RAISE EXCEPTION '%', TG_ARGV[0] USING ERRCODE = 'restrict_violation';
END;
$$;

CREATE TRIGGER policies_refuse_update BEFORE UPDATE ON policies
    FOR EACH ROW EXECUTE FUNCTION qbatch_refuse_change('policy versions are immutable');
CREATE TRIGGER policies_refuse_delete BEFORE DELETE ON policies
    FOR EACH ROW EXECUTE FUNCTION qbatch_refuse_change('policy versions are immutable');
CREATE TRIGGER policies_refuse_truncate BEFORE TRUNCATE ON policies
    FOR EACH STATEMENT EXECUTE FUNCTION qbatch_refuse_change('policy versions are immutable');

-- The learning curve: one row per training iteration (diverged ones included).
CREATE TABLE metrics (
    run_id              TEXT NOT NULL REFERENCES runs (id),
    iteration           BIGINT NOT NULL CHECK (iteration >= 1),
    policy_version      BIGINT,
    episodes            BIGINT NOT NULL,
    transitions         BIGINT NOT NULL,
    mean_cost_per_cycle DOUBLE PRECISION,
    success_rate        DOUBLE PRECISION,
    fit_loss            DOUBLE PRECISION,
    fit_seconds         DOUBLE PRECISION NOT NULL,
    diverged            BIGINT NOT NULL CHECK (diverged IN (0, 1)),
    time                TEXT NOT NULL,
    PRIMARY KEY (run_id, iteration)
);

-- Which version a run's robots run (docs/deployment.md).
CREATE TABLE deployments (
    run_id        TEXT PRIMARY KEY NOT NULL REFERENCES runs (id),
    config        TEXT NOT NULL,
    champion      BIGINT,
    challenger    BIGINT,
    pinned        BIGINT,
    last_trialled BIGINT NOT NULL DEFAULT 0
);

-- What changed the deployment, and the figures that decided it. Append-only.
CREATE TABLE deployment_events (
    run_id            TEXT NOT NULL REFERENCES runs (id),
    seq               BIGINT NOT NULL CHECK (seq >= 1),
    kind              TEXT NOT NULL
        CHECK (kind IN ('trial', 'promote', 'retire', 'pin', 'unpin', 'rollback')),
    version           BIGINT,
    previous_champion BIGINT,
    champion          BIGINT,
    actor             TEXT NOT NULL,
    figures           TEXT,
    episodes          BIGINT NOT NULL,
    created_at        TEXT NOT NULL,
    PRIMARY KEY (run_id, seq)
);

CREATE TRIGGER deployment_events_refuse_update BEFORE UPDATE ON deployment_events
    FOR EACH ROW EXECUTE FUNCTION qbatch_refuse_change('deployment events are append-only');

-- Each agent name's slot in its run, given once.
CREATE TABLE agent_slots (
    run_id TEXT NOT NULL REFERENCES runs (id),
    agent  TEXT NOT NULL,
    slot   BIGINT NOT NULL CHECK (slot >= 0),
    PRIMARY KEY (run_id, agent),
    UNIQUE (run_id, slot)
);

-- Which server instance trains a run; times in milliseconds since the epoch (database clock).
CREATE TABLE trainer_leases (
    run_id     TEXT PRIMARY KEY NOT NULL REFERENCES runs (id),
    holder     TEXT NOT NULL,
    claimed_at BIGINT NOT NULL,
    expires_at BIGINT NOT NULL
);
