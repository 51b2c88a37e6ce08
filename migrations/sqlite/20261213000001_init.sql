-- The qbatch store. Applied at server start (sqlx::migrate!); never edit an applied migration,
-- add a new one.

-- A run: one learning experiment with its task spec, trainer RNG seed and agent token digest.
CREATE TABLE runs (
    id                 TEXT PRIMARY KEY NOT NULL,      -- UUID
    name               TEXT NOT NULL,
    task               TEXT NOT NULL,                  -- the spec's name
    rule               TEXT NOT NULL,                  -- "q-batch" | "q-learning"
    spec               TEXT NOT NULL,                  -- TaskSpec as JSON
    seed               INTEGER NOT NULL,               -- trainer RNG seed (u64 stored as i64 bits)
    agent_token_sha256 BLOB NOT NULL UNIQUE,           -- SHA-256 of the agent token; never the token
    created_at         TEXT NOT NULL,                  -- RFC 3339, UTC
    episode_count      INTEGER NOT NULL DEFAULT 0,     -- stored episodes
    transition_count   INTEGER NOT NULL DEFAULT 0,     -- stored transitions
    trained_episodes   INTEGER NOT NULL DEFAULT 0,     -- episodes stored when the last phase began
    trainer_state      TEXT NOT NULL DEFAULT 'idle' CHECK (trainer_state IN ('idle', 'training', 'error')),
    trainer_detail     TEXT
);

-- Stored (complete) episodes. The agent-chosen id is the idempotency key; the digest decides
-- whether a retry is the same episode. States, actions and costs are compact little-endian BLOBs
-- (f32, u32, f32) so the trainer decodes tens of thousands of transitions in milliseconds.
CREATE TABLE episodes (
    id             TEXT PRIMARY KEY NOT NULL,          -- agent-chosen UUID
    run_id         TEXT NOT NULL REFERENCES runs (id),
    idx            INTEGER NOT NULL,                   -- 0-based storage order within the run
    digest         BLOB NOT NULL,                      -- SHA-256 of the canonical content
    steps          INTEGER NOT NULL CHECK (steps >= 1),
    state_dim      INTEGER NOT NULL CHECK (state_dim >= 1),
    states         BLOB NOT NULL,                      -- (steps + 1) * state_dim f32
    actions        BLOB NOT NULL,                      -- steps u32
    costs          BLOB NOT NULL,                      -- steps f32
    terminal       INTEGER NOT NULL CHECK (terminal IN (0, 1)),
    policy_version INTEGER,                            -- the version that produced it, if any
    success        INTEGER CHECK (success IN (0, 1)),
    trace          TEXT,                               -- JSON rows for the dashboard, optional
    cost_sum       REAL NOT NULL,                      -- sum of the costs
    created_at     TEXT NOT NULL,
    UNIQUE (run_id, idx)
);
CREATE INDEX episodes_by_version ON episodes (run_id, policy_version);

-- Episodes being streamed over the WebSocket, and their committed steps. On `end` the steps
-- become one row of `episodes` and these rows are deleted in the same transaction.
CREATE TABLE open_episodes (
    id             TEXT PRIMARY KEY NOT NULL,
    run_id         TEXT NOT NULL REFERENCES runs (id),
    agent          TEXT NOT NULL,                      -- the name the agent gave in `hello`
    policy_version INTEGER,
    created_at     TEXT NOT NULL
);
CREATE INDEX open_episodes_by_agent ON open_episodes (run_id, agent);

CREATE TABLE open_steps (
    episode_id TEXT NOT NULL REFERENCES open_episodes (id) ON DELETE CASCADE,
    step       INTEGER NOT NULL CHECK (step >= 0),
    state      BLOB NOT NULL,                          -- state_dim f32
    action     INTEGER NOT NULL CHECK (action >= 0),
    cost       REAL NOT NULL,
    PRIMARY KEY (episode_id, step)
);

-- Published policy versions: immutable rows, numbered per run from 1.
CREATE TABLE policies (
    run_id       TEXT NOT NULL REFERENCES runs (id),
    version      INTEGER NOT NULL CHECK (version >= 1),
    content_hash TEXT NOT NULL,                        -- "sha256:<hex>" of the canonical encoding
    document     TEXT NOT NULL,                        -- the policy document as JSON
    iteration    INTEGER NOT NULL,
    created_at   TEXT NOT NULL,
    PRIMARY KEY (run_id, version)
);

CREATE TRIGGER policies_refuse_update BEFORE UPDATE ON policies
BEGIN
    SELECT RAISE(ABORT, 'policy versions are immutable');
END;

CREATE TRIGGER policies_refuse_delete BEFORE DELETE ON policies
BEGIN
    SELECT RAISE(ABORT, 'policy versions are immutable');
END;

-- The learning curve: one row per training iteration (diverged ones included).
CREATE TABLE metrics (
    run_id              TEXT NOT NULL REFERENCES runs (id),
    iteration           INTEGER NOT NULL CHECK (iteration >= 1),
    policy_version      INTEGER,                       -- published (or kept, if diverged)
    episodes            INTEGER NOT NULL,              -- episodes used by the phase
    transitions         INTEGER NOT NULL,
    mean_cost_per_cycle REAL,
    success_rate        REAL,
    fit_loss            REAL,
    fit_seconds         REAL NOT NULL,
    diverged            INTEGER NOT NULL CHECK (diverged IN (0, 1)),
    time                TEXT NOT NULL,
    PRIMARY KEY (run_id, iteration)
);
