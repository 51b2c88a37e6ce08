-- Streamed steps kept in their primary key's b-tree alone (not a rowid table plus an index):
-- each step's INSERT and each `end`'s DELETE touch one b-tree instead of two.
CREATE TABLE open_steps_clustered (
    episode_id TEXT NOT NULL REFERENCES open_episodes (id) ON DELETE CASCADE,
    step       INTEGER NOT NULL CHECK (step >= 0),
    state      BLOB NOT NULL,                          -- state_dim f32
    action     INTEGER NOT NULL CHECK (action >= 0),
    cost       REAL NOT NULL,
    PRIMARY KEY (episode_id, step)
) WITHOUT ROWID;
INSERT INTO open_steps_clustered (episode_id, step, state, action, cost)
    SELECT episode_id, step, state, action, cost FROM open_steps;
DROP TABLE open_steps;
ALTER TABLE open_steps_clustered RENAME TO open_steps;
