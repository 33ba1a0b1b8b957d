//! The paper's method at inference (Schnieders et al., AAMAS 2019): the needle pass makes a
//! needle vector, the gated haystack pass turns it into a belief map, the ungated pass is
//! the needle-agnostic map; instances are the map's regions above the threshold
//! (`super::instances`). Eval mode throughout (no dropout).

use candle_core::Tensor;

use super::method::{MethodInfo, OneShot};
use super::{instances, Answer, CropBox, InferError, Input, MapAndPoint, Prototype, Result};
use crate::data::Frame;
use crate::domain::geometry::Map;
use crate::domain::{Circle, ClassId};
use crate::model::net::OneShotNet;
use crate::model::preset::ModelConfig;
use crate::modelfile::ModelCard;

pub(super) const INFO: MethodInfo = MethodInfo {
    name: "paper",
    loss_names: ["T1", "T2", "T3", "T4"],
    fine_tunes: false,
    gated: true,
    streams: false,
};

/// The needle vectors of a batch `[B, C, H, W]`, one `[1, V]` per image.
fn vectors(net: &OneShotNet, x: &Tensor) -> Result<Vec<Prototype>> {
    let v = net.needle_vector(x, None)?;
    (0..v.dim(0)?)
        .map(|i| Ok(Prototype::new(INFO.name, v.narrow(0, i, 1)?, false)))
        .collect()
}

/// The belief maps of a batch: gated by `gates` `[B, V]` row by row, or ungated (all
/// filters on) when `None`.
fn maps(net: &OneShotNet, x: &Tensor, gates: Option<&Tensor>) -> Result<Vec<Map>> {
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

impl OneShot for OneShotNet {
    fn config(&self) -> &ModelConfig {
        OneShotNet::config(self)
    }

    /// A network trained on cropped needles cuts the needle around the box, from the
    /// frame at its full resolution (a kept needle is reduced to the input size).
    fn needle_from_full_frame(&self, has_part: bool) -> bool {
        has_part
    }

    /// A network trained on cropped needles (`train --needle-crop F`) gets a box of F
    /// label-circle diameters of this frame, centred on the drawn box, in the network's
    /// aspect; one trained on whole images the box itself.
    fn crop_needle(&self, frame: &Frame, part: &CropBox, card: &ModelCard) -> Frame {
        let plain = || crate::data::prepare::crop(frame, part.x, part.y, part.width, part.height);
        let Some(factor) = card.needle_crop() else {
            return plain();
        };
        let p = &card.config.preset;
        let aspect = p.input_width as f32 / p.input_height as f32;
        let circle = Circle {
            class: ClassId(0),
            x: part.x as f32 + part.width as f32 / 2.0,
            y: part.y as f32 + part.height as f32 / 2.0,
            radius: Circle::default_radius(frame.width()),
        };
        crate::data::prepare::crop_around(frame, &circle, factor, aspect).0
    }

    fn prototype(
        &self,
        needle: &Frame,
        part: Option<&CropBox>,
        card: &ModelCard,
        input: &dyn Fn(&Frame) -> Result<Input>,
    ) -> Result<Prototype> {
        let cropped;
        let needle = match part {
            Some(c) => {
                cropped = self.crop_needle(needle, c, card);
                &cropped
            }
            None => needle,
        };
        vectors(self, input(needle)?.tensor())?
            .pop()
            .ok_or_else(|| InferError::Mismatch("the needle pass returned nothing".into()))
    }

    fn prototypes(&self, x: &Tensor) -> Result<Vec<Prototype>> {
        vectors(self, x)
    }

    fn maps_and_points(&self, x: &Tensor, prototypes: &[&Prototype]) -> Result<Vec<MapAndPoint>> {
        let vs: Vec<&Tensor> = prototypes
            .iter()
            .map(|p| p.rows_for(INFO.name))
            .collect::<Result<_>>()?;
        let gates = Tensor::cat(&vs, 0)?.to_device(x.device())?;
        Ok(maps(self, x, Some(&gates))?
            .into_iter()
            .map(|m| (m, None))
            .collect())
    }

    fn answer(
        &self,
        input: &Input,
        prototypes: &[&Prototype],
        threshold: f32,
    ) -> Result<Vec<Answer>> {
        prototypes
            .iter()
            .map(|p| {
                let (belief, _) = self
                    .maps_and_points(input.tensor(), &[p])?
                    .pop()
                    .ok_or_else(|| InferError::Mismatch("the pass returned no map".into()))?;
                let instances =
                    instances::in_frame(&belief, threshold, input.scale(), input.frame_size());
                Ok(Answer { belief, instances })
            })
            .collect()
    }

    /// The ungated map's regions (their pickup points).
    fn candidates(&self, x: &Tensor) -> Result<Vec<Vec<(f32, f32)>>> {
        Ok(maps(self, x, None)?
            .iter()
            .map(|m| {
                instances::regions(m, super::MATCH_THRESHOLD)
                    .into_iter()
                    .map(|r| (r.x, r.y))
                    .collect()
            })
            .collect())
    }

    fn baselines(&self, x: &Tensor) -> Result<Vec<Map>> {
        maps(self, x, None)
    }

    fn paper_net(&self) -> Option<&OneShotNet> {
        Some(self)
    }
}
