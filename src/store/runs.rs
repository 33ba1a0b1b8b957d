//! Training run rows: one background training job at a time where runs start (the
//! `running` check of `start_run`/`resume_run`; a home's SQLite file also has a partial
//! unique index on it), its progress, its end, and its recovery after a killed process.
//! The checkpoints themselves are files under `checkpoint_dir` (and, in a shared store, in
//! it too). In a shared store a running run also holds a lease (`Db::hold_lease`) that its
//! process keeps renewing; the queue of a plant's worker is the PostgreSQL backend's
//! `queue.rs`. Every change tells listening processes (`Change::Run`).
//!
//! Backend-shared: compiled once inside each backend module (see `store/mod.rs`).

use serde_json::json;
use sqlx::types::Json;

use super::events::append_event;
use super::{Conn, Db};
use super::{LIVE_RUN, RUN_LOCKED};
use crate::store::{
    check_seconds, check_text, invalid, now_ms, parse_json, Change, Fence, Origin, Result, RunRow,
    RunStatus, StoreError,
};

pub(super) async fn run_on(conn: &mut Conn, id: i64) -> Result<RunRow> {
    sqlx::query_as("SELECT * FROM training_runs WHERE id = $1")
        .bind(id)
        .fetch_optional(conn)
        .await?
        .ok_or(StoreError::NotFound {
            what: "training run",
            id,
        })
}

/// The run as it is now, its row locked until the caller's transaction ends (PostgreSQL:
/// a claim waits for it, or skips it), refused as [`StoreError::Fenced`] unless its
/// lease epoch is still the one `fence` holds.
pub(super) async fn fenced_run_on(conn: &mut Conn, fence: Fence) -> Result<RunRow> {
    let row: RunRow = sqlx::query_as(RUN_LOCKED)
        .bind(fence.run)
        .fetch_optional(conn)
        .await?
        .ok_or(StoreError::NotFound {
            what: "training run",
            id: fence.run,
        })?;
    if row.lease_epoch != fence.epoch {
        return Err(StoreError::Fenced {
            run: fence.run,
            held: fence.epoch,
            now: row.lease_epoch,
        });
    }
    Ok(row)
}

async fn running_on(conn: &mut Conn) -> Result<Option<i64>> {
    Ok(sqlx::query_scalar(LIVE_RUN).fetch_optional(conn).await?)
}

impl Db {
    /// A run's audit event and its announcement to listening processes, in the caller's
    /// write transaction: every change of a run does both.
    pub(super) async fn run_event(
        &self,
        conn: &mut Conn,
        kind: &str,
        origin: Origin,
        row: &RunRow,
        detail: &serde_json::Value,
    ) -> Result<()> {
        append_event(conn, kind, origin, &format!("run:{}", row.id), detail).await?;
        self.notify(
            conn,
            &Change::Run {
                id: row.id,
                status: row.status,
            },
        )
        .await
    }
}

