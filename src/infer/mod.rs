//! The one path from an image to pickup points, for every caller: the live engine, the
//! evaluation, training (its input), the benchmark and `needle segment`. It is the one place
//! where
//! - a frame becomes the network's input ([`prepare`], [`Model::input`]);
//! - a needle becomes a prototype ([`Model::prototype`], [`crop_needle`]);
//! - a haystack becomes a belief map ([`Model::maps`], [`Model::baseline`]);
//! - a belief map becomes instances in the frame's pixels ([`Model::answer`],
//!   [`instances`]);
//!
//! and where a command finds its model ([`resolve`], [`BundledModel`]).
//!
//! A [`Model`] is a loaded one-shot method: today the paper's gated network
//! ([`crate::model::OneShotNet`], `paper.rs`). The method is a private enum, so a second
//! one plugs in here, as one more variant and its match arms in this module, and nowhere
//! else: callers hold a `Model`, an [`Input`], opaque [`Prototype`]s and [`Answer`]s.
//!
//! What it must not do: know the store's SQL, the engine's caches and swaps, or any front
//! end; train (the training loop owns the network's training passes); print.

pub mod bundled;
pub mod instances;
mod paper;
mod resolve;

use std::fmt;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::data::prepare::Prepared;
use crate::data::Frame;
use crate::domain::geometry::Map;
use crate::model::net::OneShotNet;
use crate::model::preset::{Channels, ModelConfig, Preset};
use crate::model::ModelError;
use crate::modelfile::{self, LoadedModel, ModelCard, ModelFileError};
use crate::store::{ModelRow, StoreError};
use crate::workspace::{Workspace, WorkspaceError};

pub use bundled::BundledModel;
pub use instances::Instance;
pub use resolve::{fetch_stored, resolve, resolve_in};

/// Inference's errors: one clear sentence each, with their cause kept.
#[derive(Debug, thiserror::Error)]
pub enum InferError {
    /// A model file (or the bundled model) that cannot be read, or is corrupt.
    #[error("{0}")]
    ModelFile(#[from] ModelFileError),
    #[error("{0}")]
    Model(#[from] ModelError),
    #[error("tensor error: {0}")]
    Tensor(#[from] candle_core::Error),
    #[error("the model needs depth (rgbd) but the frame has no depth image")]
    NoDepth,
    #[error(
        "the crop {}x{} at ({}, {}) does not lie inside the {}x{} frame",
        crop.width, crop.height, crop.x, crop.y, frame.0, frame.1
    )]
    Crop { crop: CropBox, frame: (u32, u32) },
    /// The caller paired inputs and prototypes that do not go together.
    #[error("{0}")]
    Mismatch(String),
    #[error("the model file {} does not exist", .0.display())]
    NoSuchFile(PathBuf),
    #[error("there is no model {id}: the home {} has no store", home.display())]
    NoStore { id: i64, home: PathBuf },
    /// `--model ID` names no model of the store.
    #[error("{0}")]
    UnknownModel(#[source] StoreError),
    #[error("no model: train one with needle train (or pass --model)")]
    NoModel,
    #[error(
        "the model file of model {id} has sha256 {found} but the workspace recorded {recorded}"
    )]
    NotAsRecorded {
        id: i64,
        found: String,
        recorded: String,
    },
    #[error("{0}")]
    Store(#[from] StoreError),
    #[error("{0}")]
    Workspace(#[from] WorkspaceError),
}

impl InferError {
    /// The user named something that is not there or is not a model, or gave an image the
    /// model cannot take (the CLI's exit code 2), rather than a failure of the machine.
    pub fn is_bad_input(&self) -> bool {
        matches!(
            self,
            InferError::ModelFile(_)
                | InferError::NoDepth
                | InferError::Crop { .. }
                | InferError::NoSuchFile(_)
                | InferError::NoStore { .. }
                | InferError::UnknownModel(_)
                | InferError::NoModel
        )
    }
}

pub type Result<T, E = InferError> = std::result::Result<T, E>;

/// A box in frame pixels: the part of a frame that shows the needle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct CropBox {
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
}

impl CropBox {
    /// It lies inside `frame` and is not empty.
    pub fn check(&self, frame: &Frame) -> Result<()> {
        let (w, h) = (frame.width(), frame.height());
        let ok = self.width > 0
            && self.height > 0
            && self.x.checked_add(self.width).is_some_and(|r| r <= w)
            && self.y.checked_add(self.height).is_some_and(|b| b <= h);
        if ok {
            Ok(())
        } else {
            Err(InferError::Crop {
                crop: *self,
                frame: (w, h),
            })
        }
    }
}

/// What a model takes in: its input size and channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InputSpec {
    pub width: usize,
    pub height: usize,
    pub channels: Channels,
}

