-- What each agent said of itself and asked for last (docs/protocol.md): whether its robot has a
-- baseline controller (NULL: it did not say), the last assignment it asked for, and when it was
-- last seen (hello, assignment query, streamed begin). The referee reads has_baseline: a run
-- whose agents declare no baseline judges its first version alone.
ALTER TABLE agent_slots
    ADD COLUMN has_baseline BIGINT CHECK (has_baseline IN (0, 1)),
    ADD COLUMN assigned_episode BIGINT,  -- the u64 counter, bit for bit
    ADD COLUMN assigned_version BIGINT,
    ADD COLUMN assigned_purpose TEXT CHECK (assigned_purpose IN ('explore', 'evaluate', 'baseline')),
    ADD COLUMN assigned_role TEXT,
    ADD COLUMN last_seen TEXT;