impl Db {
    /// Starts a run. Refused (`Invalid`) while another run is `running`.
    pub async fn start_run(
        &self,
        iterations_total: i64,
        config_json: &str,
        checkpoint_dir: &str,
        origin: Origin,
    ) -> Result<RunRow> {
        if iterations_total < 1 {
            return Err(invalid(format!(
                "a training run needs at least 1 iteration, not {iterations_total}"
            )));
        }
        let config = parse_json("run config", config_json)?;
        check_text("checkpoint folder", checkpoint_dir, 1024)?;
        let mut tx = self.write().await?;
        if let Some(other) = running_on(&mut tx).await? {
            return Err(invalid(format!(
                "training run {other} is still running; cancel it or wait for it to finish"
            )));
        }
        let now = now_ms();
        let row: RunRow = sqlx::query_as(
            "INSERT INTO training_runs (status, iterations_done, iterations_total, config,
                                        checkpoint_dir, started_at, updated_at, seconds,
                                        lease_epoch)
             VALUES ('running', 0, $1, $2, $3, $4, $5, 0, 1)
             RETURNING *",
        )
        .bind(iterations_total)
        .bind(Json(&config))
        .bind(checkpoint_dir)
        .bind(now)
        .bind(now)
        .fetch_one(&mut *tx)
        .await?;
        let row = self.hold_lease(&mut tx, row).await?;
        let detail =
            json!({ "iterations_total": iterations_total, "checkpoint_dir": checkpoint_dir });
        self.run_event(&mut tx, "train.start", origin, &row, &detail)
            .await?;
        crate::store::commit(tx).await?;
        Ok(row)
    }

    /// Records progress of a running run, refused unless its trainer still holds the
    /// lease's epoch (in the same statement). No event (it is called often).
    pub async fn update_run_progress(&self, fence: Fence, done: i64, seconds: f64) -> Result<()> {
        check_seconds(seconds)?;
        if done < 0 {
            return Err(invalid("a run's iterations done cannot be negative"));
        }
        let id = fence.run;
        let mut tx = self.write().await?;
        let updated = sqlx::query(
            "UPDATE training_runs SET iterations_done = $1, seconds = $2, updated_at = $3
             WHERE id = $4 AND status = 'running' AND $5 <= iterations_total
               AND lease_epoch = $6",
        )
        .bind(done)
        .bind(seconds)
        .bind(now_ms())
        .bind(id)
        .bind(done)
        .bind(fence.epoch)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        if updated == 0 {
            let run = run_on(&mut tx, id).await?;
            return Err(if run.lease_epoch != fence.epoch {
                StoreError::Fenced {
                    run: id,
                    held: fence.epoch,
                    now: run.lease_epoch,
                }
            } else if run.status != RunStatus::Running {
                invalid(format!("training run {id} is {}, not running", run.status))
            } else {
                invalid(format!(
                    "training run {id} has {} iterations; {done} cannot be done",
                    run.iterations_total
                ))
            });
        }
        self.notify(
            &mut tx,
            &Change::Run {
                id,
                status: RunStatus::Running,
            },
        )
        .await?;
        crate::store::commit(tx).await?;
        Ok(())
    }

    /// Ends a running run successfully, with the model it produced (if one was
    /// registered), refused unless its trainer still holds the lease's epoch.
    pub async fn finish_run(
        &self,
        fence: Fence,
        model_id: Option<i64>,
        seconds: f64,
        origin: Origin,
    ) -> Result<RunRow> {
        check_seconds(seconds)?;
        let id = fence.run;
        let mut tx = self.write().await?;
        let run = fenced_run_on(&mut tx, fence).await?;
        if run.status != RunStatus::Running {
            return Err(invalid(format!(
                "training run {id} is {}; only a running run can finish",
                run.status
            )));
        }
        if let Some(model_id) = model_id {
            let found: Option<i64> = sqlx::query_scalar("SELECT id FROM models WHERE id = $1")
                .bind(model_id)
                .fetch_optional(&mut *tx)
                .await?;
            if found.is_none() {
                return Err(StoreError::NotFound {
                    what: "model",
                    id: model_id,
                });
            }
        }
        let now = now_ms();
        let row: RunRow = sqlx::query_as(
            "UPDATE training_runs
             SET status = 'finished', iterations_done = iterations_total, seconds = $1,
                 model_id = $2, updated_at = $3, finished_at = $4
             WHERE id = $5
             RETURNING *",
        )
        .bind(seconds)
        .bind(model_id)
        .bind(now)
        .bind(now)
        .bind(id)
        .fetch_one(&mut *tx)
        .await?;
        // A finished run is never resumed: a shared store drops its checkpoints.
        self.drop_checkpoints(&mut tx, &row.checkpoint_dir).await?;
        let detail = json!({ "model_id": model_id, "seconds": seconds });
        self.run_event(&mut tx, "train.finish", origin, &row, &detail)
            .await?;
        crate::store::commit(tx).await?;
        Ok(row)
    }

    /// Ends a running run with an error message (its trainer's, at the epoch it holds).
    pub async fn fail_run(&self, fence: Fence, error: &str, origin: Origin) -> Result<RunRow> {
        let error: String = error.chars().take(4000).collect();
        self.end_run(fence, RunStatus::Failed, Some(&error), "train.fail", origin)
            .await
    }

    /// Ends a running run at the caller's request (its last checkpoint stays resumable).
    pub async fn cancel_run(&self, fence: Fence, origin: Origin) -> Result<RunRow> {
        self.end_run(fence, RunStatus::Cancelled, None, "train.cancel", origin)
            .await
    }

    async fn end_run(
        &self,
        fence: Fence,
        status: RunStatus,
        error: Option<&str>,
        kind: &str,
        origin: Origin,
    ) -> Result<RunRow> {
        let id = fence.run;
        let mut tx = self.write().await?;
        let run = fenced_run_on(&mut tx, fence).await?;
        if run.status != RunStatus::Running {
            return Err(invalid(format!(
                "training run {id} is {}, not running",
                run.status
            )));
        }
        let now = now_ms();
        let row: RunRow = sqlx::query_as(
            "UPDATE training_runs SET status = $1, error = $2, updated_at = $3, finished_at = $4
             WHERE id = $5
             RETURNING *",
        )
        .bind(status)
        .bind(error)
        .bind(now)
        .bind(now)
        .bind(id)
        .fetch_one(&mut *tx)
        .await?;
        if status == RunStatus::Failed {
            self.drop_checkpoints(&mut tx, &row.checkpoint_dir).await?;
        }
        let detail = json!({ "error": error, "iterations_done": row.iterations_done });
        self.run_event(&mut tx, kind, origin, &row, &detail).await?;
        crate::store::commit(tx).await?;
        Ok(row)
    }

    /// Marks one `running` run `interrupted` (its process is known to be gone: the caller
    /// checked the run's lock). `None` when the run was no longer running.
    pub async fn mark_run_interrupted(&self, id: i64, origin: Origin) -> Result<Option<RunRow>> {
        let mut tx = self.write().await?;
        let row: Option<RunRow> = sqlx::query_as(
            "UPDATE training_runs SET status = 'interrupted', updated_at = $1
             WHERE id = $2 AND status = 'running'
             RETURNING *",
        )
        .bind(now_ms())
        .bind(id)
        .fetch_optional(&mut *tx)
        .await?;
        if let Some(row) = &row {
            let detail = json!({ "iterations_done": row.iterations_done });
            self.run_event(&mut tx, "train.interrupted", origin, row, &detail)
                .await?;
        }
        crate::store::commit(tx).await?;
        Ok(row)
    }

    /// Sets an interrupted or cancelled run running again (the trainer continues from its
    /// checkpoint). Refused while another run is running.
    pub async fn resume_run(&self, id: i64, origin: Origin) -> Result<RunRow> {
        let mut tx = self.write().await?;
        let run = run_on(&mut tx, id).await?;
        if !matches!(run.status, RunStatus::Interrupted | RunStatus::Cancelled) {
            return Err(invalid(format!(
                "training run {id} is {}; only an interrupted or cancelled run can be resumed",
                run.status
            )));
        }
        if let Some(other) = running_on(&mut tx).await? {
            return Err(invalid(format!(
                "training run {other} is still running; cancel it or wait for it to finish"
            )));
        }
        let row: RunRow = sqlx::query_as(
            "UPDATE training_runs
             SET status = 'running', error = NULL, finished_at = NULL, updated_at = $1,
                 lease_epoch = lease_epoch + 1
             WHERE id = $2
             RETURNING *",
        )
        .bind(now_ms())
        .bind(id)
        .fetch_one(&mut *tx)
        .await?;
        let row = self.hold_lease(&mut tx, row).await?;
        let detail = json!({ "from_status": run.status, "iterations_done": run.iterations_done });
        self.run_event(&mut tx, "train.resume", origin, &row, &detail)
            .await?;
        crate::store::commit(tx).await?;
        Ok(row)
    }

    pub async fn run(&self, id: i64) -> Result<RunRow> {
        let mut conn = self.pool.acquire().await?;
        run_on(&mut conn, id).await
    }

    /// All runs, newest first.
    pub async fn runs(&self) -> Result<Vec<RunRow>> {
        Ok(
            sqlx::query_as("SELECT * FROM training_runs ORDER BY id DESC")
                .fetch_all(&self.pool)
                .await?,
        )
    }

    /// The most recently started run.
    pub async fn last_run(&self) -> Result<Option<RunRow>> {
        Ok(
            sqlx::query_as("SELECT * FROM training_runs ORDER BY id DESC LIMIT 1")
                .fetch_optional(&self.pool)
                .await?,
        )
    }
}
