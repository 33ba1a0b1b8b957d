//! The paper's method at inference (Schnieders et al., AAMAS 2019): the needle pass makes a
//! needle vector, the gated haystack pass turns it into a belief map, the ungated pass is
//! the needle-agnostic map; instances are the map's regions above the threshold
//! (`super::instances`). Eval mode throughout (no dropout).

use candle_core::Tensor;

use super::{CropBox, Result};
use crate::data::Frame;
use crate::domain::geometry::Map;
use crate::domain::{Circle, ClassId};
use crate::model::net::OneShotNet;
use crate::modelfile::ModelCard;

/// The needle vectors of a batch `[B, C, H, W]`, one `[1, V]` per image.
pub(super) fn vectors(net: &OneShotNet, x: &Tensor) -> Result<Vec<Tensor>> {
    let v = net.needle_vector(x, None)?;
    let b = v.dim(0)?;
    (0..b)
        .map(|i| Ok(v.narrow(0, i, 1)?))
        .collect::<Result<Vec<_>>>()
}

/// The belief maps of a batch: gated by `gates` `[B, V]` row by row, or ungated (all
/// filters on) when `None`.
pub(super) fn maps(net: &OneShotNet, x: &Tensor, gates: Option<&Tensor>) -> Result<Vec<Map>> {
    let out = net.segment(x, gates, None)?;
    let (b, _, h, w) = out.dims4()?;
    let flat = out.flatten_all()?.to_vec1::<f32>()?;
    Ok((0..b)
        .map(|i| Map {
            width: w,
            height: h,
            data: flat[i * h * w..(i + 1) * h * w].to_vec(),
        })
        .collect())
}

/// The needle a network trained on cropped needles expects for a drawn box (see
/// `super::crop_needle`); `None` when it was trained on whole images.
pub(super) fn crop_needle(frame: &Frame, part: &CropBox, card: &ModelCard) -> Option<Frame> {
    let factor = card.needle_crop()?;
    let p = &card.config.preset;
    let aspect = p.input_width as f32 / p.input_height as f32;
    let circle = Circle {
        class: ClassId(0),
        x: part.x as f32 + part.width as f32 / 2.0,
        y: part.y as f32 + part.height as f32 / 2.0,
        radius: Circle::default_radius(frame.width()),
    };
    Some(crate::data::prepare::crop_around(frame, &circle, factor, aspect).0)
}
