//! Training run rows: one background training job at a time (the schema's partial unique
//! index on `status = 'running'` enforces it), its progress, its end, and its recovery after
//! a killed process. The checkpoints themselves are files under `checkpoint_dir`.

use serde::{Deserialize, Serialize};
use serde_json::json;
use sqlx::SqliteConnection;

use super::events::append_event;
use super::{
    check_json, check_text, invalid, now_ms, Origin, Result, RunStatus, Store, StoreError,
};

#[derive(Debug, Clone, Serialize, Deserialize, sqlx::FromRow)]
pub struct RunRow {
    pub id: i64,
    pub status: RunStatus,
    pub iterations_done: i64,
    pub iterations_total: i64,
    #[sqlx(json)]
    pub config: serde_json::Value,
    /// As the trainer gave it (relative to the home folder, by convention).
    pub checkpoint_dir: String,
    pub started_at: i64,
    pub updated_at: i64,
    pub finished_at: Option<i64>,
    /// Training time spent so far (across resumes).
    pub seconds: f64,
    pub error: Option<String>,
    pub model_id: Option<i64>,
}

async fn run_on(conn: &mut SqliteConnection, id: i64) -> Result<RunRow> {
    sqlx::query_as("SELECT * FROM training_runs WHERE id = ?")
        .bind(id)
        .fetch_optional(conn)
        .await?
        .ok_or(StoreError::NotFound {
            what: "training run",
            id,
        })
}

async fn running_on(conn: &mut SqliteConnection) -> Result<Option<i64>> {
    Ok(
        sqlx::query_scalar("SELECT id FROM training_runs WHERE status = 'running'")
            .fetch_optional(conn)
            .await?,
    )
}

fn check_seconds(seconds: f64) -> Result<()> {
    if seconds.is_finite() && seconds >= 0.0 {
        Ok(())
    } else {
        Err(invalid(format!(
            "a run's time must be a non-negative number of seconds, not {seconds}"
        )))
    }
}

