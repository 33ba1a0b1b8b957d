//! Prototypes: each class's needle image and where its part is, as the engine holds it
//! (by class id, in an immutable table behind a lock-free swap that a capture replaces),
//! reading them at open (and again when another process changed them), listing them, and
//! capturing a new one (stored content-addressed, audit-logged). Their prototypes for a
//! model (needle vectors) are computed on first use and cached per model
//! ([`super::ModelHandle`]).
//!
//! Memory is bounded: the table keeps each needle at the active model's input size (what
//! `infer` would reduce it to anyway, so its vector is the same), never the full frame, and
//! holds at most [`MAX_PROTOTYPES`] classes. A model of another input size reads the stored
//! file once when it first needs the vector.

use std::collections::HashMap;
use std::sync::Arc;

use arc_swap::ArcSwap;
use serde::Serialize;
use serde_json::json;

use super::{encode_frame, Engine, EngineError, EngineEvent, Result};
use crate::data::image_io::{self, DecodeLimits};
use crate::data::Frame;
use crate::infer::CropBox;
use crate::store::{ImageRow, ImageSource, NewImage, Origin};

/// At most this many classes have a prototype in the engine.
pub const MAX_PROTOTYPES: usize = 512;

/// Without a model, a needle is kept at most this large on its longer side.
const KEEP_SIDE: u32 = 640;

/// A class's needle image as the engine holds it: reduced to the model's input size.
pub(super) struct Prototype {
    pub class_id: i64,
    pub class_name: String,
    pub image_id: i64,
    pub image_sha: String,
    /// The stored image, to read the needle again at another model's size.
    pub row: ImageRow,
    /// The needle at the active model's input size when it was taken (or at most
    /// [`KEEP_SIDE`] when no model was active).
    pub frame: Frame,
    /// Where the part is in `frame` (the operator's box), when the needle was captured
    /// from a frame: each model makes its prototype from the frame and the box (the
    /// paper's network from a crop, the compare network from the frame at the camera's
    /// scale). `None`: the whole image is the needle.
    pub part: Option<CropBox>,
}

impl Prototype {
    /// What a model's prototype of it is cached under: the image and the box (one frame
    /// can be the needle of several classes, one box each).
    pub fn cache_key(&self) -> String {
        match &self.part {
            Some(c) => format!(
                "{}@{},{},{}x{}",
                self.image_sha, c.x, c.y, c.width, c.height
            ),
            None => self.image_sha.clone(),
        }
    }
}

impl Prototype {
    /// The part's box in `frame`, this needle at some size (`part` is in the stored
    /// image's pixels).
    pub(super) fn part_in(&self, frame: &Frame) -> Option<CropBox> {
        let c = self.part?;
        let sx = frame.width() as f64 / self.row.width.max(1) as f64;
        let sy = frame.height() as f64 / self.row.height.max(1) as f64;
        let x0 = ((c.x as f64 * sx).floor() as u32).min(frame.width().saturating_sub(1));
        let y0 = ((c.y as f64 * sy).floor() as u32).min(frame.height().saturating_sub(1));
        let x1 = (((c.x + c.width) as f64 * sx).ceil() as u32).clamp(x0 + 1, frame.width());
        let y1 = (((c.y + c.height) as f64 * sy).ceil() as u32).clamp(y0 + 1, frame.height());
        Some(CropBox {
            x: x0,
            y: y0,
            width: x1 - x0,
            height: y1 - y0,
        })
    }

    /// Whether `frame` is this needle as a model of input `size` prepares it.
    pub(super) fn is_at(&self, size: (usize, usize)) -> bool {
        (self.frame.width() as usize, self.frame.height() as usize) == size
    }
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
    /// A camera frame, optionally with the box of the part. The whole frame is kept, with
    /// the box as a label of the class on it, so that any model can make its prototype.
    Frame { frame: Frame, crop: Option<CropBox> },
}

/// The prototypes' state: the table, and the lock that orders captures.
pub(super) struct Prototypes {
    table: ArcSwap<HashMap<i64, Arc<Prototype>>>,
    write: tokio::sync::Mutex<()>,
    /// The store's (class, prototype image, threshold) of the classes the table was made
    /// from, those that did not load included: what "the store changed them" is compared
    /// with.
    seen: std::sync::Mutex<Vec<Seen>>,
    /// The operator's confidence threshold of each class that has one.
    thresholds: ArcSwap<HashMap<i64, f32>>,
}

/// A class as the prototypes' table saw it: id, prototype image, threshold (as bits, so
/// that it compares exactly).
type Seen = (i64, i64, Option<u32>);

fn seen_of(c: &crate::store::ClassRow) -> Option<Seen> {
    c.prototype_image_id
        .map(|i| (c.id, i, c.threshold.map(|t| (t as f32).to_bits())))
}

