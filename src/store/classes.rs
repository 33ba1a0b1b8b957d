//! Class rows: the parts needle knows by name (case-insensitive), each with an optional
//! prototype image (the needle shown to the camera).

use serde::{Deserialize, Serialize};
use serde_json::json;
use sqlx::SqliteConnection;

use super::events::append_event;
use super::{check_text, invalid, now_ms, Origin, Result, Store, StoreError};

#[derive(Debug, Clone, Serialize, Deserialize, sqlx::FromRow)]
pub struct ClassRow {
    pub id: i64,
    pub name: String,
    pub prototype_image_id: Option<i64>,
    pub created_at: i64,
}

const MAX_CLASS_NAME: usize = 64;

/// [`Store::ensure_class`] in the caller's write transaction.
pub(super) async fn ensure_class_on(
    conn: &mut SqliteConnection,
    name: &str,
    origin: Origin,
) -> Result<ClassRow> {
    let name = name.trim();
    check_text("class name", name, MAX_CLASS_NAME)?;
    // The column's NOCASE collation makes `=` case-insensitive.
    let existing: Option<ClassRow> = sqlx::query_as("SELECT * FROM classes WHERE name = ?")
        .bind(name)
        .fetch_optional(&mut *conn)
        .await?;
    if let Some(row) = existing {
        return Ok(row);
    }
    let row: ClassRow =
        sqlx::query_as("INSERT INTO classes (name, created_at) VALUES (?, ?) RETURNING *")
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

impl Store {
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
        tx.commit().await?;
        Ok(row)
    }

    pub async fn class(&self, id: i64) -> Result<ClassRow> {
        sqlx::query_as("SELECT * FROM classes WHERE id = ?")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?
            .ok_or(StoreError::NotFound { what: "class", id })
    }

    /// Case-insensitive; `None` if no class has this name.
    pub async fn class_by_name(&self, name: &str) -> Result<Option<ClassRow>> {
        Ok(sqlx::query_as("SELECT * FROM classes WHERE name = ?")
            .bind(name.trim())
            .fetch_optional(&self.pool)
            .await?)
    }

    /// Like [`Store::class_by_name`], but an unknown name is an `Invalid` error (for names
    /// typed by a user or found in a file).
    pub async fn require_class(&self, name: &str) -> Result<ClassRow> {
        self.class_by_name(name)
            .await?
            .ok_or_else(|| invalid(format!("there is no class named '{}'", name.trim())))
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
            sqlx::query_scalar("SELECT prototype_image_id FROM classes WHERE id = ?")
                .bind(class_id)
                .fetch_optional(&mut *tx)
                .await?;
        let Some(previous) = previous else {
            return Err(StoreError::NotFound {
                what: "class",
                id: class_id,
            });
        };
        let image_exists: Option<i64> = sqlx::query_scalar("SELECT id FROM images WHERE id = ?")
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
            sqlx::query_as("UPDATE classes SET prototype_image_id = ? WHERE id = ? RETURNING *")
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
        tx.commit().await?;
        Ok(row)
    }
}
