//! Model rows: trained weights files and their life (candidate, active, retired, rejected).
//! At most one model is active; the schema enforces it with a partial unique index, and
//! `promote`/`rollback` swap the active one inside one transaction, which also tells every
//! listening process (`Change::Model`) when it commits. The weights themselves are files
//! the engine writes and loads; the store keeps their names and hashes (and, in a shared
//! store, the files' bytes: `files.rs` of the PostgreSQL backend).
//!
//! Backend-shared: compiled once inside each backend module (see `store/mod.rs`).

use serde_json::json;
use sqlx::types::Json;

use super::events::append_event;
use super::{Conn, Db};
use crate::store::{
    check_relative_path, check_sha256, invalid, now_ms, parse_json, Change, ModelRow, ModelState,
    NewModel, Origin, Result, StoreError,
};

async fn model_on(conn: &mut Conn, id: i64) -> Result<ModelRow> {
    sqlx::query_as("SELECT * FROM models WHERE id = $1")
        .bind(id)
        .fetch_optional(conn)
        .await?
        .ok_or(StoreError::NotFound { what: "model", id })
}

fn check_reason(reason: &str) -> Result<()> {
    if reason.chars().count() > 2000 {
        return Err(invalid("a reason is longer than 2000 characters"));
    }
    Ok(())
}

