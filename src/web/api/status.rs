//! The station's status, its classes, the engine's events as server-sent events, and
//! one-shot segmentation of a stored frame or an uploaded image.

use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::{FromRequest, Multipart, Request, State};
use axum::http::header;
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post, put};
use axum::{Json, Router};
use futures_util::Stream;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use tokio::sync::{broadcast, watch};

use super::upload::{check_upload_header, decode_slot, decode_upload, read_upload, upload_room};
use super::{class_css_color, ApiResult};
use crate::engine::EngineEvent;
use crate::web::error::{parse_id, ApiJson};
use crate::web::{ApiError, AppState};

pub(super) fn routes() -> Router<AppState> {
    Router::new()
        .route("/api/status", get(status))
        .route("/api/classes", get(classes))
        .route("/api/classes/{id}/threshold", put(set_threshold))
        .route("/api/events", get(events))
}

/// `/api/segment` takes an upload (the larger body limit).
pub(super) fn upload_routes() -> Router<AppState> {
    Router::new().route("/api/segment", post(segment))
}

async fn status(State(s): State<AppState>) -> ApiResult<Json<Value>> {
    let active = s.engine.active();
    // Answered during a store outage too (the station serves on): the count is null then.
    let images = s.engine.store().count_images().await.ok();
    let store = s.engine.store().health();
    Ok(Json(json!({
        "model_id": active.as_ref().and_then(|m| m.id),
        "model": active.as_ref().map(|m| json!({
            "id": m.id, "sha256": m.sha256, "generation": m.generation,
            "preset": m.model.config().preset.name,
        })),
        "training_run": s.engine.training_run(),
        "camera": s.engine.camera().map(|c| c.describe().to_string()),
        "camera_status": s.engine.camera().map(|c| c.status()),
        "images": images,
        "store": store,
        "store_line": store.line(),
        "uptime_s": s.engine.uptime_s(),
    })))
}

#[derive(Serialize)]
pub struct ClassJson {
    pub id: i64,
    pub name: String,
    pub color: String,
    pub prototype_image_id: Option<i64>,
    /// The operator's threshold for the class (null: the station's default).
    pub threshold: Option<f64>,
    /// The threshold its instances must pass now: its own, else the default.
    pub effective_threshold: f32,
}

impl ClassJson {
    /// The effective threshold as the slider shows it (two decimals).
    pub fn threshold_text(&self) -> String {
        format!("{:.2}", self.effective_threshold)
    }
}

pub async fn class_list(s: &AppState) -> ApiResult<Vec<ClassJson>> {
    Ok(s.engine
        .store()
        .classes()
        .await?
        .into_iter()
        .map(|c| ClassJson {
            color: class_css_color(c.id),
            effective_threshold: s.engine.threshold_of(c.id),
            id: c.id,
            name: c.name,
            prototype_image_id: c.prototype_image_id,
            threshold: c.threshold,
        })
        .collect())
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ThresholdJson {
    /// null clears it (the station's default applies again).
    threshold: Option<f32>,
}

/// `PUT /api/classes/{id}/threshold` `{"threshold": 0.6}` (or null): the class's own
/// confidence threshold, kept in the home, used from the next frame on.
async fn set_threshold(
    State(s): State<AppState>,
    axum::extract::Path(id): axum::extract::Path<String>,
    ApiJson(body): ApiJson<ThresholdJson>,
) -> ApiResult<Json<Value>> {
    let id = parse_id("class", &id)?;
    let threshold = threshold_from(body.threshold)?;
    let row = s
        .engine
        .set_threshold(id, threshold, crate::store::Origin::Web)
        .await?;
    Ok(Json(json!({
        "id": row.id, "name": row.name, "threshold": row.threshold,
        "effective_threshold": s.engine.threshold_of(row.id),
    })))
}

async fn classes(State(s): State<AppState>) -> ApiResult<Json<Vec<ClassJson>>> {
    Ok(Json(class_list(&s).await?))
}

/// The engine's events as server-sent events: each event's name is its `event` tag, its
/// data the JSON the log has. A slow client that falls behind gets a `lagged` event.
async fn events(State(s): State<AppState>) -> Sse<impl Stream<Item = Result<Event, Infallible>>> {
    let rx = s.engine.subscribe();
    let hello = json!({
        "event": "hello",
        "training_run": s.engine.training_run(),
        "model_id": s.engine.active_model_id(),
    });
    type St = (
        Option<Value>,
        broadcast::Receiver<EngineEvent>,
        watch::Receiver<bool>,
    );
    let stream = futures_util::stream::unfold(
        (Some(hello), rx, s.closing.subscribe()),
        |(first, mut rx, mut closing): St| async move {
            if let Some(h) = first {
                let ev = Event::default().event("hello").data(h.to_string());
                return Some((Ok(ev), (None, rx, closing)));
            }
            if *closing.borrow() {
                return None;
            }
            let got = tokio::select! {
                got = rx.recv() => got,
                _ = closing.changed() => return None,
            };
            let ev = match got {
                Ok(e) => {
                    let v = serde_json::to_value(&e).unwrap_or(Value::Null);
                    let name = v["event"].as_str().unwrap_or("event").to_string();
                    Event::default().event(name).data(v.to_string())
                }
                Err(broadcast::error::RecvError::Lagged(n)) => Event::default()
                    .event("lagged")
                    .data(json!({ "event": "lagged", "missed": n }).to_string()),
                Err(broadcast::error::RecvError::Closed) => return None,
            };
            Some((Ok(ev), (None, rx, closing)))
        },
    );
    Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15)))
}

