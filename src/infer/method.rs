//! The seam where a one-shot method plugs in: the [`OneShot`] trait that every method's
//! inference implements (`paper.rs`, `compare.rs`, `matching.rs`), and [`build`] (in the
//! parent module), the one place that turns a model's configuration into its method's
//! network.
//!
//! A new method implements [`OneShot`] in its own file of this module, adds one arm to
//! [`build`] and to [`info`], and a training step in `train::methods` (see ARCHITECTURE.md).
//! Nothing outside `infer` and the methods' own files names a method.

use candle_core::Tensor;

use super::{Answer, CropBox, Input, MapAndPoint, Prototype, Result};
use crate::data::Frame;
use crate::domain::geometry::Map;
use crate::model::net::OneShotNet;
use crate::model::preset::ModelConfig;
use crate::modelfile::ModelCard;

/// What a method's network does at inference, on batches already at the network's input
/// size (`x`: `[B, C, H, W]`). Eval mode throughout: no dropout, no gradients.
pub trait OneShot: Send + Sync {
    /// The configuration it was built for.
    fn config(&self) -> &ModelConfig;

    /// Whether the prototype of a needle with a drawn box needs the needle frame at its full
    /// resolution (the paper's network cuts the needle around the box) rather than at the
    /// network's input size.
    fn needle_from_full_frame(&self, _has_part: bool) -> bool {
        false
    }

    /// The needle image a drawn box becomes for this method (checked by the caller to lie
    /// inside the frame): by default the box itself.
    fn crop_needle(&self, frame: &Frame, part: &CropBox, _card: &ModelCard) -> Frame {
        crate::data::prepare::crop(frame, part.x, part.y, part.width, part.height)
    }

    /// A needle frame's prototype; `part` is the box around the needle's part, already
    /// checked to lie inside `needle`. `input` makes a frame the network's input.
    fn prototype(
        &self,
        needle: &Frame,
        part: Option<&CropBox>,
        card: &ModelCard,
        input: &dyn Fn(&Frame) -> Result<Input>,
    ) -> Result<Prototype>;

    /// The prototypes of a batch of whole needle images (their parts found by the method).
    fn prototypes(&self, x: &Tensor) -> Result<Vec<Prototype>>;

    /// Each image's belief map for the prototype at the same position and, where the method
    /// decides one itself, its best point in network pixels.
    fn maps_and_points(&self, x: &Tensor, prototypes: &[&Prototype]) -> Result<Vec<MapAndPoint>>;

    /// The answer for each prototype in one frame: its belief map and instances in the
    /// frame's pixels.
    fn answer(
        &self,
        input: &Input,
        prototypes: &[&Prototype],
        threshold: f32,
    ) -> Result<Vec<Answer>>;

    /// The class-agnostic candidate parts of each image, network pixels, best first.
    fn candidates(&self, x: &Tensor) -> Result<Vec<Vec<(f32, f32)>>>;

    /// The prototype's score of the parts at `points` (network pixels) of one input (the
    /// evaluation's oracle candidates); `None` for a method with no candidates to score.
    fn score_points(
        &self,
        _input: &Input,
        _points: &[(f32, f32)],
        _prototype: &Prototype,
    ) -> Result<Option<Vec<f32>>> {
        Ok(None)
    }

    /// The needle-agnostic map of each image (the baseline control).
    fn baselines(&self, x: &Tensor) -> Result<Vec<Map>>;

    /// The paper's network, for the diagnostics that look inside it (`needle eval --step0`).
    fn paper_net(&self) -> Option<&OneShotNet> {
        None
    }
}

/// What people and front ends are told about a method, without a network.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MethodInfo {
    pub name: &'static str,
    /// What the four loss slots of its training events hold.
    pub loss_names: [&'static str; 4],
    /// Whether a station's re-training starts from the active model (fine-tuning) rather
    /// than from random weights.
    pub fine_tunes: bool,
    /// Whether it takes the paper's gate, task and needle-crop options.
    pub gated: bool,
    /// Whether it can train on a stream of rendered episodes (`--data synth:KINDS`).
    pub streams: bool,
}

// The dispatch over the methods lives in the parent (`infer/mod.rs`), which may name its
// children; here they are only re-exported, so that each method imports this trait and
// nothing imports back.
pub use super::{build, info, init, random_weights};
