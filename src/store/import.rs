//! An imported image and its labels in one transaction: the image row (or the one with the
//! same content), the classes its labels name, and the labels themselves, so a crash or a
//! refusal leaves either all of it or none. An image already in the store gets the
//! dataset's labels when it has none of its own; a person's labels are never replaced.

//!
//! Backend-shared: compiled once inside each backend module (see `store/mod.rs`).

use serde_json::json;

use super::classes::ensure_class_on;
use super::events::append_event;
use super::images::{check_new_image, insert_image_on};
use super::labels::replace_frame_on;
use super::Db;
use crate::store::{
    Change, ImageRow, ImportCircle, ImportedImage, LabelState, NewCircle, NewImage, Origin, Result,
};

impl Db {
    /// Adds an image with its labels as confirmed, all in one write transaction.
    pub async fn import_image(
        &self,
        mut new: NewImage,
        circles: &[ImportCircle],
        origin: Origin,
    ) -> Result<ImportedImage> {
        check_new_image(&mut new)?;
        let mut tx = self.write().await?;
        let existing: Option<ImageRow> = sqlx::query_as("SELECT * FROM images WHERE sha256 = $1")
            .bind(&new.sha256)
            .fetch_optional(&mut *tx)
            .await?;
        let (row, created) = match existing {
            Some(row) => (row, false),
            None => (insert_image_on(&mut tx, &new, origin).await?, true),
        };
        let own: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM labels WHERE image_id = $1")
            .bind(row.id)
            .fetch_one(&mut *tx)
            .await?;
        if circles.is_empty() || own > 0 || row.label_state != LabelState::None {
            crate::store::commit(tx).await?;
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
        self.notify(
            &mut tx,
            &Change::Frame {
                image_id: row.id,
                labels_version: frame.labels_version,
                origin,
            },
        )
        .await?;
        crate::store::commit(tx).await?;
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