// ---- segmentation ----------------------------------------------------------------

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SegmentJson {
    #[serde(default)]
    class_id: Option<i64>,
    #[serde(default)]
    class_ids: Vec<i64>,
    #[serde(default)]
    image_id: Option<i64>,
    /// The shared camera's newest frame instead of a stored one (503 while it is older
    /// than `--max-frame-age` or the camera is lost).
    #[serde(default)]
    live: bool,
    /// The request's own confidence threshold, instead of each class's.
    #[serde(default)]
    threshold: Option<f32>,
}

/// A request's threshold, checked: at least 0 and below 1.
fn threshold_from(t: Option<f32>) -> ApiResult<Option<f32>> {
    match t {
        Some(v) if !(v.is_finite() && (0.0..1.0).contains(&v)) => Err(ApiError::bad_request(
            format!("threshold must be at least 0 and below 1, not {v}"),
        )),
        t => Ok(t),
    }
}

fn classes_from(one: Option<i64>, many: Vec<i64>) -> ApiResult<Vec<i64>> {
    let mut v = many;
    if let Some(c) = one {
        v.insert(0, c);
    }
    if v.is_empty() {
        return Err(ApiError::bad_request(
            "name the part: class_id (or class_ids) of a class with a prototype",
        ));
    }
    if v.len() > 64 {
        return Err(ApiError::bad_request("at most 64 classes per request"));
    }
    Ok(v)
}

/// One-shot segmentation of a stored frame (JSON `{class_id, image_id}`), of the camera's
/// newest frame (JSON `{class_id, live: true}`) or of an uploaded image (multipart:
/// `class_id` and `image`).
async fn segment(State(s): State<AppState>, req: Request) -> ApiResult<Response> {
    let ty = req
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_ascii_lowercase();
    let room = if ty.starts_with("multipart/form-data") {
        Some(upload_room(&s, req.headers()).await?)
    } else {
        None
    };
    let (frame, full, class_ids, image_id, threshold, slot) = if ty
        .starts_with("multipart/form-data")
    {
        let mp = Multipart::from_request(req, &s)
            .await
            .map_err(|e| ApiError::new(e.status(), e.body_text()))?;
        let up = read_upload(&s, mp).await?;
        let mut ids = Vec::new();
        for raw in up.all("class_id") {
            ids.push(parse_id("class", raw.trim())?);
        }
        let ids = classes_from(None, ids)?;
        let threshold = match up.all("threshold").first() {
            Some(raw) => threshold_from(Some(raw.trim().parse::<f32>().map_err(|_| {
                ApiError::bad_request(format!("threshold {raw:?} is not a number"))
            })?))?,
            None => None,
        };
        let bytes = up
            .image
            .ok_or_else(|| ApiError::bad_request("attach the image (field image)"))?;
        // Cheap refusals first: no model or no prototype costs no decode.
        s.engine.can_segment(&ids)?;
        check_upload_header(&bytes)?;
        let slot = decode_slot(&s).await?;
        let (frame, full) = decode_upload(bytes).await?;
        (frame, full, ids, None, threshold, slot)
    } else {
        let ApiJson(body) = ApiJson::<SegmentJson>::from_request(req, &s).await?;
        let ids = classes_from(body.class_id, body.class_ids)?;
        let threshold = threshold_from(body.threshold)?;
        let image_id = match (body.image_id, body.live) {
                (Some(id), false) => id,
                (None, true) => {
                    let live = s.engine.segment_live(ids, threshold).await?;
                    return Ok(Json(live).into_response());
                }
                // As a body with a missing field is answered (422), not as a bad value.
                _ => {
                    return Err(ApiError::unprocessable(
                        "give either image_id (a stored frame) or \"live\": true (the camera's newest frame)",
                    ))
                }
            };
        s.engine.can_segment(&ids)?;
        let row = s.engine.store().image(image_id).await?;
        let slot = decode_slot(&s).await?;
        let ws = s.engine.workspace().clone();
        ws.fetch_image(s.engine.store(), &row).await?;
        let frame = tokio::task::spawn_blocking(move || ws.read_frame(&row, true))
            .await
            .map_err(ApiError::internal)??;
        let full = (frame.width(), frame.height());
        (frame, full, ids, Some(image_id), threshold, slot)
    };
    // The body's bytes are gone; the decoded frame stays until the answer is done.
    drop(room);
    let seg = s
        .engine
        .segment_reduced_async(Arc::new(frame), full, class_ids, threshold)
        .await?;
    drop(slot);
    let mut v = serde_json::to_value(&seg).map_err(ApiError::internal)?;
    v["image_id"] = json!(image_id);
    Ok(Json(v).into_response())
}
