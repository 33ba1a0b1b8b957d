//! The JSON API (documented in `API.md`): frames and their labels, classes, prototypes,
//! one-shot segmentation, the live camera, training with its events as server-sent events,
//! and the model versions. Every state change is an [`crate::engine::Engine`] call with
//! origin `web`; reads are store reads.
//!
//! One module per resource, each owning its routes: `frames`, `labels`, `prototypes`,
//! `live`, `training`, `models`, and `status` (with the classes, the event stream and
//! segmentation); `upload` reads the multipart bodies of the two routes that take an image.
//! Errors become responses in one place, `super::error`.

mod frames;
mod labels;
mod live;
mod models;
mod prototypes;
mod status;
mod training;
mod upload;

use axum::Router;

use super::{ApiError, AppState};

pub use frames::FrameQuery;
pub use status::{class_list, ClassJson};

type ApiResult<T> = Result<T, ApiError>;

/// Routes whose bodies are small JSON.
pub fn routes() -> Router<AppState> {
    Router::new()
        .merge(status::routes())
        .merge(frames::routes())
        .merge(labels::routes())
        .merge(prototypes::routes())
        .merge(live::routes())
        .merge(training::routes())
        .merge(models::routes())
}

/// Routes that take uploads (the larger body limit).
pub fn upload_routes() -> Router<AppState> {
    Router::new()
        .merge(prototypes::upload_routes())
        .merge(status::upload_routes())
}

/// The class colour as CSS, the same palette as the pictures and the terminal app (store
/// ids count from 1, palette indices from 0).
pub fn class_css_color(class_id: i64) -> String {
    let [r, g, b] = crate::data::draw::store_class_color(class_id);
    format!("#{r:02x}{g:02x}{b:02x}")
}
