//! The prototypes: the list, a new one from an uploaded image, and one cut from a live
//! frame that the camera still holds.

use axum::extract::{Multipart, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::{json, Value};

use super::live::held;
use super::upload::{check_upload_header, decode_slot, read_upload, upload_room};
use super::{class_css_color, ApiResult};
use crate::engine::{CropBox, PrototypeImage};
use crate::store::Origin;
use crate::web::error::ApiJson;
use crate::web::{ApiError, AppState};

pub(super) fn routes() -> Router<AppState> {
    Router::new()
        .route("/api/prototypes", get(prototypes))
        .route("/api/prototypes/from-camera", post(prototype_from_camera))
}

/// The upload of a prototype's image (the larger body limit).
pub(super) fn upload_routes() -> Router<AppState> {
    Router::new().route("/api/prototypes", post(upload_prototype))
}

async fn prototypes(State(s): State<AppState>) -> Json<Value> {
    let list: Vec<Value> = s
        .engine
        .prototypes()
        .into_iter()
        .map(|p| {
            json!({
                "class_id": p.class_id, "class_name": p.class_name, "image_id": p.image_id,
                "color": class_css_color(p.class_id),
            })
        })
        .collect();
    Json(Value::Array(list))
}

async fn upload_prototype(
    State(s): State<AppState>,
    headers: axum::http::HeaderMap,
    mp: Multipart,
) -> ApiResult<Response> {
    let _room = upload_room(&s, &headers).await?;
    let up = read_upload(&s, mp).await?;
    let name = up
        .text("class_name")
        .map(str::trim)
        .filter(|n| !n.is_empty())
        .ok_or_else(|| ApiError::bad_request("name the class (field class_name)"))?
        .to_string();
    let bytes = up
        .image
        .ok_or_else(|| ApiError::bad_request("attach the image (field image)"))?;
    check_upload_header(&bytes)?;
    // The engine decodes (reduced, bounded) before it stores anything, so a bomb or a
    // corrupt file is refused first; the slot bounds how many decode at once.
    let _slot = decode_slot(&s).await?;
    let info = s
        .engine
        .capture_prototype(&name, PrototypeImage::Bytes(bytes.to_vec()), Origin::Web)
        .await?;
    Ok((StatusCode::CREATED, Json(info)).into_response())
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FromCamera {
    class_name: String,
    /// The live result the box was drawn on.
    seq: u64,
    crop: Option<CropBox>,
}

async fn prototype_from_camera(
    State(s): State<AppState>,
    ApiJson(body): ApiJson<FromCamera>,
) -> ApiResult<Response> {
    let h = held(&s, body.seq)?;
    let frame = (*h.result.frame).clone();
    let info = s
        .engine
        .capture_prototype(
            &body.class_name,
            PrototypeImage::Frame {
                frame,
                crop: body.crop,
            },
            Origin::Web,
        )
        .await?;
    Ok((StatusCode::CREATED, Json(info)).into_response())
}
