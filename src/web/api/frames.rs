//! The kept frames: the list (filtered and ordered), one frame with its labels, and its
//! stored image.

use axum::extract::{Path, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use super::ApiResult;
use crate::data::image_io;
use crate::store::{ImageFilter, ImageOrder, ImageRow, LabelState};
use crate::web::error::{parse_id, ApiQuery};
use crate::web::{ApiError, AppState};

pub(super) fn routes() -> Router<AppState> {
    Router::new()
        .route("/api/frames", get(frames))
        .route("/api/frames/{id}", get(frame))
        .route("/api/frames/{id}/image", get(frame_image))
}

/// The frame list's filter, as the query string spells it.
#[derive(Debug, Default, Clone, Deserialize, Serialize)]
pub struct FrameQuery {
    /// none, draft or confirmed (empty: any).
    #[serde(default)]
    pub state: Option<String>,
    #[serde(default)]
    pub class_id: Option<String>,
    /// id (oldest first), id_desc (newest first), confidence (least sure first).
    #[serde(default)]
    pub order: Option<String>,
    #[serde(default)]
    pub limit: Option<u32>,
    #[serde(default)]
    pub offset: Option<u32>,
}

impl FrameQuery {
    pub fn filter(&self) -> ApiResult<ImageFilter> {
        let label_state = match self.state.as_deref().map(str::trim) {
            None | Some("") | Some("any") => None,
            Some(s) => Some(s.parse::<LabelState>().map_err(|_| {
                ApiError::bad_request(format!(
                    "unknown state '{}': use none, draft or confirmed",
                    s.chars().take(40).collect::<String>()
                ))
            })?),
        };
        let class_id = match self.class_id.as_deref().map(str::trim) {
            None | Some("") => None,
            Some(c) => Some(parse_id("class", c)?),
        };
        let order = match self.order.as_deref().map(str::trim) {
            None | Some("") | Some("id") => ImageOrder::Id,
            Some("id_desc") => ImageOrder::IdDesc,
            Some("confidence") | Some("confidence_asc") => ImageOrder::ConfidenceAsc,
            Some(o) => {
                return Err(ApiError::bad_request(format!(
                    "unknown order '{}': use id, id_desc or confidence",
                    o.chars().take(40).collect::<String>()
                )))
            }
        };
        Ok(ImageFilter {
            label_state,
            class_id,
            order,
            limit: Some(self.limit.unwrap_or(200).min(1000)),
            offset: self.offset.unwrap_or(0),
        })
    }
}

async fn frames(
    State(s): State<AppState>,
    ApiQuery(q): ApiQuery<FrameQuery>,
) -> ApiResult<Json<Vec<ImageRow>>> {
    Ok(Json(s.engine.store().list_images(&q.filter()?).await?))
}

async fn frame(State(s): State<AppState>, Path(id): Path<String>) -> ApiResult<Json<Value>> {
    let id = parse_id("frame", &id)?;
    let image = s.engine.store().image(id).await?;
    let labels = s.engine.store().frame_labels(id).await?;
    Ok(Json(json!({ "image": image, "labels": labels })))
}

/// The stored colour image, with the type its bytes really have.
async fn frame_image(State(s): State<AppState>, Path(id): Path<String>) -> ApiResult<Response> {
    let id = parse_id("frame", &id)?;
    let row = s.engine.store().image(id).await?;
    let path = s
        .engine
        .workspace()
        .fetch(s.engine.store(), &row.file)
        .await?;
    let bytes = tokio::fs::read(&path)
        .await
        .map_err(|e| ApiError::internal(format!("{}: {e}", path.display())))?;
    let ty = match image_io::sniff(&bytes) {
        Ok(image::ImageFormat::Png) => "image/png",
        Ok(image::ImageFormat::Jpeg) => "image/jpeg",
        _ => {
            return Err(ApiError::internal(format!(
                "image {id} is not a PNG or JPEG"
            )))
        }
    };
    Ok((
        [
            (header::CONTENT_TYPE, ty),
            (header::CACHE_CONTROL, "private, max-age=3600"),
        ],
        bytes,
    )
        .into_response())
}
