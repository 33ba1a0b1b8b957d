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
pub mod compare;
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
use crate::model::compare::CompareNet;
use crate::model::net::OneShotNet;
use crate::model::preset::{Channels, ModelConfig, Preset};
use crate::model::ModelError;
use crate::modelfile::{self, LoadedModel, ModelCard, ModelFileError, Network};
use crate::store::{ModelRow, StoreError};
use crate::workspace::{Workspace, WorkspaceError};

pub use bundled::BundledModel;
pub use instances::Instance;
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
    /// The compare method's embeddings of the needle's part, `[P, D]`: one row per
    /// example of the class (few-shot), a candidate scored by its best row.
    Embedding(Tensor),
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

    /// The prototype as one vector (what the evaluation's retrieval compares): the
    /// paper's needle vector, or the compare method's embedding (the first example's).
    pub fn vector(&self) -> Result<Vec<f32>> {
        match &self.0 {
            Proto::Vector(t) => Ok(t.flatten_all()?.to_vec1::<f32>()?),
            Proto::Embedding(t) => Ok(t.get(0)?.to_vec1::<f32>()?),
        }
    }

    /// How many examples it holds (1 unless [`Prototype::combine`]d).
    pub fn examples(&self) -> usize {
        match &self.0 {
            Proto::Vector(_) => 1,
            Proto::Embedding(t) => t.dim(0).unwrap_or(1),
        }
    }

    /// One prototype from several examples of a class (few-shot, the paper's future work):
    /// the compare method scores a candidate by its best match among them; the paper's
    /// network, which has one needle vector per query, keeps the newest (the last).
    /// `None` for no examples or a mix of methods.
    pub fn combine(examples: &[&Prototype]) -> Option<Prototype> {
        let last = examples.last()?;
        match &last.0 {
            Proto::Vector(_) => Some((*last).clone()),
            Proto::Embedding(_) => {
                let rows: Option<Vec<&Tensor>> = examples
                    .iter()
                    .map(|p| match &p.0 {
                        Proto::Embedding(t) => Some(t),
                        Proto::Vector(_) => None,
                    })
                    .collect();
                let t = Tensor::cat(&rows?, 0).ok()?;
                Some(Prototype(Proto::Embedding(t)))
            }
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
    /// Candidates from a class-agnostic centre head, compared with the needle by the
    /// cosine of pooled embeddings (`compare.rs`).
    Compare(CompareNet),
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
            net: match m.net {
                Network::Paper(n) => Net::Paper(n),
                Network::Compare(n) => Net::Compare(n),
            },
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
        Self::unsaved_network(Network::Paper(net.clone()), device)
    }

    /// A network of either method as it stands, in no file (see [`Model::unsaved`]).
    pub fn unsaved_network(net: Network, device: &Device) -> Self {
        let config = match &net {
            Network::Paper(n) => n.config().clone(),
            Network::Compare(n) => n.config().clone(),
        };
        let card = ModelCard {
            format: modelfile::CARD_FORMAT.into(),
            version: 1,
            config,
            classes: Vec::new(),
            iterations: 0,
            training: serde_json::Value::Null,
            metrics: serde_json::Value::Null,
            sha256: String::new(),
            created_ms: 0,
        };
        Self {
            net: match net {
                Network::Paper(n) => Net::Paper(n),
                Network::Compare(n) => Net::Compare(n),
            },
            card,
            source: Source::Unsaved,
            device: device.clone(),
        }
    }

    /// The paper's network, for the diagnostics that look inside it (`needle eval
    /// --step0`); `None` for another method.
    pub fn paper_net(&self) -> Option<&OneShotNet> {
        match &self.net {
            Net::Paper(n) => Some(n),
            Net::Compare(_) => None,
        }
    }

    /// Which method it implements.
    pub fn method(&self) -> crate::model::Method {
        self.card.config.preset.method()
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
        if let Net::Compare(net) = &self.net {
            // The needle stays at the camera's scale: the whole frame is the input, the box
            // only says where the part is.
            if let Some(c) = part {
                c.check(needle)?;
            }
            let x = self.input(needle)?;
            let (sx, sy) = x.scale();
            let hint = part.map(|c| {
                (
                    (c.x as f32 + c.width as f32 / 2.0) * sx,
                    (c.y as f32 + c.height as f32 / 2.0) * sy,
                )
            });
            let e = compare::embeddings(net, x.tensor(), &[hint])?;
            return e
                .into_iter()
                .next()
                .map(|t| Prototype(Proto::Embedding(t)))
                .ok_or_else(|| InferError::Mismatch("the needle pass returned nothing".into()));
        }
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
            Net::Compare(net) => Ok(compare::embeddings(net, &x, &vec![None; needles.len()])?
                .into_iter()
                .map(|e| Prototype(Proto::Embedding(e)))
                .collect()),
        }
    }

    fn embeddings_of<'a>(prototypes: &[&'a Prototype]) -> Result<Vec<&'a Tensor>> {
        prototypes
            .iter()
            .map(|p| match &p.0 {
                Proto::Embedding(t) => Ok(t),
                Proto::Vector(_) => Err(InferError::Mismatch(
                    "a prototype of the paper's network given to a compare model".into(),
                )),
            })
            .collect()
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
                        Proto::Vector(v) => Ok(v),
                        Proto::Embedding(_) => Err(InferError::Mismatch(
                            "a prototype of a compare model given to the paper's network".into(),
                        )),
                    })
                    .collect::<Result<_>>()?;
                let gates = Tensor::cat(&vs, 0)?.to_device(&self.device)?;
                paper::maps(net, &x, Some(&gates))
            }
            Net::Compare(net) => {
                let (_, _, h, w) = x.dims4()?;
                let scored = compare::score(net, &x, &Self::embeddings_of(prototypes)?)?;
                Ok(scored
                    .iter()
                    .map(|s| compare::belief(s, MATCH_THRESHOLD, net.radius(), w, h))
                    .collect())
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
        match &self.net {
            Net::Compare(net) => {
                // One pass of the haystack for every prototype: the candidates do not
                // depend on the needle, only their scores do.
                let embs = Self::embeddings_of(prototypes)?;
                let f = net.forward(input.tensor())?;
                let (_, _, h, w) = input.tensor().dims4()?;
                embs.iter()
                    .map(|e| {
                        let s = compare::score_features(net, &f, 0, e)?;
                        Ok(Answer {
                            belief: compare::belief(&s, threshold, net.radius(), w, h),
                            instances: compare::instances(
                                &s,
                                threshold,
                                net.radius(),
                                input.scale(),
                            ),
                        })
                    })
                    .collect()
            }
            Net::Paper(_) => prototypes
                .iter()
                .map(|p| {
                    let belief = self
                        .maps(&[input], &[p])?
                        .pop()
                        .ok_or_else(|| InferError::Mismatch("the pass returned no map".into()))?;
                    let instances = instances::in_frame(&belief, threshold, input.scale());
                    Ok(Answer { belief, instances })
                })
                .collect(),
        }
    }

    /// The best point of each input's answer for the prototype at the same position, in
    /// network pixels, where the method decides one itself (the compare method: its best
    /// candidate); `None` for a method whose point is read off its map (the paper's).
    pub fn best_points(
        &self,
        inputs: &[&Input],
        prototypes: &[&Prototype],
    ) -> Result<Vec<Option<(f32, f32)>>> {
        match &self.net {
            Net::Paper(_) => Ok(vec![None; inputs.len()]),
            Net::Compare(net) => {
                if inputs.is_empty() {
                    return Ok(Vec::new());
                }
                let x = batch(inputs)?;
                let scored = compare::score(net, &x, &Self::embeddings_of(prototypes)?)?;
                Ok(scored
                    .iter()
                    .map(|s| compare::best(s).map(|c| (c.candidate.x, c.candidate.y)))
                    .collect())
            }
        }
    }

    /// Each input's map for the prototype at the same position and, where the method
    /// decides one itself, its best point in network pixels (the compare method: its best
    /// candidate; the paper's network: `None`, its point is read off the map). One pass.
    pub fn maps_and_points(
        &self,
        inputs: &[&Input],
        prototypes: &[&Prototype],
    ) -> Result<Vec<MapAndPoint>> {
        match &self.net {
            Net::Paper(_) => Ok(self
                .maps(inputs, prototypes)?
                .into_iter()
                .map(|m| (m, None))
                .collect()),
            Net::Compare(net) => {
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
                let (_, _, h, w) = x.dims4()?;
                let scored = compare::score(net, &x, &Self::embeddings_of(prototypes)?)?;
                Ok(scored
                    .iter()
                    .map(|s| {
                        (
                            compare::belief(s, MATCH_THRESHOLD, net.radius(), w, h),
                            compare::best(s).map(|c| (c.candidate.x, c.candidate.y)),
                        )
                    })
                    .collect())
            }
        }
    }

    /// The class-agnostic candidate parts of each input, network pixels, best first: the
    /// compare method's centre peaks, or the paper's ungated map's regions (their pickup
    /// points). What the evaluation's no-learning matcher ranks.
    pub fn candidates(&self, inputs: &[&Input]) -> Result<Vec<Vec<(f32, f32)>>> {
        if inputs.is_empty() {
            return Ok(Vec::new());
        }
        match &self.net {
            Net::Paper(net) => {
                let x = batch(inputs)?;
                Ok(paper::maps(net, &x, None)?
                    .iter()
                    .map(|m| {
                        instances::regions(m, MATCH_THRESHOLD)
                            .into_iter()
                            .map(|r| (r.x, r.y))
                            .collect()
                    })
                    .collect())
            }
            Net::Compare(net) => Ok(compare::candidates(net, &batch(inputs)?)?
                .into_iter()
                .map(|c| c.into_iter().map(|c| (c.x, c.y)).collect())
                .collect()),
        }
    }

    /// The compare method's cosine of the prototype to the discs at `points` (network
    /// pixels) of one input: the evaluation's oracle candidates (the true parts). `None`
    /// for the paper's network, which has no candidates to score.
    pub fn score_points(
        &self,
        input: &Input,
        points: &[(f32, f32)],
        prototype: &Prototype,
    ) -> Result<Option<Vec<f32>>> {
        let Net::Compare(net) = &self.net else {
            return Ok(None);
        };
        if points.is_empty() {
            return Ok(Some(Vec::new()));
        }
        let e = Self::embeddings_of(&[prototype])?[0];
        let f = net.forward(input.tensor())?;
        let discs: Vec<crate::model::compare::Disc> = points
            .iter()
            .map(|&(x, y)| crate::model::compare::Disc { image: 0, x, y })
            .collect();
        let c = net.embed(&f, &discs, net.radius())?;
        let cos = crate::model::compare::cosine(&e.to_device(c.device())?, &c)?
            .max(0)?
            .to_vec1::<f32>()?;
        Ok(Some(cos))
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
            Net::Compare(net) => {
                let (_, _, h, w) = x.dims4()?;
                Ok(compare::candidates(net, &x)?
                    .iter()
                    .map(|c| compare::baseline(c, net.radius(), w, h))
                    .collect())
            }
        }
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
    let plain = || crate::data::prepare::crop(frame, part.x, part.y, part.width, part.height);
    let Some(m) = model else {
        return Ok(plain());
    };
    match &m.net {
        Net::Paper(_) => Ok(paper::crop_needle(frame, part, &m.card).unwrap_or_else(plain)),
        // The compare method needs no crop: [`Model::prototype`] takes the frame and the box.
        Net::Compare(_) => Ok(plain()),
    }
}

#[cfg(test)]
mod tests;