impl InputSpec {
    pub fn of(cfg: &ModelConfig) -> Self {
        Self::of_preset(&cfg.preset, cfg.channels)
    }

    pub fn of_preset(preset: &Preset, channels: Channels) -> Self {
        Self {
            width: preset.input_width,
            height: preset.input_height,
            channels,
        }
    }
}

/// A frame as the network takes it: the normalised tensor `[1, C, H, W]` and the scale
/// back to the frame's pixels.
#[derive(Debug, Clone)]
pub struct Input {
    tensor: Tensor,
    /// Network pixels per frame pixel.
    scale: (f32, f32),
}

impl Input {
    /// The input of a frame already at network resolution (`data::prepare`): colour, and
    /// depth where the spec takes it. The one place pixels are normalised for the network.
    pub fn from_prepared(p: &Prepared, spec: &InputSpec, device: &Device) -> Result<Self> {
        let depth = match spec.channels {
            Channels::Rgbd => Some(p.depth.as_deref().ok_or(InferError::NoDepth)?),
            Channels::Rgb => None,
        };
        let tensor = crate::model::net::input_tensor(
            &p.rgb,
            depth,
            p.width,
            p.height,
            spec.channels,
            device,
        )?;
        Ok(Self {
            tensor,
            scale: (p.sx, p.sy),
        })
    }

    /// An input from a tensor made elsewhere (tests of the evaluation).
    #[cfg(test)]
    pub(crate) fn from_tensor(tensor: Tensor, scale: (f32, f32)) -> Self {
        Self { tensor, scale }
    }

    /// `[1, C, H, W]`.
    pub fn tensor(&self) -> &Tensor {
        &self.tensor
    }

    pub fn into_tensor(self) -> Tensor {
        self.tensor
    }

    /// Network pixels per frame pixel (x, y).
    pub fn scale(&self) -> (f32, f32) {
        self.scale
    }
}

/// A frame at the spec's size: the network's input, and the prepared pixels (for pictures
/// and for mapping labels into network pixels).
pub fn prepare(frame: &Frame, spec: &InputSpec, device: &Device) -> Result<(Input, Prepared)> {
    let p = crate::data::prepare::prepare(frame, spec.width, spec.height);
    let input = Input::from_prepared(&p, spec, device)?;
    Ok((input, p))
}

/// A needle as a model compares it with haystacks: opaque, cheap to clone, valid only with
/// the model that made it.
#[derive(Debug, Clone)]
pub struct Prototype(Proto);

#[derive(Debug, Clone)]
enum Proto {
    /// The paper's needle vector, `[1, V]`.
    Vector(Tensor),
}

impl Prototype {
    /// A prototype that is just this vector (the evaluation's test doubles).
    pub fn from_vector(v: Vec<f32>) -> Result<Self> {
        let n = v.len();
        Ok(Self(Proto::Vector(Tensor::from_vec(
            v,
            (1, n),
            &Device::Cpu,
        )?)))
    }

    /// The prototype as one vector (what the evaluation's retrieval compares).
    pub fn vector(&self) -> Result<Vec<f32>> {
        match &self.0 {
            Proto::Vector(t) => Ok(t.flatten_all()?.to_vec1::<f32>()?),
        }
    }
}

/// A model's answer for one prototype in one frame.
#[derive(Debug, Clone)]
pub struct Answer {
    /// The belief map at network resolution, values in 0..1.
    pub belief: Map,
    /// The parts found, in the frame's pixels, best first. The method decides them.
    pub instances: Vec<Instance>,
}

