-- Which version a run's robots run (docs/deployment.md): the champion (deployed), the
-- challenger on trial, an admin's pin, and the run's deployment settings.
CREATE TABLE deployments (
    run_id        TEXT PRIMARY KEY NOT NULL REFERENCES runs (id),
    config        TEXT NOT NULL,                   -- DeploymentConfig as JSON ('{}': defaults)
    champion      INTEGER,                         -- the deployed version
    challenger    INTEGER,                         -- the version on trial
    pinned        INTEGER,                         -- an admin's pin (promotion paused)
    last_trialled INTEGER NOT NULL DEFAULT 0       -- trials only go to newer versions
);
INSERT INTO deployments (run_id, config) SELECT id, '{}' FROM runs;

-- What changed the deployment, and the figures that decided it. Append-only.
CREATE TABLE deployment_events (
    run_id            TEXT NOT NULL REFERENCES runs (id),
    seq               INTEGER NOT NULL CHECK (seq >= 1),
    kind              TEXT NOT NULL
        CHECK (kind IN ('trial', 'promote', 'retire', 'pin', 'unpin', 'rollback')),
    version           INTEGER,
    previous_champion INTEGER,
    champion          INTEGER,
    actor             TEXT NOT NULL,                -- 'referee' or 'admin'
    figures           TEXT,                         -- the rule's decision as JSON
    episodes          INTEGER NOT NULL,             -- the run's stored episodes at the time
    created_at        TEXT NOT NULL,
    PRIMARY KEY (run_id, seq)
);

CREATE TRIGGER deployment_events_refuse_update BEFORE UPDATE ON deployment_events
BEGIN
    SELECT RAISE(ABORT, 'deployment events are append-only');
END;

-- Each agent name's slot in its run (the offset of its assignments), given once.
CREATE TABLE agent_slots (
    run_id TEXT NOT NULL REFERENCES runs (id),
    agent  TEXT NOT NULL,
    slot   INTEGER NOT NULL CHECK (slot >= 0),
    PRIMARY KEY (run_id, agent),
    UNIQUE (run_id, slot)
);
