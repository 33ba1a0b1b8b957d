//! The compare method at inference (`model::compare`): a needle becomes the embedding of its
//! own part, a haystack becomes its candidates (the centre head's peaks), each scored by the
//! cosine of its embedding to the prototype's (the best over a class's prototypes), and the
//! belief map and the instances follow from those scores alone.
//!
//! - A candidate's **match score** is σ(τ·(cos − m)) with the network's learned temperature
//!   τ and margin m: above 0.5 exactly when the cosine beats the margin, which is what
//!   training taught to mean "this is the needle's kind".
//! - The **belief map** paints each candidate's label disc with its match score where the
//!   candidate matches (score above the threshold), or only the best candidate when none
//!   does, so the map's strongest disc is the answer; the **needle-agnostic baseline**
//!   paints every candidate with its objectness (the same candidates, no needle).
//! - The **instances** are the matching candidates, best first, with their pickup points
//!   in frame pixels.
//!
//! Eval mode throughout. Pure: tensors and numbers in, numbers out.

use candle_core::Tensor;

use super::method::{MethodInfo, OneShot};
use super::{Answer, CropBox, InferError, Input, Instance, MapAndPoint, Prototype, Result};
use crate::data::Frame;
use crate::domain::geometry::Map;
use crate::model::compare::{
    cosine, window, window_origin, Candidate, CompareNet, Disc, Features, CANDIDATE_THRESHOLD,
};
use crate::model::preset::ModelConfig;
use crate::modelfile::ModelCard;

pub(super) const INFO: MethodInfo = MethodInfo {
    name: "compare",
    loss_names: ["match", "centre", "needle centre", "offset"],
    fine_tunes: true,
    gated: false,
    streams: true,
    point_instances: true,
};

/// The compare method's belief maps for the evaluation show the candidates whose match
/// score is above this (the engine passes its own threshold to `Model::answer`).
const MAP_THRESHOLD: f32 = super::MATCH_THRESHOLD;

impl OneShot for CompareNet {
    fn config(&self) -> &ModelConfig {
        CompareNet::config(self)
    }

    /// The needle stays at the camera's scale: the whole frame is the input, the box only
    /// says where the part is.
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
            (
                (c.x as f32 + c.width as f32 / 2.0) * sx,
                (c.y as f32 + c.height as f32 / 2.0) * sy,
            )
        });
        embeddings(self, x.tensor(), &[hint])?
            .into_iter()
            .next()
            .ok_or_else(|| InferError::Mismatch("the needle pass returned nothing".into()))
    }

    fn prototypes(&self, x: &Tensor) -> Result<Vec<Prototype>> {
        embeddings(self, x, &vec![None; x.dim(0)?])
    }

    fn maps_and_points(&self, x: &Tensor, prototypes: &[&Prototype]) -> Result<Vec<MapAndPoint>> {
        let (_, _, h, w) = x.dims4()?;
        let scored = score(self, x, &rows(prototypes)?)?;
        Ok(scored
            .iter()
            .map(|s| {
                (
                    belief(s, MAP_THRESHOLD, self.radius(), w, h),
                    best(s).map(|c| (c.candidate.x, c.candidate.y)),
                )
            })
            .collect())
    }

    /// One pass of the haystack for every prototype: the candidates do not depend on the
    /// needle, only their scores do.
    fn answer(
        &self,
        input: &Input,
        prototypes: &[&Prototype],
        threshold: f32,
    ) -> Result<Vec<Answer>> {
        let embs = rows(prototypes)?;
        let f = self.forward(input.tensor())?;
        let (_, _, h, w) = input.tensor().dims4()?;
        embs.iter()
            .map(|e| {
                let s = score_features(self, &f, 0, e)?;
                Ok(Answer {
                    belief: belief(&s, threshold, self.radius(), w, h),
                    instances: instances(&s, threshold, self.radius(), input.scale())
                        .into_iter()
                        .map(|i| i.clamped(input.frame_size()))
                        .collect(),
                })
            })
            .collect()
    }

    fn candidates(&self, x: &Tensor) -> Result<Vec<Vec<(f32, f32)>>> {
        Ok(candidates(self, x)?
            .into_iter()
            .map(|c| c.into_iter().map(|c| (c.x, c.y)).collect())
            .collect())
    }

    /// The cosine of the prototype to the discs at `points`.
    fn score_points(
        &self,
        input: &Input,
        points: &[(f32, f32)],
        prototype: &Prototype,
    ) -> Result<Option<Vec<f32>>> {
        if points.is_empty() {
            return Ok(Some(Vec::new()));
        }
        let e = prototype.rows_for(INFO.name)?;
        let f = self.forward(input.tensor())?;
        let discs: Vec<Disc> = points
            .iter()
            .map(|&(x, y)| Disc { image: 0, x, y })
            .collect();
        let c = self.embed(&f, &discs, self.radius())?;
        let cos = cosine(&e.to_device(c.device())?, &c)?
            .max(0)?
            .to_vec1::<f32>()?;
        Ok(Some(cos))
    }

    fn baselines(&self, x: &Tensor) -> Result<Vec<Map>> {
        let (_, _, h, w) = x.dims4()?;
        Ok(candidates(self, x)?
            .iter()
            .map(|c| baseline(c, self.radius(), w, h))
            .collect())
    }
}

