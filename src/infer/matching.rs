//! The match method at inference: the compare method's class-agnostic candidates (its
//! centre head), each described by a frozen ImageNet backbone (EfficientNet-Lite0,
//! `model::backbone`) over its own upscaled crop, and compared with the needle's part
//! described the same way.
//!
//! - A candidate's **crop** is the square around its disc (the label circle's radius at the
//!   network's resolution) plus [`MatchTable::margin`] on each side, cut from the frame at the
//!   network's resolution and resized to S×S; pixels outside the disc are grey 128, so that
//!   the neighbours and the table do not describe it.
//! - Its **descriptor** is the backbone's stages 2, 4 and 6 (40, 112 and 320 channels at
//!   strides 8, 16, 32), each mean-pooled over the disc's cells and L2-normalised, side by
//!   side: the dot product of two descriptors over 3 is the mean of the three stages' cosines.
//! - The **match score** is σ(τ·(cos − m)) ([`MatchTable::tau`], [`MatchTable::cos_half`]).
//! - A **prototype** is the needle's part cut and described exactly as a candidate is: the
//!   operator's box (its square plus the margin, its inscribed disc), or in a whole needle
//!   image the centre head's most confident part.
//! - The **belief map** and the **instances** follow from the scores as in the compare
//!   method (`infer/compare.rs`), so the output keeps the paper's contract.
//!
//! The backbone is frozen: re-training trains the candidate head only (`train/compare.rs`'s
//! step on a match preset). Pure: tensors and numbers in, numbers out.

use candle_core::{DType, Tensor};
use candle_nn::VarBuilder;

use super::compare::{baseline, belief, instances, Scored};
use super::method::{MethodInfo, OneShot};
use super::{Answer, CropBox, InferError, Input, MapAndPoint, Prototype, Result};
use crate::data::Frame;
use crate::domain::geometry::Map;
use crate::model::backbone::Backbone;
use crate::model::compare::{Candidate, CompareNet, CANDIDATE_THRESHOLD};
use crate::model::net::{INPUT_SCALE, MEAN_PIXEL};
use crate::model::preset::{MatchTable, ModelConfig};
use crate::model::{invalid, ModelError};
use crate::modelfile::ModelCard;

pub(super) const INFO: MethodInfo = MethodInfo {
    name: "match",
    loss_names: ["match", "centre", "needle centre", "offset"],
    fine_tunes: true,
    gated: false,
    streams: true,
    point_instances: true,
};

/// Width of a descriptor: the three pooled stages side by side.
pub const DESCRIPTOR: usize = 40 + 112 + 320;

/// A whole needle image's part is looked for above this objectness (as the compare method).
const NEEDLE_THRESHOLD: f32 = 0.05;

/// A benchmark's switch (`NEEDLE_BENCH_CANDIDATES=8 needle bench --live`): every frame
/// describes exactly this many candidates, the best peaks of the centre map whatever
/// their objectness, so that a frame's cost is the same from frame to frame (the
/// operating point of issue 28's live target). Never set in use: it changes the answers.
pub const BENCH_CANDIDATES: &str = "NEEDLE_BENCH_CANDIDATES";

fn bench_candidates() -> Option<usize> {
    static K: std::sync::OnceLock<Option<usize>> = std::sync::OnceLock::new();
    *K.get_or_init(|| {
        std::env::var(BENCH_CANDIDATES)
            .ok()
            .and_then(|v| v.parse::<usize>().ok())
            .filter(|&k| (1..=64).contains(&k))
    })
}

/// The grey outside a crop's disc and outside the frame, in [0, 1].
const GREY: f32 = 128.0 / 255.0;

/// The match method's network: the compare network for candidates, the frozen backbone
/// for descriptors.
pub struct MatchNet {
    head: CompareNet,
    backbone: Backbone,
    table: MatchTable,
}

/// Where a crop is cut, network pixels: its centre, the half side of its square, and the
/// radius of the disc that is kept (the rest is grey).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CropAt {
    pub x: f32,
    pub y: f32,
    pub half: f32,
    pub radius: f32,
}

