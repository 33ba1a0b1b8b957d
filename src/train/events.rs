//! The progress events of a training run: one stream that every front end renders.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum TrainEvent {
    Started {
        preset: String,
        iterations: u64,
        start_iteration: u64,
        pairs: usize,
        classes: Vec<String>,
        parameters: usize,
        /// What the four loss slots of the `Iteration` events hold, for the method being
        /// trained (the paper's tasks, or the compare method's terms).
        #[serde(default)]
        loss_names: [String; 4],
    },
    Iteration {
        iteration: u64,
        total: u64,
        /// Task 1..4 losses; null for tasks that are off.
        losses: [Option<f32>; 4],
        /// The weight each task got this step.
        weights: [f32; 4],
        total_loss: f32,
        /// The similarity loss (`--similarity-loss`), before its weight; absent when off.
        /// `total_loss` includes it times its weight.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        similarity_loss: Option<f32>,
        /// Mean distance (network pixels) between the Task 1 map's centroid and the
        /// needle's pickup point in the haystack.
        pickup_px: f32,
        iterations_per_second: f32,
        eta_seconds: f32,
    },
    /// A periodic evaluation (learning curves): whatever the evaluation reported.
    Eval {
        iteration: u64,
        metrics: serde_json::Value,
    },
    Checkpoint {
        iteration: u64,
        file: String,
    },
    Stopped {
        iteration: u64,
    },
    Finished {
        iterations: u64,
        seconds: f64,
        file: String,
    },
}
