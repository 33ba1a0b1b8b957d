//! Label rows: circles (class, pickup point, radius) on an image, with optimistic versions.
//!
//! Two kinds of version guard the two ways of editing:
//! - one label (`update_label`, `delete_label`) names the label's `version`;
//! - a whole frame (`save_frame_labels`, what the web editor and the terminal app save)
//!   names the image's `labels_version`, which every change to that frame's labels bumps.
//!
//! A stale version is a `Conflict` carrying the current state, never an overwrite. Every
//! write runs under the backend's write lock (`Db::write`), so a check and the change it
//! guards see the same rows on both backends.
//!
//! Backend-shared: compiled once inside each backend module (see `store/mod.rs`).

use serde_json::json;

use super::events::append_event;
use super::{Conn, Db};
use crate::store::{
    check_origin_for_label, invalid, now_ms, Change, Current, FrameLabels, ImageRow, LabelEdit,
    LabelRow, LabelState, NewCircle, NewLabel, Origin, Result, StoreError,
};

async fn image_on(conn: &mut Conn, image_id: i64) -> Result<ImageRow> {
    sqlx::query_as("SELECT * FROM images WHERE id = $1")
        .bind(image_id)
        .fetch_optional(conn)
        .await?
        .ok_or(StoreError::NotFound {
            what: "image",
            id: image_id,
        })
}

async fn labels_on(conn: &mut Conn, image_id: i64) -> Result<Vec<LabelRow>> {
    Ok(
        sqlx::query_as("SELECT * FROM labels WHERE image_id = $1 ORDER BY id")
            .bind(image_id)
            .fetch_all(conn)
            .await?,
    )
}

async fn frame_on(conn: &mut Conn, image_id: i64) -> Result<FrameLabels> {
    let image = image_on(conn, image_id).await?;
    let labels = labels_on(conn, image_id).await?;
    Ok(FrameLabels {
        image_id,
        labels_version: image.labels_version,
        label_state: image.label_state,
        labels,
    })
}

async fn label_on(conn: &mut Conn, id: i64) -> Result<LabelRow> {
    sqlx::query_as("SELECT * FROM labels WHERE id = $1")
        .bind(id)
        .fetch_optional(conn)
        .await?
        .ok_or(StoreError::NotFound { what: "label", id })
}

async fn check_class_on(conn: &mut Conn, class_id: i64) -> Result<()> {
    let found: Option<i64> = sqlx::query_scalar("SELECT id FROM classes WHERE id = $1")
        .bind(class_id)
        .fetch_optional(conn)
        .await?;
    match found {
        Some(_) => Ok(()),
        None => Err(invalid(format!("there is no class with id {class_id}"))),
    }
}

/// A circle must lie on its image: a point outside is a scaling bug upstream, better caught
/// here than trained on.
fn check_circle(image: &ImageRow, x: f64, y: f64, radius: f64) -> Result<()> {
    if !(x.is_finite() && y.is_finite() && radius.is_finite()) {
        return Err(invalid("a label's x, y and radius must be finite numbers"));
    }
    if radius <= 0.0 || radius > image.width.max(image.height) as f64 {
        return Err(invalid(format!(
            "a label's radius must be above 0 and at most the image's size; it is {radius}"
        )));
    }
    if x < 0.0 || y < 0.0 || x > image.width as f64 || y > image.height as f64 {
        return Err(invalid(format!(
            "the point ({x}, {y}) lies outside image {} ({}x{})",
            image.id, image.width, image.height
        )));
    }
    Ok(())
}

/// Bumps the frame's labels_version; a frame that had no labels becomes a draft.
async fn bump_frame(conn: &mut Conn, image_id: i64) -> Result<i64> {
    Ok(sqlx::query_scalar(
        "UPDATE images
         SET labels_version = labels_version + 1,
             label_state = CASE WHEN label_state = 'none' THEN 'draft' ELSE label_state END
         WHERE id = $1
         RETURNING labels_version",
    )
    .bind(image_id)
    .fetch_one(conn)
    .await?)
}

