//! Errors to HTTP: every error is JSON `{"error": "..."}` with the right status. A 4xx
//! says what was wrong in one sentence; a 5xx is logged with its cause and answered with a
//! fixed text (the cause may name files or internals). A stale label save is a 409 whose
//! body also carries the frame as it is now (`current`).

use axum::extract::rejection::{JsonRejection, QueryRejection};
use axum::extract::{FromRequest, FromRequestParts, Request};
use axum::http::request::Parts;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::de::DeserializeOwned;
use serde_json::{json, Value};

use crate::data::DataError;
use crate::engine::EngineError;
use crate::infer::InferError;
use crate::store::StoreError;
use crate::workspace::WorkspaceError;

/// An error answer.
#[derive(Debug)]
pub struct ApiError {
    pub status: StatusCode,
    pub message: String,
    /// More fields of the body (`current` on a conflict).
    pub extra: Option<(&'static str, Value)>,
}

const INTERNAL: &str = "internal error: the server could not do this (the cause is in its log)";

impl ApiError {
    pub fn new(status: StatusCode, message: impl Into<String>) -> Self {
        Self {
            status,
            message: message.into(),
            extra: None,
        }
    }

    pub fn bad_request(message: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, message)
    }

    pub fn not_found(message: impl Into<String>) -> Self {
        Self::new(StatusCode::NOT_FOUND, message)
    }

    pub fn unprocessable(message: impl Into<String>) -> Self {
        Self::new(StatusCode::UNPROCESSABLE_ENTITY, message)
    }

    pub fn forbidden(message: impl Into<String>) -> Self {
        Self::new(StatusCode::FORBIDDEN, message)
    }

    /// A 500: the cause goes to the log only.
    pub fn internal(cause: impl std::fmt::Display) -> Self {
        tracing::error!("web request failed: {cause}");
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, INTERNAL)
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        // A 503 is a state the client waits out (the camera is lost): its reason is
        // written for the client; other server errors' details are for the log only.
        let for_client = self.status == StatusCode::SERVICE_UNAVAILABLE
            || self.status == StatusCode::INSUFFICIENT_STORAGE;
        if self.status.is_server_error() && !for_client && self.message != INTERNAL {
            tracing::error!("web request failed: {}", self.message);
            return (self.status, Json(json!({ "error": INTERNAL }))).into_response();
        }
        let mut body = json!({ "error": self.message });
        if let Some((k, v)) = self.extra {
            body[k] = v;
        }
        (self.status, Json(body)).into_response()
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::NotFound { .. } => ApiError::not_found(e.to_string()),
            StoreError::Conflict { ref current, .. } => {
                let current = serde_json::to_value(current).unwrap_or(Value::Null);
                let current = match current {
                    // `Current` is tagged: hand the frame (or label) itself to the client.
                    Value::Object(mut m) => {
                        m.remove("kind");
                        Value::Object(m)
                    }
                    v => v,
                };
                ApiError {
                    status: StatusCode::CONFLICT,
                    message: e.to_string(),
                    extra: Some(("current", current)),
                }
            }
            StoreError::Invalid(m) => ApiError::unprocessable(m),
            // A client tells "not saved, send it again" from "may have been saved, reload
            // first" by `outcome`.
            StoreError::Unavailable(m) => ApiError {
                status: StatusCode::SERVICE_UNAVAILABLE,
                message: m,
                extra: Some(("outcome", json!("not_saved"))),
            },
            StoreError::OutcomeUnknown(m) => ApiError {
                status: StatusCode::SERVICE_UNAVAILABLE,
                message: m,
                extra: Some(("outcome", json!("unknown"))),
            },
            StoreError::DiskFull(m) => ApiError {
                status: StatusCode::INSUFFICIENT_STORAGE,
                message: m,
                extra: Some(("outcome", json!("not_saved"))),
            },
            StoreError::Fenced { .. } => ApiError::new(StatusCode::CONFLICT, e.to_string()),
            StoreError::Db(m) => ApiError::internal(m),
        }
    }
}

impl From<DataError> for ApiError {
    fn from(e: DataError) -> Self {
        match e {
            DataError::Invalid(m) => ApiError::unprocessable(m),
            DataError::Unsupported(m) => ApiError::new(StatusCode::UNSUPPORTED_MEDIA_TYPE, m),
            DataError::TooLarge(m) => ApiError::unprocessable(m),
            DataError::DiskFull(m) => ApiError {
                status: StatusCode::INSUFFICIENT_STORAGE,
                message: m,
                extra: Some(("outcome", json!("not_saved"))),
            },
            DataError::Io(m) => ApiError::internal(m),
        }
    }
}