impl MatchNet {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self, ModelError> {
        let Some(table) = cfg.preset.matcher.clone() else {
            return invalid(format!(
                "preset {} is not a match-method preset",
                cfg.preset.name
            ));
        };
        let device = vb.device().clone();
        let head = CompareNet::new(cfg, vb)?;
        let backbone = Backbone::bundled(&device)?;
        Ok(Self {
            head,
            backbone,
            table,
        })
    }

    /// A match network around a candidate head being trained (the training loop's
    /// evaluation hook).
    pub fn from_head(head: CompareNet, device: &candle_core::Device) -> Result<Self, ModelError> {
        let Some(table) = head.config().preset.matcher.clone() else {
            return invalid("the head is not a match-method preset's");
        };
        let backbone = Backbone::bundled(device)?;
        Ok(Self {
            head,
            backbone,
            table,
        })
    }

    /// The candidate head (the compare network).
    pub fn head(&self) -> &CompareNet {
        &self.head
    }

    fn at_disc(&self, x: f32, y: f32) -> CropAt {
        let r = self.head.radius();
        CropAt {
            x,
            y,
            half: r * (1.0 + self.table.margin),
            radius: r,
        }
    }

    fn score_of(&self, cos: f32) -> f32 {
        1.0 / (1.0 + (-(self.table.tau * (cos - self.table.cos_half))).exp())
    }

    /// The descriptors `[N, DESCRIPTOR]` of the crops `at` of image `i` of `x` (the
    /// network's input, `[B, C, H, W]`), in one batched backbone pass.
    pub fn describe(&self, x: &Tensor, i: usize, at: &[CropAt]) -> Result<Tensor> {
        let s = self.table.crop;
        if at.is_empty() {
            return Ok(Tensor::zeros((0, DESCRIPTOR), DType::F32, x.device())?);
        }
        let rgb = planes01(&x.narrow(0, i, 1)?)?;
        let (_, _, h, w) = x.dims4()?;
        let mut data = Vec::with_capacity(at.len() * 3 * s * s);
        for a in at {
            data.extend(crop_square(&rgb, w, h, a, s));
        }
        let crops = Tensor::from_vec(data, (at.len(), 3, s, s), self.backbone.device())?;
        let stages = self.backbone.forward_stages(&crops)?;
        let mut parts = Vec::with_capacity(3);
        for st in &stages {
            let (_, c, gh, gw) = st.dims4()?;
            let mask = disc_cells(gw, gh, 1.0 / (1.0 + self.table.margin));
            let m = Tensor::from_vec(mask.clone(), (1, 1, gh, gw), st.device())?;
            let n: f32 = mask.iter().sum::<f32>().max(1.0);
            let pooled = st
                .broadcast_mul(&m)?
                .sum((2, 3))?
                .affine(1.0 / n as f64, 0.0)?;
            let norm = pooled
                .sqr()?
                .sum_keepdim(1)?
                .sqrt()?
                .clamp(1e-6, f32::MAX)?;
            parts.push(pooled.broadcast_div(&norm)?);
            debug_assert_eq!(parts.last().map(|p| p.dim(1).ok()), Some(Some(c)));
        }
        Ok(Tensor::cat(&parts, 1)?.to_device(x.device())?)
    }

    /// The candidates of image `i` of `x`, best objectness first, at most the table's count
    /// (with [`BENCH_CANDIDATES`] set: exactly that many, whatever their objectness).
    fn top_candidates(&self, x: &Tensor, i: usize) -> Result<Vec<Candidate>> {
        let f = self.head.forward(&x.narrow(0, i, 1)?)?;
        let (threshold, k) = match bench_candidates() {
            Some(k) => (0.0, k),
            None => (CANDIDATE_THRESHOLD, self.table.candidates),
        };
        let mut c = self.head.candidates(&f, 0, threshold)?;
        c.truncate(k);
        Ok(c)
    }