async fn insert_label(
    conn: &mut Conn,
    image_id: i64,
    c: &NewCircle,
    origin: Origin,
    at: i64,
) -> Result<LabelRow> {
    Ok(sqlx::query_as(
        "INSERT INTO labels (image_id, class_id, x, y, radius, version, updated_at, origin)
         VALUES ($1, $2, $3, $4, $5, 1, $6, $7)
         RETURNING *",
    )
    .bind(image_id)
    .bind(c.class_id)
    .bind(c.x)
    .bind(c.y)
    .bind(c.radius)
    .bind(at)
    .bind(origin)
    .fetch_one(conn)
    .await?)
}

/// Replaces all labels of a frame and sets its state, in the caller's transaction; the
/// version checks are the caller's.
pub(super) async fn replace_frame_on(
    conn: &mut Conn,
    image: &ImageRow,
    circles: &[NewCircle],
    state: LabelState,
    origin: Origin,
) -> Result<FrameLabels> {
    if state == LabelState::None && !circles.is_empty() {
        return Err(invalid(
            "a frame with labels cannot be in the state 'none'; save it as a draft or confirmed",
        ));
    }
    let mut seen_classes = Vec::new();
    for c in circles {
        check_circle(image, c.x, c.y, c.radius)?;
        if !seen_classes.contains(&c.class_id) {
            check_class_on(conn, c.class_id).await?;
            seen_classes.push(c.class_id);
        }
    }
    sqlx::query("DELETE FROM labels WHERE image_id = $1")
        .bind(image.id)
        .execute(&mut *conn)
        .await?;
    let at = now_ms();
    let mut labels = Vec::with_capacity(circles.len());
    for c in circles {
        labels.push(insert_label(conn, image.id, c, origin, at).await?);
    }
    let labels_version: i64 = sqlx::query_scalar(
        "UPDATE images SET labels_version = labels_version + 1, label_state = $1
         WHERE id = $2
         RETURNING labels_version",
    )
    .bind(state)
    .bind(image.id)
    .fetch_one(&mut *conn)
    .await?;
    Ok(FrameLabels {
        image_id: image.id,
        labels_version,
        label_state: state,
        labels,
    })
}

impl Db {
    /// The labels of one image, in the order they were drawn.
    pub async fn labels_for_image(&self, image_id: i64) -> Result<Vec<LabelRow>> {
        let mut conn = self.pool.acquire().await?;
        image_on(&mut conn, image_id).await?;
        labels_on(&mut conn, image_id).await
    }

    /// One frame's labels with the `labels_version` a whole-frame save must name. Read in
    /// one snapshot (`Db::read`), so the version matches the labels.
    pub async fn frame_labels(&self, image_id: i64) -> Result<FrameLabels> {
        let mut tx = self.read().await?;
        let frame = frame_on(&mut tx, image_id).await?;
        crate::store::commit(tx).await?;
        Ok(frame)
    }

    pub async fn label(&self, id: i64) -> Result<LabelRow> {
        let mut conn = self.pool.acquire().await?;
        label_on(&mut conn, id).await
    }

    /// Adds one circle. A frame that had no labels becomes a draft.
    pub async fn add_label(&self, new: NewLabel, origin: Origin) -> Result<LabelRow> {
        check_origin_for_label(origin)?;
        let mut tx = self.write().await?;
        let image = image_on(&mut tx, new.image_id).await?;
        check_circle(&image, new.x, new.y, new.radius)?;
        check_class_on(&mut tx, new.class_id).await?;
        let circle = NewCircle {
            class_id: new.class_id,
            x: new.x,
            y: new.y,
            radius: new.radius,
        };
        let row = insert_label(&mut tx, image.id, &circle, origin, now_ms()).await?;
        let labels_version = bump_frame(&mut tx, image.id).await?;
        append_event(
            &mut tx,
            "label.add",
            origin,
            &format!("label:{}", row.id),
            &json!({
                "image_id": row.image_id, "class_id": row.class_id,
                "x": row.x, "y": row.y, "radius": row.radius,
                "labels_version": labels_version,
            }),
        )
        .await?;
        self.notify(
            &mut tx,
            &Change::Frame {
                image_id: row.image_id,
                labels_version,
                origin,
            },
        )
        .await?;
        crate::store::commit(tx).await?;
        Ok(row)
    }

