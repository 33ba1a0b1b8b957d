//! A frame's labels: read them, and save an edit against the version it started from.

use axum::extract::{Path, State};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use serde::Deserialize;

use super::ApiResult;
use crate::store::{LabelState, NewCircle, Origin};
use crate::web::error::{parse_id, ApiJson};
use crate::web::{ApiError, AppState};

pub(super) fn routes() -> Router<AppState> {
    Router::new().route("/api/frames/{id}/labels", get(labels).put(save_labels))
}

async fn labels(State(s): State<AppState>, Path(id): Path<String>) -> ApiResult<Response> {
    let id = parse_id("frame", &id)?;
    Ok(Json(s.engine.store().frame_labels(id).await?).into_response())
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SaveLabels {
    /// The `labels_version` the edit started from.
    version: i64,
    #[serde(default = "confirmed")]
    state: LabelState,
    labels: Vec<NewCircle>,
}

fn confirmed() -> LabelState {
    LabelState::Confirmed
}

const MAX_LABELS: usize = 2000;

async fn save_labels(
    State(s): State<AppState>,
    Path(id): Path<String>,
    ApiJson(body): ApiJson<SaveLabels>,
) -> ApiResult<Response> {
    let id = parse_id("frame", &id)?;
    if body.labels.len() > MAX_LABELS {
        return Err(ApiError::unprocessable(format!(
            "at most {MAX_LABELS} labels per frame"
        )));
    }
    let f = s
        .engine
        .save_frame_labels(id, body.version, &body.labels, body.state, Origin::Web)
        .await?;
    Ok(Json(f).into_response())
}