impl Store {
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
        check_json("run config", config_json)?;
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
                                        checkpoint_dir, started_at, updated_at, seconds)
             VALUES ('running', 0, ?, ?, ?, ?, ?, 0)
             RETURNING *",
        )
        .bind(iterations_total)
        .bind(config_json)
        .bind(checkpoint_dir)
        .bind(now)
        .bind(now)
        .fetch_one(&mut *tx)
        .await?;
        append_event(
            &mut tx,
            "train.start",
            origin,
            &format!("run:{}", row.id),
            &json!({ "iterations_total": iterations_total, "checkpoint_dir": checkpoint_dir }),
        )
        .await?;
        tx.commit().await?;
        Ok(row)
    }

    /// Records progress of a running run. No event (it is called often): one statement.
    pub async fn update_run_progress(&self, id: i64, done: i64, seconds: f64) -> Result<()> {
        check_seconds(seconds)?;
        if done < 0 {
            return Err(invalid("a run's iterations done cannot be negative"));
        }
        let mut tx = self.write().await?;
        let updated = sqlx::query(
            "UPDATE training_runs SET iterations_done = ?, seconds = ?, updated_at = ?
             WHERE id = ? AND status = 'running' AND ? <= iterations_total",
        )
        .bind(done)
        .bind(seconds)
        .bind(now_ms())
        .bind(id)
        .bind(done)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        if updated == 0 {
            let run = run_on(&mut tx, id).await?;
            return Err(if run.status != RunStatus::Running {
                invalid(format!("training run {id} is {}, not running", run.status))
            } else {
                invalid(format!(
                    "training run {id} has {} iterations; {done} cannot be done",
                    run.iterations_total
                ))
            });
        }
        tx.commit().await?;
        Ok(())
    }

    /// Ends a running run successfully, with the model it produced (if one was registered).
    pub async fn finish_run(
        &self,
        id: i64,
        model_id: Option<i64>,
        seconds: f64,
        origin: Origin,
    ) -> Result<RunRow> {
        check_seconds(seconds)?;
        let mut tx = self.write().await?;
        let run = run_on(&mut tx, id).await?;
        if run.status != RunStatus::Running {
            return Err(invalid(format!(
                "training run {id} is {}; only a running run can finish",
                run.status
            )));
        }
        if let Some(model_id) = model_id {
            let found: Option<i64> = sqlx::query_scalar("SELECT id FROM models WHERE id = ?")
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
             SET status = 'finished', iterations_done = iterations_total, seconds = ?,
                 model_id = ?, updated_at = ?, finished_at = ?
             WHERE id = ?
             RETURNING *",
        )
        .bind(seconds)
        .bind(model_id)
        .bind(now)
        .bind(now)
        .bind(id)
        .fetch_one(&mut *tx)
        .await?;
        append_event(
            &mut tx,
            "train.finish",
            origin,
            &format!("run:{id}"),
            &json!({ "model_id": model_id, "seconds": seconds }),
        )
        .await?;
        tx.commit().await?;
        Ok(row)
    }

    /// Ends a running run with an error message.
    pub async fn fail_run(&self, id: i64, error: &str, origin: Origin) -> Result<RunRow> {
        let error: String = error.chars().take(4000).collect();
        self.end_run(id, RunStatus::Failed, Some(&error), "train.fail", origin)
            .await
    }

    /// Ends a running run at the caller's request (its last checkpoint stays resumable).
    pub async fn cancel_run(&self, id: i64, origin: Origin) -> Result<RunRow> {
        self.end_run(id, RunStatus::Cancelled, None, "train.cancel", origin)
            .await
    }

    async fn end_run(
        &self,
        id: i64,
        status: RunStatus,
        error: Option<&str>,
        kind: &str,
        origin: Origin,
    ) -> Result<RunRow> {
        let mut tx = self.write().await?;
        let run = run_on(&mut tx, id).await?;
        if run.status != RunStatus::Running {
            return Err(invalid(format!(
                "training run {id} is {}, not running",
                run.status
            )));
        }
        let now = now_ms();
        let row: RunRow = sqlx::query_as(
            "UPDATE training_runs SET status = ?, error = ?, updated_at = ?, finished_at = ?
             WHERE id = ?
             RETURNING *",
        )
        .bind(status)
        .bind(error)
        .bind(now)
        .bind(now)
        .bind(id)
        .fetch_one(&mut *tx)
        .await?;
        append_event(
            &mut tx,
            kind,
            origin,
            &format!("run:{id}"),
            &json!({ "error": error, "iterations_done": row.iterations_done }),
        )
        .await?;
        tx.commit().await?;
        Ok(row)
    }

    /// Marks one `running` run `interrupted` (its process is known to be gone: the caller
    /// checked the run's lock). `None` when the run was no longer running.
    pub async fn mark_run_interrupted(&self, id: i64, origin: Origin) -> Result<Option<RunRow>> {
        let mut tx = self.write().await?;
        let row: Option<RunRow> = sqlx::query_as(
            "UPDATE training_runs SET status = 'interrupted', updated_at = ?
             WHERE id = ? AND status = 'running'
             RETURNING *",
        )
        .bind(now_ms())
        .bind(id)
        .fetch_optional(&mut *tx)
        .await?;
        if let Some(row) = &row {
            append_event(
                &mut tx,
                "train.interrupted",
                origin,
                &format!("run:{}", row.id),
                &json!({ "iterations_done": row.iterations_done }),
            )
            .await?;
        }
        tx.commit().await?;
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
             SET status = 'running', error = NULL, finished_at = NULL, updated_at = ?
             WHERE id = ?
             RETURNING *",
        )
        .bind(now_ms())
        .bind(id)
        .fetch_one(&mut *tx)
        .await?;
        append_event(
            &mut tx,
            "train.resume",
            origin,
            &format!("run:{id}"),
            &json!({ "from_status": run.status, "iterations_done": run.iterations_done }),
        )
        .await?;
        tx.commit().await?;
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