    /// Each candidate of image `i` scored against `proto` (`[P, DESCRIPTOR]`: the best of
    /// its rows counts).
    fn score_image(&self, x: &Tensor, i: usize, proto: &Tensor) -> Result<Vec<Scored>> {
        let cands = self.top_candidates(x, i)?;
        let at: Vec<CropAt> = cands.iter().map(|c| self.at_disc(c.x, c.y)).collect();
        let cos = self.cosines(x, i, &at, proto)?;
        Ok(cands
            .into_iter()
            .zip(cos)
            .map(|(candidate, cosine)| Scored {
                candidate,
                cosine,
                score: self.score_of(cosine),
            })
            .collect())
    }

    /// The mean stage cosine of each crop to the best of the prototype's rows.
    fn cosines(&self, x: &Tensor, i: usize, at: &[CropAt], proto: &Tensor) -> Result<Vec<f32>> {
        if at.is_empty() {
            return Ok(Vec::new());
        }
        let d = self.describe(x, i, at)?;
        let proto = proto.to_device(d.device())?;
        // [N, P]: each crop against each row; a class's best prototype counts.
        let sims = d.matmul(&proto.t()?)?.affine(1.0 / 3.0, 0.0)?;
        Ok(sims.max(1)?.to_vec1::<f32>()?)
    }

    /// The prototypes of a batch of whole needle images: each one's most confident part.
    fn needle_rows(&self, x: &Tensor, hints: &[Option<CropAt>]) -> Result<Vec<Prototype>> {
        let (b, _, h, w) = x.dims4()?;
        (0..b)
            .map(|i| {
                let at = match hints.get(i).copied().flatten() {
                    Some(a) => a,
                    None => {
                        let f = self.head.forward(&x.narrow(0, i, 1)?)?;
                        let c = self.head.candidates(&f, 0, NEEDLE_THRESHOLD)?;
                        let (cx, cy) = c
                            .first()
                            .map(|c| (c.x, c.y))
                            .unwrap_or((w as f32 / 2.0, h as f32 / 2.0));
                        self.at_disc(cx, cy)
                    }
                };
                let d = self.describe(x, i, &[at])?;
                Ok(Prototype::new(INFO.name, d, true))
            })
            .collect()
    }
}

impl OneShot for MatchNet {
    fn config(&self) -> &ModelConfig {
        self.head.config()
    }

    /// The needle stays at the camera's scale: the whole frame is the input, the box says
    /// where the part is and how large.
    fn prototype(
        &self,
        needle: &Frame,
        part: Option<&CropBox>,
        _card: &ModelCard,
        input: &dyn Fn(&Frame) -> Result<Input>,
    ) -> Result<Prototype> {
        let x = input(needle)?;
        let (sx, sy) = x.scale();
        let hint = part.map(|c| {
            let (bw, bh) = (c.width as f32 * sx, c.height as f32 * sy);
            CropAt {
                x: (c.x as f32 + c.width as f32 / 2.0) * sx,
                y: (c.y as f32 + c.height as f32 / 2.0) * sy,
                half: bw.max(bh) / 2.0 * (1.0 + self.table.margin),
                radius: bw.min(bh) / 2.0,
            }
        });
        self.needle_rows(x.tensor(), &[hint])?
            .into_iter()
            .next()
            .ok_or_else(|| InferError::Mismatch("the needle pass returned nothing".into()))
    }

    fn prototypes(&self, x: &Tensor) -> Result<Vec<Prototype>> {
        self.needle_rows(x, &vec![None; x.dim(0)?])
    }

