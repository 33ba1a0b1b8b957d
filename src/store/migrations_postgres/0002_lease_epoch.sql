-- Fencing for a worker's lease: every claim (and every start or resume of a run) bumps the
-- run's lease epoch, and every write a worker makes for the run (progress, checkpoint
-- files, its candidate model, its end) names the epoch it holds and is refused in the same
-- statement or transaction once the epoch has moved on. A worker cut off for longer than
-- its lease, whose run another worker took over, can then write nothing for it when it
-- comes back.
ALTER TABLE training_runs ADD COLUMN lease_epoch BIGINT NOT NULL DEFAULT 0;
