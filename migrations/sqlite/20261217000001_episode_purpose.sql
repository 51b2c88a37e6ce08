-- Why each episode was run: 'explore' (epsilon-greedy, and every episode stored before purposes
-- existed), 'evaluate' (greedy, to measure its version) or 'baseline' (the hand-coded or the
-- robot's own controller).
ALTER TABLE episodes ADD COLUMN purpose TEXT NOT NULL DEFAULT 'explore'
    CHECK (purpose IN ('explore', 'evaluate', 'baseline'));
ALTER TABLE open_episodes ADD COLUMN purpose TEXT NOT NULL DEFAULT 'explore'
    CHECK (purpose IN ('explore', 'evaluate', 'baseline'));
-- A version's measurement reads its episodes of one purpose.
CREATE INDEX episodes_by_version_purpose ON episodes (run_id, policy_version, purpose);
