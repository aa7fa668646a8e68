-- The heartbeat interval (ms) that the run's coordinators have given their workers: written by
-- a coordinator that starts on the run (the larger of its own and the stored one) and lowered
-- to its own once every worker of its predecessor has had time to call back. A coordinator
-- restarted with a shorter --heartbeat-ms waits for the longer interval before it takes a
-- busy worker of its predecessor for gone (docs/MODEL.md, "Service and storage"). NULL: not
-- known (a run stored before this migration).
ALTER TABLE runs ADD COLUMN serving_heartbeat_ms INTEGER;
