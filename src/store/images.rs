//! Image rows: content-addressed (sha256) frames and their labeling state. The store keeps
//! the file's relative name and size only; reading or writing pixels is `data`'s job.
//!
//! Backend-shared: compiled once inside each backend module (see `store/mod.rs`).

use serde_json::json;

use super::events::append_event;
use super::{Conn, Db};
use crate::store::{
    check_relative_path, check_sha256, invalid, now_ms, ImageFilter, ImageOrder, ImageRow,
    NewImage, Origin, Result, StoreError,
};

/// A new image's fields, checked (and its sha256 lowercased).
pub(super) fn check_new_image(new: &mut NewImage) -> Result<()> {
    new.sha256.make_ascii_lowercase();
    check_sha256(&new.sha256)?;
    check_relative_path("image file", &new.file)?;
    if let Some(depth) = &new.depth_file {
        check_relative_path("depth file", depth)?;
    }
    if new.width == 0 || new.height == 0 {
        return Err(invalid(format!(
            "an image of {}x{} pixels is empty",
            new.width, new.height
        )));
    }
    Ok(())
}

/// Inserts a checked new image and its audit event, in the caller's write transaction.
pub(super) async fn insert_image_on(
    conn: &mut Conn,
    new: &NewImage,
    origin: Origin,
) -> Result<ImageRow> {
    let row: ImageRow = sqlx::query_as(
        "INSERT INTO images (sha256, file, width, height, has_depth, depth_file, source,
                             created_at)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8)
         RETURNING *",
    )
    .bind(&new.sha256)
    .bind(&new.file)
    .bind(i64::from(new.width))
    .bind(i64::from(new.height))
    .bind(new.has_depth)
    .bind(&new.depth_file)
    .bind(new.source)
    .bind(now_ms())
    .fetch_one(&mut *conn)
    .await?;
    append_event(
        conn,
        "image.add",
        origin,
        &format!("image:{}", row.id),
        &json!({ "sha256": row.sha256, "file": row.file, "source": row.source }),
    )
    .await?;
    Ok(row)
}

impl Db {
    /// Adds an image, or returns the one with the same sha256 (`false`: not created). The
    /// caller has already written the file under the home.
    pub async fn put_image(&self, mut new: NewImage, origin: Origin) -> Result<(ImageRow, bool)> {
        check_new_image(&mut new)?;
        // Re-imports are common: answer them without taking the write lock.
        if let Some(row) = self.image_by_sha(&new.sha256).await? {
            return Ok((row, false));
        }
        let mut tx = self.write().await?;
        let existing: Option<ImageRow> = sqlx::query_as("SELECT * FROM images WHERE sha256 = $1")
            .bind(&new.sha256)
            .fetch_optional(&mut *tx)
            .await?;
        if let Some(row) = existing {
            return Ok((row, false));
        }
        let row = insert_image_on(&mut tx, &new, origin).await?;
        crate::store::commit(tx).await?;
        Ok((row, true))
    }

    pub async fn image(&self, id: i64) -> Result<ImageRow> {
        sqlx::query_as("SELECT * FROM images WHERE id = $1")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?
            .ok_or(StoreError::NotFound { what: "image", id })
    }

    pub async fn image_by_sha(&self, sha256: &str) -> Result<Option<ImageRow>> {
        Ok(sqlx::query_as("SELECT * FROM images WHERE sha256 = $1")
            .bind(sha256.to_ascii_lowercase())
            .fetch_optional(&self.pool)
            .await?)
    }

    pub async fn list_images(&self, filter: &ImageFilter) -> Result<Vec<ImageRow>> {
        // One static statement per order; the filters are NULL-or-match parameters.
        let sql = match filter.order {
            ImageOrder::Id => {
                "SELECT * FROM images
                 WHERE ($1 IS NULL OR label_state = $1)
                   AND ($2 IS NULL OR EXISTS (SELECT 1 FROM labels l
                                              WHERE l.image_id = images.id AND l.class_id = $2))
                 ORDER BY id
                 LIMIT $3 OFFSET $4"
            }
            ImageOrder::IdDesc => {
                "SELECT * FROM images
                 WHERE ($1 IS NULL OR label_state = $1)
                   AND ($2 IS NULL OR EXISTS (SELECT 1 FROM labels l
                                              WHERE l.image_id = images.id AND l.class_id = $2))
                 ORDER BY id DESC
                 LIMIT $3 OFFSET $4"
            }
            ImageOrder::ConfidenceAsc => {
                "SELECT * FROM images
                 WHERE ($1 IS NULL OR label_state = $1)
                   AND ($2 IS NULL OR EXISTS (SELECT 1 FROM labels l
                                              WHERE l.image_id = images.id AND l.class_id = $2))
                 ORDER BY confidence IS NULL, confidence, id
                 LIMIT $3 OFFSET $4"
            }
        };
        // No LIMIT is the largest one: PostgreSQL refuses SQLite's -1.
        let limit = filter.limit.map_or(i64::MAX, i64::from);
        Ok(sqlx::query_as(sql)
            .bind(filter.label_state)
            .bind(filter.class_id)
            .bind(limit)
            .bind(i64::from(filter.offset))
            .fetch_all(&self.pool)
            .await?)
    }

    pub async fn count_images(&self) -> Result<i64> {
        Ok(sqlx::query_scalar("SELECT COUNT(*) FROM images")
            .fetch_one(&self.pool)
            .await?)
    }
}
