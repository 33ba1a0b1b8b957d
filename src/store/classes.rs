//! Class rows: the parts needle knows by name (case-insensitive), each with an optional
//! prototype image (the needle shown to the camera).
//!
//! Backend-shared: compiled once inside each backend module (see `store/mod.rs`), so
//! `Db` and `Conn` are SQLite's or PostgreSQL's; the one statement that differs (a
//! case-insensitive name) comes from the backend as `CLASS_BY_NAME`.

use serde_json::json;

use super::events::append_event;
use super::{Conn, Db, CLASS_BY_NAME};
use crate::store::{check_text, now_ms, Change, ClassRow, Origin, Result, StoreError};

const MAX_CLASS_NAME: usize = 64;

/// [`Db::ensure_class`] in the caller's write transaction.
pub(super) async fn ensure_class_on(
    conn: &mut Conn,
    name: &str,
    origin: Origin,
) -> Result<ClassRow> {
    let name = name.trim();
    check_text("class name", name, MAX_CLASS_NAME)?;
    let existing: Option<ClassRow> = sqlx::query_as(CLASS_BY_NAME)
        .bind(name)
        .fetch_optional(&mut *conn)
        .await?;
    if let Some(row) = existing {
        return Ok(row);
    }
    let row: ClassRow =
        sqlx::query_as("INSERT INTO classes (name, created_at) VALUES ($1, $2) RETURNING *")
            .bind(name)
            .bind(now_ms())
            .fetch_one(&mut *conn)
            .await?;
    append_event(
        conn,
        "class.create",
        origin,
        &format!("class:{}", row.id),
        &json!({ "name": row.name }),
    )
    .await?;
    Ok(row)
}

impl Db {
    /// The class of this name (any case), created if missing. The name is trimmed; the
    /// first spelling stored is kept.
    pub async fn ensure_class(&self, name: &str, origin: Origin) -> Result<ClassRow> {
        let name = name.trim();
        check_text("class name", name, MAX_CLASS_NAME)?;
        if let Some(row) = self.class_by_name(name).await? {
            return Ok(row);
        }
        let mut tx = self.write().await?;
        let row = ensure_class_on(&mut tx, name, origin).await?;
        crate::store::commit(tx).await?;
        Ok(row)
    }

    pub async fn class(&self, id: i64) -> Result<ClassRow> {
        sqlx::query_as("SELECT * FROM classes WHERE id = $1")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?
            .ok_or(StoreError::NotFound { what: "class", id })
    }

    /// Case-insensitive; `None` if no class has this name.
    pub async fn class_by_name(&self, name: &str) -> Result<Option<ClassRow>> {
        Ok(sqlx::query_as(CLASS_BY_NAME)
            .bind(name.trim())
            .fetch_optional(&self.pool)
            .await?)
    }

    /// All classes, in the order they were created.
    pub async fn classes(&self) -> Result<Vec<ClassRow>> {
        Ok(sqlx::query_as("SELECT * FROM classes ORDER BY id")
            .fetch_all(&self.pool)
            .await?)
    }

    /// Makes `image_id` the prototype (needle) of the class.
    pub async fn set_prototype(
        &self,
        class_id: i64,
        image_id: i64,
        origin: Origin,
    ) -> Result<ClassRow> {
        let mut tx = self.write().await?;
        let previous: Option<Option<i64>> =
            sqlx::query_scalar("SELECT prototype_image_id FROM classes WHERE id = $1")
                .bind(class_id)
                .fetch_optional(&mut *tx)
                .await?;
        let Some(previous) = previous else {
            return Err(StoreError::NotFound {
                what: "class",
                id: class_id,
            });
        };
        let image_exists: Option<i64> = sqlx::query_scalar("SELECT id FROM images WHERE id = $1")
            .bind(image_id)
            .fetch_optional(&mut *tx)
            .await?;
        if image_exists.is_none() {
            return Err(StoreError::NotFound {
                what: "image",
                id: image_id,
            });
        }
        let row: ClassRow =
            sqlx::query_as("UPDATE classes SET prototype_image_id = $1 WHERE id = $2 RETURNING *")
                .bind(image_id)
                .bind(class_id)
                .fetch_one(&mut *tx)
                .await?;
        append_event(
            &mut tx,
            "prototype.set",
            origin,
            &format!("class:{class_id}"),
            &json!({ "image_id": image_id, "previous": previous }),
        )
        .await?;
        self.notify(&mut tx, &Change::Prototype { class_id })
            .await?;
        crate::store::commit(tx).await?;
        Ok(row)
    }

    /// Sets (or with `None` clears) the class's confidence threshold, audit-logged. Other
    /// stations hear of it as a change of the class's prototype entry, which holds it.
    pub async fn set_class_threshold(
        &self,
        class_id: i64,
        threshold: Option<f64>,
        origin: Origin,
    ) -> Result<ClassRow> {
        if let Some(t) = threshold {
            if !(t.is_finite() && (0.0..1.0).contains(&t)) {
                return Err(StoreError::Invalid(format!(
                    "a threshold is at least 0 and below 1, not {t}"
                )));
            }
        }
        let mut tx = self.write().await?;
        let previous: Option<Option<f64>> =
            sqlx::query_scalar("SELECT threshold FROM classes WHERE id = $1")
                .bind(class_id)
                .fetch_optional(&mut *tx)
                .await?;
        let Some(previous) = previous else {
            return Err(StoreError::NotFound {
                what: "class",
                id: class_id,
            });
        };
        let row: ClassRow =
            sqlx::query_as("UPDATE classes SET threshold = $1 WHERE id = $2 RETURNING *")
                .bind(threshold)
                .bind(class_id)
                .fetch_one(&mut *tx)
                .await?;
        append_event(
            &mut tx,
            "class.threshold",
            origin,
            &format!("class:{class_id}"),
            &json!({ "threshold": threshold, "previous": previous }),
        )
        .await?;
        self.notify(&mut tx, &Change::Prototype { class_id })
            .await?;
        crate::store::commit(tx).await?;
        Ok(row)
    }
}