    /// Changes one label if it is still at `expected_version`; otherwise `Conflict` with the
    /// label as it is now.
    pub async fn update_label(
        &self,
        id: i64,
        expected_version: i64,
        edit: LabelEdit,
        origin: Origin,
    ) -> Result<LabelRow> {
        check_origin_for_label(origin)?;
        let mut tx = self.write().await?;
        let before = label_on(&mut tx, id).await?;
        if before.version != expected_version {
            return Err(StoreError::Conflict {
                what: "label",
                id,
                expected: expected_version,
                current: Box::new(Current::Label(before)),
            });
        }
        let image = image_on(&mut tx, before.image_id).await?;
        check_circle(&image, edit.x, edit.y, edit.radius)?;
        check_class_on(&mut tx, edit.class_id).await?;
        // The version in the WHERE is what makes the edit safe even without the lock above.
        let row: Option<LabelRow> = sqlx::query_as(
            "UPDATE labels
             SET class_id = $1, x = $2, y = $3, radius = $4, version = version + 1,
                 updated_at = $5, origin = $6
             WHERE id = $7 AND version = $8
             RETURNING *",
        )
        .bind(edit.class_id)
        .bind(edit.x)
        .bind(edit.y)
        .bind(edit.radius)
        .bind(now_ms())
        .bind(origin)
        .bind(id)
        .bind(expected_version)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(row) = row else {
            let current = label_on(&mut tx, id).await?;
            return Err(StoreError::Conflict {
                what: "label",
                id,
                expected: expected_version,
                current: Box::new(Current::Label(current)),
            });
        };
        let labels_version = bump_frame(&mut tx, row.image_id).await?;
        append_event(
            &mut tx,
            "label.update",
            origin,
            &format!("label:{id}"),
            &json!({
                "image_id": row.image_id, "version": row.version,
                "labels_version": labels_version,
                "from": { "class_id": before.class_id, "x": before.x, "y": before.y,
                          "radius": before.radius },
                "to": { "class_id": row.class_id, "x": row.x, "y": row.y,
                        "radius": row.radius },
            }),
        )
        .await?;
        self.notify(
            &mut tx,
            &Change::Frame {
                image_id: row.image_id,
                labels_version,
                origin,
            },
        )
        .await?;
        crate::store::commit(tx).await?;
        Ok(row)
    }

    /// Removes one label if it is still at `expected_version`; otherwise `Conflict`.
    pub async fn delete_label(&self, id: i64, expected_version: i64, origin: Origin) -> Result<()> {
        let mut tx = self.write().await?;
        let before = label_on(&mut tx, id).await?;
        let deleted = sqlx::query("DELETE FROM labels WHERE id = $1 AND version = $2")
            .bind(id)
            .bind(expected_version)
            .execute(&mut *tx)
            .await?
            .rows_affected();
        if deleted == 0 {
            return Err(StoreError::Conflict {
                what: "label",
                id,
                expected: expected_version,
                current: Box::new(Current::Label(before)),
            });
        }
        let labels_version = bump_frame(&mut tx, before.image_id).await?;
        append_event(
            &mut tx,
            "label.delete",
            origin,
            &format!("label:{id}"),
            &json!({
                "image_id": before.image_id, "version": before.version,
                "labels_version": labels_version, "class_id": before.class_id,
                "x": before.x, "y": before.y, "radius": before.radius,
            }),
        )
        .await?;
        self.notify(
            &mut tx,
            &Change::Frame {
                image_id: before.image_id,
                labels_version,
                origin,
            },
        )
        .await?;
        crate::store::commit(tx).await?;
        Ok(())
    }

