//! Multipart uploads, for the two routes that take an image (a prototype, a segmentation):
//! reading the fields within the body timeout, the memory an upload may hold, and decoding
//! its image bounded and off the executor.

use axum::body::Bytes;
use axum::extract::Multipart;
use axum::http::header;

use super::ApiResult;
use crate::data::image_io::{self, DecodeLimits};
use crate::data::Frame;
use crate::web::error::{body_timeout, multipart_error};
use crate::web::{ApiError, AppState};

/// The fields of a multipart upload: text fields and the one image.
pub(super) struct Upload {
    fields: Vec<(String, String)>,
    pub(super) image: Option<Bytes>,
}

impl Upload {
    pub(super) fn text(&self, name: &str) -> Option<&str> {
        self.fields
            .iter()
            .find(|(k, _)| k == name)
            .map(|(_, v)| v.as_str())
    }

    pub(super) fn all(&self, name: &str) -> Vec<&str> {
        self.fields
            .iter()
            .filter(|(k, _)| k == name)
            .map(|(_, v)| v.as_str())
            .collect()
    }
}

/// The whole upload, within the server's body timeout (a 408 when it dawdles).
pub(super) async fn read_upload(s: &AppState, mp: Multipart) -> ApiResult<Upload> {
    tokio::time::timeout(s.body_timeout, read_fields(mp))
        .await
        .map_err(|_| body_timeout())?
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
pub(super) async fn decode_slot(s: &AppState) -> ApiResult<tokio::sync::OwnedSemaphorePermit> {
    s.decodes
        .clone()
        .acquire_owned()
        .await
        .map_err(ApiError::internal)
}

/// Room for an upload's body in memory: its size in MiB (the largest upload's when it does
/// not say) from the server's upload budget, held until the request is done.
pub(super) async fn upload_room(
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
pub(super) async fn decode_upload(bytes: Bytes) -> ApiResult<(Frame, (u32, u32))> {
    let (rgb, full) = tokio::task::spawn_blocking(move || {
        image_io::decode_rgb_within(&bytes, &DecodeLimits::default(), image_io::REDUCE_SIDE)
    })
    .await
    .map_err(ApiError::internal)??;
    Ok((Frame { rgb, depth: None }, full))
}

/// Checks an uploaded image's header (type and size) without decoding its pixels.
pub(super) fn check_upload_header(bytes: &[u8]) -> ApiResult<()> {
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
