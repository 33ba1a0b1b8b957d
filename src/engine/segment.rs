//! One-shot inference: prototypes (a class's needle image), their needle vectors cached per
//! model, segmentation of a frame into instances with pickup points, and keeping a frame
//! with the model's answer as its draft labels.

use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Instant;

use candle_core::Tensor;
use serde::Serialize;
use serde_json::json;

use super::instances::{instances, Instance as RawInstance};
use super::registry::ModelHandle;
use super::{encode_frame, Engine, EngineError, EngineEvent, Result};
use crate::data::image_io::{self, DecodeLimits};
use crate::data::prepare::prepare;
use crate::data::Frame;
use crate::domain::Circle;
use crate::model::net::input_tensor;
use crate::model::preset::Channels;
use crate::store::{ImageSource, NewCircle, NewImage, Origin};

pub use super::instances::Instance;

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

/// A box in frame pixels: the part of a frame that shows the needle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct CropBox {
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
}

/// Where a prototype's image comes from.
pub enum PrototypeImage {
    /// An uploaded PNG or JPEG file.
    Bytes(Vec<u8>),
    /// A camera frame, optionally cropped to the part.
    Frame { frame: Frame, crop: Option<CropBox> },
}

/// The parts of one class found in a frame.
#[derive(Debug, Clone, Serialize)]
pub struct Detection {
    pub class_id: i64,
    pub class_name: String,
    pub prototype_image_id: i64,
    /// Best first.
    pub instances: Vec<Instance>,
    pub model_id: Option<i64>,
    /// The belief map at network resolution (for drawing), row-major.
    #[serde(skip)]
    pub belief: Arc<Vec<f32>>,
    #[serde(skip)]
    pub belief_size: (usize, usize),
}

/// One frame's answer, tagged with the model that produced it.
#[derive(Debug, Clone, Serialize)]
pub struct Segmentation {
    pub model_id: Option<i64>,
    pub model_sha256: String,
    /// The swap generation of the model (see [`Engine::active_history`]).
    pub generation: u64,
    pub width: u32,
    pub height: u32,
    pub detections: Vec<Detection>,
    pub elapsed_ms: f64,
}

fn check_crop(frame: &Frame, c: &CropBox) -> Result<()> {
    let (w, h) = (frame.width(), frame.height());
    let ok = c.width > 0
        && c.height > 0
        && c.x.checked_add(c.width).is_some_and(|r| r <= w)
        && c.y.checked_add(c.height).is_some_and(|b| b <= h);
    if ok {
        Ok(())
    } else {
        Err(EngineError::Invalid(format!(
            "the crop {}x{} at ({}, {}) does not lie inside the {w}x{h} frame",
            c.width, c.height, c.x, c.y
        )))
    }
}

/// The network's input for a frame.
fn input_for(
    handle: &ModelHandle,
    frame: &Frame,
    device: &candle_core::Device,
) -> Result<(Tensor, crate::data::prepare::Prepared)> {
    let cfg = handle.model.net.config();
    let p = prepare(frame, cfg.preset.input_width, cfg.preset.input_height);
    let depth = match cfg.channels {
        Channels::Rgbd => Some(p.depth.as_deref().ok_or_else(|| {
            EngineError::Invalid(
                "the model needs depth (rgbd) but the frame has no depth image".into(),
            )
        })?),
        Channels::Rgb => None,
    };
    let x = input_tensor(&p.rgb, depth, p.width, p.height, cfg.channels, device)?;
    Ok((x, p))
}

/// The prototype image for a box the operator drew around a part. A model trained on needles
/// cropped around their part (`train --needle-crop F`) gets its needle as in training: a box
/// of F label-circle diameters of this frame, centred on the drawn box, so the part has the
/// size and place the model learned (the similarity gate pools the centre). Otherwise the
/// drawn box itself.
fn prototype_crop(frame: &Frame, c: &CropBox, model: Option<&ModelHandle>) -> Frame {
    let trained = model.and_then(|m| {
        let p = &m.model.net.config().preset;
        let aspect = p.input_width as f32 / p.input_height as f32;
        m.model.card.needle_crop().map(|f| (f, aspect))
    });
    let Some((factor, aspect)) = trained else {
        return crate::data::prepare::crop(frame, c.x, c.y, c.width, c.height);
    };
    let circle = crate::domain::Circle {
        class: crate::domain::ClassId(0),
        x: c.x as f32 + c.width as f32 / 2.0,
        y: c.y as f32 + c.height as f32 / 2.0,
        radius: crate::domain::Circle::default_radius(frame.width()),
    };
    crate::data::prepare::crop_around(frame, &circle, factor, aspect).0
}

