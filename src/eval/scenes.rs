//! The evaluation's images at network resolution: the model's input, the colour pixels (for
//! the example panels), the circles, the true instance mask where the data has one, and
//! each part's distance from the camera (for errors in cm). Read from a needle dataset
//! folder or from frames the workspace already decoded; only the scenes a protocol needs
//! are loaded.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::Device;

use super::EvalError;
use crate::data::image_io::{self, DecodeLimits};
use crate::data::prepare::crop_around;
use crate::data::{Dataset, Frame};
use crate::domain::{Circle, ClassId, ClassTable};
use crate::infer::{self, InferError, Input, InputSpec};
use crate::model::preset::Channels;

/// One image ready for the network and for scoring.
#[derive(Debug, Clone)]
pub struct EvalScene {
    pub id: String,
    /// The network's input (`infer::prepare`).
    pub input: Input,
    /// HWC u8 at network resolution (`width · height · 3`), for pictures.
    pub rgb: Vec<u8>,
    pub width: usize,
    pub height: usize,
    /// In network pixels.
    pub circles: Vec<Circle>,
    /// At network resolution: 0 = background, k = the visible pixels of `circles[k - 1]`.
    pub instances: Option<Vec<u8>>,
    /// Distance from the camera at each circle's pickup point, in cm, where known.
    pub depth_cm: Vec<Option<f32>>,
    /// Network pixels per source-image pixel (x, y).
    pub scale: (f32, f32),
}

impl EvalScene {
    /// The classes of its parts, in label order.
    pub fn classes(&self) -> Vec<ClassId> {
        self.circles.iter().map(|c| c.class).collect()
    }
}

/// Where the evaluation's images come from.
pub enum EvalData {
    /// A needle dataset folder (`dataset.json`).
    Dataset(Dataset),
    /// Frames already read (the workspace's labelled images): id, frame, circles in frame
    /// pixels.
    Frames {
        classes: ClassTable,
        frames: Vec<(String, Frame, Vec<Circle>)>,
    },
}

impl EvalData {
    pub fn open_dataset(dir: &Path) -> Result<Self, EvalError> {
        Ok(Self::Dataset(
            Dataset::open(dir).map_err(|e| EvalError::Data(e.to_string()))?,
        ))
    }

    pub fn classes(&self) -> &ClassTable {
        match self {
            EvalData::Dataset(d) => &d.classes,
            EvalData::Frames { classes, .. } => classes,
        }
    }