/// Where a model came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Source {
    /// A model file named by its path.
    File(PathBuf),
    /// A model registered in the workspace's store.
    Stored {
        id: i64,
        file: String,
        run_id: Option<i64>,
    },
    /// The bundled model: the built-in one (`None`) or a file standing in for it.
    Bundled(Option<PathBuf>),
    /// A network that is in no file (training's learning curves, the benchmark).
    Unsaved,
}

impl fmt::Display for Source {
    /// For people and reports: "model 3 (models/model-ab12.safetensors)", a path,
    /// "bundled (...)".
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Source::File(p) => write!(f, "{}", p.display()),
            Source::Stored { id, file, .. } => write!(f, "model {id} ({file})"),
            Source::Bundled(Some(p)) => write!(f, "bundled ({})", p.display()),
            Source::Bundled(None) => f.write_str("bundled (built in)"),
            Source::Unsaved => f.write_str("unsaved network"),
        }
    }
}

/// The one-shot methods. Adding one: a variant here, and an arm in each `match` of this
/// module.
enum Net {
    /// The paper's gated Siamese network.
    Paper(OneShotNet),
}

/// A loaded model: the method's network, its card, where it came from, its device.
pub struct Model {
    net: Net,
    card: ModelCard,
    source: Source,
    device: Device,
}

impl Model {
    pub(crate) fn from_loaded(m: LoadedModel, source: Source, device: &Device) -> Self {
        Self {
            net: Net::Paper(m.net),
            card: m.card,
            source,
            device: device.clone(),
        }
    }

    /// A model file (its card beside it), checked: sha256, shapes, finite weights.
    pub fn load_file(path: &Path, device: &Device) -> Result<Self> {
        Ok(Self::from_loaded(
            modelfile::load(path, device)?,
            Source::File(path.to_path_buf()),
            device,
        ))
    }

    /// A model of the store: its file under the home, checked, and its hash the one the
    /// store recorded.
    pub fn load_stored(ws: &Workspace, row: &ModelRow, device: &Device) -> Result<Self> {
        let path = ws.path(&row.file)?;
        let m = modelfile::load(&path, device)?;
        if m.card.sha256 != row.sha256 {
            return Err(InferError::NotAsRecorded {
                id: row.id,
                found: m.card.sha256,
                recorded: row.sha256.clone(),
            });
        }
        Ok(Self::from_loaded(
            m,
            Source::Stored {
                id: row.id,
                file: row.file.clone(),
                run_id: row.training_run_id,
            },
            device,
        ))
    }

    /// The paper's network as it stands, in no file (training's learning curves, the
    /// benchmark): a card with its configuration only, no hash.
    pub fn unsaved(net: &OneShotNet, device: &Device) -> Self {
        let card = ModelCard {
            format: modelfile::CARD_FORMAT.into(),
            version: 1,
            config: net.config().clone(),
            classes: Vec::new(),
            iterations: 0,
            training: serde_json::Value::Null,
            metrics: serde_json::Value::Null,
            sha256: String::new(),
            created_ms: 0,
        };
        Self {
            net: Net::Paper(net.clone()),
            card,
            source: Source::Unsaved,
            device: device.clone(),
        }
    }

    pub fn card(&self) -> &ModelCard {
        &self.card
    }

    pub fn config(&self) -> &ModelConfig {
        &self.card.config
    }

    /// The weights' sha256 (checked against the card when loaded).
    pub fn sha256(&self) -> &str {
        &self.card.sha256
    }

    pub fn source(&self) -> &Source {
        &self.source
    }

