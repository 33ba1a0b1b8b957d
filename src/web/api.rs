//! The JSON API (documented in `API.md`): frames and their labels, classes, prototypes,
//! one-shot segmentation, the live camera, training with its events as server-sent events,
//! and the model versions. Every state change is an [`crate::engine::Engine`] call with
//! origin `web`; reads are store reads.

use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use axum::body::Bytes;
use axum::extract::{FromRequest, Multipart, Path, Request, State};
use axum::http::{header, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use futures_util::Stream;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use tokio::sync::{broadcast, watch};

use super::error::{parse_id, ApiJson, ApiQuery};
use super::live::HeldResult;
use super::{ApiError, AppState};
use crate::data::image_io::{self, DecodeLimits};
use crate::data::Frame;
use crate::engine::{CropBox, EngineEvent, PrototypeImage, Segmentation};
use crate::store::{ImageFilter, ImageOrder, ImageRow, LabelState, NewCircle, Origin};
use crate::train::TrainSettings;

type ApiResult<T> = Result<T, ApiError>;

/// Routes whose bodies are small JSON.
pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/api/status", get(status))
        .route("/api/classes", get(classes))
        .route("/api/frames", get(frames))
        .route("/api/frames/{id}", get(frame))
        .route("/api/frames/{id}/image", get(frame_image))
        .route("/api/frames/{id}/labels", get(labels).put(save_labels))
        .route("/api/prototypes", get(prototypes))
        .route("/api/prototypes/from-camera", post(prototype_from_camera))
        .route("/api/live", get(live))
        .route("/api/live/{seq}/frame.png", get(live_png))
        .route("/api/live/keep", post(live_keep))
        .route("/api/live/select", post(live_select))
        .route("/api/training", get(training).post(start_training))
        .route("/api/training/cancel", post(cancel_training))
        .route("/api/events", get(events))
        .route("/api/models", get(models))
        .route("/api/models/{id}/promote", post(promote))
        .route("/api/models/{id}/rollback", post(rollback))
        .route("/api/models/{id}/report/{n}", get(report_file))
}

/// Routes that take uploads (the larger body limit).
pub fn upload_routes() -> Router<AppState> {
    Router::new()
        .route("/api/prototypes", post(upload_prototype))
        .route("/api/segment", post(segment))
}

/// The class colour as CSS, the same palette as the pictures and the terminal app (store
/// ids count from 1, palette indices from 0).
pub fn class_css_color(class_id: i64) -> String {
    let [r, g, b] = crate::data::draw::store_class_color(class_id);
    format!("#{r:02x}{g:02x}{b:02x}")
}

// ---- status, classes ---------------------------------------------------------------

async fn status(State(s): State<AppState>) -> ApiResult<Json<Value>> {
    let active = s.engine.active();
    Ok(Json(json!({
        "model_id": active.as_ref().and_then(|m| m.id),
        "model": active.as_ref().map(|m| json!({
            "id": m.id, "sha256": m.sha256, "generation": m.generation,
            "preset": m.model.config().preset.name,
        })),
        "training_run": s.engine.training_run(),
        "camera": s.engine.camera().map(|c| c.describe().to_string()),
        "camera_status": s.engine.camera().map(|c| c.status()),
        "images": s.engine.store().count_images().await?,
        "uptime_s": s.engine.uptime_s(),
    })))
}

#[derive(Serialize)]
pub struct ClassJson {
    pub id: i64,
    pub name: String,
    pub color: String,
    pub prototype_image_id: Option<i64>,
}

pub async fn class_list(s: &AppState) -> ApiResult<Vec<ClassJson>> {
    Ok(s.engine
        .store()
        .classes()
        .await?
        .into_iter()
        .map(|c| ClassJson {
            color: class_css_color(c.id),
            id: c.id,
            name: c.name,
            prototype_image_id: c.prototype_image_id,
        })
        .collect())
}

async fn classes(State(s): State<AppState>) -> ApiResult<Json<Vec<ClassJson>>> {
    Ok(Json(class_list(&s).await?))
}

// ---- frames and labels -------------------------------------------------------------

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

// ---- prototypes ------------------------------------------------------------------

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

/// The fields of a multipart upload: text fields and the one image.
struct Upload {
    fields: Vec<(String, String)>,
    image: Option<Bytes>,
}

impl Upload {
    fn text(&self, name: &str) -> Option<&str> {
        self.fields
            .iter()
            .find(|(k, _)| k == name)
            .map(|(_, v)| v.as_str())
    }

    fn all(&self, name: &str) -> Vec<&str> {
        self.fields
            .iter()
            .filter(|(k, _)| k == name)
            .map(|(_, v)| v.as_str())
            .collect()
    }
}

fn multipart_error(e: axum::extract::multipart::MultipartError) -> ApiError {
    let status = e.status();
    if status == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::new(status, "the upload is larger than the server accepts")
    } else {
        ApiError::new(
            status,
            format!("the upload is not valid multipart data: {}", e.body_text()),
        )
    }
}