    fn maps_and_points(&self, x: &Tensor, prototypes: &[&Prototype]) -> Result<Vec<MapAndPoint>> {
        let (b, _, h, w) = x.dims4()?;
        (0..b)
            .map(|i| {
                let Some(p) = prototypes.get(i) else {
                    return Ok((Map::zeros(w, h), None));
                };
                let s = self.score_image(x, i, p.rows_for(INFO.name)?)?;
                let best = s
                    .iter()
                    .max_by(|a, b| a.score.total_cmp(&b.score))
                    .map(|c| (c.candidate.x, c.candidate.y));
                Ok((
                    belief(&s, super::MATCH_THRESHOLD, self.head.radius(), w, h),
                    best,
                ))
            })
            .collect()
    }

    /// One head pass and one backbone pass of the haystack for every prototype: only the
    /// cosines depend on the needle.
    fn answer(
        &self,
        input: &Input,
        prototypes: &[&Prototype],
        threshold: f32,
    ) -> Result<Vec<Answer>> {
        let x = input.tensor();
        let (_, _, h, w) = x.dims4()?;
        let cands = self.top_candidates(x, 0)?;
        let at: Vec<CropAt> = cands.iter().map(|c| self.at_disc(c.x, c.y)).collect();
        let d = self.describe(x, 0, &at)?;
        prototypes
            .iter()
            .map(|p| {
                let rows = p.rows_for(INFO.name)?.to_device(d.device())?;
                let cos = if at.is_empty() {
                    Vec::new()
                } else {
                    d.matmul(&rows.t()?)?
                        .affine(1.0 / 3.0, 0.0)?
                        .max(1)?
                        .to_vec1::<f32>()?
                };
                let s: Vec<Scored> = cands
                    .iter()
                    .zip(cos)
                    .map(|(c, cosine)| Scored {
                        candidate: *c,
                        cosine,
                        score: self.score_of(cosine),
                    })
                    .collect();
                Ok(Answer {
                    belief: belief(&s, threshold, self.head.radius(), w, h),
                    instances: instances(&s, threshold, self.head.radius(), input.scale())
                        .into_iter()
                        .map(|i| i.clamped(input.frame_size()))
                        .collect(),
                })
            })
            .collect()
    }

    fn candidates(&self, x: &Tensor) -> Result<Vec<Vec<(f32, f32)>>> {
        (0..x.dim(0)?)
            .map(|i| {
                Ok(self
                    .top_candidates(x, i)?
                    .into_iter()
                    .map(|c| (c.x, c.y))
                    .collect())
            })
            .collect()
    }

    /// The mean stage cosine of the prototype to crops at `points` (the oracle control).
    fn score_points(
        &self,
        input: &Input,
        points: &[(f32, f32)],
        prototype: &Prototype,
    ) -> Result<Option<Vec<f32>>> {
        let at: Vec<CropAt> = points.iter().map(|&(x, y)| self.at_disc(x, y)).collect();
        let rows = prototype.rows_for(INFO.name)?;
        Ok(Some(self.cosines(input.tensor(), 0, &at, rows)?))
    }

    fn baselines(&self, x: &Tensor) -> Result<Vec<Map>> {
        let (b, _, h, w) = x.dims4()?;
        (0..b)
            .map(|i| {
                Ok(baseline(
                    &self.top_candidates(x, i)?,
                    self.head.radius(),
                    w,
                    h,
                ))
            })
            .collect()
    }
}

/// The RGB planes of a one-image input `[1, C, H, W]` (normalised for the networks) back in
/// [0, 1]: `3 × H × W` values.
fn planes01(x: &Tensor) -> Result<Vec<f32>> {
    let (_, _, h, w) = x.dims4()?;
    let n = h * w;
    let rgb = x.narrow(1, 0, 3)?.flatten_all()?.to_vec1::<f32>()?;
    Ok(rgb
        .iter()
        .enumerate()
        .map(|(k, &v)| ((v * INPUT_SCALE + MEAN_PIXEL[k / n]) / 255.0).clamp(0.0, 1.0))
        .collect())
}