/// The needle vector `[1, V]` of a prototype with this model: computed once, then cached.
fn needle_vector(
    handle: &ModelHandle,
    proto: &Prototype,
    device: &candle_core::Device,
) -> Result<Tensor> {
    if let Some(v) = handle
        .vectors
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .get(&proto.image_sha)
    {
        return Ok(v.clone());
    }
    let (x, _) = input_for(handle, &proto.frame, device)?;
    let v = handle.model.net.needle_vector(&x, None)?;
    let mut cache = handle.vectors.lock().unwrap_or_else(|p| p.into_inner());
    let v = cache
        .entry(proto.image_sha.clone())
        .or_insert_with(|| {
            handle.vectors_computed.fetch_add(1, Ordering::Relaxed);
            v
        })
        .clone();
    Ok(v)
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
            match self
                .blocking(move |e| Ok(e.inner.ws.read_frame(&row, true)?))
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
        self.inner.prototypes.store(Arc::new(table));
        Ok(())
    }

    /// The classes that have a prototype, by class id.
    pub fn prototypes(&self) -> Vec<PrototypeInfo> {
        let mut v: Vec<PrototypeInfo> = self
            .inner
            .prototypes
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
                            check_crop(&frame, c)?;
                            prototype_crop(&frame, c, engine.active().as_deref())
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
        let (sha, file) = ws.put_file(&rgb_bytes, ext)?;
        let depth_file = match &depth_bytes {
            Some(d) => Some(ws.put_file(d, "png")?.1),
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
            let _w = self.inner.prototypes_write.lock().await;
            let mut table: HashMap<i64, Arc<Prototype>> = (**self.inner.prototypes.load()).clone();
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
            self.inner.prototypes.store(Arc::new(table));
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

    /// Segments a frame for the given classes (their prototypes; empty = every class with
    /// one) on the model active when the call starts. Blocking CPU work: call it from a
    /// thread of your own, or use [`Engine::segment_async`] from async code.
    pub fn segment(&self, frame: &Frame, class_ids: &[i64]) -> Result<Segmentation> {
        // A panic inside the tensor code must not take a front end's thread down with it.
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            self.segment_inner(frame, class_ids)
        }))
        .unwrap_or_else(|_| {
            Err(EngineError::Model(
                "inference failed inside the tensor code; the frame was skipped".into(),
            ))
        })
    }

    fn segment_inner(&self, frame: &Frame, class_ids: &[i64]) -> Result<Segmentation> {
        let t0 = Instant::now();
        // One load per request: a swap meanwhile does not change what this call uses.
        let handle = self.active().ok_or(EngineError::NoModel)?;
        let protos = self.inner.prototypes.load_full();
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
        let (w, h) = (frame.width(), frame.height());
        if w == 0 || h == 0 {
            return Err(EngineError::Invalid("the frame is empty".into()));
        }
        let (x, prepared) = input_for(&handle, frame, self.device())?;
        let mut detections = Vec::with_capacity(chosen.len());
        for proto in chosen {
            let v = needle_vector(&handle, &proto, self.device())?;
            let map = handle.model.net.segment(&x, Some(&v), None)?;
            let (mh, mw) = (prepared.height, prepared.width);
            let data = map.flatten_all()?.to_vec1::<f32>()?;
            let found: Vec<RawInstance> = instances(
                &data,
                mw,
                mh,
                self.inner.opts.threshold,
                prepared.sx,
                prepared.sy,
            );
            detections.push(Detection {
                class_id: proto.class_id,
                class_name: proto.class_name.clone(),
                prototype_image_id: proto.image_id,
                instances: found,
                model_id: handle.id,
                belief: Arc::new(data),
                belief_size: (mw, mh),
            });
        }
        Ok(Segmentation {
            model_id: handle.id,
            model_sha256: handle.sha256.clone(),
            generation: handle.generation,
            width: w,
            height: h,
            detections,
            elapsed_ms: t0.elapsed().as_secs_f64() * 1e3,
        })
    }

    /// [`Engine::segment`] on the blocking pool.
    pub async fn segment_async(
        &self,
        frame: Arc<Frame>,
        class_ids: Vec<i64>,
    ) -> Result<Segmentation> {
        self.blocking(move |e| e.segment(&frame, &class_ids)).await
    }

    /// Stores a frame the operator keeps (content-addressed) with the model's answer as
    /// its draft labels (one circle per instance, at the pickup point) and the lowest
    /// instance score as its confidence (lower = review first). Returns the image id.
    pub async fn keep_frame(
        &self,
        frame: Arc<Frame>,
        segmentation: &Segmentation,
        origin: Origin,
    ) -> Result<i64> {
        let (rgb, depth) = {
            let f = frame.clone();
            self.blocking(move |_| encode_frame(&f)).await?
        };
        let ws = &self.inner.ws;
        let (sha, file) = ws.put_file(&rgb, "png")?;
        let depth_file = match &depth {
            Some(d) => Some(ws.put_file(d, "png")?.1),
            None => None,
        };
        let (row, _) = self
            .inner
            .store
            .put_image(
                NewImage {
                    sha256: sha,
                    file,
                    width: frame.width(),
                    height: frame.height(),
                    has_depth: depth_file.is_some(),
                    depth_file,
                    source: ImageSource::Camera,
                },
                origin,
            )
            .await?;
        let radius = Circle::default_radius(frame.width()) as f64;
        let (fw, fh) = (frame.width() as f64, frame.height() as f64);
        let mut circles = Vec::new();
        let mut confidence = f64::INFINITY;
        for d in &segmentation.detections {
            for i in &d.instances {
                circles.push(NewCircle {
                    class_id: d.class_id,
                    x: (i.x as f64).clamp(0.0, fw),
                    y: (i.y as f64).clamp(0.0, fh),
                    radius: radius.min(fw.max(fh)).max(1.0),
                });
                confidence = confidence.min(i.score as f64);
            }
        }
        if !confidence.is_finite() {
            confidence = 0.0;
        }
        // The model id must name a stored model: the bundled one has none.
        let model_id = match segmentation.model_id {
            Some(id) if self.inner.store.model(id).await.is_ok() => Some(id),
            _ => None,
        };
        let draft = if circles.is_empty() {
            None
        } else {
            self.inner
                .store
                .set_draft(row.id, &circles, confidence, model_id, Origin::Model)
                .await?
        };
        self.emit(EngineEvent::FrameKept {
            image_id: row.id,
            model_id,
            instances: circles.len(),
            draft_written: draft.is_some(),
        });
        if let Some(f) = draft {
            self.emit(EngineEvent::LabelChanged {
                image_id: row.id,
                labels_version: f.labels_version,
                origin: Origin::Model,
            });
        }
        Ok(row.id)
    }
}