/// The whole upload, within the server's body timeout (a 408 when it dawdles).
async fn read_upload(s: &AppState, mp: Multipart) -> ApiResult<Upload> {
    tokio::time::timeout(s.body_timeout, read_fields(mp))
        .await
        .map_err(|_| super::error::body_timeout())?
}

async fn read_fields(mut mp: Multipart) -> ApiResult<Upload> {
    let mut up = Upload {
        fields: Vec::new(),
        image: None,
    };
    let mut n = 0;
    while let Some(field) = mp.next_field().await.map_err(multipart_error)? {
        n += 1;
        if n > 32 {
            return Err(ApiError::bad_request("too many fields in the upload"));
        }
        let name = field.name().unwrap_or_default().to_string();
        if name == "image" {
            if up.image.is_some() {
                return Err(ApiError::bad_request("send one image per request"));
            }
            up.image = Some(field.bytes().await.map_err(multipart_error)?);
        } else {
            let text = field.text().await.map_err(multipart_error)?;
            if text.len() > 4096 {
                return Err(ApiError::bad_request(format!(
                    "the field '{}' is too long",
                    name.chars().take(40).collect::<String>()
                )));
            }
            up.fields.push((name, text));
        }
    }
    Ok(up)
}

/// A decode slot: held from before an image is decoded until the answer computed from it
/// is done, so at most `max_decodes` decoded images (and their inference) are in memory.
async fn decode_slot(s: &AppState) -> ApiResult<tokio::sync::OwnedSemaphorePermit> {
    s.decodes
        .clone()
        .acquire_owned()
        .await
        .map_err(ApiError::internal)
}

/// Room for an upload's body in memory: its size in MiB (the largest upload's when it does
/// not say) from the server's upload budget, held until the request is done.
async fn upload_room(
    s: &AppState,
    headers: &axum::http::HeaderMap,
) -> ApiResult<tokio::sync::OwnedSemaphorePermit> {
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    let mib = declared
        .map(|n| n.div_ceil(1 << 20))
        .unwrap_or(u64::MAX)
        .clamp(1, s.upload_budget_mib as u64) as u32;
    s.uploads
        .clone()
        .acquire_many_owned(mib)
        .await
        .map_err(ApiError::internal)
}

/// Decodes an uploaded image off the executor, reduced while it decodes (at most
/// `image_io::REDUCE_SIDE` per side); returns the frame and the full image's size. The
/// caller holds a decode slot.
async fn decode_upload(bytes: Bytes) -> ApiResult<(Frame, (u32, u32))> {
    let (rgb, full) = tokio::task::spawn_blocking(move || {
        image_io::decode_rgb_within(&bytes, &DecodeLimits::default(), image_io::REDUCE_SIDE)
    })
    .await
    .map_err(ApiError::internal)??;
    Ok((Frame { rgb, depth: None }, full))
}

