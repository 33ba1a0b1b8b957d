//! Training: the runs, starting (or resuming) one, and cancelling the one that runs.

use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::{json, Value};

use super::ApiResult;
use crate::store::Origin;
use crate::train::TrainSettings;
use crate::web::error::ApiJson;
use crate::web::{ApiError, AppState};

pub(super) fn routes() -> Router<AppState> {
    Router::new()
        .route("/api/training", get(training).post(start_training))
        .route("/api/training/cancel", post(cancel_training))
}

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
