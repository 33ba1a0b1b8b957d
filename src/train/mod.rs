//! Training: its settings and their one mapping to a configuration ([`settings`]), loading
//! samples, pair sampling, the loop (the network's four tasks and their weighting), the
//! saveable Adam, crash-safe checkpoints and exact resume, and a whole run in the workspace
//! from prepared row to registered model file ([`runs`], shared by `needle train` and the
//! engine's jobs). Progress is a stream of [`TrainEvent`]s given to a callback: this module
//! never prints; the CLI, the terminal app and the web page all render the same events.

pub mod adam;
pub mod checkpoint;
pub mod compare;
pub mod episodes;
pub mod events;
pub mod methods;
pub mod paper;
pub mod run;
pub mod runs;
pub mod sampler;
pub mod samples;
pub mod settings;
pub mod shared;
pub mod stream;

use serde::{Deserialize, Serialize};

pub use events::TrainEvent;

/// The run folder's event log, one JSON object per line (appended across resumes).
pub const EVENTS_FILE: &str = "events.jsonl";
pub use run::{train, EvalHook, TrainOutcome};
pub use runs::{
    execute_run, prepare_new_run, prepare_resume, register_file, RunEnd, RunParams, TrainData,
};
pub use samples::{Sample, TrainSet};
pub use settings::TrainSettings;

use crate::model::losses::TaskSet;
use crate::model::preset::{Channels, Preset};
use crate::model::weighting::Weighting;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("{0}")]
    Data(String),
    #[error("{0}")]
    Config(String),
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error("the loss became NaN at iteration {0}: lower the learning rate or check the data")]
    NotFinite(u64),
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Model(#[from] crate::model::ModelError),
    #[error("{0}")]
    Io(String),
    /// A frame the model cannot take (see `infer`).
    #[error(transparent)]
    Infer(#[from] crate::infer::InferError),
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
    #[error(transparent)]
    Workspace(#[from] crate::workspace::WorkspaceError),
    #[error(transparent)]
    ModelFile(#[from] crate::modelfile::ModelFileError),
}

impl TrainError {
    /// A write for the run was refused: another trainer holds its lease now.
    pub fn is_fenced(&self) -> bool {
        matches!(
            self,
            TrainError::Store(crate::store::StoreError::Fenced { .. })
                | TrainError::Workspace(crate::workspace::WorkspaceError::Store(
                    crate::store::StoreError::Fenced { .. }
                ))
        )
    }
}

impl From<crate::data::DataError> for TrainError {
    fn from(e: crate::data::DataError) -> Self {
        TrainError::Data(e.to_string())
    }
}

/// Everything that determines a run. Stored with every checkpoint, so a resume uses the
/// same settings as the run it continues.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub preset: Preset,
    pub channels: Channels,
    pub iterations: u64,
    pub batch: usize,
    pub lr: f64,
    /// Serialised as "1", "1-3", "1-4", or a list like "1,2,4".
    pub tasks: TaskSet,
    /// Serialised as "aux" (the paper's auxiliary network), "kgc" (the code's variance
    /// weighting) or "equal".
    pub weighting: Weighting,
    /// Class names held out of training.
    pub holdout: Vec<String>,
    pub seed: u64,
    pub checkpoint_every: u64,
    pub keep_checkpoints: usize,
    /// Without a hold-out, train only on the 4/5 side of the fixed-seed 4:1 split (the
    /// 1/5 is what `needle eval` and the swap gate judge on); `None` trains on everything.
    #[serde(default = "default_split_seed")]
    pub split_seed: Option<u64>,
    /// Needles cropped around their part, `factor` circle diameters high (see
    /// `data::prepare::crop_around`), as an operator's prototype box crops them; `None`:
    /// the whole single-part image, as the paper and its code use it. The evaluation crops
    /// its needles the same way for a model trained so.
    #[serde(default)]
    pub needle_crop: Option<f32>,
    /// Switch pairs (`PairSampler::switch_batch`): every haystack of a batch is asked for
    /// two kinds it holds; `false` is the paper's independent pairs.
    #[serde(default)]
    pub switch_pairs: bool,
    /// A model file (a path, relative to the home or absolute) whose weights the run starts
    /// from instead of random ones: re-training fine-tunes the active model. Its network
    /// must be this run's (same preset and channels). Compare method only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_weights: Option<String>,
    /// Train on a stream of freshly rendered episodes (`--data synth:KINDS`) instead of
    /// labelled frames. Compare method only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stream: Option<stream::StreamSpec>,
}

fn default_split_seed() -> Option<u64> {
    Some(1)
}

impl TrainConfig {
    pub fn new(preset: Preset, channels: Channels) -> Self {
        Self {
            batch: preset.batch,
            lr: preset.lr,
            preset,
            channels,
            iterations: 4000,
            tasks: TaskSet::default(),
            weighting: Weighting::Aux,
            holdout: Vec::new(),
            seed: 1,
            checkpoint_every: 500,
            keep_checkpoints: 2,
            split_seed: default_split_seed(),
            needle_crop: None,
            switch_pairs: false,
            init_weights: None,
            stream: None,
        }
    }

    pub fn validate(&self) -> Result<(), TrainError> {
        if self.iterations == 0 {
            return Err(TrainError::Config("--iterations must be at least 1".into()));
        }
        if self.batch == 0 {
            return Err(TrainError::Config("--batch must be at least 1".into()));
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(TrainError::Config("--lr must be a positive number".into()));
        }
        if let Some(f) = self.needle_crop {
            if !(f.is_finite() && (0.5..=50.0).contains(&f)) {
                return Err(TrainError::Config(
                    "--needle-crop must be between 0.5 and 50 circle diameters".into(),
                ));
            }
        }
        if self.checkpoint_every == 0 {
            return Err(TrainError::Config(
                "--checkpoint-every must be at least 1".into(),
            ));
        }
        self.preset.validate()?;
        if self.preset.similarity_loss.is_some() && !self.tasks.t1 {
            return Err(TrainError::Config(
                "--similarity-loss needs task 1: it is computed in Task 1's gated haystack pass"
                    .into(),
            ));
        }
        Ok(())
    }
}

/// The training step of `cfg`'s method, on `set` (labelled frames), or on the stream the
/// configuration names. A method that needs labelled frames refuses a run without them.
pub fn trainer<'a>(
    cfg: &TrainConfig,
    set: Option<&'a TrainSet>,
    device: &candle_core::Device,
) -> Result<Box<dyn methods::TrainStep + 'a>, TrainError> {
    let mcfg = crate::model::preset::ModelConfig {
        preset: cfg.preset.clone(),
        channels: cfg.channels,
    };
    match crate::infer::method::info(&cfg.preset).name {
        "paper" => Ok(Box::new(paper::PaperTrainer::new(cfg, &mcfg, set, device)?)),
        "compare" => Ok(Box::new(compare::CompareTrainer::new(
            cfg, &mcfg, set, device,
        )?)),
        // The match method trains its candidate head (a compare network); its backbone
        // is frozen.
        "match" => Ok(Box::new(compare::CompareTrainer::new(
            cfg, &mcfg, set, device,
        )?)),
        other => Err(TrainError::Config(format!(
            "the {other} method cannot be trained here"
        ))),
    }
}