impl Prototypes {
    pub(super) fn new() -> Self {
        Self {
            table: ArcSwap::from_pointee(HashMap::new()),
            write: tokio::sync::Mutex::new(()),
            seen: std::sync::Mutex::new(Vec::new()),
            thresholds: ArcSwap::from_pointee(HashMap::new()),
        }
    }

    fn set_seen(&self, classes: &[crate::store::ClassRow]) {
        let mut seen: Vec<Seen> = classes.iter().filter_map(seen_of).collect();
        seen.sort_unstable();
        *self.seen.lock().unwrap_or_else(|p| p.into_inner()) = seen;
        self.thresholds.store(Arc::new(
            classes
                .iter()
                .filter_map(|c| c.threshold.map(|t| (c.id, t as f32)))
                .collect(),
        ));
    }

    fn note_seen(&self, class: &crate::store::ClassRow) {
        let mut s = self.seen.lock().unwrap_or_else(|p| p.into_inner());
        s.retain(|(c, _, _)| *c != class.id);
        s.extend(seen_of(class));
        s.sort_unstable();
        let mut t: HashMap<i64, f32> = (**self.thresholds.load()).clone();
        match class.threshold {
            Some(v) => t.insert(class.id, v as f32),
            None => t.remove(&class.id),
        };
        self.thresholds.store(Arc::new(t));
    }

    /// The class's own confidence threshold, when the operator set one.
    pub(super) fn threshold(&self, class_id: i64) -> Option<f32> {
        self.thresholds.load().get(&class_id).copied()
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
    /// The size needles are kept at: the active model's input (None: no model).
    fn keep_size(&self) -> Option<(usize, usize)> {
        self.active().map(|a| {
            let s = a.model.input_spec();
            (s.width, s.height)
        })
    }

    /// A needle reduced to what the engine keeps of it.
    pub(super) fn keep_needle(frame: Frame, size: Option<(usize, usize)>) -> Frame {
        match size {
            Some((w, h)) => crate::data::prepare::resize_frame(&frame, w, h),
            None if frame.width().max(frame.height()) > KEEP_SIDE => {
                let k = frame.width().max(frame.height()) as f32 / KEEP_SIDE as f32;
                let w = ((frame.width() as f32 / k).round() as usize).max(1);
                let h = ((frame.height() as f32 / k).round() as usize).max(1);
                crate::data::prepare::resize_frame(&frame, w, h)
            }
            None => frame,
        }
    }

    /// Whether the store's prototypes are the ones in the table (same classes, same
    /// images): false after another process captured one.
    pub(super) async fn prototypes_current(&self) -> Result<bool> {
        let mut with: Vec<Seen> = self
            .inner
            .store
            .classes()
            .await?
            .iter()
            .filter_map(seen_of)
            .collect();
        with.sort_unstable();
        let seen = self
            .inner
            .prototypes
            .seen
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        Ok(*seen == with)
    }

    /// Reads the classes' prototypes from the store (at open, and when another process
    /// changed them).
    pub(super) async fn load_prototypes(&self) -> Result<()> {
        let _w = self.inner.prototypes.write.lock().await;
        let mut table = HashMap::new();
        let size = self.keep_size();
        let classes = self.inner.store.classes().await?;
        self.inner.prototypes.set_seen(&classes);
        for class in classes {
            let Some(image_id) = class.prototype_image_id else {
                continue;
            };
            if table.len() >= MAX_PROTOTYPES {
                tracing::warn!(
                    "more than {MAX_PROTOTYPES} classes have a prototype; class {} is left out",
                    class.name
                );
                continue;
            }
            let row = self.inner.store.image(image_id).await?;
            let sha = row.sha256.clone();
            let part = self
                .inner
                .store
                .labels_for_image(image_id)
                .await?
                .iter()
                .find(|l| l.class_id == class.id)
                .map(|l| circle_box(l.x, l.y, l.radius, row.width as u32, row.height as u32));
            // A shared store's image is fetched into this home first.
            let fetched = self.inner.ws.fetch_image(&self.inner.store, &row).await;
            let read = row.clone();
            match self
                .blocking(move |e| {
                    fetched?;
                    let full = e.inner.ws.read_frame(&read, true)?;
                    Ok(Self::keep_needle(full, size))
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
                            row,
                            frame,
                            part,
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
        {
            let table = self.inner.prototypes.snapshot();
            let known = self
                .inner
                .store
                .class_by_name(class_name)
                .await?
                .is_some_and(|c| table.contains_key(&c.id));
            if !known && table.len() >= MAX_PROTOTYPES {
                return Err(EngineError::Invalid(format!(
                    "at most {MAX_PROTOTYPES} classes can have a prototype"
                )));
            }
        }
        let size = self.keep_size();
        let (frame, full, rgb_bytes, ext, depth_bytes, crop) = self
            .blocking(move |engine| match image {
                PrototypeImage::Bytes(bytes) => {
                    let fmt = image_io::sniff(&bytes)?;
                    // Reduced while decoding: a large upload never sits in memory whole.
                    let (rgb, full) = image_io::decode_rgb_within(
                        &bytes,
                        &DecodeLimits::default(),
                        image_io::REDUCE_SIDE,
                    )?;
                    let frame = Frame { rgb, depth: None };
                    let ext = if fmt == image::ImageFormat::Jpeg {
                        "jpg"
                    } else {
                        "png"
                    };
                    Ok((Self::keep_needle(frame, size), full, bytes, ext, None, None))
                }
                PrototypeImage::Frame { frame, crop } => {
                    if let Some(c) = &crop {
                        c.check(&frame)?;
                    }
                    let _ = engine;
                    let (rgb, depth) = encode_frame(&frame)?;
                    let full = (frame.width(), frame.height());
                    Ok((
                        Self::keep_needle(frame, size),
                        full,
                        rgb,
                        "png",
                        depth,
                        crop,
                    ))
                }
            })
            .await?;
        let ws = &self.inner.ws;
        let store = &self.inner.store;
        // The name is checked (and the class made) before anything is stored for it.
        let class = store.ensure_class(class_name, origin).await?;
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
                    width: full.0,
                    height: full.1,
                    has_depth: depth_file.is_some(),
                    depth_file,
                    source,
                },
                origin,
            )
            .await?;
        let class = store.set_prototype(class.id, row.id, origin).await?;
        // The box as a circle of the class on the needle frame: it survives a restart and is
        // what an operator would label there.
        if let Some(c) = crop.as_ref().filter(|_| origin.is_label_origin()) {
            let (x, y, r) = box_circle(c);
            let mut has = false;
            for l in store.labels_for_image(row.id).await? {
                if l.class_id != class.id {
                    continue;
                }
                if (l.x, l.y, l.radius) == (x, y, r) {
                    has = true;
                } else {
                    // The class's earlier box on this frame: the new capture replaces it.
                    store.delete_label(l.id, l.version, origin).await?;
                }
            }
            if !has {
                store
                    .add_label(
                        crate::store::NewLabel {
                            image_id: row.id,
                            class_id: class.id,
                            x,
                            y,
                            radius: r,
                        },
                        origin,
                    )
                    .await?;
            }
        }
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
                    row: row.clone(),
                    frame,
                    // The box as its label circle keeps it (and after a restart reads it back).
                    part: crop.map(|c| {
                        let (x, y, r) = box_circle(&c);
                        circle_box(x, y, r, row.width as u32, row.height as u32)
                    }),
                }),
            );
            self.inner.prototypes.table.store(Arc::new(table));
            self.inner.prototypes.note_seen(&crate::store::ClassRow {
                prototype_image_id: Some(row.id),
                ..class.clone()
            });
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

