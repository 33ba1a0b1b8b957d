//! Step 0 of the compare method: before any comparison training, how often do the paper
//! network's own encoder features, averaged over a candidate part's disc and compared by
//! cosine with the needle part's, pick the asked-for kind? Two candidate sets: the true
//! parts (oracle) and the regions of the network's needle-agnostic (ungated) map. It shows
//! at once whether comparing over candidates can work with the features there are.
//! `needle eval --step0`, for a model of the paper's method.

use std::collections::{BTreeMap, HashMap};

use candle_core::Tensor;

use super::controls::{self, ControlFigure};
use super::protocol::Protocol;
use super::scenes::EvalScene;
use super::EvalError;
use crate::domain::geometry::Map;
use crate::model::compare::{disc_weights, Disc};
use crate::model::net::OneShotNet;
use crate::model::ops::l2_normalize;

/// The encoder stacks whose features are pooled (2-5: stack 1 is too local, stack 6 too
/// coarse for a part of a few cells).
const STACKS: std::ops::Range<usize> = 1..5;

/// The descriptors `[N, ΣC]` of discs in one image: each stack's features averaged over
/// the disc, L2-normalised per stack so that every stack weighs the same, concatenated.
fn descriptors(
    net: &OneShotNet,
    x: &Tensor,
    points: &[(f32, f32)],
    radius: f32,
) -> Result<Tensor, EvalError> {
    let feats = net.encoder_features(x)?;
    let discs: Vec<Disc> = points
        .iter()
        .map(|&(x, y)| Disc { image: 0, x, y })
        .collect();
    let mut parts = Vec::new();
    for (f, stride) in feats[STACKS].iter() {
        let (_, c, h, w) = f.dims4()?;
        let wts = disc_weights(&discs, radius, 1, h, w, *stride);
        let wt = Tensor::from_vec(wts, (discs.len(), h * w), f.device())?;
        let flat = f.squeeze(0)?.reshape((c, h * w))?.t()?;
        parts.push(l2_normalize(&wt.matmul(&flat)?)?);
    }
    Ok(l2_normalize(&Tensor::cat(&parts, 1)?)?)
}

/// The two figures (oracle candidates, the ungated map's regions) over the protocol's
/// queries.
/// A haystack's descriptors: its true parts', the regions of its ungated map, and theirs.
type HayDescriptors = (Tensor, Vec<(f32, f32)>, Option<Tensor>);

pub fn step0(
    net: &OneShotNet,
    scenes: &BTreeMap<usize, EvalScene>,
    protocol: &Protocol,
) -> Result<Vec<ControlFigure>, EvalError> {
    let get = |i: usize| {
        scenes
            .get(&i)
            .ok_or_else(|| EvalError::Data(format!("scene {i} of the protocol was not loaded")))
    };
    let radius = net.config().preset.circle_radius();
    let mut needle: HashMap<usize, Tensor> = HashMap::new();
    for &n in &protocol.needles {
        let s = get(n)?;
        let Some(c) = s.circles.first() else { continue };
        let d = descriptors(net, s.input.tensor(), &[(c.x, c.y)], radius)?;
        needle.insert(n, d);
    }
    let (mut oracle, mut proposals) = ((0usize, 0usize), (0usize, 0usize));
    let mut hay_cache: HashMap<usize, HayDescriptors> = HashMap::new();
    for q in &protocol.queries {
        let Some(qd) = needle.get(&q.needle) else {
            continue;
        };
        let hay = get(q.haystack)?;
        if let std::collections::hash_map::Entry::Vacant(slot) = hay_cache.entry(q.haystack) {
            let x = hay.input.tensor();
            let points: Vec<(f32, f32)> = hay.circles.iter().map(|c| (c.x, c.y)).collect();
            let truth = descriptors(net, x, &points, radius)?;
            let map = net.segment(x, None, None)?;
            let (_, _, h, w) = map.dims4()?;
            let m = Map {
                width: w,
                height: h,
                data: map.flatten_all()?.to_vec1::<f32>()?,
            };
            let regions: Vec<(f32, f32)> =
                crate::infer::instances::regions(&m, crate::infer::MATCH_THRESHOLD)
                    .into_iter()
                    .map(|r| (r.x, r.y))
                    .collect();
            let prop = if regions.is_empty() {
                None
            } else {
                Some(descriptors(net, x, &regions, radius)?)
            };
            slot.insert((truth, regions, prop));
        }
        let (truth, regions, prop) = &hay_cache[&q.haystack];
        let best = |d: &Tensor| -> Result<Option<usize>, EvalError> {
            let cos = qd.matmul(&d.t()?)?.flatten_all()?.to_vec1::<f32>()?;
            Ok(controls::argmax(&cos))
        };
        oracle.1 += 1;
        if best(truth)?.is_some_and(|b| hay.circles[b].class == q.class) {
            oracle.0 += 1;
        }
        proposals.1 += 1;
        if let Some(p) = prop {
            if let Some(b) = best(p)? {
                let (x, y) = regions[b];
                if hay
                    .circles
                    .iter()
                    .any(|c| c.class == q.class && c.contains(x, y))
                {
                    proposals.0 += 1;
                }
            }
        }
    }
    let figure = |name: &str, (k, n): (usize, usize)| ControlFigure {
        control: name.into(),
        group: "all".into(),
        queries: n,
        accuracy: (n > 0).then(|| k as f64 / n as f64),
        ci95: controls::wilson(k, n),
        point_hit: (n > 0).then(|| k as f64 / n as f64),
    };
    Ok(vec![
        figure("step0_oracle_candidates", oracle),
        figure("step0_ungated_regions", proposals),
    ])
}
