//! Image rows: content-addressed (sha256) frames and their labeling state. The store keeps
//! the file's relative name and size only; reading or writing pixels is `data`'s job.

use serde::{Deserialize, Serialize};
use serde_json::json;
use sqlx::SqliteConnection;

use super::events::append_event;
use super::{
    check_relative_path, check_sha256, invalid, now_ms, ImageSource, LabelState, Origin, Result,
    Store, StoreError,
};

#[derive(Debug, Clone, Serialize, Deserialize, sqlx::FromRow)]
pub struct ImageRow {
    pub id: i64,
    /// Lowercase hex sha256 of the file's bytes: the content address.
    pub sha256: String,
    /// Relative to the home folder, e.g. `images/ab/abcdef....png`.
    pub file: String,
    pub width: i64,
    pub height: i64,
    pub has_depth: bool,
    /// A separate 16-bit depth PNG, relative to the home; `None` when the depth is inside
    /// `file` (RGBD) or absent.
    pub depth_file: Option<String>,
    pub source: ImageSource,
    pub created_at: i64,
    pub label_state: LabelState,
    /// Bumped on every change to this frame's labels: what a whole-frame save names.
    pub labels_version: i64,
    /// The model's score for its draft labels (lower = review first).
    pub confidence: Option<f64>,
    pub draft_model_id: Option<i64>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct NewImage {
    pub sha256: String,
    pub file: String,
    pub width: u32,
    pub height: u32,
    pub has_depth: bool,
    pub depth_file: Option<String>,
    pub source: ImageSource,
}

/// The order of [`Store::list_images`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageOrder {
    /// Oldest first.
    #[default]
    Id,
    /// Newest first.
    IdDesc,
    /// Least confident draft first, frames without a score last: the review queue.
    ConfidenceAsc,
}

/// Which images [`Store::list_images`] returns. The default is all of them, oldest first.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ImageFilter {
    pub label_state: Option<LabelState>,
    /// Only frames with at least one label of this class.
    pub class_id: Option<i64>,
    pub order: ImageOrder,
    pub limit: Option<u32>,
    pub offset: u32,
}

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
    conn: &mut SqliteConnection,
    new: &NewImage,
    origin: Origin,
) -> Result<ImageRow> {
    let row: ImageRow = sqlx::query_as(
        "INSERT INTO images (sha256, file, width, height, has_depth, depth_file, source,
                             created_at)
         VALUES (?, ?, ?, ?, ?, ?, ?, ?)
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

impl Store {
    /// Adds an image, or returns the one with the same sha256 (`false`: not created). The
    /// caller has already written the file under the home.
    pub async fn put_image(&self, mut new: NewImage, origin: Origin) -> Result<(ImageRow, bool)> {
        check_new_image(&mut new)?;
        // Re-imports are common: answer them without taking the write lock.
        if let Some(row) = self.image_by_sha(&new.sha256).await? {
            return Ok((row, false));
        }
        let mut tx = self.write().await?;
        let existing: Option<ImageRow> = sqlx::query_as("SELECT * FROM images WHERE sha256 = ?")
            .bind(&new.sha256)
            .fetch_optional(&mut *tx)
            .await?;
        if let Some(row) = existing {
            return Ok((row, false));
        }
        let row = insert_image_on(&mut tx, &new, origin).await?;
        tx.commit().await?;
        Ok((row, true))
    }

    pub async fn image(&self, id: i64) -> Result<ImageRow> {
        sqlx::query_as("SELECT * FROM images WHERE id = ?")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?
            .ok_or(StoreError::NotFound { what: "image", id })
    }

    pub async fn image_by_sha(&self, sha256: &str) -> Result<Option<ImageRow>> {
        Ok(sqlx::query_as("SELECT * FROM images WHERE sha256 = ?")
            .bind(sha256.to_ascii_lowercase())
            .fetch_optional(&self.pool)
            .await?)
    }

    pub async fn list_images(&self, filter: &ImageFilter) -> Result<Vec<ImageRow>> {
        // One static statement per order; the filters are NULL-or-match parameters.
        let sql = match filter.order {
            ImageOrder::Id => {
                "SELECT * FROM images
                 WHERE (?1 IS NULL OR label_state = ?1)
                   AND (?2 IS NULL OR EXISTS (SELECT 1 FROM labels l
                                              WHERE l.image_id = images.id AND l.class_id = ?2))
                 ORDER BY id
                 LIMIT ?3 OFFSET ?4"
            }
            ImageOrder::IdDesc => {
                "SELECT * FROM images
                 WHERE (?1 IS NULL OR label_state = ?1)
                   AND (?2 IS NULL OR EXISTS (SELECT 1 FROM labels l
                                              WHERE l.image_id = images.id AND l.class_id = ?2))
                 ORDER BY id DESC
                 LIMIT ?3 OFFSET ?4"
            }
            ImageOrder::ConfidenceAsc => {
                "SELECT * FROM images
                 WHERE (?1 IS NULL OR label_state = ?1)
                   AND (?2 IS NULL OR EXISTS (SELECT 1 FROM labels l
                                              WHERE l.image_id = images.id AND l.class_id = ?2))
                 ORDER BY confidence IS NULL, confidence, id
                 LIMIT ?3 OFFSET ?4"
            }
        };
        // SQLite reads a negative LIMIT as "no limit".
        let limit = filter.limit.map_or(-1, i64::from);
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