    /// Sets (None: clears) a class's confidence threshold: kept in the home's store, used
    /// from the next frame on by the live view, `/api/segment` and kept frames' drafts.
    pub async fn set_threshold(
        &self,
        class_id: i64,
        threshold: Option<f32>,
        origin: Origin,
    ) -> Result<crate::store::ClassRow> {
        let row = self
            .inner
            .store
            .set_class_threshold(class_id, threshold.map(f64::from), origin)
            .await?;
        {
            let _w = self.inner.prototypes.write.lock().await;
            self.inner.prototypes.note_seen(&row);
        }
        self.emit(EngineEvent::ThresholdChanged {
            class_id,
            threshold: row.threshold.map(|t| t as f32),
            effective: self.threshold_of(class_id),
            origin,
        });
        Ok(row)
    }

    /// The confidence threshold a class's instances must pass: its own, else the engine's.
    pub fn threshold_of(&self, class_id: i64) -> f32 {
        self.inner
            .prototypes
            .threshold(class_id)
            .unwrap_or(self.inner.opts.threshold)
    }
}

/// The box of a label circle, inside a `width`x`height` image.
fn circle_box(x: f64, y: f64, r: f64, width: u32, height: u32) -> CropBox {
    let x0 = (x - r).floor().clamp(0.0, width.saturating_sub(1) as f64) as u32;
    let y0 = (y - r).floor().clamp(0.0, height.saturating_sub(1) as f64) as u32;
    let x1 = ((x + r).ceil() as u32).clamp(x0 + 1, width.max(1));
    let y1 = ((y + r).ceil() as u32).clamp(y0 + 1, height.max(1));
    CropBox {
        x: x0,
        y: y0,
        width: x1 - x0,
        height: y1 - y0,
    }
}

/// The label circle of an operator's box: its centre, and half its shorter side.
fn box_circle(c: &CropBox) -> (f64, f64, f64) {
    (
        c.x as f64 + c.width as f64 / 2.0,
        c.y as f64 + c.height as f64 / 2.0,
        c.width.min(c.height).max(2) as f64 / 2.0,
    )
}
