//! The training screen: the run's progress and losses, how its model fared at the gate,
//! and starting or cancelling a run.

use std::collections::VecDeque;

use super::{Action, App, Confirm, Effect, Msg};
use crate::engine::EngineEvent;
use crate::train::TrainEvent;

pub(super) const KEYS: &[(&str, &str)] = &[
    ("t", "start re-training"),
    ("x", "cancel"),
    ("+-", "iterations"),
];

/// How a finished run ended at the gate.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Outcome {
    pub model_id: Option<i64>,
    /// None: not decided yet.
    pub promoted: Option<bool>,
    pub reason: String,
    pub candidate_score: Option<f64>,
    pub active_score: Option<f64>,
    /// The evaluation summaries the gate compared (accuracy, baseline, switch test, ...).
    pub candidate_metrics: Option<serde_json::Value>,
    pub active_metrics: Option<serde_json::Value>,
    pub previous: Option<i64>,
}

/// The most loss points kept per task for the sparklines.
pub const LOSS_HISTORY: usize = 600;

#[derive(Debug)]
pub struct Training {
    pub run_id: Option<i64>,
    pub running: bool,
    pub starting: bool,
    pub iteration: u64,
    pub total: u64,
    pub eta_seconds: f32,
    pub per_second: f32,
    pub losses: [VecDeque<f32>; 4],
    pub last_losses: [Option<f32>; 4],
    /// What the run's method calls its four loss slots (its `started` event).
    pub loss_names: [String; 4],
    /// The iterations of the next run.
    pub iterations: u64,
    pub outcome: Option<Outcome>,
    pub last: String,
}

impl Default for Training {
    fn default() -> Self {
        Self {
            run_id: None,
            running: false,
            starting: false,
            iteration: 0,
            total: 0,
            eta_seconds: 0.0,
            per_second: 0.0,
            losses: Default::default(),
            last_losses: [None; 4],
            loss_names: Default::default(),
            iterations: 4000,
            outcome: None,
            last: String::new(),
        }
    }
}

impl App {
    /// The gate's "no" (rejected, or held for too little evidence) on the outcome panel.
    fn not_promoted(&mut self, model_id: i64, reason: &str, fx: &mut Vec<Effect>) {
        if let Some(o) = self
            .training
            .outcome
            .as_mut()
            .filter(|o| o.model_id == Some(model_id))
        {
            o.promoted = Some(false);
            o.reason = reason.to_string();
        }
        fx.push(Effect::LoadModels);
    }

    pub(super) fn training_action(&mut self, action: Action, fx: &mut Vec<Effect>) {
        match action {
            Action::StartTraining => {
                if self.training.running || self.training.starting {
                    self.warn(format!(
                        "run {} is already training: cancel it first (x)",
                        self.training.run_id.unwrap_or_default()
                    ));
                } else {
                    self.training.starting = true;
                    self.info(format!(
                        "starting a training run of {} iterations",
                        self.training.iterations
                    ));
                    fx.push(Effect::StartTraining {
                        iterations: self.training.iterations,
                    });
                }
            }
            Action::CancelTraining => {
                if self.training.running {
                    self.confirm = Some(Confirm::CancelTraining);
                } else {
                    self.info("no training run to cancel");
                }
            }
            Action::AdjustIterations(d) => {
                let v = self.training.iterations as i64 + d * 500;
                self.training.iterations = v.clamp(500, 100_000) as u64;
            }
            _ => {}
        }
    }

    /// The run that trains now, as the engine said at start.
    pub(super) fn training_message(&mut self, m: Msg) {
        let Msg::TrainingRun(r) = m else { return };
        self.training.run_id = r;
        self.training.running = r.is_some();
        if let Some(id) = r {
            self.training.last = format!("run {id} is training");
        }
    }

