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
//! A [`Model`] is a loaded one-shot method behind one trait, [`OneShot`] (`method.rs`): the
//! paper's gated network (`paper.rs`) and the compare method (`compare.rs`). A method plugs
//! in there and nowhere else: callers hold a `Model`, an [`Input`], opaque [`Prototype`]s
//! and [`Answer`]s, and learn what a method is called and reports from [`MethodInfo`].
//!
//! What it must not do: know the store's SQL, the engine's caches and swaps, or any front
//! end; train (the training loop owns the network's training passes); print.

pub mod bundled;
pub mod compare;
pub mod instances;
pub mod matching;
pub mod method;
mod paper;
mod resolve;

use std::fmt;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use crate::data::prepare::Prepared;
use crate::data::Frame;
use crate::domain::geometry::Map;
use crate::model::net::OneShotNet;
use crate::model::preset::{Channels, Method, ModelConfig, Preset};
use crate::model::ModelError;
use crate::modelfile::{self, LoadedModel, ModelCard, ModelFileError};
use crate::store::{ModelRow, StoreError};
use crate::workspace::{Workspace, WorkspaceError};

pub use bundled::BundledModel;
pub use instances::Instance;
pub use method::{MethodInfo, OneShot};
pub use resolve::{fetch_stored, resolve, resolve_in};

/// Inference's errors: one clear sentence each, with their cause kept.
#[derive(Debug, thiserror::Error)]
pub enum InferError {
    /// A model file (or the bundled model) that cannot be read, or is corrupt.
    #[error(transparent)]
    ModelFile(#[from] ModelFileError),
    #[error(transparent)]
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
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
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
    /// The frame's own size, pixels.
    frame: (u32, u32),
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
        let size = |n: usize, s: f32| {
            if s > 0.0 {
                (n as f32 / s).round() as u32
            } else {
                0
            }
        };
        Ok(Self {
            tensor,
            scale: (p.sx, p.sy),
            frame: (size(p.width, p.sx), size(p.height, p.sy)),
        })
    }