    /// Replaces all of a frame's labels and sets its state, if the frame is still at
    /// `expected_labels_version`; otherwise `Conflict` with the frame as it is now. The
    /// labels get new ids (version 1).
    pub async fn save_frame_labels(
        &self,
        image_id: i64,
        expected_labels_version: i64,
        circles: &[NewCircle],
        state: LabelState,
        origin: Origin,
    ) -> Result<FrameLabels> {
        check_origin_for_label(origin)?;
        let mut tx = self.write().await?;
        let image = image_on(&mut tx, image_id).await?;
        if image.labels_version != expected_labels_version {
            let current = frame_on(&mut tx, image_id).await?;
            return Err(StoreError::Conflict {
                what: "image",
                id: image_id,
                expected: expected_labels_version,
                current: Box::new(Current::Frame(current)),
            });
        }
        let frame = replace_frame_on(&mut tx, &image, circles, state, origin).await?;
        append_event(
            &mut tx,
            "frame.save",
            origin,
            &format!("image:{image_id}"),
            &json!({
                "labels_version": frame.labels_version, "state": state,
                "previous_state": image.label_state, "count": frame.labels.len(),
            }),
        )
        .await?;
        self.notify(
            &mut tx,
            &Change::Frame {
                image_id,
                labels_version: frame.labels_version,
                origin,
            },
        )
        .await?;
        crate::store::commit(tx).await?;
        Ok(frame)
    }

    /// Writes a model's predictions as the frame's draft labels. `None` (nothing written)
    /// when a person's work is there: the frame is confirmed, or any of its labels came from
    /// somewhere other than a model (a draft someone has started to fix).
    pub async fn set_draft(
        &self,
        image_id: i64,
        circles: &[NewCircle],
        confidence: f64,
        model_id: Option<i64>,
        origin: Origin,
    ) -> Result<Option<FrameLabels>> {
        check_origin_for_label(origin)?;
        if !confidence.is_finite() {
            return Err(invalid("a draft's confidence must be a finite number"));
        }
        let mut tx = self.write().await?;
        let image = image_on(&mut tx, image_id).await?;
        if image.label_state == LabelState::Confirmed {
            return Ok(None);
        }
        let human: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM labels WHERE image_id = $1 AND origin <> 'model'",
        )
        .bind(image_id)
        .fetch_one(&mut *tx)
        .await?;
        if human > 0 {
            return Ok(None);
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
        let frame = replace_frame_on(&mut tx, &image, circles, LabelState::Draft, origin).await?;
        sqlx::query("UPDATE images SET confidence = $1, draft_model_id = $2 WHERE id = $3")
            .bind(confidence)
            .bind(model_id)
            .bind(image_id)
            .execute(&mut *tx)
            .await?;
        append_event(
            &mut tx,
            "frame.draft",
            origin,
            &format!("image:{image_id}"),
            &json!({
                "labels_version": frame.labels_version, "count": frame.labels.len(),
                "confidence": confidence, "model_id": model_id,
            }),
        )
        .await?;
        self.notify(
            &mut tx,
            &Change::Frame {
                image_id,
                labels_version: frame.labels_version,
                origin,
            },
        )
        .await?;
        crate::store::commit(tx).await?;
        Ok(Some(frame))
    }

    /// Every label of every frame, by image then drawing order.
    pub async fn all_labels(&self) -> Result<Vec<LabelRow>> {
        Ok(sqlx::query_as("SELECT * FROM labels ORDER BY image_id, id")
            .fetch_all(&self.pool)
            .await?)
    }

    /// The labels of the frames in one state (training wants `Confirmed`: a model's
    /// unreviewed drafts would teach it its own mistakes).
    pub async fn labels_in_state(&self, state: LabelState) -> Result<Vec<LabelRow>> {
        Ok(sqlx::query_as(
            "SELECT l.* FROM labels l JOIN images i ON i.id = l.image_id
             WHERE i.label_state = $1
             ORDER BY l.image_id, l.id",
        )
        .bind(state)
        .fetch_all(&self.pool)
        .await?)
    }
}
