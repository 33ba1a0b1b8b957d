//! The store's rows and the inputs of its writes: plain data (serde, `sqlx::FromRow`), the
//! same whichever database holds them. No SQL and no IO here: the statements are in the
//! backend-shared files beside this one (`classes.rs`, `images.rs`, ...).

use serde::{Deserialize, Serialize};

use super::{ImageSource, LabelState, ModelState, Origin, RunStatus};

// ---- classes ---------------------------------------------------------------------

/// A part needle knows by name (case-insensitive), with an optional prototype image (the
/// needle shown to the camera).
#[derive(Debug, Clone, Serialize, Deserialize, sqlx::FromRow)]
pub struct ClassRow {
    pub id: i64,
    pub name: String,
    pub prototype_image_id: Option<i64>,
    pub created_at: i64,
    /// The operator's confidence threshold for this class (None: the engine's default).
    #[serde(default)]
    pub threshold: Option<f64>,
}

// ---- events ----------------------------------------------------------------------

#[derive(Debug, Clone, Serialize, Deserialize, sqlx::FromRow)]
pub struct EventRow {
    pub id: i64,
    /// Unix milliseconds.
    pub at: i64,
    /// Dotted and lowercase: `label.update`, `model.promote`, `train.finish`, `import`, ...
    pub kind: String,
    pub origin: Origin,
    /// What it is about, as `table:id`: `label:12`, `image:3`, `model:2`, `run:1`.
    pub subject: String,
    #[sqlx(json)]
    pub detail: serde_json::Value,
}

// ---- images ----------------------------------------------------------------------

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

/// The order of [`super::Store::list_images`].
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

/// Which images [`super::Store::list_images`] returns. The default is all of them, oldest
/// first.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ImageFilter {
    pub label_state: Option<LabelState>,
    /// Only frames with at least one label of this class.
    pub class_id: Option<i64>,
    pub order: ImageOrder,
    pub limit: Option<u32>,
    pub offset: u32,
}

// ---- labels ----------------------------------------------------------------------

#[derive(Debug, Clone, Serialize, Deserialize, sqlx::FromRow)]
pub struct LabelRow {
    pub id: i64,
    pub image_id: i64,
    pub class_id: i64,
    /// Pickup point in the pixel coordinates of the stored image.
    pub x: f64,
    pub y: f64,
    pub radius: f64,
    /// 1 when created, bumped on every update.
    pub version: i64,
    pub updated_at: i64,
    pub origin: Origin,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct NewLabel {
    pub image_id: i64,
    pub class_id: i64,
    pub x: f64,
    pub y: f64,
    pub radius: f64,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct LabelEdit {
    pub class_id: i64,
    pub x: f64,
    pub y: f64,
    pub radius: f64,
}

/// One circle of a whole-frame save.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct NewCircle {
    pub class_id: i64,
    pub x: f64,
    pub y: f64,
    pub radius: f64,
}

/// A frame's labels at one `labels_version`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FrameLabels {
    pub image_id: i64,
    pub labels_version: i64,
    pub label_state: LabelState,
    /// In the order they were drawn (later circles overwrite earlier ones in the target).
    pub labels: Vec<LabelRow>,
}

// ---- models ----------------------------------------------------------------------

#[derive(Debug, Clone, Serialize, Deserialize, sqlx::FromRow)]
pub struct ModelRow {
    pub id: i64,
    /// The weights file, relative to the home folder.
    pub file: String,
    pub sha256: String,
    #[sqlx(json)]
    pub preset: serde_json::Value,
    #[sqlx(json)]
    pub classes: serde_json::Value,
    #[sqlx(json)]
    pub metrics: serde_json::Value,
    pub created_at: i64,
    pub state: ModelState,
    /// Why it was promoted or rejected, as the caller put it.
    pub reason: Option<String>,
    pub training_run_id: Option<i64>,
}

/// A model to register. The JSON fields are JSON texts (checked to parse).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct NewModel {
    pub file: String,
    pub sha256: String,
    pub preset_json: String,
    pub classes_json: String,
    pub metrics_json: String,
    pub training_run_id: Option<i64>,
    /// The lease epoch its trainer holds: with it, the model is refused
    /// ([`super::StoreError::Fenced`]) once another trainer has claimed the run.
    pub run_epoch: Option<i64>,
}

// ---- training runs -----------------------------------------------------------------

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
    // The columns below exist in a shared (PostgreSQL) store only; a home's SQLite file
    // reads them as their defaults.
    /// Queued for a plant's worker (`needle worker`) rather than trained where it started.
    #[sqlx(default)]
    #[serde(default)]
    pub for_worker: bool,
    /// The store session (process) that trains it while it is running.
    #[sqlx(default)]
    #[serde(default)]
    pub lease_owner: Option<String>,
    /// When the lease runs out unless renewed (unix ms, the database server's clock): a
    /// running run past it belongs to a dead process.
    #[sqlx(default)]
    #[serde(default)]
    pub lease_expires_at: Option<i64>,
    /// Someone asked the run's trainer, in another process, to stop it.
    #[sqlx(default)]
    #[serde(default)]
    pub cancel_requested: bool,
    /// Bumped by every claim, start and resume: the trainer's writes name the epoch they
    /// hold ([`RunRow::fence`]) and are refused once it has moved on.
    #[sqlx(default)]
    #[serde(default)]
    pub lease_epoch: i64,
}

impl RunRow {
    /// What this trainer's writes for the run carry: the run and the epoch it holds.
    pub fn fence(&self) -> Fence {
        Fence {
            run: self.id,
            epoch: self.lease_epoch,
        }
    }
}

/// A training run and the lease epoch its trainer holds (see [`RunRow::fence`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Fence {
    pub run: i64,
    pub epoch: i64,
}

// ---- files (shared stores) -------------------------------------------------------------

/// A file a shared store keeps for every home: its path relative to a home, and what its
/// bytes must hash to.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, sqlx::FromRow)]
pub struct FileRow {
    pub path: String,
    pub sha256: String,
    pub size: i64,
    pub created_at: i64,
}

/// One label of an imported image, its class by name (created if missing).
#[derive(Debug, Clone)]
pub struct ImportCircle {
    pub class: String,
    pub x: f64,
    pub y: f64,
    pub radius: f64,
}

/// What [`super::Store::import_image`] did.
#[derive(Debug, Clone, Serialize)]
pub struct ImportedImage {
    pub row: ImageRow,
    /// A new image row (false: the same content was already stored).
    pub created: bool,
    /// Labels written (0 when the image had labels of its own, or the item none).
    pub labels: usize,
}