/// The embeddings `[P, D]` of each prototype, checked to be this method's.
fn rows<'a>(prototypes: &[&'a Prototype]) -> Result<Vec<&'a Tensor>> {
    prototypes.iter().map(|p| p.rows_for(INFO.name)).collect()
}

/// A needle frame's part is looked for in the whole frame above this belief (lower than
/// a haystack's: a needle shows one part, and a faint one is still the part).
const NEEDLE_THRESHOLD: f32 = 0.05;

/// One candidate with its scores.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scored {
    pub candidate: Candidate,
    /// Best cosine to the prototype's embeddings.
    pub cosine: f32,
    /// σ(τ·(cos − m)), 0..1.
    pub score: f32,
}

/// The embedding `[1, D]` of each needle of a batch `x` `[B, C, H, W]` (frames at the
/// network's scale): its part is `hints[i]` (network pixels) when known, else the centre
/// head's most confident part of the frame, else the frame's centre; the embedding is
/// pooled in a window around it, as in training.
fn embeddings(
    net: &CompareNet,
    x: &Tensor,
    hints: &[Option<(f32, f32)>],
) -> Result<Vec<Prototype>> {
    let (b, _, h, w) = x.dims4()?;
    let full = if hints.iter().any(Option::is_none) {
        Some(net.forward(x)?)
    } else {
        None
    };
    let size = net.table().needle_size;
    let mut windows = Vec::with_capacity(b);
    let mut centres = Vec::with_capacity(b);
    for i in 0..b {
        let at = match (hints.get(i).copied().flatten(), &full) {
            (Some(p), _) => p,
            (None, Some(f)) => net
                .candidates(f, i, NEEDLE_THRESHOLD)?
                .first()
                .map(|c| (c.x, c.y))
                .unwrap_or((w as f32 / 2.0, h as f32 / 2.0)),
            (None, None) => (w as f32 / 2.0, h as f32 / 2.0),
        };
        windows.push(window(&x.narrow(0, i, 1)?, at.0, at.1, size)?);
        let (ox, oy) = window_origin(at.0, at.1, size);
        centres.push((at.0 - ox, at.1 - oy));
    }
    let fw = net.forward(&Tensor::cat(&windows, 0)?)?;
    let mut discs = Vec::with_capacity(b);
    for (i, hint) in centres.iter().enumerate() {
        let (x, y) = net.needle_part(&fw, i, *hint)?;
        discs.push(Disc { image: i, x, y });
    }
    let e = net.embed(&fw, &discs, net.radius())?;
    (0..b)
        .map(|i| Ok(Prototype::new(INFO.name, e.narrow(0, i, 1)?, true)))
        .collect()
}

