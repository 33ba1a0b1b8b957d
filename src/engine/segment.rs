//! Live one-shot inference on a frame: every chosen class's prototype, through `infer`, on
//! the model active when the request starts, as instances with pickup points; and keeping a
//! frame with the model's answer as its draft labels.

use std::sync::Arc;
use std::time::Instant;

use serde::Serialize;

use super::locate::RobotFrame;
use super::{encode_frame, Engine, EngineError, EngineEvent, Result};
use crate::data::Frame;
use crate::domain::camera::Calibration;
use crate::domain::Circle;
use crate::store::{ImageSource, NewCircle, NewImage, Origin};

pub use crate::infer::Instance;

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
    /// With a calibration: how the instances' `x_mm`, `y_mm`, `z_mm` were found, or why
    /// they are missing (see [`super::locate`]); absent without one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub robot_frame: Option<RobotFrame>,
}

impl Engine {
    /// Segments a frame for the given classes (their prototypes; empty = every class with
    /// one) on the model active when the call starts. Blocking CPU work: call it from a
    /// thread of your own, or use [`Engine::segment_async`] from async code.
    pub fn segment(&self, frame: &Frame, class_ids: &[i64]) -> Result<Segmentation> {
        self.segment_calibrated(frame, class_ids, None, None)
    }

    /// [`Engine::segment`] with the pickup points in millimetres from `calibration` (a
    /// frame's own, from the synthetic camera) or, without one, the engine's; `threshold`:
    /// one for every class (a request's own), else each class's.
    pub fn segment_calibrated(
        &self,
        frame: &Frame,
        class_ids: &[i64],
        calibration: Option<&Calibration>,
        threshold: Option<f32>,
    ) -> Result<Segmentation> {
        let mut seg = self.segment_pixels(frame, class_ids, threshold)?;
        let full = (frame.width(), frame.height());
        self.locate(&mut seg, frame, full, calibration);
        Ok(seg)
    }

    /// The millimetres of `seg`'s instances (pixels of a `full`-size image; `frame` may be
    /// a reduction of it), when a calibration is known.
    fn locate(
        &self,
        seg: &mut Segmentation,
        frame: &Frame,
        full: (u32, u32),
        calibration: Option<&Calibration>,
    ) {
        let Some(cal) = calibration.or(self.inner.opts.calibration.as_deref()) else {
            return;
        };
        let mut rf = None;
        let point_instances = self
            .active()
            .is_some_and(|h| h.model.method().point_instances);
        for d in &mut seg.detections {
            let threshold = self.threshold_of(d.class_id);
            let belief = super::locate::Belief {
                width: d.belief_size.0,
                height: d.belief_size.1,
                data: &d.belief,
                threshold,
                point_instances,
            };
            rf = Some(super::locate::locate(
                cal,
                frame,
                full,
                &mut d.instances,
                Some(&belief),
            ));
        }
        seg.robot_frame = rf.or_else(|| {
            // No detection to place: still say how points would be found, or why not.
            Some(super::locate::locate(cal, frame, full, &mut [], None))
        });
    }

