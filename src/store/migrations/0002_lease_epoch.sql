-- Fencing for training runs: every claim or (re)start of a run bumps its lease epoch, and
-- every write its trainer makes for it (progress, checkpoint files, its model, its end)
-- names the epoch it holds and is refused in the same statement once the epoch has moved
-- on. A home's own file has one trainer at a time, but keeps the same rule (one code).
ALTER TABLE training_runs ADD COLUMN lease_epoch INTEGER NOT NULL DEFAULT 0;
