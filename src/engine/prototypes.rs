//! Prototypes: each class's needle image, as the engine holds it (decoded, by class id, in
//! an immutable table behind a lock-free swap that a capture replaces), reading them at
//! open, listing them, and capturing a new one (stored content-addressed, audit-logged).
//! Their prototypes for a model (needle vectors) are computed on first use and cached per
//! model ([`super::ModelHandle`]).

use std::collections::HashMap;
use std::sync::Arc;

use arc_swap::ArcSwap;
use serde::Serialize;
use serde_json::json;

use super::{encode_frame, Engine, EngineError, EngineEvent, Result};
use crate::data::image_io::{self, DecodeLimits};
use crate::data::Frame;
use crate::infer::{crop_needle, CropBox};
use crate::store::{ImageSource, NewImage, Origin};

/// A class's needle image, decoded, as the engine holds it.
pub(super) struct Prototype {
    pub class_id: i64,
    pub class_name: String,
    pub image_id: i64,
    pub image_sha: String,
    pub frame: Frame,
}

/// A prototype as front ends list it.
#[derive(Debug, Clone, Serialize)]
pub struct PrototypeInfo {
    pub class_id: i64,
    pub class_name: String,
    pub image_id: i64,
}

/// Where a prototype's image comes from.
pub enum PrototypeImage {
    /// An uploaded PNG or JPEG file.
    Bytes(Vec<u8>),
    /// A camera frame, optionally cropped to the part (see `infer::crop_needle`).
    Frame { frame: Frame, crop: Option<CropBox> },
}

/// The prototypes' state: the table, and the lock that orders captures.
pub(super) struct Prototypes {
    table: ArcSwap<HashMap<i64, Arc<Prototype>>>,
    write: tokio::sync::Mutex<()>,
}

impl Prototypes {
    pub(super) fn new() -> Self {
        Self {
            table: ArcSwap::from_pointee(HashMap::new()),
            write: tokio::sync::Mutex::new(()),
        }
    }

    /// The table now (one atomic load).
    pub(super) fn snapshot(&self) -> Arc<HashMap<i64, Arc<Prototype>>> {
        self.table.load_full()
    }

    /// The prototypes of `class_ids` (empty = every class with one, by class id).
    pub(super) fn chosen(&self, class_ids: &[i64]) -> Result<Vec<Arc<Prototype>>> {
        let protos = self.snapshot();
        let chosen: Vec<Arc<Prototype>> = if class_ids.is_empty() {
            let mut v: Vec<_> = protos.values().cloned().collect();
            v.sort_by_key(|p| p.class_id);
            v
        } else {
            class_ids
                .iter()
                .map(|id| {
                    protos.get(id).cloned().ok_or_else(|| {
                        EngineError::NoPrototype(format!(
                            "class {id} has no prototype: capture one first"
                        ))
                    })
                })
                .collect::<Result<_>>()?
        };
        if chosen.is_empty() {
            return Err(EngineError::NoPrototype(
                "no class has a prototype yet: capture one first".into(),
            ));
        }
        Ok(chosen)
    }
}

impl Engine {
    /// Reads the classes' prototypes from the store (at open).
    pub(super) async fn load_prototypes(&self) -> Result<()> {
        let mut table = HashMap::new();
        for class in self.inner.store.classes().await? {
            let Some(image_id) = class.prototype_image_id else {
                continue;
            };
            let row = self.inner.store.image(image_id).await?;
            let sha = row.sha256.clone();
            let fetched = self.inner.ws.fetch_image(&self.inner.store, &row).await;
            match self
                .blocking(move |e| {
                    fetched?;
                    Ok(e.inner.ws.read_frame(&row, true)?)
                })
                .await
            {
                Ok(frame) => {
                    table.insert(
                        class.id,
                        Arc::new(Prototype {
                            class_id: class.id,
                            class_name: class.name.clone(),
                            image_id,
                            image_sha: sha,
                            frame,
                        }),
                    );
                }
                Err(e) => tracing::warn!(
                    "the prototype of class {} (image {image_id}) cannot be read: {e}",
                    class.name
                ),
            }
        }
        self.inner.prototypes.table.store(Arc::new(table));
        Ok(())
    }

