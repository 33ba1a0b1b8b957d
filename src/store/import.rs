//! An imported image and its labels in one transaction: the image row (or the one with the
//! same content), the classes its labels name, and the labels themselves, so a crash or a
//! refusal leaves either all of it or none. An image already in the store gets the
//! dataset's labels when it has none of its own; a person's labels are never replaced.

use serde::Serialize;
use serde_json::json;

use super::classes::ensure_class_on;
use super::events::append_event;
use super::images::{check_new_image, insert_image_on};
use super::labels::replace_frame_on;
use super::{ImageRow, LabelState, NewCircle, NewImage, Origin, Result, Store};

/// One label of an imported image, its class by name (created if missing).
#[derive(Debug, Clone)]
pub struct ImportCircle {
    pub class: String,
    pub x: f64,
    pub y: f64,
    pub radius: f64,
}

/// What [`Store::import_image`] did.
#[derive(Debug, Clone, Serialize)]
pub struct ImportedImage {
    pub row: ImageRow,
    /// A new image row (false: the same content was already stored).
    pub created: bool,
    /// Labels written (0 when the image had labels of its own, or the item none).
    pub labels: usize,
}

impl Store {
    /// Adds an image with its labels as confirmed, all in one write transaction.
    pub async fn import_image(
        &self,
        mut new: NewImage,
        circles: &[ImportCircle],
        origin: Origin,
    ) -> Result<ImportedImage> {
        check_new_image(&mut new)?;
        let mut tx = self.write().await?;
        let existing: Option<ImageRow> = sqlx::query_as("SELECT * FROM images WHERE sha256 = ?")
            .bind(&new.sha256)
            .fetch_optional(&mut *tx)
            .await?;
        let (row, created) = match existing {
            Some(row) => (row, false),
            None => (insert_image_on(&mut tx, &new, origin).await?, true),
        };
        let own: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM labels WHERE image_id = ?")
            .bind(row.id)
            .fetch_one(&mut *tx)
            .await?;
        if circles.is_empty() || own > 0 || row.label_state != LabelState::None {
            tx.commit().await?;
            return Ok(ImportedImage {
                row,
                created,
                labels: 0,
            });
        }
        let mut new_circles = Vec::with_capacity(circles.len());
        for c in circles {
            let class = ensure_class_on(&mut tx, &c.class, origin).await?;
            new_circles.push(NewCircle {
                class_id: class.id,
                x: c.x,
                y: c.y,
                radius: c.radius,
            });
        }
        let frame =
            replace_frame_on(&mut tx, &row, &new_circles, LabelState::Confirmed, origin).await?;
        append_event(
            &mut tx,
            "frame.save",
            origin,
            &format!("image:{}", row.id),
            &json!({
                "labels_version": frame.labels_version, "state": LabelState::Confirmed,
                "previous_state": row.label_state, "count": frame.labels.len(),
                "import": true,
            }),
        )
        .await?;
        tx.commit().await?;
        let row = ImageRow {
            labels_version: frame.labels_version,
            label_state: frame.label_state,
            ..row
        };
        Ok(ImportedImage {
            row,
            created,
            labels: frame.labels.len(),
        })
    }
}
