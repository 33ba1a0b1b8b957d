//! The live camera: its newest result (held, so that a later call can name it), that
//! frame as a PNG, keeping it, and which prototypes the camera looks for.

use std::sync::Arc;

use axum::extract::{Path, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::{json, Value};

use super::ApiResult;
use crate::engine::Segmentation;
use crate::store::Origin;
use crate::web::error::{parse_id, ApiJson};
use crate::web::live::HeldResult;
use crate::web::{ApiError, AppState};

pub(super) fn routes() -> Router<AppState> {
    Router::new()
        .route("/api/live", get(live))
        .route("/api/live/{seq}/frame.png", get(live_png))
        .route("/api/live/keep", post(live_keep))
        .route("/api/live/select", post(live_select))
}

pub(super) fn held(s: &AppState, seq: u64) -> ApiResult<Arc<HeldResult>> {
    s.live.get(seq).ok_or_else(|| {
        ApiError::new(
            StatusCode::GONE,
            format!("live frame {seq} is no longer held; use a newer one"),
        )
    })
}

fn live_json(h: &HeldResult, describe: &str, selection: &[i64]) -> Value {
    let r = &h.result;
    let (seg, err) = match &r.result {
        Ok(seg) => (serde_json::to_value(seg).unwrap_or(Value::Null), None),
        Err(e) => (Value::Null, Some(e.clone())),
    };
    json!({
        "seq": r.seq,
        "frame_id": r.frame_id,
        "width": r.frame.width(),
        "height": r.frame.height(),
        "segmentation": seg,
        "error": err,
        "camera": describe,
        "selection": selection,
        "frame_url": format!("/api/live/{}/frame.png", r.seq),
    })
}

async fn live(State(s): State<AppState>) -> ApiResult<Json<Value>> {
    let cam = s
        .engine
        .camera()
        .ok_or_else(|| ApiError::not_found("no camera is running (needle serve --camera ...)"))?;
    let latest = cam
        .latest()
        .ok_or_else(|| ApiError::not_found("the camera has not delivered a frame yet"))?;
    let h = s.live.hold(latest);
    let mut v = live_json(&h, cam.describe(), &cam.selection());
    // The camera's health: the page says "camera lost: …" over the last frame it has.
    let st = cam.status();
    v["camera_line"] = json!(st.line());
    v["camera_status"] = json!(st);
    Ok(Json(v))
}

async fn live_png(State(s): State<AppState>, Path(seq): Path<String>) -> ApiResult<Response> {
    let seq = parse_id("live frame", &seq)? as u64;
    let h = held(&s, seq)?;
    let png = match h.png.get() {
        Some(p) => p.clone(),
        None => {
            let _permit = s
                .decodes
                .clone()
                .acquire_owned()
                .await
                .map_err(ApiError::internal)?;
            let frame = h.result.frame.clone();
            let bytes = tokio::task::spawn_blocking(move || {
                use image::codecs::png::PngEncoder;
                use image::{ExtendedColorType, ImageEncoder};
                let mut out = Vec::new();
                PngEncoder::new(&mut out)
                    .write_image(
                        frame.rgb.as_raw(),
                        frame.width(),
                        frame.height(),
                        ExtendedColorType::Rgb8,
                    )
                    .map(|_| out)
            })
            .await
            .map_err(ApiError::internal)?
            .map_err(ApiError::internal)?;
            h.png.get_or_init(|| Arc::new(bytes)).clone()
        }
    };
    Ok((
        [
            (header::CONTENT_TYPE, "image/png"),
            (header::CACHE_CONTROL, "private, max-age=60"),
        ],
        png.as_ref().clone(),
    )
        .into_response())
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Keep {
    seq: u64,
}

async fn live_keep(State(s): State<AppState>, ApiJson(body): ApiJson<Keep>) -> ApiResult<Response> {
    let h = held(&s, body.seq)?;
    let r = &h.result;
    let seg = match &r.result {
        Ok(seg) => seg.clone(),
        // No answer for this frame (no model, no prototype): keep it without a draft.
        Err(_) => Segmentation {
            model_id: None,
            model_sha256: String::new(),
            generation: 0,
            width: r.frame.width(),
            height: r.frame.height(),
            detections: Vec::new(),
            elapsed_ms: 0.0,
            robot_frame: None,
        },
    };
    let id = s
        .engine
        .keep_frame(r.frame.clone(), &seg, Origin::Web)
        .await?;
    Ok((StatusCode::CREATED, Json(json!({ "image_id": id }))).into_response())
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Select {
    class_ids: Vec<i64>,
}

async fn live_select(
    State(s): State<AppState>,
    ApiJson(body): ApiJson<Select>,
) -> ApiResult<Json<Value>> {
    let cam = s
        .engine
        .camera()
        .ok_or_else(|| ApiError::not_found("no camera is running"))?;
    let known: Vec<i64> = s.engine.prototypes().iter().map(|p| p.class_id).collect();
    if let Some(bad) = body.class_ids.iter().find(|c| !known.contains(c)) {
        return Err(ApiError::unprocessable(format!(
            "class {bad} has no prototype: capture one first"
        )));
    }
    cam.select(body.class_ids.clone());
    Ok(Json(json!({ "selection": body.class_ids })))
}