    /// An input from a tensor made elsewhere (tests of the evaluation).
    #[cfg(test)]
    pub(crate) fn from_tensor(tensor: Tensor, scale: (f32, f32)) -> Self {
        let (_, _, h, w) = tensor.dims4().unwrap_or((1, 1, 1, 1));
        let frame = ((w as f32 / scale.0) as u32, (h as f32 / scale.1) as u32);
        Self {
            tensor,
            scale,
            frame,
        }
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

    /// The size of the frame it was made from (width, height): where its instances lie.
    pub fn frame_size(&self) -> (u32, u32) {
        self.frame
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
/// the method that made it. One row per example of the class (`[P, D]`): the method reads
/// them (`method.rs`), callers only combine them.
#[derive(Debug, Clone)]
pub struct Prototype {
    /// The method that made it ([`method::MethodInfo::name`]).
    method: &'static str,
    rows: Tensor,
    /// Whether a class's examples stack (few-shot: a candidate is scored by its best row)
    /// or the newest replaces the others (a method with one needle per query).
    stacks: bool,
}

impl Prototype {
    /// A prototype of `method` from its rows `[P, D]`.
    pub(crate) fn new(method: &'static str, rows: Tensor, stacks: bool) -> Self {
        Self {
            method,
            rows,
            stacks,
        }
    }

    /// A prototype that is just this vector (the evaluation's test doubles).
    pub fn from_vector(v: Vec<f32>) -> Result<Self> {
        let n = v.len();
        Ok(Self::new(
            "vector",
            Tensor::from_vec(v, (1, n), &Device::Cpu)?,
            false,
        ))
    }

    /// Its rows, when `method` made it; a clear mismatch otherwise.
    pub(crate) fn rows_for(&self, method: &'static str) -> Result<&Tensor> {
        if self.method == method {
            Ok(&self.rows)
        } else {
            Err(InferError::Mismatch(format!(
                "a prototype of the {} method given to a {method} model",
                self.method
            )))
        }
    }

    /// The prototype as one vector (what the evaluation's retrieval compares): its first
    /// example's row.
    pub fn vector(&self) -> Result<Vec<f32>> {
        Ok(self.rows.get(0)?.to_vec1::<f32>()?)
    }

    /// How many examples it holds (1 unless [`Prototype::combine`]d).
    pub fn examples(&self) -> usize {
        self.rows.dim(0).unwrap_or(1)
    }

    /// One prototype from several examples of a class (few-shot, the paper's future work):
    /// a method that stacks them scores a candidate by its best match among them; the
    /// paper's network, which has one needle vector per query, keeps the newest (the last).
    /// `None` for no examples or a mix of methods.
    pub fn combine(examples: &[&Prototype]) -> Option<Prototype> {
        let last = examples.last()?;
        if examples.iter().any(|p| p.method != last.method) {
            return None;
        }
        if !last.stacks {
            return Some((*last).clone());
        }
        let rows: Vec<&Tensor> = examples.iter().map(|p| &p.rows).collect();
        let t = Tensor::cat(&rows, 0).ok()?;
        Some(Prototype::new(last.method, t, true))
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

/// A loaded model: the method's network, its card, where it came from, its device.
pub struct Model {
    net: Box<dyn OneShot>,
    card: ModelCard,
    source: Source,
    device: Device,
}

impl Model {
    /// A model from its card and weights (checked: the method's network must take every
    /// tensor, with its shape; the weights finite).
    pub(crate) fn from_loaded(m: LoadedModel, source: Source, device: &Device) -> Result<Self> {
        let name = source.to_string();
        let bad = |e: ModelError| ModelFileError::Invalid(format!("{name}: {e}"));
        let (varmap, net) = method::build(&m.card.config, device).map_err(bad)?;
        crate::model::weights::load_safetensors(&varmap, &m.weights).map_err(bad)?;
        Ok(Self {
            net,
            card: m.card,
            source,
            device: device.clone(),
        })
    }

    /// A model file (its card beside it), checked: sha256, shapes, finite weights.
    pub fn load_file(path: &Path, device: &Device) -> Result<Self> {
        Self::from_loaded(
            modelfile::load(path)?,
            Source::File(path.to_path_buf()),
            device,
        )
    }

    /// A model of the store: its file under the home, checked, and its hash the one the
    /// store recorded.
    pub fn load_stored(ws: &Workspace, row: &ModelRow, device: &Device) -> Result<Self> {
        let path = ws.path(&row.file)?;
        let m = modelfile::load(&path)?;
        if m.card.sha256 != row.sha256 {
            return Err(InferError::NotAsRecorded {
                id: row.id,
                found: m.card.sha256,
                recorded: row.sha256.clone(),
            });
        }
        Self::from_loaded(
            m,
            Source::Stored {
                id: row.id,
                file: row.file.clone(),
                run_id: row.training_run_id,
            },
            device,
        )
    }

    /// A network as it stands, in no file (training's learning curves, the benchmark): a
    /// card with its configuration only, no hash.
    pub fn unsaved(net: Box<dyn OneShot>, device: &Device) -> Self {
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
            net,
            card,
            source: Source::Unsaved,
            device: device.clone(),
        }
    }

    /// A network of `cfg` with these weights (safetensors), in no file.
    pub fn from_weights(cfg: &ModelConfig, weights: &[u8], device: &Device) -> Result<Self> {
        let (varmap, net) = method::build(cfg, device)?;
        crate::model::weights::load_safetensors(&varmap, weights)?;
        Ok(Self::unsaved(net, device))
    }

    /// The paper's network, for the diagnostics that look inside it (`needle eval
    /// --step0`); `None` for another method.
    pub fn paper_net(&self) -> Option<&OneShotNet> {
        self.net.paper_net()
    }

    /// Its method, described.
    pub fn method(&self) -> MethodInfo {
        method::info(&self.card.config.preset)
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

    /// Whether the prototype of a needle with a drawn box needs the needle frame at its full
    /// resolution (a method that cuts the needle around the box) rather than the frame at
    /// the model's input size.
    pub fn needle_from_full_frame(&self, has_part: bool) -> bool {
        self.net.needle_from_full_frame(has_part)
    }

    /// A needle image's prototype: with `part`, the box around the needle's part (checked
    /// to lie inside the needle), which the method uses as it was trained to (the paper's
    /// network crops the needle to it, see [`crop_needle`]).
    pub fn prototype(&self, needle: &Frame, part: Option<&CropBox>) -> Result<Prototype> {
        if let Some(c) = part {
            c.check(needle)?;
        }
        self.net
            .prototype(needle, part, &self.card, &|f| self.input(f))
    }

    /// The prototypes of many needles' inputs at once (one forward pass), in order.
    pub fn prototypes(&self, needles: &[&Input]) -> Result<Vec<Prototype>> {
        if needles.is_empty() {
            return Ok(Vec::new());
        }
        self.net.prototypes(&batch(needles)?)
    }

    /// The belief map of each input for the prototype at the same position, in batches of
    /// however many are given (the evaluation's batched form of [`Model::answer`]).
    pub fn maps(&self, inputs: &[&Input], prototypes: &[&Prototype]) -> Result<Vec<Map>> {
        Ok(self
            .maps_and_points(inputs, prototypes)?
            .into_iter()
            .map(|(m, _)| m)
            .collect())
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
        self.net.answer(input, prototypes, threshold)
    }

    /// The best point of each input's answer for the prototype at the same position, in
    /// network pixels, where the method decides one itself (the compare method: its best
    /// candidate); `None` for a method whose point is read off its map (the paper's).
    pub fn best_points(
        &self,
        inputs: &[&Input],
        prototypes: &[&Prototype],
    ) -> Result<Vec<Option<(f32, f32)>>> {
        Ok(self
            .maps_and_points(inputs, prototypes)?
            .into_iter()
            .map(|(_, p)| p)
            .collect())
    }

    /// Each input's map for the prototype at the same position and, where the method
    /// decides one itself, its best point in network pixels (the compare method: its best
    /// candidate; the paper's network: `None`, its point is read off the map). One pass.
    pub fn maps_and_points(
        &self,
        inputs: &[&Input],
        prototypes: &[&Prototype],
    ) -> Result<Vec<MapAndPoint>> {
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
        self.net.maps_and_points(&batch(inputs)?, prototypes)
    }

    /// The class-agnostic candidate parts of each input, network pixels, best first: the
    /// compare method's centre peaks, or the paper's ungated map's regions (their pickup
    /// points). What the evaluation's no-learning matcher ranks.
    pub fn candidates(&self, inputs: &[&Input]) -> Result<Vec<Vec<(f32, f32)>>> {
        if inputs.is_empty() {
            return Ok(Vec::new());
        }
        self.net.candidates(&batch(inputs)?)
    }

    /// The prototype's score of the parts at `points` (network pixels) of one input: the
    /// evaluation's oracle candidates (the true parts). `None` for a method with no
    /// candidates to score (the paper's network).
    pub fn score_points(
        &self,
        input: &Input,
        points: &[(f32, f32)],
        prototype: &Prototype,
    ) -> Result<Option<Vec<f32>>> {
        if points.is_empty() {
            return Ok(self
                .net
                .score_points(input, points, prototype)?
                .map(|_| Vec::new()));
        }
        self.net.score_points(input, points, prototype)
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
        self.net.baselines(&batch(inputs)?)
    }
}

/// A belief map and, where the method decides one itself, its best point (network pixels).
pub type MapAndPoint = (Map, Option<(f32, f32)>);

/// The compare method's belief maps for the evaluation show the candidates whose match
/// score is above this (the engine passes its own threshold to [`Model::answer`]).
pub const MATCH_THRESHOLD: f32 = 0.5;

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
    Ok(match model {
        Some(m) => m.net.crop_needle(frame, part, &m.card),
        None => crate::data::prepare::crop(frame, part.x, part.y, part.width, part.height),
    })
}

/// The method of a preset, described.
pub fn info(preset: &Preset) -> MethodInfo {
    match preset.method() {
        Method::Paper => paper::INFO,
        Method::Compare => compare::INFO,
        Method::Match => matching::INFO,
    }
}

/// The network of `cfg`'s method, with its variables in a new `VarMap` (random init
/// pending: fill them from a file or a checkpoint).
pub fn build(
    cfg: &ModelConfig,
    device: &Device,
) -> std::result::Result<(VarMap, Box<dyn OneShot>), ModelError> {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
    let net: Box<dyn OneShot> = match cfg.preset.method() {
        Method::Paper => Box::new(OneShotNet::new(cfg, vb)?),
        Method::Compare => Box::new(crate::model::compare::CompareNet::new(cfg, vb)?),
        Method::Match => Box::new(matching::MatchNet::new(cfg, vb)?),
    };
    Ok((varmap, net))
}

/// Seeded random initial weights for the variables of [`build`]'s network (each method's
/// own initialisation, as its training starts).
pub fn init(cfg: &ModelConfig, varmap: &VarMap, seed: u64) -> std::result::Result<(), ModelError> {
    match cfg.preset.method() {
        Method::Paper => crate::model::net::init_weights(varmap, seed),
        // The match method's only variables are its candidate head's (the backbone is
        // frozen and built in).
        Method::Compare | Method::Match => crate::model::compare::init_weights(varmap, seed),
    }
}

/// The weights (safetensors) of a freshly initialised network of `cfg` from `seed`: what a
/// run starts from before its first step (tests and benchmarks make models this way).
pub fn random_weights(
    cfg: &ModelConfig,
    seed: u64,
    device: &Device,
) -> std::result::Result<Vec<u8>, ModelError> {
    let (varmap, _) = build(cfg, device)?;
    init(cfg, &varmap, seed)?;
    crate::model::weights::to_safetensors(&varmap)
}

#[cfg(test)]
mod tests;
