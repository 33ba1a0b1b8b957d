//! The model versions: the list, promoting one and rolling back to one, and the report
//! pictures a model's evaluation wrote.

use axum::extract::{Path, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde_json::{json, Value};

use super::ApiResult;
use crate::data::image_io;
use crate::store::Origin;
use crate::web::error::parse_id;
use crate::web::{ApiError, AppState};

pub(super) fn routes() -> Router<AppState> {
    Router::new()
        .route("/api/models", get(models))
        .route("/api/models/{id}/promote", post(promote))
        .route("/api/models/{id}/rollback", post(rollback))
        .route("/api/models/{id}/report/{n}", get(report_file))
}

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
