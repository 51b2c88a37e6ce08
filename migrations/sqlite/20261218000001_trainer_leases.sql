-- Which server instance trains a run (docs/scale-out.md): a lease that its holder renews while
-- a phase runs and that another instance may take once it has expired. Times are milliseconds
-- since the Unix epoch on the database's clock.
CREATE TABLE trainer_leases (
    run_id     TEXT PRIMARY KEY NOT NULL REFERENCES runs (id),
    holder     TEXT NOT NULL,                   -- the instance's id
    claimed_at INTEGER NOT NULL,                -- when this holder took it
    expires_at INTEGER NOT NULL
);