    /// The run's progress and end, and how the gate judged its model.
    #[allow(clippy::collapsible_match)]
    pub(super) fn training_event(&mut self, e: EngineEvent, fx: &mut Vec<Effect>) {
        match e {
            EngineEvent::Training { run_id, progress } => {
                let t = &mut self.training;
                t.run_id = Some(run_id);
                match progress {
                    TrainEvent::Started {
                        iterations,
                        start_iteration,
                        loss_names,
                        ..
                    } => {
                        t.loss_names = loss_names;
                        t.running = true;
                        t.total = iterations;
                        t.iteration = start_iteration;
                    }
                    TrainEvent::Iteration {
                        iteration,
                        total,
                        losses,
                        iterations_per_second,
                        eta_seconds,
                        ..
                    } => {
                        t.running = true;
                        t.iteration = iteration;
                        t.total = total;
                        t.per_second = iterations_per_second;
                        t.eta_seconds = eta_seconds;
                        t.last_losses = losses;
                        for (k, l) in losses.iter().enumerate() {
                            if let Some(v) = l.filter(|v| v.is_finite()) {
                                t.losses[k].push_back(v);
                                if t.losses[k].len() > LOSS_HISTORY {
                                    t.losses[k].pop_front();
                                }
                            }
                        }
                    }
                    TrainEvent::Checkpoint { iteration, .. } => {
                        t.last = format!("checkpoint at iteration {iteration}")
                    }
                    TrainEvent::Stopped { iteration } => {
                        t.last = format!("stopped at iteration {iteration}")
                    }
                    TrainEvent::Finished { iterations, .. } => {
                        t.iteration = iterations;
                        t.last = format!("trained {iterations} iterations: judging…");
                    }
                    TrainEvent::Eval { .. } => {}
                }
            }
            EngineEvent::JobStarted {
                run_id,
                iterations,
                resumed,
                ..
            } => {
                let t = &mut self.training;
                t.run_id = Some(run_id);
                t.running = true;
                t.starting = false;
                t.total = iterations;
                if !resumed {
                    t.iteration = 0;
                }
                t.losses = Default::default();
                t.last_losses = [None; 4];
                t.outcome = None;
                t.last = format!(
                    "run {run_id} {} ({iterations} iterations)",
                    if resumed { "resumed" } else { "started" }
                );
            }
            EngineEvent::JobFinished {
                run_id,
                model_id,
                seconds,
            } => {
                let t = &mut self.training;
                t.running = false;
                t.last = format!("run {run_id} finished in {seconds:.0} s: model {model_id}");
                let o = t.outcome.get_or_insert_with(Outcome::default);
                o.model_id = Some(model_id);
                fx.push(Effect::LoadModels);
            }
            EngineEvent::JobCancelled { run_id, iteration } => {
                self.training.running = false;
                self.training.starting = false;
                self.training.last =
                    format!("run {run_id} cancelled at iteration {iteration} (resumable)");
                self.info(self.training.last.clone());
            }
            EngineEvent::JobFailed { run_id, error } => {
                self.training.running = false;
                self.training.starting = false;
                self.training.last = format!("run {run_id} failed: {error}");
                self.error(self.training.last.clone());
            }
            EngineEvent::Judged {
                model_id,
                candidate_score,
                active_score,
                candidate_metrics,
                active_metrics,
                ..
            } => {
                let o = self.training.outcome.get_or_insert_with(Outcome::default);
                o.model_id = Some(model_id);
                o.candidate_score = candidate_score;
                o.active_score = active_score;
                o.candidate_metrics = candidate_metrics;
                o.active_metrics = active_metrics;
            }
            EngineEvent::Promoted {
                model_id,
                previous,
                reason,
                ..
            } => {
                if self
                    .training
                    .outcome
                    .as_ref()
                    .is_some_and(|o| o.model_id == Some(model_id) && o.promoted.is_none())
                {
                    let o = self.training.outcome.as_mut().expect("checked");
                    o.promoted = Some(true);
                    o.reason = reason.clone();
                    o.previous = previous;
                }
            }
            EngineEvent::Rejected { model_id, reason } => {
                self.not_promoted(model_id, &reason, fx);
                self.warn(format!("model {model_id} rejected: {reason}"));
            }
            EngineEvent::Held { model_id, reason } => {
                self.not_promoted(model_id, &reason, fx);
                self.warn(format!("model {model_id} stays a candidate: {reason}"));
            }
            EngineEvent::JobQueued { run_id, .. } => {
                // Nothing trains here: the station is free to queue another run.
                self.training.starting = false;
                self.training.last = format!("run {run_id} is queued for the plant's worker");
                self.info(self.training.last.clone());
            }
            EngineEvent::RunChanged { run_id, status } => {
                if !self.training.running {
                    self.training.last = format!("run {run_id} on the plant's worker: {status}");
                }
                self.info(format!(
                    "training run {run_id} (the plant's worker): {status}"
                ));
            }
            _ => {}
        }
    }
}