    pub fn len(&self) -> usize {
        match self {
            EvalData::Dataset(d) => d.meta.scenes.len(),
            EvalData::Frames { frames, .. } => frames.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The dataset's one-shot episodes (`needle synth --episodes`) by scene index; empty
    /// for plain datasets and frames.
    pub fn episodes(&self) -> Result<Vec<super::protocol::EpisodeRef>, EvalError> {
        let EvalData::Dataset(d) = self else {
            return Ok(Vec::new());
        };
        let index: std::collections::HashMap<&str, usize> = d
            .meta
            .scenes
            .iter()
            .enumerate()
            .map(|(i, s)| (s.id.as_str(), i))
            .collect();
        let scene = |id: &str, e: &str| {
            index.get(id).copied().ok_or_else(|| {
                EvalError::Data(format!(
                    "episode {e} names the scene {id:?}, which the dataset lacks"
                ))
            })
        };
        let class = |name: &str, e: &str| {
            d.classes.id(name).ok_or_else(|| {
                EvalError::Data(format!(
                    "episode {e} names the class {name:?}, which the dataset lacks"
                ))
            })
        };
        d.meta
            .episodes
            .iter()
            .map(|e| {
                Ok(super::protocol::EpisodeRef {
                    class: class(&e.target, &e.id)?,
                    needle: scene(&e.needle, &e.id)?,
                    haystack: scene(&e.haystack, &e.id)?,
                    switch_needles: e
                        .switch_needles
                        .iter()
                        .map(|(c, n)| Ok((class(c, &e.id)?, scene(n, &e.id)?)))
                        .collect::<Result<_, EvalError>>()?,
                    absent: e.absent,
                })
            })
            .collect()
    }

    /// Scene ids, in order.
    pub fn ids(&self) -> Vec<String> {
        match self {
            EvalData::Dataset(d) => d.meta.scenes.iter().map(|s| s.id.clone()).collect(),
            EvalData::Frames { frames, .. } => frames.iter().map(|f| f.0.clone()).collect(),
        }
    }

    /// The classes of every scene's parts (what the protocol needs), in order.
    pub fn scene_classes(&self) -> Result<Vec<Vec<ClassId>>, EvalError> {
        match self {
            EvalData::Dataset(d) => d
                .meta
                .scenes
                .iter()
                .map(|s| {
                    Ok(s.circles(&d.classes)
                        .map_err(|e| EvalError::Data(e.to_string()))?
                        .iter()
                        .map(|c| c.class)
                        .collect())
                })
                .collect(),
            EvalData::Frames { frames, .. } => Ok(frames
                .iter()
                .map(|(_, _, cs)| cs.iter().map(|c| c.class).collect())
                .collect()),
        }
    }

    /// Loads the scenes at `indices` as a model takes them (`spec`), keyed by index. With
    /// `needle_crop` (the model's training setting), single-part scenes (needles) are
    /// cropped around their part as the model's training needles were.
    pub fn load(
        &self,
        indices: &[usize],
        spec: &InputSpec,
        needle_crop: Option<f32>,
        device: &Device,
    ) -> Result<BTreeMap<usize, EvalScene>, EvalError> {
        let aspect = spec.width as f32 / spec.height.max(1) as f32;
        let mut wanted: Vec<usize> = indices.to_vec();
        wanted.sort_unstable();
        wanted.dedup();
        let load_one = |&i: &usize| -> Result<(usize, EvalScene), EvalError> {
            let scene = match self {
                EvalData::Dataset(d) => load_dataset_scene(d, i, spec, needle_crop, device)?,
                EvalData::Frames { frames, .. } => {
                    let (id, frame, circles) = frames.get(i).ok_or_else(|| {
                        EvalError::Data(format!("scene index {i} is out of range"))
                    })?;
                    match (needle_crop, circles.as_slice()) {
                        (Some(f), [c]) => {
                            let (crop, cc) = crop_around(frame, c, f, aspect);
                            scene_from_frame(id, &crop, &[cc], None, None, spec, device)?
                        }
                        _ => scene_from_frame(id, frame, circles, None, None, spec, device)?,
                    }
                }
            };
            Ok((i, scene))
        };
        let loaded = crate::train::samples::parallel_map(&wanted, |i| {
            load_one(i).map_err(|e| crate::train::TrainError::Data(e.to_string()))
        })
        .map_err(|e| EvalError::Data(e.to_string()))?;
        Ok(loaded.into_iter().collect())
    }
}

fn load_dataset_scene(
    d: &Dataset,
    i: usize,
    spec: &InputSpec,
    needle_crop: Option<f32>,
    device: &Device,
) -> Result<EvalScene, EvalError> {
    let s = d
        .meta
        .scenes
        .get(i)
        .ok_or_else(|| EvalError::Data(format!("scene index {i} is out of range")))?;
    let limits = DecodeLimits::default();
    let data = |e: crate::data::DataError| EvalError::Data(e.to_string());
    let rgb = image_io::read_rgb(&d.path(&s.rgb), &limits).map_err(data)?;
    let want_depth =
        spec.channels == Channels::Rgbd || s.objects.iter().any(|o| o.depth_mm.is_none());
    let depth = match (&s.depth, want_depth) {
        (Some(p), true) => {
            let (w, h, v) = image_io::read_depth(&d.path(p), &limits).map_err(data)?;
            if (w, h) != rgb.dimensions() {
                return Err(EvalError::Data(format!(
                    "scene {}: depth and colour sizes differ",
                    s.id
                )));
            }
            Some(v)
        }
        _ => None,
    };
    let mask = match &s.mask {
        Some(p) => {
            let img = image_io::read_image(&d.path(p), &limits).map_err(data)?;
            let g = img.to_luma8();
            if g.dimensions() != rgb.dimensions() {
                return Err(EvalError::Data(format!(
                    "scene {}: mask and colour sizes differ",
                    s.id
                )));
            }
            Some(g)
        }
        None => None,
    };
    let circles = s.circles(&d.classes).map_err(data)?;
    let depth_mm: Vec<Option<f32>> = s.objects.iter().map(|o| o.depth_mm).collect();
    let frame = Frame { rgb, depth };
    if let (Some(f), [c]) = (needle_crop, circles.as_slice()) {
        let aspect = spec.width as f32 / spec.height.max(1) as f32;
        let (crop, cc) = crop_around(&frame, c, f, aspect);
        return scene_from_frame(&s.id, &crop, &[cc], None, Some(&depth_mm), spec, device);
    }
    scene_from_frame(
        &s.id,
        &frame,
        &circles,
        mask.as_ref(),
        Some(&depth_mm),
        spec,
        device,
    )
}

/// One frame (circles in frame pixels) → a scene at network resolution. The depth of a part
/// is its label's `depth_mm` when given, else the frame's depth reading at the pickup point.
pub fn scene_from_frame(
    id: &str,
    frame: &Frame,
    circles: &[Circle],
    mask: Option<&image::GrayImage>,
    depth_mm: Option<&[Option<f32>]>,
    spec: &InputSpec,
    device: &Device,
) -> Result<EvalScene, EvalError> {
    let (input, p) = infer::prepare(frame, spec, device).map_err(|e| match e {
        InferError::NoDepth => EvalError::Data(format!(
            "scene {id} has no depth, but the model needs RGB-D input"
        )),
        e => e.into(),
    })?;
    let depth_cm = circles
        .iter()
        .enumerate()
        .map(|(k, c)| {
            let labelled = depth_mm.and_then(|d| d.get(k).copied().flatten());
            labelled
                .or_else(|| frame_depth_at(frame, c.x, c.y))
                .filter(|v| v.is_finite() && *v > 0.0)
                .map(|mm| mm / 10.0)
        })
        .collect();
    let instances = mask.map(|m| resize_nearest(m, p.width, p.height));
    Ok(EvalScene {
        id: id.to_string(),
        input,
        rgb: p.rgb.clone(),
        width: p.width,
        height: p.height,
        circles: circles.iter().map(|c| p.to_net(c)).collect(),
        instances,
        depth_cm,
        scale: (p.sx, p.sy),
    })
}

fn frame_depth_at(frame: &Frame, x: f32, y: f32) -> Option<f32> {
    let d = frame.depth.as_ref()?;
    let (w, h) = (frame.width() as i64, frame.height() as i64);
    let (xi, yi) = (x.round() as i64, y.round() as i64);
    if xi < 0 || yi < 0 || xi >= w || yi >= h {
        return None;
    }
    let v = *d.get((yi * w + xi) as usize)?;
    (v > 0).then_some(v as f32)
}

/// A label image resized by nearest neighbour (labels must not be blended).
pub fn resize_nearest(m: &image::GrayImage, width: usize, height: usize) -> Vec<u8> {
    let (fw, fh) = (m.width() as usize, m.height() as usize);
    let mut out = vec![0u8; width * height];
    if fw == 0 || fh == 0 {
        return out;
    }
    for y in 0..height {
        let sy = ((y * 2 + 1) * fh / (height * 2)).min(fh - 1);
        for x in 0..width {
            let sx = ((x * 2 + 1) * fw / (width * 2)).min(fw - 1);
            out[y * width + x] = m.get_pixel(sx as u32, sy as u32).0[0];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_resize_keeps_labels() {
        let mut m = image::GrayImage::new(4, 2);
        m.put_pixel(3, 1, image::Luma([2]));
        m.put_pixel(0, 0, image::Luma([1]));
        let r = resize_nearest(&m, 2, 1);
        assert_eq!(r.len(), 2);
        assert!(r.iter().all(|&v| v <= 2));
        let up = resize_nearest(&m, 8, 4);
        assert_eq!(up[0], 1);
        assert_eq!(up[3 * 8 + 7], 2);
    }
}
