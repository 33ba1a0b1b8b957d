//! A plant's training queue: stations queue runs, workers claim them (`FOR UPDATE SKIP
//! LOCKED`: two workers never take the same run, and neither waits for the other), a
//! worker's lease keeps its run (renewed by the session's heartbeat), and a run whose
//! worker died (its lease ran out) is claimed again and resumes from its checkpoint in the
//! store. Stations' own runs that lost their process are marked interrupted here, by their
//! lease (their lock file is on another machine).

use serde_json::json;
use sqlx::types::Json;

use super::runs::run_on;
use super::{db_now_ms, Db};
use crate::store::{invalid, now_ms, parse_json, Origin, Result, RunRow, RunStatus};

impl Db {
    pub(crate) async fn queue_run(
        &self,
        iterations_total: i64,
        config_json: &str,
        origin: Origin,
    ) -> Result<RunRow> {
        if iterations_total < 1 {
            return Err(invalid(format!(
                "a training run needs at least 1 iteration, not {iterations_total}"
            )));
        }
        let config = parse_json("run config", config_json)?;
        let mut tx = self.write().await?;
        let now = now_ms();
        // The folder is named after the id, so that every worker finds the same one.
        let row: RunRow = sqlx::query_as(
            "INSERT INTO training_runs (status, iterations_done, iterations_total, config,
                                        checkpoint_dir, started_at, updated_at, seconds,
                                        for_worker)
             VALUES ('queued', 0, $1, $2, '', $3, $4, 0, TRUE)
             RETURNING *",
        )
        .bind(iterations_total)
        .bind(Json(&config))
        .bind(now)
        .bind(now)
        .fetch_one(&mut *tx)
        .await?;
        let row: RunRow = sqlx::query_as(
            "UPDATE training_runs SET checkpoint_dir = 'runs/run-' || id WHERE id = $1
             RETURNING *",
        )
        .bind(row.id)
        .fetch_one(&mut *tx)
        .await?;
        let detail =
            json!({ "iterations_total": iterations_total, "checkpoint_dir": row.checkpoint_dir });
        self.run_event(&mut tx, "train.queue", origin, &row, &detail)
            .await?;
        crate::store::commit(tx).await?;
        Ok(row)
    }

    pub(crate) async fn claim_run(&self) -> Result<Option<RunRow>> {
        let mut tx = self.pool.begin().await?;
        let found: Option<(i64, RunStatus, Option<String>)> = sqlx::query_as(concat!(
            "SELECT id, status, lease_owner FROM training_runs
             WHERE for_worker AND (status IN ('queued', 'interrupted')
                                   OR (status = 'running' AND lease_expires_at < ",
            db_now_ms!(),
            "))
             ORDER BY id
             LIMIT 1
             FOR UPDATE SKIP LOCKED"
        ))
        .fetch_optional(&mut *tx)
        .await?;
        let Some((id, from, previous_owner)) = found else {
            return Ok(None);
        };
        let row: RunRow = sqlx::query_as(concat!(
            "UPDATE training_runs
             SET status = 'running', lease_owner = $1, lease_expires_at = ",
            db_now_ms!(),
            " + $2, cancel_requested = FALSE, error = NULL, finished_at = NULL, updated_at = $3,
                 lease_epoch = lease_epoch + 1
             WHERE id = $4
             RETURNING *"
        ))
        .bind(self.session())
        .bind(self.lease_ms())
        .bind(now_ms())
        .bind(id)
        .fetch_one(&mut *tx)
        .await?;
        self.run_event(
            &mut tx,
            "train.claim",
            Origin::Engine,
            &row,
            &json!({
                "worker": self.session(), "from_status": from,
                "previous_worker": previous_owner, "iterations_done": row.iterations_done,
                "lease_epoch": row.lease_epoch,
            }),
        )
        .await?;
        crate::store::commit(tx).await?;
        Ok(Some(row))
    }

    pub(crate) async fn release_run(&self, fence: crate::store::Fence) -> Result<Option<RunRow>> {
        let id = fence.run;
        let mut tx = self.write().await?;
        let row: Option<RunRow> = sqlx::query_as(
            "UPDATE training_runs
             SET status = 'queued', lease_owner = NULL, lease_expires_at = NULL, updated_at = $1
             WHERE id = $2 AND status = 'running' AND lease_owner = $3 AND for_worker
               AND lease_epoch = $4
             RETURNING *",
        )
        .bind(now_ms())
        .bind(id)
        .bind(self.session())
        .bind(fence.epoch)
        .fetch_optional(&mut *tx)
        .await?;
        if let Some(row) = &row {
            self.run_event(
                &mut tx,
                "train.release",
                Origin::Engine,
                row,
                &json!({ "worker": self.session(), "iterations_done": row.iterations_done }),
            )
            .await?;
        }
        crate::store::commit(tx).await?;
        Ok(row)
    }

    pub(crate) async fn requeue_run(&self, id: i64, origin: Origin) -> Result<RunRow> {
        let mut tx = self.write().await?;
        let run = run_on(&mut tx, id).await?;
        if !matches!(run.status, RunStatus::Interrupted | RunStatus::Cancelled) {
            return Err(invalid(format!(
                "training run {id} is {}; only an interrupted or cancelled run can be resumed",
                run.status
            )));
        }
        let row: RunRow = sqlx::query_as(
            "UPDATE training_runs
             SET status = 'queued', for_worker = TRUE, lease_owner = NULL,
                 lease_expires_at = NULL, cancel_requested = FALSE, error = NULL,
                 finished_at = NULL, updated_at = $1
             WHERE id = $2
             RETURNING *",
        )
        .bind(now_ms())
        .bind(id)
        .fetch_one(&mut *tx)
        .await?;
        self.run_event(
            &mut tx,
            "train.queue",
            origin,
            &row,
            &json!({ "from_status": run.status, "iterations_done": run.iterations_done }),
        )
        .await?;
        crate::store::commit(tx).await?;
        Ok(row)
    }

    pub(crate) async fn request_cancel(&self, id: i64, origin: Origin) -> Result<RunRow> {
        let mut tx = self.write().await?;
        let run = run_on(&mut tx, id).await?;
        let (row, kind): (RunRow, &str) = match run.status {
            RunStatus::Queued | RunStatus::Interrupted => {
                let now = now_ms();
                let row = sqlx::query_as(
                    "UPDATE training_runs SET status = 'cancelled', updated_at = $1,
                                              finished_at = $2
                     WHERE id = $3
                     RETURNING *",
                )
                .bind(now)
                .bind(now)
                .bind(id)
                .fetch_one(&mut *tx)
                .await?;
                (row, "train.cancel")
            }
            RunStatus::Running => {
                let row = sqlx::query_as(
                    "UPDATE training_runs SET cancel_requested = TRUE, updated_at = $1
                     WHERE id = $2
                     RETURNING *",
                )
                .bind(now_ms())
                .bind(id)
                .fetch_one(&mut *tx)
                .await?;
                (row, "train.cancel_request")
            }
            other => {
                return Err(invalid(format!(
                    "training run {id} is {other}; only a queued or running run can be cancelled"
                )))
            }
        };
        let detail = json!({ "from_status": run.status, "iterations_done": run.iterations_done });
        self.run_event(&mut tx, kind, origin, &row, &detail).await?;
        crate::store::commit(tx).await?;
        Ok(row)
    }

    pub(crate) async fn interrupt_expired_runs(&self, origin: Origin) -> Result<Vec<RunRow>> {
        let mut tx = self.write().await?;
        let rows: Vec<RunRow> = sqlx::query_as(concat!(
            "UPDATE training_runs SET status = 'interrupted', updated_at = $1
             WHERE status = 'running' AND NOT for_worker
               AND (lease_expires_at IS NULL OR lease_expires_at < ",
            db_now_ms!(),
            ")
             RETURNING *"
        ))
        .bind(now_ms())
        .fetch_all(&mut *tx)
        .await?;
        for row in &rows {
            let detail =
                json!({ "iterations_done": row.iterations_done, "lease_owner": row.lease_owner });
            self.run_event(&mut tx, "train.interrupted", origin, row, &detail)
                .await?;
        }
        crate::store::commit(tx).await?;
        Ok(rows)
    }
}