/// The candidates of every haystack of `x`, each scored against the prototype at the same
/// position (`[P, D]` embeddings: the best of its rows counts).
fn score(net: &CompareNet, x: &Tensor, protos: &[&Tensor]) -> Result<Vec<Vec<Scored>>> {
    let f = net.forward(x)?;
    (0..x.dim(0)?)
        .map(|i| match protos.get(i) {
            Some(p) => score_features(net, &f, i, p),
            None => Ok(Vec::new()),
        })
        .collect()
}

/// [`score`] for image `i` of an already computed pass `f`.
fn score_features(net: &CompareNet, f: &Features, i: usize, proto: &Tensor) -> Result<Vec<Scored>> {
    let cands = net.candidates(f, i, CANDIDATE_THRESHOLD)?;
    if cands.is_empty() {
        return Ok(Vec::new());
    }
    let discs: Vec<Disc> = cands
        .iter()
        .map(|c| Disc {
            image: i,
            x: c.x,
            y: c.y,
        })
        .collect();
    let e = net.embed(f, &discs, net.radius())?;
    let tau = net.tau()?.to_scalar::<f32>()?;
    let margin = net.margin()?.to_scalar::<f32>()?;
    let cos = cosine(&proto.to_device(e.device())?, &e)?
        .max(0)?
        .to_vec1::<f32>()?;
    Ok(cands
        .into_iter()
        .zip(cos)
        .map(|(candidate, cosine)| Scored {
            candidate,
            cosine,
            score: 1.0 / (1.0 + (-(tau * (cosine - margin))).exp()),
        })
        .collect())
}

/// The best candidate (highest match score), if any.
pub fn best(scored: &[Scored]) -> Option<Scored> {
    ranked(scored).into_iter().next()
}

/// The candidates of every haystack of `x`, with no needle (the baseline).
fn candidates(net: &CompareNet, x: &Tensor) -> Result<Vec<Vec<Candidate>>> {
    let f = net.forward(x)?;
    (0..x.dim(0)?)
        .map(|i| Ok(net.candidates(&f, i, CANDIDATE_THRESHOLD)?))
        .collect()
}

/// Paints discs of `radius` (map pixels) at the points with their values (the maximum
/// where two overlap) on a `w × h` map.
pub fn paint(points: &[(f32, f32, f32)], radius: f32, w: usize, h: usize) -> Map {
    let mut m = Map::zeros(w, h);
    let r2 = radius * radius;
    for &(px, py, v) in points {
        let y0 = (py - radius).floor().max(0.0) as usize;
        let y1 = ((py + radius).ceil().max(0.0) as usize).min(h);
        let x0 = (px - radius).floor().max(0.0) as usize;
        let x1 = ((px + radius).ceil().max(0.0) as usize).min(w);
        for y in y0..y1 {
            for x in x0..x1 {
                let (dx, dy) = (x as f32 + 0.5 - px, y as f32 + 0.5 - py);
                if dx * dx + dy * dy <= r2 {
                    let cell = &mut m.data[y * w + x];
                    *cell = cell.max(v);
                }
            }
        }
    }
    m
}

/// Best first: by score, then by objectness (ties in the candidates' own order).
fn ranked(scored: &[Scored]) -> Vec<Scored> {
    let mut v = scored.to_vec();
    v.sort_by(|a, b| {
        b.score
            .total_cmp(&a.score)
            .then(b.candidate.objectness.total_cmp(&a.candidate.objectness))
    });
    v
}

/// The belief map of one haystack's scored candidates (see the module's docs).
pub fn belief(scored: &[Scored], threshold: f32, radius: f32, w: usize, h: usize) -> Map {
    let r = ranked(scored);
    let mut pts: Vec<(f32, f32, f32)> = r
        .iter()
        .filter(|s| s.score > threshold)
        .map(|s| (s.candidate.x, s.candidate.y, s.score))
        .collect();
    if pts.is_empty() {
        if let Some(s) = r.first() {
            pts.push((s.candidate.x, s.candidate.y, s.score));
        }
    }
    paint(&pts, radius, w, h)
}

