//! The training side of the method seam: the [`TrainStep`] trait that each method's training
//! implements (`paper.rs`, `compare.rs`), and [`trainer`], the one place that picks a
//! method's step for a run. The loop around a step (resume, checkpoints, Ctrl-C, events,
//! the evaluation hook, the finish) is written once, in `run.rs`.
//!
//! A new method implements [`TrainStep`] in its own file of this module's parent, and adds
//! one arm to [`trainer`] (by the method's name, `infer::MethodInfo::name`).

use candle_core::{Device, Tensor};

use super::adam::NamedVars;
use super::TrainError;
use crate::domain::Rng;
use crate::model::weighting::LossStats;

/// What one iteration measured.
pub struct Step {
    /// The loss to minimise (its backward pass gives the gradients).
    pub total: Tensor,
    /// The four loss slots (`infer::MethodInfo::loss_names`); `None` for an unused slot.
    pub losses: [Option<f32>; 4],
    /// The weight each slot got this step.
    pub weights: [f32; 4],
    /// An extra loss reported apart (the paper's `--similarity-loss`), before its weight.
    pub similarity: Option<f32>,
    /// Mean pickup-point error of the step's haystacks, network pixels.
    pub pickup_px: f32,
}

/// One method's training: its network and whatever feeds it. The loop owns the optimizer,
/// the random generator, checkpoints and events.
pub trait TrainStep {
    /// The variables the optimizer updates, by name.
    fn vars(&self) -> NamedVars;
    /// Seeded random initial weights, then `init` (a model's weights, safetensors) over
    /// them when given: re-training starts from a trained model.
    fn init(&mut self, seed: u64, init: Option<&[u8]>) -> Result<(), TrainError>;
    /// Everything a checkpoint holds (the network and any nets only training uses).
    fn checkpoint_weights(&self) -> Result<Vec<u8>, TrainError>;
    /// Restores [`TrainStep::checkpoint_weights`].
    fn load_checkpoint(&mut self, bytes: &[u8]) -> Result<(), TrainError>;
    /// What the model file holds: the network's weights alone.
    fn model_weights(&self) -> Result<Vec<u8>, TrainError>;
    /// The network's parameter count.
    fn parameters(&self) -> usize;
    /// Called once before the first step with the iteration the run starts at, so that a
    /// source that is a function of its position continues where it was.
    fn skip_to(&mut self, _iteration: u64) {}
    /// How many distinct pairs it draws from (0: a stream) and the classes it shows, for the
    /// run's `Started` event.
    fn started(&self) -> (usize, Vec<String>);
    /// The classes the trained model knows (its card).
    fn classes(&self) -> Vec<String>;
    /// One iteration's losses; `stats` are the running loss statistics (the paper's
    /// weightings read them).
    fn step(&mut self, rng: &mut Rng, stats: &LossStats) -> Result<Step, TrainError>;
    /// The network as it stands, for the evaluation hook (eval mode).
    fn model(&self, device: &Device) -> crate::infer::Model;
    /// Salt of the run's random generator: each method keeps its own stream of draws.
    fn rng_salt(&self) -> u64;
}

// The dispatch over the methods is in the parent (`train/mod.rs`), which may name its
// children; it is re-exported here beside the trait.
pub use super::trainer;