    /// The classes that have a prototype, by class id.
    pub fn prototypes(&self) -> Vec<PrototypeInfo> {
        let mut v: Vec<PrototypeInfo> = self
            .inner
            .prototypes
            .table
            .load()
            .values()
            .map(|p| PrototypeInfo {
                class_id: p.class_id,
                class_name: p.class_name.clone(),
                image_id: p.image_id,
            })
            .collect();
        v.sort_by_key(|p| p.class_id);
        v
    }

    /// Makes an image the prototype (needle) of a class, creating the class when new: the
    /// image is stored content-addressed, the change audit-logged. Its needle vector is
    /// computed on the first request that uses it, once per model.
    pub async fn capture_prototype(
        &self,
        class_name: &str,
        image: PrototypeImage,
        origin: Origin,
    ) -> Result<PrototypeInfo> {
        let (frame, rgb_bytes, ext, depth_bytes, crop) = self
            .blocking(move |engine| match image {
                PrototypeImage::Bytes(bytes) => {
                    let fmt = image_io::sniff(&bytes)?;
                    let frame = Frame {
                        rgb: image_io::decode(&bytes, &DecodeLimits::default())?.to_rgb8(),
                        depth: None,
                    };
                    let ext = if fmt == image::ImageFormat::Jpeg {
                        "jpg"
                    } else {
                        "png"
                    };
                    Ok((frame, bytes, ext, None, None))
                }
                PrototypeImage::Frame { frame, crop } => {
                    let frame = match &crop {
                        Some(c) => {
                            let active = engine.active();
                            crop_needle(&frame, c, active.as_deref().map(|h| &h.model))?
                        }
                        None => frame,
                    };
                    let (rgb, depth) = encode_frame(&frame)?;
                    Ok((frame, rgb, "png", depth, crop))
                }
            })
            .await?;
        let ws = &self.inner.ws;
        let store = &self.inner.store;
        let (sha, file) = ws.put_shared_file(store, &rgb_bytes, ext).await?;
        let depth_file = match &depth_bytes {
            Some(d) => Some(ws.put_shared_file(store, d, "png").await?.1),
            None => None,
        };
        let source = match origin {
            Origin::Web => ImageSource::Upload,
            Origin::Synth => ImageSource::Synth,
            _ => ImageSource::Camera,
        };
        let (row, _) = store
            .put_image(
                NewImage {
                    sha256: sha.clone(),
                    file,
                    width: frame.width(),
                    height: frame.height(),
                    has_depth: depth_file.is_some(),
                    depth_file,
                    source,
                },
                origin,
            )
            .await?;
        let class = store.ensure_class(class_name, origin).await?;
        let class = store.set_prototype(class.id, row.id, origin).await?;
        self.audit(
            "prototype.capture",
            origin,
            &format!("class:{}", class.id),
            json!({ "image_id": row.id, "sha256": sha, "crop": crop }),
        )
        .await;
        {
            let _w = self.inner.prototypes.write.lock().await;
            let mut table: HashMap<i64, Arc<Prototype>> =
                (**self.inner.prototypes.table.load()).clone();
            table.insert(
                class.id,
                Arc::new(Prototype {
                    class_id: class.id,
                    class_name: class.name.clone(),
                    image_id: row.id,
                    image_sha: sha,
                    frame,
                }),
            );
            self.inner.prototypes.table.store(Arc::new(table));
        }
        self.emit(EngineEvent::PrototypeCaptured {
            class_id: class.id,
            class_name: class.name.clone(),
            image_id: row.id,
            origin,
        });
        Ok(PrototypeInfo {
            class_id: class.id,
            class_name: class.name,
            image_id: row.id,
        })
    }
}
