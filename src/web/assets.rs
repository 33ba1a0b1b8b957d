//! The page's static files, embedded in the binary from `static/` at build time: a fixed
//! table of names, so no request can name any other file (no traversal, no symlinks).

use axum::extract::Path;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;

use super::{ApiError, AppState};

/// (name, content type, bytes).
const FILES: &[(&str, &str, &[u8])] = &[
    (
        "app.css",
        "text/css; charset=utf-8",
        include_bytes!("../../static/app.css"),
    ),
    (
        "common.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../static/common.js"),
    ),
    (
        "frames.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../static/frames.js"),
    ),
    (
        "editor.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../static/editor.js"),
    ),
    (
        "live.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../static/live.js"),
    ),
    (
        "prototypes.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../static/prototypes.js"),
    ),
    (
        "training.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../static/training.js"),
    ),
    (
        "models.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../static/models.js"),
    ),
];

pub fn routes() -> Router<AppState> {
    Router::new().route("/static/{name}", get(file))
}

async fn file(Path(name): Path<String>) -> Response {
    match FILES.iter().find(|(n, _, _)| *n == name) {
        Some((_, ty, bytes)) => (
            [
                (header::CONTENT_TYPE, *ty),
                (header::CACHE_CONTROL, "no-cache"),
            ],
            *bytes,
        )
            .into_response(),
        None => ApiError::not_found("no such static file").into_response(),
    }
}

/// The names served (for tests).
#[cfg(test)]
pub fn names() -> Vec<&'static str> {
    FILES.iter().map(|f| f.0).collect()
}