impl From<WorkspaceError> for ApiError {
    fn from(e: WorkspaceError) -> Self {
        match e {
            WorkspaceError::Store(e) => e.into(),
            WorkspaceError::Data(e) => e.into(),
            WorkspaceError::Io(m) => ApiError::internal(m),
            WorkspaceError::Busy(m) => ApiError::new(StatusCode::CONFLICT, m),
        }
    }
}

impl From<EngineError> for ApiError {
    fn from(e: EngineError) -> Self {
        match e {
            EngineError::NoModel | EngineError::Busy(_) | EngineError::NoJob => {
                ApiError::new(StatusCode::CONFLICT, e.to_string())
            }
            EngineError::NoPrototype(m) | EngineError::Invalid(m) => ApiError::unprocessable(m),
            EngineError::Store(e) => e.into(),
            EngineError::Workspace(e) => e.into(),
            EngineError::Data(e) => e.into(),
            EngineError::Train(e) => ApiError::unprocessable(e.to_string()),
            EngineError::Infer(InferError::NoDepth | InferError::Crop { .. }) => {
                ApiError::unprocessable(e.to_string())
            }
            EngineError::Infer(_) => ApiError::internal(e),
            EngineError::CameraUnavailable(m) => ApiError::new(StatusCode::SERVICE_UNAVAILABLE, m),
            EngineError::Model(_) | EngineError::Io(_) | EngineError::Injected(_) => {
                ApiError::internal(e)
            }
        }
    }
}

/// `Json<T>` whose rejections are JSON errors too.
pub struct ApiJson<T>(pub T);

impl<T: DeserializeOwned> FromRequest<super::AppState> for ApiJson<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &super::AppState) -> Result<Self, ApiError> {
        match tokio::time::timeout(state.body_timeout, Json::<T>::from_request(req, state)).await {
            Ok(Ok(Json(v))) => Ok(ApiJson(v)),
            Ok(Err(e)) => Err(json_rejection(e)),
            Err(_) => Err(body_timeout()),
        }
    }
}

/// A 408: the body did not arrive in time.
pub fn body_timeout() -> ApiError {
    ApiError::new(
        StatusCode::REQUEST_TIMEOUT,
        "the request body took too long to arrive",
    )
}

/// A multipart body that could not be read: too large (413), or not multipart.
pub fn multipart_error(e: axum::extract::multipart::MultipartError) -> ApiError {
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

fn json_rejection(e: JsonRejection) -> ApiError {
    let status = e.status();
    let msg = match &e {
        JsonRejection::MissingJsonContentType(_) => {
            "send the body as JSON with Content-Type: application/json".to_string()
        }
        _ if status == StatusCode::PAYLOAD_TOO_LARGE => {
            "the request body is larger than the server accepts".to_string()
        }
        _ => format!(
            "the JSON body is not what this route takes: {}",
            e.body_text()
        ),
    };
    ApiError::new(status, msg)
}

/// `Query<T>` whose rejections are JSON errors.
pub struct ApiQuery<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequestParts<S> for ApiQuery<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        match axum::extract::Query::<T>::from_request_parts(parts, state).await {
            Ok(axum::extract::Query(v)) => Ok(ApiQuery(v)),
            Err(e) => Err(query_rejection(e)),
        }
    }
}

fn query_rejection(e: QueryRejection) -> ApiError {
    ApiError::bad_request(format!("the query string is not valid: {}", e.body_text()))
}

/// A database id from the path: digits only, so `..`, `%2e%2e`, `1;drop` or a file name
/// is a 400, never a lookup.
pub fn parse_id(what: &str, raw: &str) -> Result<i64, ApiError> {
    let ok = !raw.is_empty() && raw.len() <= 18 && raw.bytes().all(|b| b.is_ascii_digit());
    match raw.parse::<i64>() {
        Ok(v) if ok && v > 0 => Ok(v),
        _ => Err(ApiError::bad_request(format!(
            "'{}' is not a {what} id (a positive whole number)",
            raw.chars().take(40).collect::<String>()
        ))),
    }
}

/// The fallback: JSON 404 for everything.
pub async fn not_found(uri: axum::http::Uri) -> ApiError {
    ApiError::not_found(format!(
        "there is nothing at {}",
        uri.path().chars().take(200).collect::<String>()
    ))
}

pub async fn method_not_allowed() -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "this route does not take that method",
    )
}