/// The crop `at` of planes `rgb` (`3 × h × w` in [0, 1]) resized to `s × s` (bilinear),
/// grey outside its disc and outside the frame, mapped to [-1, 1] for the backbone:
/// `3 × s × s` values, planar.
pub fn crop_square(rgb: &[f32], w: usize, h: usize, at: &CropAt, s: usize) -> Vec<f32> {
    let n = w * h;
    let mut out = vec![2.0 * GREY - 1.0; 3 * s * s];
    if n == 0 || rgb.len() < 3 * n || at.half.is_nan() || at.half <= 0.0 {
        return out;
    }
    let step = 2.0 * at.half / s as f32;
    let r2 = at.radius * at.radius;
    let sample = |c: usize, fx: f32, fy: f32| -> f32 {
        // Bilinear on pixel centres; outside the frame is grey.
        let (gx, gy) = (fx - 0.5, fy - 0.5);
        let (x0, y0) = (gx.floor(), gy.floor());
        let (tx, ty) = (gx - x0, gy - y0);
        let px = |xi: f32, yi: f32| -> f32 {
            if xi < 0.0 || yi < 0.0 || xi >= w as f32 || yi >= h as f32 {
                GREY
            } else {
                rgb[c * n + yi as usize * w + xi as usize]
            }
        };
        let a = px(x0, y0) * (1.0 - tx) + px(x0 + 1.0, y0) * tx;
        let b = px(x0, y0 + 1.0) * (1.0 - tx) + px(x0 + 1.0, y0 + 1.0) * tx;
        a * (1.0 - ty) + b * ty
    };
    for v in 0..s {
        let fy = at.y - at.half + (v as f32 + 0.5) * step;
        for u in 0..s {
            let fx = at.x - at.half + (u as f32 + 0.5) * step;
            let (dx, dy) = (fx - at.x, fy - at.y);
            if dx * dx + dy * dy > r2 {
                continue;
            }
            for c in 0..3 {
                out[c * s * s + v * s + u] = 2.0 * sample(c, fx, fy) - 1.0;
            }
        }
    }
    out
}

/// The cells of a `gw × gh` grid over a crop whose centres lie inside its disc (radius
/// `share` of the crop's half side), as weights 0/1; the centre cell at least, so that a
/// coarse grid still pools something.
pub fn disc_cells(gw: usize, gh: usize, share: f32) -> Vec<f32> {
    let mut m = vec![0f32; gw * gh];
    for j in 0..gh {
        for i in 0..gw {
            let u = (i as f32 + 0.5) / gw as f32 * 2.0 - 1.0;
            let v = (j as f32 + 0.5) / gh as f32 * 2.0 - 1.0;
            if u * u + v * v <= share * share {
                m[j * gw + i] = 1.0;
            }
        }
    }
    if m.iter().all(|&v| v == 0.0) && !m.is_empty() {
        m[(gh / 2) * gw + gw / 2] = 1.0;
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_crop_is_grey_outside_its_disc_and_outside_the_frame() {
        // A 4x4 white frame; a crop centred on its corner.
        let rgb = vec![1.0f32; 3 * 16];
        let at = CropAt {
            x: 0.0,
            y: 0.0,
            half: 2.0,
            radius: 2.0,
        };
        let c = crop_square(&rgb, 4, 4, &at, 8);
        let g = 2.0 * GREY - 1.0;
        // Far corner of the crop: outside the disc.
        assert_eq!(c[0], g);
        // Inside the disc and inside the frame (crop pixel (6, 6) ~ frame (1.25, 1.25)).
        assert!((c[6 * 8 + 6] - 1.0).abs() < 1e-6);
        // Inside the disc, outside the frame (crop pixel (1, 4) ~ frame (-1.25, 0.25)).
        assert!((c[4 * 8 + 1] - g).abs() < 0.3);
    }

    #[test]
    fn the_disc_cells_keep_the_centre_even_on_a_one_cell_grid() {
        assert_eq!(disc_cells(1, 1, 0.87), vec![1.0]);
        let m = disc_cells(4, 4, 0.87);
        assert_eq!(m.iter().sum::<f32>(), 12.0);
        assert_eq!(m[0], 0.0);
    }
}