impl Db {
    /// Registers a trained model as a `candidate`. The event's origin is `engine`: models
    /// come from training runs.
    pub async fn register_model(&self, new: NewModel) -> Result<ModelRow> {
        check_relative_path("model file", &new.file)?;
        let sha256 = new.sha256.to_ascii_lowercase();
        check_sha256(&sha256)?;
        let preset = parse_json("model preset", &new.preset_json)?;
        let classes = parse_json("model classes", &new.classes_json)?;
        let metrics = parse_json("model metrics", &new.metrics_json)?;
        let mut tx = self.write().await?;
        if let (Some(run), Some(epoch)) = (new.training_run_id, new.run_epoch) {
            super::runs::fenced_run_on(&mut tx, crate::store::Fence { run, epoch }).await?;
        } else if let Some(run_id) = new.training_run_id {
            let found: Option<i64> =
                sqlx::query_scalar("SELECT id FROM training_runs WHERE id = $1")
                    .bind(run_id)
                    .fetch_optional(&mut *tx)
                    .await?;
            if found.is_none() {
                return Err(StoreError::NotFound {
                    what: "training run",
                    id: run_id,
                });
            }
        }
        let row: ModelRow = sqlx::query_as(
            "INSERT INTO models (file, sha256, preset, classes, metrics, created_at, state,
                                 training_run_id)
             VALUES ($1, $2, $3, $4, $5, $6, 'candidate', $7)
             RETURNING *",
        )
        .bind(&new.file)
        .bind(&sha256)
        .bind(Json(&preset))
        .bind(Json(&classes))
        .bind(Json(&metrics))
        .bind(now_ms())
        .bind(new.training_run_id)
        .fetch_one(&mut *tx)
        .await?;
        append_event(
            &mut tx,
            "model.register",
            Origin::Engine,
            &format!("model:{}", row.id),
            &json!({ "file": row.file, "sha256": row.sha256,
                     "training_run_id": row.training_run_id }),
        )
        .await?;
        crate::store::commit(tx).await?;
        Ok(row)
    }

    pub async fn model(&self, id: i64) -> Result<ModelRow> {
        let mut conn = self.pool.acquire().await?;
        model_on(&mut conn, id).await
    }

    /// All models, newest first.
    pub async fn models(&self) -> Result<Vec<ModelRow>> {
        Ok(sqlx::query_as("SELECT * FROM models ORDER BY id DESC")
            .fetch_all(&self.pool)
            .await?)
    }

    pub async fn active_model(&self) -> Result<Option<ModelRow>> {
        Ok(
            sqlx::query_as("SELECT * FROM models WHERE state = 'active'")
                .fetch_optional(&self.pool)
                .await?,
        )
    }

    /// Makes a candidate (or retired) model the active one; the previous active one is
    /// retired in the same transaction.
    pub async fn promote(&self, id: i64, origin: Origin, reason: Option<&str>) -> Result<ModelRow> {
        if let Some(r) = reason {
            check_reason(r)?;
        }
        self.swap_active(
            id,
            origin,
            reason,
            "model.promote",
            &[ModelState::Candidate, ModelState::Retired],
            None,
        )
        .await
        .map(|r| r.expect("an unconditional swap always happens"))
    }

    /// [`Store::promote`], but only while the active model is still `expected_active`
    /// (checked inside the same transaction): `None`, and nothing changed, when someone
    /// else made another model active meanwhile. What the gate uses, so that an
    /// operator's promote during its evaluation is never undone.
    pub async fn promote_if_active_is(
        &self,
        id: i64,
        expected_active: Option<i64>,
        origin: Origin,
        reason: Option<&str>,
    ) -> Result<Option<ModelRow>> {
        if let Some(r) = reason {
            check_reason(r)?;
        }
        self.swap_active(
            id,
            origin,
            reason,
            "model.promote",
            &[ModelState::Candidate, ModelState::Retired],
            Some(expected_active),
        )
        .await
    }

    /// Makes a previously active (now retired) model the active one again.
    pub async fn rollback(&self, to_id: i64, origin: Origin) -> Result<ModelRow> {
        self.swap_active(
            to_id,
            origin,
            None,
            "model.rollback",
            &[ModelState::Retired],
            None,
        )
        .await
        .map(|r| r.expect("an unconditional swap always happens"))
    }

    async fn swap_active(
        &self,
        id: i64,
        origin: Origin,
        reason: Option<&str>,
        kind: &str,
        allowed: &[ModelState],
        expect_active: Option<Option<i64>>,
    ) -> Result<Option<ModelRow>> {
        let mut tx = self.write().await?;
        if let Some(expected) = expect_active {
            let now: Option<i64> =
                sqlx::query_scalar("SELECT id FROM models WHERE state = 'active'")
                    .fetch_optional(&mut *tx)
                    .await?;
            if now != expected {
                return Ok(None);
            }
        }
        let target = model_on(&mut tx, id).await?;
        if !allowed.contains(&target.state) {
            let allowed: Vec<&str> = allowed.iter().map(|s| s.as_str()).collect();
            return Err(invalid(format!(
                "model {id} is {}; only a {} model can be made active this way",
                target.state,
                allowed.join(" or ")
            )));
        }
        // The fence on a promote: a model of a run is its run's only once the run finished
        // with it. A worker cut off past its lease may have registered a model before it
        // found itself fenced; the run, taken over, is still running or ended with another.
        if let Some(run_id) = target.training_run_id {
            let run: Option<(crate::store::RunStatus, Option<i64>)> =
                sqlx::query_as("SELECT status, model_id FROM training_runs WHERE id = $1")
                    .bind(run_id)
                    .fetch_optional(&mut *tx)
                    .await?;
            if let Some((status, model)) = run {
                if status == crate::store::RunStatus::Running || model.is_some_and(|m| m != id) {
                    return Err(invalid(format!(
                        "model {id} is not training run {run_id}'s model (the run is {status}{}): another worker took the run over",
                        model.map(|m| format!(" with model {m}")).unwrap_or_default()
                    )));
                }
            }
        }
        // Retire first: the partial unique index allows one active row at any moment.
        let previous: Option<i64> = sqlx::query_scalar(
            "UPDATE models SET state = 'retired' WHERE state = 'active' RETURNING id",
        )
        .fetch_optional(&mut *tx)
        .await?;
        let row: ModelRow = sqlx::query_as(
            "UPDATE models SET state = 'active', reason = COALESCE($1, reason) WHERE id = $2
             RETURNING *",
        )
        .bind(reason)
        .bind(id)
        .fetch_one(&mut *tx)
        .await?;
        append_event(
            &mut tx,
            kind,
            origin,
            &format!("model:{id}"),
            &json!({ "previous": previous, "from_state": target.state, "reason": reason }),
        )
        .await?;
        self.notify(&mut tx, &Change::Model { active: id }).await?;
        crate::store::commit(tx).await?;
        Ok(Some(row))
    }

    /// Marks a model as refused (by the gate or a person). The active model cannot be
    /// rejected: roll back or promote another first.
    pub async fn reject(&self, id: i64, reason: &str, origin: Origin) -> Result<ModelRow> {
        check_reason(reason)?;
        let mut tx = self.write().await?;
        let target = model_on(&mut tx, id).await?;
        if target.state == ModelState::Active {
            return Err(invalid(format!(
                "model {id} is the active model; promote or roll back to another before rejecting it"
            )));
        }
        let row: ModelRow = sqlx::query_as(
            "UPDATE models SET state = 'rejected', reason = $1 WHERE id = $2 RETURNING *",
        )
        .bind(reason)
        .bind(id)
        .fetch_one(&mut *tx)
        .await?;
        append_event(
            &mut tx,
            "model.reject",
            origin,
            &format!("model:{id}"),
            &json!({ "reason": reason, "from_state": target.state }),
        )
        .await?;
        crate::store::commit(tx).await?;
        Ok(row)
    }

    /// Replaces a model's metrics (after an evaluation).
    pub async fn set_model_metrics(&self, id: i64, metrics_json: &str) -> Result<ModelRow> {
        let metrics = parse_json("model metrics", metrics_json)?;
        let mut tx = self.write().await?;
        let row: Option<ModelRow> =
            sqlx::query_as("UPDATE models SET metrics = $1 WHERE id = $2 RETURNING *")
                .bind(Json(&metrics))
                .bind(id)
                .fetch_optional(&mut *tx)
                .await?;
        let row = row.ok_or(StoreError::NotFound { what: "model", id })?;
        append_event(
            &mut tx,
            "model.metrics",
            Origin::Engine,
            &format!("model:{id}"),
            &json!({ "metrics": row.metrics }),
        )
        .await?;
        crate::store::commit(tx).await?;
        Ok(row)
    }

    /// Removes a model's row (pruning old retired or rejected ones; the caller deletes the
    /// file). The active model cannot be removed. Drafts and runs that point at it keep
    /// their rows, with the reference cleared.
    pub async fn delete_model_row(&self, id: i64) -> Result<()> {
        let mut tx = self.write().await?;
        let target = model_on(&mut tx, id).await?;
        if target.state == ModelState::Active {
            return Err(invalid(format!(
                "model {id} is the active model and cannot be deleted"
            )));
        }
        sqlx::query("DELETE FROM models WHERE id = $1")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        append_event(
            &mut tx,
            "model.delete",
            Origin::Engine,
            &format!("model:{id}"),
            &json!({ "file": target.file, "sha256": target.sha256, "state": target.state }),
        )
        .await?;
        crate::store::commit(tx).await?;
        Ok(())
    }
}
