//! Background re-training and the gate.
//!
//! A job is one training run on the store's confirmed labels, in its own thread, through
//! [`crate::train::train`] (the same loop as `needle train`): progress events go to every
//! subscriber and to the run's `events.jsonl`; the stop flag ends it at a checkpoint; an
//! interrupted or cancelled run resumes from its last checkpoint. When it finishes, the
//! model file is written and registered as a candidate, and the gate decides.
//!
//! The gate promotes a candidate only if it loads (sha256, shapes, no NaN: `modelfile::load`),
//! has the expected configuration (preset and channels), and scores at least as well as the
//! active model (within a margin) on the same validation split, judged by a [`Judge`]
//! (by default [`EvalJudge`]: the evaluation's metrics, the paper's accuracy compared).
//! Otherwise the candidate is rejected with the reason. Both are events and audit entries.
//!
//! [`prepare_new_run`], [`prepare_resume`] and [`execute_run`] are the shared part of a
//! training run, meant for `needle train` as well.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use candle_core::Device;
use serde::Serialize;
use serde_json::json;
use tokio::runtime::Handle;
use tokio::sync::watch;

use super::{Engine, EngineError, EngineEvent, Result};
use crate::data::Frame;
use crate::domain::Circle;
use crate::eval::{
    evaluate, split_protocol_with_needles, EvalData, EvalOptions, Protocol, ProtocolOptions,
};
use crate::model::preset::{Channels, ModelConfig, Preset};
use crate::modelfile::{self, LoadedModel, ModelCard};
use crate::store::{ModelRow, ModelState, NewModel, Origin, RunRow, RunStatus, Store};
use crate::train::{self, TrainConfig, TrainEvent, TrainSet};
use crate::workspace::{RunLock, Workspace};

/// What a training job is asked to do. `Default` is `needle train`'s defaults, with the
/// preset of the active model (or the engine's default preset).
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct TrainOptions {
    pub iterations: u64,
    /// None: the active model's preset, else the engine's default.
    pub preset: Option<String>,
    pub channels: Channels,
    pub holdout: Vec<String>,
    pub tasks: String,
    pub weighting: String,
    pub batch: Option<usize>,
    pub lr: Option<f64>,
    pub seed: u64,
    pub checkpoint_every: u64,
    /// See `TrainConfig::needle_crop`.
    #[serde(default)]
    pub needle_crop: Option<f32>,
    /// See `TrainConfig::switch_pairs`.
    #[serde(default)]
    pub switch_pairs: bool,
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self {
            iterations: 4000,
            preset: None,
            channels: Channels::Rgb,
            holdout: Vec::new(),
            tasks: "1-4".into(),
            weighting: "aux".into(),
            batch: None,
            lr: None,
            seed: 1,
            checkpoint_every: 500,
            needle_crop: None,
            switch_pairs: false,
        }
    }
}