/// The needle-agnostic map: every candidate painted with its objectness.
pub fn baseline(cands: &[Candidate], radius: f32, w: usize, h: usize) -> Map {
    let pts: Vec<(f32, f32, f32)> = cands.iter().map(|c| (c.x, c.y, c.objectness)).collect();
    paint(&pts, radius, w, h)
}

/// The matching candidates (score above `threshold`), best first, in frame pixels:
/// `(sx, sy)` are network pixels per frame pixel; the area is the label disc's.
pub fn instances(
    scored: &[Scored],
    threshold: f32,
    radius: f32,
    (sx, sy): (f32, f32),
) -> Vec<Instance> {
    if !(sx > 0.0 && sy > 0.0) {
        return Vec::new();
    }
    let area = std::f32::consts::PI * radius * radius / (sx * sy);
    ranked(scored)
        .into_iter()
        .filter(|s| s.score > threshold)
        .map(|s| Instance {
            x: s.candidate.x / sx,
            y: s.candidate.y / sy,
            area,
            score: s.score,
            // The highest belief of its region: the belief map paints the disc with the
            // score (the objectness is the candidate's, not the map's).
            peak: s.score,
            x_mm: None,
            y_mm: None,
            z_mm: None,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(x: f32, y: f32, objectness: f32, score: f32) -> Scored {
        Scored {
            candidate: Candidate { x, y, objectness },
            cosine: 0.0,
            score,
        }
    }

    #[test]
    fn paint_draws_discs_with_the_maximum_where_they_overlap() {
        let m = paint(&[(2.0, 2.0, 0.5), (3.0, 2.0, 0.8)], 1.0, 6, 4);
        // Pixel (1, 1) centre (1.5, 1.5): 0.71 from (2, 2), inside the first disc only.
        assert_eq!(m.data[6 + 1], 0.5);
        // Pixel (2, 1) centre (2.5, 1.5): inside both discs.
        assert_eq!(m.data[6 + 2], 0.8);
        assert_eq!(m.data[0], 0.0);
        // Off the map: nothing, no panic.
        let off = paint(&[(-10.0, 50.0, 1.0)], 2.0, 6, 4);
        assert!(off.data.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn the_belief_map_shows_the_matches_or_else_the_best() {
        let sc = [
            s(2.0, 2.0, 0.9, 0.2),
            s(8.0, 2.0, 0.4, 0.9),
            s(14.0, 2.0, 0.5, 0.7),
        ];
        let m = belief(&sc, 0.5, 1.0, 20, 4);
        // The two matches are painted with their scores; the non-match is not.
        assert_eq!(m.data[20 + 8], 0.9);
        assert_eq!(m.data[20 + 14], 0.7);
        assert_eq!(m.data[20 + 2], 0.0);
        let none = [s(2.0, 2.0, 0.9, 0.2), s(8.0, 2.0, 0.4, 0.3)];
        let m = belief(&none, 0.5, 1.0, 20, 4);
        assert_eq!(m.data[20 + 8], 0.3);
        assert_eq!(m.data[20 + 2], 0.0);
        // The baseline paints every candidate with its objectness instead.
        let b = baseline(&none.map(|s| s.candidate), 1.0, 20, 4);
        assert_eq!(b.data[20 + 2], 0.9);
        assert_eq!(b.data[20 + 8], 0.4);
    }

    #[test]
    fn instances_are_the_matches_best_first_in_frame_pixels() {
        let sc = [
            s(2.0, 2.0, 0.9, 0.2),
            s(8.0, 4.0, 0.4, 0.7),
            s(14.0, 6.0, 0.5, 0.9),
        ];
        let v = instances(&sc, 0.5, 2.0, (0.5, 0.25));
        assert_eq!(v.len(), 2);
        assert_eq!((v[0].x, v[0].y, v[0].score), (28.0, 24.0, 0.9));
        assert_eq!((v[1].x, v[1].y, v[1].score), (16.0, 16.0, 0.7));
        assert!((v[0].area - std::f32::consts::PI * 4.0 / 0.125).abs() < 1e-3);
        assert!(instances(&sc, 0.5, 2.0, (0.0, 1.0)).is_empty());
    }
}