    /// How people and reports name it (see [`Source`]).
    pub fn label(&self) -> String {
        self.source.to_string()
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn input_spec(&self) -> InputSpec {
        InputSpec::of(&self.card.config)
    }

    /// Whether its input has a depth channel.
    pub fn needs_depth(&self) -> bool {
        self.card.config.channels == Channels::Rgbd
    }

    /// A frame as this model's input.
    pub fn input(&self, frame: &Frame) -> Result<Input> {
        Ok(prepare(frame, &self.input_spec(), &self.device)?.0)
    }

    /// A needle image's prototype: with `part`, the needle is first cropped to it as
    /// [`crop_needle`] does.
    pub fn prototype(&self, needle: &Frame, part: Option<&CropBox>) -> Result<Prototype> {
        let cropped;
        let needle = match part {
            Some(c) => {
                cropped = crop_needle(needle, c, Some(self))?;
                &cropped
            }
            None => needle,
        };
        let x = self.input(needle)?;
        self.prototypes(&[&x])?
            .pop()
            .ok_or_else(|| InferError::Mismatch("the needle pass returned nothing".into()))
    }

    /// The prototypes of many needles' inputs at once (one forward pass), in order.
    pub fn prototypes(&self, needles: &[&Input]) -> Result<Vec<Prototype>> {
        if needles.is_empty() {
            return Ok(Vec::new());
        }
        let x = batch(needles)?;
        match &self.net {
            Net::Paper(net) => Ok(paper::vectors(net, &x)?
                .into_iter()
                .map(|v| Prototype(Proto::Vector(v)))
                .collect()),
        }
    }

    /// The belief map of each input for the prototype at the same position, in batches of
    /// however many are given (the evaluation's batched form of [`Model::answer`]).
    pub fn maps(&self, inputs: &[&Input], prototypes: &[&Prototype]) -> Result<Vec<Map>> {
        if inputs.len() != prototypes.len() {
            return Err(InferError::Mismatch(format!(
                "{} prototypes for {} inputs",
                prototypes.len(),
                inputs.len()
            )));
        }
        if inputs.is_empty() {
            return Ok(Vec::new());
        }
        let x = batch(inputs)?;
        match &self.net {
            Net::Paper(net) => {
                let vs: Vec<&Tensor> = prototypes
                    .iter()
                    .map(|p| match &p.0 {
                        Proto::Vector(v) => v,
                    })
                    .collect();
                let gates = Tensor::cat(&vs, 0)?.to_device(&self.device)?;
                paper::maps(net, &x, Some(&gates))
            }
        }
    }

    /// The answer for each prototype in one frame: the belief map and the instances, in
    /// frame pixels, the method finds in it (regions above `threshold` for the paper's
    /// network).
    pub fn answer(
        &self,
        input: &Input,
        prototypes: &[&Prototype],
        threshold: f32,
    ) -> Result<Vec<Answer>> {
        prototypes
            .iter()
            .map(|p| {
                let belief = self
                    .maps(&[input], &[p])?
                    .pop()
                    .ok_or_else(|| InferError::Mismatch("the pass returned no map".into()))?;
                let instances = match &self.net {
                    Net::Paper(_) => instances::in_frame(&belief, threshold, input.scale()),
                };
                Ok(Answer { belief, instances })
            })
            .collect()
    }

    /// The needle-agnostic map of a frame (the evaluation's baseline control: it cannot
    /// depend on any needle).
    pub fn baseline(&self, input: &Input) -> Result<Map> {
        self.baselines(&[input])?
            .pop()
            .ok_or_else(|| InferError::Mismatch("the pass returned no map".into()))
    }

    /// [`Model::baseline`] of many inputs in one pass.
    pub fn baselines(&self, inputs: &[&Input]) -> Result<Vec<Map>> {
        if inputs.is_empty() {
            return Ok(Vec::new());
        }
        let x = batch(inputs)?;
        match &self.net {
            Net::Paper(net) => paper::maps(net, &x, None),
        }
    }
}

fn batch(inputs: &[&Input]) -> Result<Tensor> {
    let xs: Vec<&Tensor> = inputs.iter().map(|i| &i.tensor).collect();
    Ok(Tensor::cat(&xs, 0)?)
}

/// The needle image for a box an operator drew around a part (checked to lie inside the
/// frame), as `model` wants its needles: the paper's network trained on needles cropped
/// around their part (`train --needle-crop F`) gets a box of F label-circle diameters of
/// this frame, centred on the drawn box, so the part has the size and place it learned;
/// otherwise (or with no model) the drawn box itself.
pub fn crop_needle(frame: &Frame, part: &CropBox, model: Option<&Model>) -> Result<Frame> {
    part.check(frame)?;
    let plain = || crate::data::prepare::crop(frame, part.x, part.y, part.width, part.height);
    let Some(m) = model else {
        return Ok(plain());
    };
    match &m.net {
        Net::Paper(_) => Ok(paper::crop_needle(frame, part, &m.card).unwrap_or_else(plain)),
    }
}

#[cfg(test)]
mod tests;