impl TrainOptions {
    /// The run's settings.
    pub fn config(&self, preset: Preset) -> Result<TrainConfig> {
        let mut cfg = TrainConfig::new(preset, self.channels);
        cfg.iterations = self.iterations;
        cfg.holdout = self.holdout.clone();
        cfg.tasks = self.tasks.clone();
        cfg.weighting = self.weighting.clone();
        cfg.seed = self.seed;
        cfg.checkpoint_every = self.checkpoint_every;
        cfg.needle_crop = self.needle_crop;
        cfg.switch_pairs = self.switch_pairs;
        if let Some(b) = self.batch {
            cfg.batch = b;
        }
        if let Some(lr) = self.lr {
            cfg.lr = lr;
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

/// How a job ended.
#[derive(Debug, Clone, Serialize)]
#[serde(tag = "end", rename_all = "snake_case")]
pub enum JobEnd {
    Finished {
        run_id: i64,
        model_id: i64,
        decision: Option<GateDecision>,
    },
    Cancelled {
        run_id: i64,
        iteration: u64,
    },
    Failed {
        run_id: i64,
        error: String,
    },
}

/// What the gate decided about a candidate.
#[derive(Debug, Clone, Serialize)]
pub struct GateDecision {
    pub model_id: i64,
    pub promoted: bool,
    pub reason: String,
    pub candidate_score: Option<f64>,
    pub active_score: Option<f64>,
}

/// The running job, as the engine holds it.
pub(super) struct Job {
    pub run_id: i64,
    stop: Arc<AtomicBool>,
    cancel_origin: Arc<Mutex<Origin>>,
    done: watch::Receiver<Option<JobEnd>>,
}

/// What [`execute_run`] produced.
pub enum RunEnd {
    /// The model file written and registered as a candidate (the run is finished).
    Model {
        row: Box<ModelRow>,
        iterations: u64,
        seconds: f64,
        classes: Vec<String>,
    },
    /// The stop flag ended it after a checkpoint; the run is still `running` and the
    /// caller ends it (`store.cancel_run`, with the origin of whoever asked to stop).
    Stopped { iteration: u64 },
}

/// A new run: its folder named and locked (before the row exists, so no other process
/// takes it for a dead run), then its row.
pub async fn prepare_new_run(
    ws: &Workspace,
    store: &Store,
    cfg: &TrainConfig,
    origin: Origin,
) -> Result<(RunRow, RunLock)> {
    cfg.validate()?;
    let dir = format!("runs/run-{}-{}", modelfile::now_ms(), std::process::id());
    let lock = ws.lock_run(&dir)?;
    let cfg_json = serde_json::to_string(cfg)
        .map_err(|e| EngineError::Invalid(format!("cannot encode the settings: {e}")))?;
    let run = store
        .start_run(cfg.iterations as i64, &cfg_json, &dir, origin)
        .await?;
    Ok((run, lock))
}

/// An interrupted or cancelled run made running again: `run_id`, or the newest such run.
/// `iterations` changes the total (to train further than planned).
pub async fn prepare_resume(
    ws: &Workspace,
    store: &Store,
    run_id: Option<i64>,
    iterations: Option<u64>,
    origin: Origin,
) -> Result<(RunRow, TrainConfig, RunLock)> {
    ws.recover_runs(store).await?;
    let resumable = |r: &RunRow| matches!(r.status, RunStatus::Interrupted | RunStatus::Cancelled);
    let run = match run_id {
        Some(id) => {
            let r = store.run(id).await?;
            if !resumable(&r) {
                return Err(EngineError::Invalid(format!(
                    "training run {id} is {}; only an interrupted or cancelled run can be resumed",
                    r.status
                )));
            }
            r
        }
        None => store
            .runs()
            .await?
            .into_iter()
            .find(resumable)
            .ok_or_else(|| {
                EngineError::Invalid(
                    "there is no interrupted or stopped training run to resume".into(),
                )
            })?,
    };
    let mut cfg: TrainConfig = serde_json::from_value(run.config.clone()).map_err(|e| {
        EngineError::Invalid(format!(
            "the stored settings of training run {} are unreadable: {e}",
            run.id
        ))
    })?;
    if let Some(n) = iterations {
        cfg.iterations = n;
    }
    let lock = ws.lock_run(&run.checkpoint_dir)?;
    let run = store.resume_run(run.id, origin).await?;
    Ok((run, cfg, lock))
}

/// Which labelled frames a run trains on.
#[derive(Debug, Clone)]
pub enum TrainData<'a> {
    /// The store's confirmed frames, except these image ids (the validation split).
    Store { exclude: &'a [i64] },
    /// A needle dataset folder (`needle train --data`).
    Dataset(&'a Path),
}

/// Runs a prepared run to its end, blocking: loads the frames, trains (every event goes to
/// `on_event` and the run's `events.jsonl`; checkpoints update the run's progress), then
/// writes the model file and registers it as a candidate and finishes the run; a stop
/// cancels the run (resumable); an error fails it. `rt` runs the store calls: call this
/// from a thread that is not an async worker.
#[allow(clippy::too_many_arguments)]
pub fn execute_run(
    rt: &Handle,
    ws: &Workspace,
    store: &Store,
    run: &RunRow,
    cfg: &TrainConfig,
    resume: bool,
    data: TrainData<'_>,
    stop: &AtomicBool,
    device: &Device,
    origin: Origin,
    eval: Option<train::EvalHook<'_>>,
    on_event: &mut dyn FnMut(TrainEvent),
) -> Result<RunEnd> {
    let r = execute_inner(
        rt, ws, store, run, cfg, resume, data, stop, device, origin, eval, on_event,
    );
    if let Err(e) = &r {
        let _ = rt.block_on(store.fail_run(run.id, &e.to_string(), origin));
    }
    r
}

#[allow(clippy::too_many_arguments)]
fn execute_inner(
    rt: &Handle,
    ws: &Workspace,
    store: &Store,
    run: &RunRow,
    cfg: &TrainConfig,
    resume: bool,
    data: TrainData<'_>,
    stop: &AtomicBool,
    device: &Device,
    origin: Origin,
    eval: Option<train::EvalHook<'_>>,
    on_event: &mut dyn FnMut(TrainEvent),
) -> Result<RunEnd> {
    let set = match data {
        TrainData::Dataset(dir) => {
            TrainSet::from_dataset(dir, &cfg.preset, cfg.channels, cfg.needle_crop, device)?
        }
        TrainData::Store { exclude } => {
            let with_depth = cfg.channels == Channels::Rgbd;
            let (classes, frames) = rt.block_on(ws.labeled_frames(store, with_depth))?;
            if frames.is_empty() {
                return Err(EngineError::Train(train::TrainError::Data(format!(
                    "the workspace {} has no labelled images: import some (needle import DIR) or confirm some labels",
                    ws.root.display()
                ))));
            }
            let frames: Vec<(String, Frame, Vec<Circle>)> = frames
                .into_iter()
                .filter(|(id, _, _)| !exclude.contains(id))
                .map(|(id, f, c)| (format!("image {id}"), f, c))
                .collect();
            TrainSet::from_frames(
                classes,
                &frames,
                &cfg.preset,
                cfg.channels,
                cfg.needle_crop,
                device,
            )?
        }
    };
    let run_dir = ws.path(&run.checkpoint_dir)?;
    std::fs::create_dir_all(&run_dir)
        .map_err(|e| EngineError::Io(format!("cannot create {}: {e}", run_dir.display())))?;
    let log_path = run_dir.join(train::EVENTS_FILE);
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(|e| EngineError::Io(format!("cannot open {}: {e}", log_path.display())))?;
    let mut events = |e: TrainEvent| {
        if let Ok(s) = serde_json::to_string(&e) {
            use std::io::Write;
            let _ = writeln!(log, "{s}");
        }
        if let TrainEvent::Checkpoint { iteration, .. } = &e {
            let _ = rt.block_on(store.update_run_progress(run.id, *iteration as i64, 0.0));
        }
        on_event(e);
    };
    let outcome = train::train(cfg, &set, &run_dir, resume, stop, device, eval, &mut events)?;
    if outcome.stopped {
        rt.block_on(store.update_run_progress(
            run.id,
            outcome.iterations_done as i64,
            outcome.seconds,
        ))?;
        return Ok(RunEnd::Stopped {
            iteration: outcome.iterations_done,
        });
    }
    let weights = crate::model::weights::to_safetensors(&outcome.varmap)?;
    let metrics = json!({
        "final_losses": outcome.last_losses,
        "iterations": outcome.iterations_done,
        "train_seconds": outcome.seconds,
    });
    let card = ModelCard {
        format: modelfile::CARD_FORMAT.into(),
        version: 1,
        config: ModelConfig {
            preset: cfg.preset.clone(),
            channels: cfg.channels,
        },
        classes: outcome.classes.clone(),
        iterations: outcome.iterations_done,
        training: serde_json::to_value(cfg).unwrap_or_default(),
        metrics: metrics.clone(),
        sha256: String::new(),
        created_ms: modelfile::now_ms(),
    };
    let path = modelfile::write(&ws.models_dir(), &weights, card)?;
    let row = rt.block_on(register_file(ws, store, &path, &metrics, Some(run.id)))?;
    rt.block_on(store.finish_run(run.id, Some(row.id), outcome.seconds, origin))?;
    Ok(RunEnd::Model {
        row: Box::new(row),
        iterations: outcome.iterations_done,
        seconds: outcome.seconds,
        classes: outcome.classes,
    })
}

/// Registers a model file under the home as a candidate (its card gives the rest).
pub async fn register_file(
    ws: &Workspace,
    store: &Store,
    path: &Path,
    metrics: &serde_json::Value,
    run_id: Option<i64>,
) -> Result<ModelRow> {
    let rel = path
        .strip_prefix(&ws.root)
        .map_err(|_| {
            EngineError::Invalid(format!(
                "the model {} is not inside the home {}",
                path.display(),
                ws.root.display()
            ))
        })?
        .to_string_lossy()
        .into_owned();
    let card = modelfile::read_card(path)?;
    let enc = |v: serde_json::Result<String>| {
        v.map_err(|e| EngineError::Invalid(format!("cannot encode the model card: {e}")))
    };
    Ok(store
        .register_model(NewModel {
            file: rel,
            sha256: card.sha256.clone(),
            preset_json: enc(serde_json::to_string(&card.config))?,
            classes_json: enc(serde_json::to_string(&card.classes))?,
            metrics_json: metrics.to_string(),
            training_run_id: run_id,
        })
        .await?)
}

/// The gate's validation split: every confirmed frame of the store, and the evaluation
/// protocol of the re-training case over them (`eval::split_protocol`: the fifth of
/// [`crate::domain::split::split_80_20`] that training jobs leave out, by the engine's
/// `validation_seed`; needles and haystacks both from that fifth). Frames are kept at
/// their own size: each judged model prepares them at its input size.
pub struct ValidationSet {
    pub data: EvalData,
    /// `None` when the split has no (haystack, needle) query to ask.
    pub protocol: Option<Protocol>,
    /// The store ids of the validation frames.
    pub frame_ids: Vec<i64>,
}

impl ValidationSet {
    pub fn is_empty(&self) -> bool {
        self.protocol.as_ref().is_none_or(|p| p.queries.is_empty())
    }
}

/// What a judge found: the score the gate compares (higher is better) and the metrics
/// shown beside it (stored on the model row, sent with the `judged` event).
#[derive(Clone, Serialize)]
pub struct Judgement {
    pub score: f64,
    pub metrics: serde_json::Value,
    /// The whole evaluation, for the report pictures (when the judge ran one).
    #[serde(skip)]
    pub outcome: Option<Arc<crate::eval::EvalOutcome>>,
}

/// Scores a model on a validation split.
pub trait Judge: Send + Sync {
    fn judge(&self, model: &LoadedModel, split: &ValidationSet) -> Result<Judgement>;
}

/// The evaluation's own metrics ([`crate::eval::evaluate`], as `needle eval` computes them
/// without `--holdout`): the score is the paper's accuracy; the metrics are the report's
/// summary (accuracy, the code's accuracy, IoU, pickup success, the needle-agnostic baseline
/// and the switch test), so that every model considered for a swap is judged by them.
pub struct EvalJudge;

impl Judge for EvalJudge {
    fn judge(&self, model: &LoadedModel, split: &ValidationSet) -> Result<Judgement> {
        let protocol = split.protocol.as_ref().ok_or_else(|| {
            EngineError::Invalid("the validation split has no (haystack, needle) query".into())
        })?;
        let cfg = model.net.config();
        let device = model
            .varmap
            .all_vars()
            .first()
            .map(|v| v.device().clone())
            .unwrap_or(Device::Cpu);
        let ev = |e: crate::eval::EvalError| EngineError::Invalid(e.to_string());
        let scenes = split
            .data
            .load(
                &protocol.scenes(),
                cfg.preset.input_width,
                cfg.preset.input_height,
                cfg.channels,
                model.card.needle_crop(),
                &device,
            )
            .map_err(ev)?;
        // A few example panels for the report the model's page shows.
        let opts = EvalOptions {
            examples: 4,
            ..Default::default()
        };
        let out =
            evaluate(&model.net, &scenes, protocol, split.data.classes(), &opts).map_err(ev)?;
        let metrics = out.report.summary();
        let main = out
            .report
            .main()
            .ok_or_else(|| EngineError::Invalid("the validation split asked no query".into()))?;
        if main.soft_iou.is_some_and(|v| !v.is_finite()) {
            return Err(EngineError::Model(
                "the model's belief map contains NaN".into(),
            ));
        }
        let score = main.accuracy.unwrap_or(0.0);
        Ok(Judgement {
            score,
            metrics,
            outcome: Some(Arc::new(out)),
        })
    }
}

impl Engine {
    /// The validation split of the store's confirmed frames (blocking: decodes images).
    fn validation_set_blocking(&self) -> Result<ValidationSet> {
        let o = &self.inner.opts;
        let (classes, frames) = self
            .inner
            .rt
            .block_on(self.inner.ws.labeled_frames(&self.inner.store, true))?;
        let store_ids: Vec<i64> = frames.iter().map(|f| f.0).collect();
        let ids: Vec<String> = store_ids.iter().map(|id| format!("image {id}")).collect();
        let (train_side, held) = crate::domain::split::split_80_20(&ids, o.validation_seed);
        let frame_ids = held.iter().map(|&i| store_ids[i]).collect();
        let mut scenes: Vec<(String, Frame, Vec<Circle>)> = frames
            .into_iter()
            .zip(&ids)
            .map(|((_, f, c), id)| (id.clone(), f, c))
            .collect();
        // The prototypes are the operator's needles: one part each, asked with first.
        let protos = self.inner.prototypes.load_full();
        let mut proto_idx = Vec::new();
        for p in protos.values() {
            let Some(k) = classes.id(&p.class_name) else {
                continue;
            };
            let (w, h) = (p.frame.width() as f32, p.frame.height() as f32);
            let circle = Circle {
                class: k,
                x: w / 2.0,
                y: h / 2.0,
                radius: w.min(h) / 2.0,
            };
            proto_idx.push(scenes.len());
            scenes.push((
                format!("prototype {}", p.image_id),
                p.frame.clone(),
                vec![circle],
            ));
        }
        let data = EvalData::Frames {
            classes,
            frames: scenes,
        };
        let infos = data
            .scene_classes()
            .map_err(|e| EngineError::Invalid(e.to_string()))?;
        let popts = ProtocolOptions {
            max_queries: Some(o.max_validation_pairs.max(1)),
            ..Default::default()
        };
        // Needles: the validation fifth's single-part frames and the prototypes; a workspace
        // with neither for its kinds asks with training-side frames too. A split without a
        // query (too few labelled frames) is not an error here: the gate says what that
        // means for the candidate.
        let protocol =
            split_protocol_with_needles(&infos, &ids, o.validation_seed, &popts, &proto_idx)
                .or_else(|_| {
                    let mut pool = proto_idx.clone();
                    pool.extend_from_slice(&train_side);
                    split_protocol_with_needles(&infos, &ids, o.validation_seed, &popts, &pool)
                })
                .ok();
        Ok(ValidationSet {
            data,
            protocol,
            frame_ids,
        })
    }

    /// Judges a candidate against the active model and promotes or rejects it.
    pub async fn gate(&self, candidate_id: i64, origin: Origin) -> Result<GateDecision> {
        self.gate_with(candidate_id, None, origin).await
    }

    async fn gate_with(
        &self,
        candidate_id: i64,
        expected: Option<ModelConfig>,
        origin: Origin,
    ) -> Result<GateDecision> {
        let row = self.inner.store.model(candidate_id).await?;
        if row.state != ModelState::Candidate {
            return Err(EngineError::Invalid(format!(
                "model {candidate_id} is {}; only a candidate goes through the gate",
                row.state
            )));
        }
        let cand = match self.load_row(&row).await {
            Ok(m) => m,
            Err(e) => {
                return self
                    .reject(candidate_id, format!("it does not load: {e}"), None, None)
                    .await
            }
        };
        let active = self.active();
        let expected = expected.or_else(|| active.as_ref().map(|a| a.model.card.config.clone()));
        if let Some(exp) = &expected {
            let got = &cand.card.config;
            if got != exp {
                let reason = if got.preset.name != exp.preset.name {
                    format!(
                        "it has the preset {} but {} was expected",
                        got.preset.name, exp.preset.name
                    )
                } else if got.channels != exp.channels {
                    format!(
                        "it takes {} input but {} was expected",
                        got.channels, exp.channels
                    )
                } else {
                    format!(
                        "its layer table differs from the expected preset {}",
                        exp.preset.name
                    )
                };
                return self.reject(candidate_id, reason, None, None).await;
            }
        }
        if cand.card.classes.is_empty() {
            return self
                .reject(candidate_id, "its card lists no classes".into(), None, None)
                .await;
        }
        let (cand, cand_j, active_j, n, report) = self
            .blocking(move |e| {
                let val = e.validation_set_blocking()?;
                let n = val.frame_ids.len();
                if val.is_empty() {
                    return Ok((cand, None, None, n, None));
                }
                let judge = e.inner.judge.clone();
                let c = match judge.judge(&cand, &val) {
                    Ok(j) => j,
                    Err(err) => {
                        tracing::warn!("judging candidate {candidate_id} failed: {err}");
                        Judgement {
                            score: f64::NAN,
                            metrics: json!({ "error": err.to_string() }),
                            outcome: None,
                        }
                    }
                };
                let a = active
                    .as_ref()
                    .and_then(|a| judge.judge(&a.model, &val).ok());
                // The candidate's report (report.md, metrics.json, confusion matrix, example
                // panels) under the home, for the front ends' model pages.
                let mut report = None;
                if let Some(o) = &c.outcome {
                    let rel = format!("reports/model-{candidate_id}");
                    let dir = e.inner.ws.root.join(&rel);
                    match crate::eval::report::write_dir(&dir, o, val.data.classes(), None) {
                        Ok(files) => {
                            let pngs: Vec<String> = files
                                .iter()
                                .filter(|f| f.extension().is_some_and(|x| x == "png"))
                                .filter_map(|f| f.file_name())
                                .map(|f| format!("{rel}/{}", f.to_string_lossy()))
                                .collect();
                            report = Some(json!({ "report_dir": rel, "report_files": pngs }));
                        }
                        Err(err) => tracing::warn!(
                            "could not write the report of model {candidate_id}: {err}"
                        ),
                    }
                }
                Ok((cand, Some(c), a, n, report))
            })
            .await?;
        let cand_score = cand_j.as_ref().map(|j| j.score);
        let active_score = active_j.as_ref().map(|j| j.score);
        if let Some(j) = &cand_j {
            // Beside what training recorded (iterations, final losses), not instead of it.
            let mut m = match &row.metrics {
                serde_json::Value::Object(o) => serde_json::Value::Object(o.clone()),
                _ => json!({}),
            };
            m["validation"] = j.metrics.clone();
            m["validation_frames"] = json!(n);
            // Where the model pages find the report and its pictures.
            if let Some(serde_json::Value::Object(r)) = &report {
                for (k, v) in r {
                    m[k] = v.clone();
                }
            }
            if let Err(e) = self
                .inner
                .store
                .set_model_metrics(candidate_id, &m.to_string())
                .await
            {
                tracing::warn!("could not store the metrics of model {candidate_id}: {e}");
            }
        }
        self.emit(EngineEvent::Judged {
            model_id: candidate_id,
            candidate_score: cand_score,
            active_score,
            candidate_metrics: cand_j.map(|j| j.metrics),
            active_metrics: active_j.map(|j| j.metrics),
            validation_frames: n,
        });
        let margin = self.inner.opts.gate_margin;
        let has_active = self.active().is_some();
        let reason = match (cand_score, active_score) {
            (Some(c), _) if !c.is_finite() => {
                return self
                    .reject(
                        candidate_id,
                        "its validation metrics could not be computed (NaN or a failed evaluation)".into(),
                        cand_score,
                        active_score,
                    )
                    .await
            }
            (Some(c), Some(a)) if c < a - margin => {
                return self
                    .reject(
                        candidate_id,
                        format!(
                            "its validation accuracy {c:.4} is below the active model's {a:.4} (margin {margin})"
                        ),
                        cand_score,
                        active_score,
                    )
                    .await
            }
            (Some(c), Some(a)) => format!(
                "its validation accuracy {c:.4} is at least the active model's {a:.4} (margin {margin})"
            ),
            (Some(c), None) if !has_active => {
                format!("first model of this workspace (validation accuracy {c:.4})")
            }
            (Some(c), None) => format!(
                "its validation accuracy is {c:.4}; the active model could not be judged on the validation split"
            ),
            (None, _) if !has_active => "first model of this workspace".into(),
            (None, _) => {
                return self
                    .reject(
                        candidate_id,
                        "there are no labelled validation frames to compare it with the active model".into(),
                        None,
                        None,
                    )
                    .await
            }
        };
        self.audit(
            "gate.pass",
            origin,
            &format!("model:{candidate_id}"),
            json!({ "candidate_score": cand_score, "active_score": active_score,
                    "margin": margin, "validation_frames": n }),
        )
        .await;
        self.promote_loaded(candidate_id, cand, origin, &reason)
            .await?;
        Ok(GateDecision {
            model_id: candidate_id,
            promoted: true,
            reason,
            candidate_score: cand_score,
            active_score,
        })
    }

    async fn reject(
        &self,
        model_id: i64,
        reason: String,
        candidate_score: Option<f64>,
        active_score: Option<f64>,
    ) -> Result<GateDecision> {
        self.inner
            .store
            .reject(model_id, &reason, Origin::Engine)
            .await?;
        self.emit(EngineEvent::Rejected {
            model_id,
            reason: reason.clone(),
        });
        self.prune().await;
        Ok(GateDecision {
            model_id,
            promoted: false,
            reason,
            candidate_score,
            active_score,
        })
    }

    /// The running job's run id, if any.
    pub fn training_run(&self) -> Option<i64> {
        self.inner
            .job
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .as_ref()
            .map(|j| j.run_id)
    }

    /// Starts a background training job on the store's labels (one at a time).
    pub async fn start_training(&self, opts: TrainOptions, origin: Origin) -> Result<RunRow> {
        if let Some(id) = self.training_run() {
            return Err(EngineError::Busy(id));
        }
        let preset_name = match &opts.preset {
            Some(p) => p.clone(),
            None => self
                .active()
                .map(|a| a.model.card.config.preset.name.clone())
                .unwrap_or_else(|| self.inner.opts.default_preset.clone()),
        };
        let preset = Preset::by_name(&preset_name).ok_or_else(|| {
            EngineError::Invalid(format!(
                "unknown preset {preset_name:?} (known: {})",
                Preset::names().join(", ")
            ))
        })?;
        let mut cfg = opts.config(preset)?;
        cfg.split_seed = Some(self.inner.opts.validation_seed);
        let (run, lock) = prepare_new_run(&self.inner.ws, &self.inner.store, &cfg, origin).await?;
        self.spawn_job(run.clone(), cfg, false, lock, origin)?;
        Ok(run)
    }

    /// Resumes an interrupted or cancelled run (`run_id`, or the newest such) from its last
    /// checkpoint as the background job; `iterations` changes its total.
    pub async fn resume_training(
        &self,
        run_id: Option<i64>,
        iterations: Option<u64>,
        origin: Origin,
    ) -> Result<RunRow> {
        if let Some(id) = self.training_run() {
            return Err(EngineError::Busy(id));
        }
        let (run, cfg, lock) = prepare_resume(
            &self.inner.ws,
            &self.inner.store,
            run_id,
            iterations,
            origin,
        )
        .await?;
        self.spawn_job(run.clone(), cfg, true, lock, origin)?;
        Ok(run)
    }

    /// Asks the job to stop: it saves a checkpoint and ends as cancelled (resumable).
    pub async fn cancel_training(&self, origin: Origin) -> Result<i64> {
        let run_id = {
            let job = self.inner.job.lock().unwrap_or_else(|p| p.into_inner());
            let job = job.as_ref().ok_or(EngineError::NoJob)?;
            *job.cancel_origin.lock().unwrap_or_else(|p| p.into_inner()) = origin;
            job.stop.store(true, Ordering::SeqCst);
            job.run_id
        };
        self.audit(
            "train.cancel_request",
            origin,
            &format!("run:{run_id}"),
            json!({}),
        )
        .await;
        Ok(run_id)
    }

    /// Waits for the running job (if any) to end, gate included.
    pub async fn wait_training(&self) -> Option<JobEnd> {
        let mut rx = {
            let job = self.inner.job.lock().unwrap_or_else(|p| p.into_inner());
            job.as_ref()?.done.clone()
        };
        loop {
            if let Some(end) = rx.borrow().clone() {
                return Some(end);
            }
            if rx.changed().await.is_err() {
                return rx.borrow().clone();
            }
        }
    }

    fn spawn_job(
        &self,
        run: RunRow,
        cfg: TrainConfig,
        resume: bool,
        lock: RunLock,
        origin: Origin,
    ) -> Result<()> {
        let stop = Arc::new(AtomicBool::new(false));
        let cancel_origin = Arc::new(Mutex::new(origin));
        let (tx, rx) = watch::channel(None);
        {
            let mut slot = self.inner.job.lock().unwrap_or_else(|p| p.into_inner());
            if let Some(j) = slot.as_ref() {
                return Err(EngineError::Busy(j.run_id));
            }
            *slot = Some(Job {
                run_id: run.id,
                stop: stop.clone(),
                cancel_origin: cancel_origin.clone(),
                done: rx,
            });
        }
        self.emit(EngineEvent::JobStarted {
            run_id: run.id,
            iterations: cfg.iterations,
            resumed: resume,
            origin,
        });
        let this = self.clone();
        let spawned = std::thread::Builder::new()
            .name(format!("needle-train-{}", run.id))
            .spawn(move || {
                let end = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    this.job_body(&run, &cfg, resume, &stop, &cancel_origin, origin)
                }))
                .unwrap_or_else(|_| {
                    let error = "the training thread failed unexpectedly (a panic inside training); start a new run".to_string();
                    let _ = this.inner.rt.block_on(this.inner.store.fail_run(run.id, &error, origin));
                    this.emit(EngineEvent::JobFailed { run_id: run.id, error: error.clone() });
                    JobEnd::Failed { run_id: run.id, error }
                });
                drop(lock);
                this.inner
                    .job
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .take();
                let _ = tx.send(Some(end));
            });
        if let Err(e) = spawned {
            self.inner
                .job
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .take();
            return Err(EngineError::Io(format!(
                "cannot start the training thread: {e}"
            )));
        }
        Ok(())
    }

    fn job_body(
        &self,
        run: &RunRow,
        cfg: &TrainConfig,
        resume: bool,
        stop: &AtomicBool,
        cancel_origin: &Mutex<Origin>,
        origin: Origin,
    ) -> JobEnd {
        let rt = self.inner.rt.clone();
        // The validation fifth is left out by the training loop itself (the run's
        // `split_seed`, set to the gate's seed when the job starts).
        let run_id = run.id;
        let events = self.inner.events.clone();
        let mut on_event = |e: TrainEvent| {
            let _ = events.send(EngineEvent::Training {
                run_id,
                progress: e,
            });
        };
        let r = execute_run(
            &rt,
            &self.inner.ws,
            &self.inner.store,
            run,
            cfg,
            resume,
            TrainData::Store { exclude: &[] },
            stop,
            self.device(),
            origin,
            None,
            &mut on_event,
        );
        match r {
            Ok(RunEnd::Model { row, seconds, .. }) => {
                self.emit(EngineEvent::JobFinished {
                    run_id,
                    model_id: row.id,
                    seconds,
                });
                let expected = ModelConfig {
                    preset: cfg.preset.clone(),
                    channels: cfg.channels,
                };
                let decision = match rt.block_on(self.gate_with(row.id, Some(expected), origin)) {
                    Ok(d) => Some(d),
                    Err(e) => {
                        tracing::warn!("the gate failed on model {}: {e}", row.id);
                        let _ = rt.block_on(self.reject(
                            row.id,
                            format!("the gate could not judge it: {e}"),
                            None,
                            None,
                        ));
                        None
                    }
                };
                JobEnd::Finished {
                    run_id,
                    model_id: row.id,
                    decision,
                }
            }
            Ok(RunEnd::Stopped { iteration }) => {
                let by = *cancel_origin.lock().unwrap_or_else(|p| p.into_inner());
                if let Err(e) = rt.block_on(self.inner.store.cancel_run(run_id, by)) {
                    tracing::warn!("cannot mark run {run_id} cancelled: {e}");
                }
                self.emit(EngineEvent::JobCancelled { run_id, iteration });
                JobEnd::Cancelled { run_id, iteration }
            }
            Err(e) => {
                let error = e.to_string();
                self.emit(EngineEvent::JobFailed {
                    run_id,
                    error: error.clone(),
                });
                JobEnd::Failed { run_id, error }
            }
        }
    }
}