    /// The segmentation in pixels only; `threshold`: one for every class (a request's own),
    /// else each class's ([`Engine::threshold_of`]).
    fn segment_pixels(
        &self,
        frame: &Frame,
        class_ids: &[i64],
        threshold: Option<f32>,
    ) -> Result<Segmentation> {
        // A panic inside the tensor code must not take a front end's thread down with it.
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            self.segment_inner(frame, class_ids, threshold)
        }))
        .unwrap_or_else(|_| {
            Err(EngineError::Model(
                "inference failed inside the tensor code; the frame was skipped".into(),
            ))
        })
    }

    fn segment_inner(
        &self,
        frame: &Frame,
        class_ids: &[i64],
        threshold: Option<f32>,
    ) -> Result<Segmentation> {
        let t0 = Instant::now();
        // One load per request: a swap meanwhile does not change what this call uses.
        let handle = self.active().ok_or(EngineError::NoModel)?;
        let chosen = self.inner.prototypes.chosen(class_ids)?;
        let (w, h) = (frame.width(), frame.height());
        if w == 0 || h == 0 {
            return Err(EngineError::Invalid("the frame is empty".into()));
        }
        let input = handle.model.input(frame)?;
        let protos = chosen
            .iter()
            .map(|p| handle.prototype(p, || Ok(self.inner.ws.read_frame(&p.row, true)?)))
            .collect::<Result<Vec<_>>>()?;
        // The prototypes of one threshold in one call: a method whose candidates do not
        // depend on the needle (compare, match) passes the frame through its network once
        // for all of them. Classes with thresholds of their own make a call each.
        let wanted: Vec<f32> = chosen
            .iter()
            .map(|p| threshold.unwrap_or_else(|| self.threshold_of(p.class_id)))
            .collect();
        let mut answers: Vec<Option<crate::infer::Answer>> = vec![None; chosen.len()];
        let mut levels: Vec<f32> = wanted.clone();
        levels.sort_by(f32::total_cmp);
        levels.dedup();
        for t in levels {
            let at: Vec<usize> = (0..chosen.len()).filter(|&i| wanted[i] == t).collect();
            let refs: Vec<&crate::infer::Prototype> = at.iter().map(|&i| &protos[i]).collect();
            let got = handle.model.answer_in(frame, &input, &refs, t)?;
            if got.len() != at.len() {
                return Err(EngineError::Model("the model gave no answer".into()));
            }
            for (i, a) in at.into_iter().zip(got) {
                answers[i] = Some(a);
            }
        }
        let answers: Vec<crate::infer::Answer> = answers
            .into_iter()
            .map(|a| a.ok_or_else(|| EngineError::Model("the model gave no answer".into())))
            .collect::<Result<_>>()?;
        let detections = chosen
            .iter()
            .zip(answers)
            .map(|(proto, answer)| {
                let size = (answer.belief.width, answer.belief.height);
                Detection {
                    class_id: proto.class_id,
                    class_name: proto.class_name.clone(),
                    prototype_image_id: proto.image_id,
                    instances: answer.instances,
                    model_id: handle.id,
                    belief: Arc::new(answer.belief.data),
                    belief_size: size,
                }
            })
            .collect();
        Ok(Segmentation {
            model_id: handle.id,
            model_sha256: handle.sha256.clone(),
            generation: handle.generation,
            width: w,
            height: h,
            detections,
            elapsed_ms: t0.elapsed().as_secs_f64() * 1e3,
            robot_frame: None,
        })
    }

    /// The parts the active model proposes in a frame whatever their class (its candidates,
    /// frame pixels, most confident first): where the capture box of a new part snaps to.
    /// A method without candidates (the paper's) proposes none.
    pub async fn proposals_async(&self, frame: Arc<Frame>) -> Result<Vec<(f32, f32)>> {
        self.blocking(move |e| {
            let handle = e.active().ok_or(EngineError::NoModel)?;
            let input = handle.model.input(&frame)?;
            let (sx, sy) = input.scale();
            if !(sx > 0.0 && sy > 0.0) {
                return Ok(Vec::new());
            }
            let (w, h) = (frame.width(), frame.height());
            Ok(handle
                .model
                .candidates(&[&input])?
                .into_iter()
                .next()
                .unwrap_or_default()
                .into_iter()
                .map(|(x, y)| {
                    (
                        (x / sx).clamp(0.0, w.saturating_sub(1) as f32),
                        (y / sy).clamp(0.0, h.saturating_sub(1) as f32),
                    )
                })
                .collect())
        })
        .await
    }

    /// Whether [`Engine::segment`] of these classes can run now (a model is active, each
    /// class has a prototype): what a request checks before it decodes its image.
    pub fn can_segment(&self, class_ids: &[i64]) -> Result<()> {
        self.active().ok_or(EngineError::NoModel)?;
        self.inner.prototypes.chosen(class_ids)?;
        Ok(())
    }

    /// [`Engine::segment_async`] of a frame reduced from an image of `full` size (see
    /// `data::image_io::decode_rgb_within`): the answer in the full image's pixels.
    /// `threshold`: one for every class (a request's own), else each class's.
    pub async fn segment_reduced_async(
        &self,
        frame: Arc<Frame>,
        full: (u32, u32),
        class_ids: Vec<i64>,
        threshold: Option<f32>,
    ) -> Result<Segmentation> {
        let (w, h) = (frame.width(), frame.height());
        let f = frame.clone();
        let mut seg = self
            .blocking(move |e| e.segment_pixels(&f, &class_ids, threshold))
            .await?;
        if (w, h) != full && w > 0 && h > 0 {
            for d in &mut seg.detections {
                for i in &mut d.instances {
                    *i = i.rescaled((w, h), full);
                }
            }
            seg.width = full.0;
            seg.height = full.1;
        }
        self.locate(&mut seg, &frame, full, None);
        Ok(seg)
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
        let (ws, store) = (&self.inner.ws, &self.inner.store);
        let (sha, file) = ws.put_shared_file(store, &rgb, "png").await?;
        let depth_file = match &depth {
            Some(d) => Some(ws.put_shared_file(store, d, "png").await?.1),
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