/// Checks an uploaded image's header (type and size) without decoding its pixels.
fn check_upload_header(bytes: &[u8]) -> ApiResult<()> {
    let l = DecodeLimits::default();
    let (w, h) = image_io::dimensions(bytes)?;
    if w == 0 || h == 0 || w > l.max_side || h > l.max_side || (w as u64 * h as u64) > l.max_pixels
    {
        return Err(ApiError::unprocessable(format!(
            "the image is {w}x{h}, larger than the limit of {} px per side and {} MP",
            l.max_side,
            l.max_pixels / 1_000_000
        )));
    }
    Ok(())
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

fn held(s: &AppState, seq: u64) -> ApiResult<Arc<HeldResult>> {
    s.live.get(seq).ok_or_else(|| {
        ApiError::new(
            StatusCode::GONE,
            format!("live frame {seq} is no longer held; use a newer one"),
        )
    })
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

/// One-shot segmentation of a stored frame (JSON `{class_id, image_id}`) or of an uploaded
/// image (multipart: `class_id` and `image`).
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
    let (frame, full, class_ids, image_id, slot) = if ty.starts_with("multipart/form-data") {
        let mp = Multipart::from_request(req, &s)
            .await
            .map_err(|e| ApiError::new(e.status(), e.body_text()))?;
        let up = read_upload(&s, mp).await?;
        let mut ids = Vec::new();
        for raw in up.all("class_id") {
            ids.push(parse_id("class", raw.trim())?);
        }
        let ids = classes_from(None, ids)?;
        let bytes = up
            .image
            .ok_or_else(|| ApiError::bad_request("attach the image (field image)"))?;
        // Cheap refusals first: no model or no prototype costs no decode.
        s.engine.can_segment(&ids)?;
        check_upload_header(&bytes)?;
        let slot = decode_slot(&s).await?;
        let (frame, full) = decode_upload(bytes).await?;
        (frame, full, ids, None, slot)
    } else {
        let ApiJson(body) = ApiJson::<SegmentJson>::from_request(req, &s).await?;
        let ids = classes_from(body.class_id, body.class_ids)?;
        let image_id = match (body.image_id, body.live) {
            (Some(id), false) => id,
            (None, true) => {
                let live = s.engine.segment_live(ids).await?;
                return Ok(Json(live).into_response());
            }
            _ => {
                return Err(ApiError::bad_request(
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
        (frame, full, ids, Some(image_id), slot)
    };
    // The body's bytes are gone; the decoded frame stays until the answer is done.
    drop(room);
    let seg = s
        .engine
        .segment_reduced_async(Arc::new(frame), full, class_ids)
        .await?;
    drop(slot);
    let mut v = serde_json::to_value(&seg).map_err(ApiError::internal)?;
    v["image_id"] = json!(image_id);
    Ok(Json(v).into_response())
}

// ---- live camera -----------------------------------------------------------------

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

// ---- training --------------------------------------------------------------------

async fn training(State(s): State<AppState>) -> ApiResult<Json<Value>> {
    let mut runs = s.engine.store().runs().await?;
    runs.truncate(20);
    Ok(Json(json!({
        "running": s.engine.training_run(),
        "runs": runs,
    })))
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct StartTraining {
    iterations: Option<u64>,
    preset: Option<String>,
    /// Continue the newest interrupted or cancelled run instead of starting a new one.
    #[serde(default)]
    resume: bool,
}

async fn start_training(
    State(s): State<AppState>,
    ApiJson(body): ApiJson<StartTraining>,
) -> ApiResult<Response> {
    if let Some(n) = body.iterations {
        if n == 0 || n > 1_000_000 {
            return Err(ApiError::unprocessable(
                "iterations must be between 1 and 1000000",
            ));
        }
    }
    let run = if body.resume {
        s.engine
            .resume_training(None, body.iterations, Origin::Web)
            .await?
    } else {
        let mut opts = TrainSettings::default();
        if let Some(n) = body.iterations {
            opts.iterations = n;
            opts.checkpoint_every = opts.checkpoint_every.min(n.max(1));
        }
        opts.preset = body.preset.filter(|p| !p.trim().is_empty());
        s.engine.start_training(opts, Origin::Web).await?
    };
    Ok((StatusCode::ACCEPTED, Json(run)).into_response())
}

async fn cancel_training(State(s): State<AppState>) -> ApiResult<Json<Value>> {
    let run_id = s.engine.cancel_training(Origin::Web).await?;
    Ok(Json(json!({ "cancelling": run_id })))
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

// ---- models ----------------------------------------------------------------------

async fn models(State(s): State<AppState>) -> ApiResult<Json<Value>> {
    let rows = s.engine.store().models().await?;
    let active = s.engine.active();
    Ok(Json(json!({
        "active_model_id": active.as_ref().and_then(|m| m.id),
        "bundled_active": active.as_ref().is_some_and(|m| m.id.is_none()),
        "models": rows.iter().map(|r| {
            let mut v = serde_json::to_value(r).unwrap_or(Value::Null);
            v["report_pictures"] = json!(report_files(&r.metrics).len());
            v
        }).collect::<Vec<_>>(),
    })))
}

/// The pictures a model row names: `metrics.report_files`, paths relative to the home.
fn report_files(metrics: &Value) -> Vec<String> {
    metrics["report_files"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|v| v.as_str())
                .filter(|p| p.ends_with(".png"))
                .map(str::to_string)
                .collect()
        })
        .unwrap_or_default()
}

async fn promote(State(s): State<AppState>, Path(id): Path<String>) -> ApiResult<Json<Value>> {
    let id = parse_id("model", &id)?;
    let row = s
        .engine
        .promote(id, Origin::Web, "promoted from the web page")
        .await?;
    Ok(Json(json!({ "model": row })))
}

async fn rollback(State(s): State<AppState>, Path(id): Path<String>) -> ApiResult<Json<Value>> {
    let id = parse_id("model", &id)?;
    let row = s.engine.rollback(id, Origin::Web).await?;
    Ok(Json(json!({ "model": row })))
}

async fn report_file(
    State(s): State<AppState>,
    Path((id, n)): Path<(String, String)>,
) -> ApiResult<Response> {
    let id = parse_id("model", &id)?;
    let n: usize = n
        .parse()
        .map_err(|_| ApiError::bad_request("a picture number is a whole number"))?;
    let row = s.engine.store().model(id).await?;
    let files = report_files(&row.metrics);
    let rel = files
        .get(n)
        .ok_or_else(|| ApiError::not_found(format!("model {id} has no picture {n}")))?;
    // The stored path must stay inside the home (no root, no `..`); a plant's other
    // stations fetch it from the shared store.
    let path = s.engine.workspace().path(rel)?;
    if !path.exists() {
        let _ = s.engine.workspace().fetch(s.engine.store(), rel).await;
    }
    let bytes = tokio::fs::read(&path)
        .await
        .map_err(|_| ApiError::not_found(format!("model {id}'s picture {n} is missing")))?;
    if !matches!(image_io::sniff(&bytes), Ok(image::ImageFormat::Png)) {
        return Err(ApiError::not_found(format!(
            "model {id}'s picture {n} is not a PNG"
        )));
    }
    Ok(([(header::CONTENT_TYPE, "image/png")], bytes).into_response())
}
