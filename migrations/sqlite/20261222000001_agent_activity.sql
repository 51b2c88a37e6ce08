-- What each agent said of itself and asked for last (docs/protocol.md): whether its robot has a
-- baseline controller (NULL: it did not say), the last assignment it asked for, and when it was
-- last seen (hello, assignment query, streamed begin). The referee reads has_baseline: a run
-- whose agents declare no baseline judges its first version alone.
ALTER TABLE agent_slots ADD COLUMN has_baseline INTEGER CHECK (has_baseline IN (0, 1));
ALTER TABLE agent_slots ADD COLUMN assigned_episode INTEGER;  -- the u64 counter, bit for bit
ALTER TABLE agent_slots ADD COLUMN assigned_version INTEGER;
ALTER TABLE agent_slots ADD COLUMN assigned_purpose TEXT
    CHECK (assigned_purpose IN ('explore', 'evaluate', 'baseline'));
ALTER TABLE agent_slots ADD COLUMN assigned_role TEXT;
ALTER TABLE agent_slots ADD COLUMN last_seen TEXT;
