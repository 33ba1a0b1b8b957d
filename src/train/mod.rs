//! Training: loading samples, pair sampling, the loop (the network's four tasks and their
//! weighting), the saveable Adam, crash-safe checkpoints and exact resume. Progress is a
//! stream of [`TrainEvent`]s given to a callback: this module never prints; the CLI, the
//! terminal app and the web page all render the same events.

pub mod adam;
pub mod checkpoint;
pub mod events;
pub mod run;
pub mod sampler;
pub mod samples;

use serde::{Deserialize, Serialize};

pub use events::TrainEvent;

/// The run folder's event log, one JSON object per line (appended across resumes).
pub const EVENTS_FILE: &str = "events.jsonl";
pub use run::{train, EvalHook, TrainOutcome};
pub use samples::{Sample, TrainSet};

use crate::model::preset::{Channels, Preset};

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
    #[error("{0}")]
    Model(#[from] crate::model::ModelError),
    #[error("{0}")]
    Io(String),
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
    /// "1", "1-3", "1-4", or a list like "1,2,4".
    pub tasks: String,
    /// "aux" (the paper's auxiliary network), "kgc" (the code's variance weighting) or "equal".
    pub weighting: String,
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
            tasks: "1-4".into(),
            weighting: "aux".into(),
            holdout: Vec::new(),
            seed: 1,
            checkpoint_every: 500,
            keep_checkpoints: 2,
            split_seed: default_split_seed(),
            needle_crop: None,
            switch_pairs: false,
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
        let tasks = self
            .tasks
            .parse::<crate::model::losses::TaskSet>()
            .map_err(|e| TrainError::Config(format!("--tasks: {e}")))?;
        self.weighting
            .parse::<crate::model::weighting::Weighting>()
            .map_err(|e| TrainError::Config(format!("--weighting: {e}")))?;
        self.preset.validate()?;
        if self.preset.similarity_loss.is_some() && !tasks.t1 {
            return Err(TrainError::Config(
                "--similarity-loss needs task 1: it is computed in Task 1's gated haystack pass"
                    .into(),
            ));
        }
        Ok(())
    }
}
