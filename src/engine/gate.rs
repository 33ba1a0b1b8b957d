//! The gate: whether a freshly trained candidate replaces the active model.
//!
//! It promotes a candidate only if it loads (sha256, shapes, no NaN), has the expected
//! configuration (preset and channels), and scores at least as well as the active model
//! (within a margin) on the same validation split, judged by a [`Judge`] (by default
//! [`EvalJudge`]: the evaluation's metrics, the paper's accuracy compared). Otherwise the
//! candidate is rejected with the reason. Both are events and audit entries.

use std::sync::Arc;

use serde::Serialize;
use serde_json::json;

use super::{Engine, EngineError, EngineEvent, Result};
use crate::data::Frame;
use crate::domain::Circle;
use crate::eval::{
    evaluate, split_protocol_with_needles, EvalData, EvalOptions, Protocol, ProtocolOptions,
};
use crate::infer::Model;
use crate::model::preset::ModelConfig;
use crate::store::{ModelState, Origin};

/// What the gate decided about a candidate.
#[derive(Debug, Clone, Serialize)]
pub struct GateDecision {
    pub model_id: i64,
    pub promoted: bool,
    pub reason: String,
    pub candidate_score: Option<f64>,
    pub active_score: Option<f64>,
    /// The 95 % (Wilson) intervals of the two scores.
    pub candidate_ci95: Option<[f64; 2]>,
    pub active_ci95: Option<[f64; 2]>,
    /// The validation queries both were judged on.
    pub queries: usize,
    /// Left a candidate for too little evidence (not rejected).
    pub held: bool,
}

impl GateDecision {
    fn new(model_id: i64, promoted: bool, reason: String) -> Self {
        Self {
            model_id,
            promoted,
            reason,
            candidate_score: None,
            active_score: None,
            candidate_ci95: None,
            active_ci95: None,
            queries: 0,
            held: false,
        }
    }
}

/// A score with its interval and query count, as people read it: "0.812 [0.74, 0.87]".
fn figure(score: f64, ci: Option<[f64; 2]>) -> String {
    match ci {
        Some([lo, hi]) => format!("{score:.3} [{lo:.2}, {hi:.2}]"),
        None => format!("{score:.3}"),
    }
}

/// The gate's state: who judges.
pub(super) struct Gate {
    pub(super) judge: Arc<dyn Judge>,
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
    /// The score's 95 % interval, where the judge knows it.
    #[serde(default)]
    pub ci95: Option<[f64; 2]>,
    pub metrics: serde_json::Value,
    /// The whole evaluation, for the report pictures (when the judge ran one).
    #[serde(skip)]
    pub outcome: Option<Arc<crate::eval::EvalOutcome>>,
}

/// Scores a model on a validation split.
pub trait Judge: Send + Sync {
    fn judge(&self, model: &Model, split: &ValidationSet) -> Result<Judgement>;
}

/// The evaluation's own metrics ([`crate::eval::evaluate`], as `needle eval` computes them
/// without `--holdout`): the score is the paper's accuracy; the metrics are the report's
/// summary (accuracy, the code's accuracy, IoU, pickup success, the needle-agnostic baseline
/// and the switch test), so that every model considered for a swap is judged by them.
pub struct EvalJudge;

impl Judge for EvalJudge {
    fn judge(&self, model: &Model, split: &ValidationSet) -> Result<Judgement> {
        let protocol = split.protocol.as_ref().ok_or_else(|| {
            EngineError::Invalid("the validation split has no (haystack, needle) query".into())
        })?;
        let ev = |e: crate::eval::EvalError| EngineError::Invalid(e.to_string());
        let scenes = split
            .data
            .load(
                &protocol.scenes(),
                &model.input_spec(),
                model.card().needle_crop(),
                model.device(),
            )
            .map_err(ev)?;
        // A few example panels for the report the model's page shows.
        // The gate needs the accuracy, not the controls.
        let opts = EvalOptions {
            examples: 4,
            controls: false,
            ..Default::default()
        };
        let out = evaluate(model, &scenes, protocol, split.data.classes(), &opts).map_err(ev)?;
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
            ci95: main.accuracy_ci95,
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
        let protos = self.inner.prototypes.snapshot();
        let mut proto_idx = Vec::new();
        for p in protos.values() {
            let Some(k) = classes.id(&p.class_name) else {
                continue;
            };
            let (w, h) = (p.frame.width() as f32, p.frame.height() as f32);
            let circle = match &p.part {
                Some(c) => Circle {
                    class: k,
                    x: c.x as f32 + c.width as f32 / 2.0,
                    y: c.y as f32 + c.height as f32 / 2.0,
                    radius: c.width.min(c.height) as f32 / 2.0,
                },
                None => Circle {
                    class: k,
                    x: w / 2.0,
                    y: h / 2.0,
                    radius: w.min(h) / 2.0,
                },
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

    /// [`Engine::gate`] of a candidate trained with `expected` (its preset and channels,
    /// as a training run knows them): what `needle train --promote gate` and the
    /// background jobs call.
    pub async fn gate_expecting(
        &self,
        candidate_id: i64,
        expected: Option<ModelConfig>,
        origin: Origin,
    ) -> Result<GateDecision> {
        self.gate_with(candidate_id, expected, origin).await
    }

    pub(super) async fn gate_with(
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
        // What the candidate is judged against; the promotion below happens only while
        // the store's active model is still this one.
        let judged_against = active.as_ref().and_then(|a| a.id);
        let expected = expected.or_else(|| active.as_ref().map(|a| a.model.config().clone()));
        if let Some(exp) = &expected {
            let got = cand.config();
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
        if cand.card().classes.is_empty() {
            return self
                .reject(candidate_id, "its card lists no classes".into(), None, None)
                .await;
        }
        // A deliberate change of method (a run trained with another preset than the one
        // serving) is allowed, and said so.
        let change = match &active {
            Some(a) if a.model.config().preset.name != cand.config().preset.name => format!(
                "a change of method: {} ({}) replaces {} ({}); ",
                cand.config().preset.method(),
                cand.config().preset.name,
                a.model.config().preset.method(),
                a.model.config().preset.name
            ),
            _ => String::new(),
        };
        let (cand, cand_j, active_j, n, queries, report) = self
            .blocking(move |e| {
                let val = e.validation_set_blocking()?;
                let n = val.frame_ids.len();
                let queries = val.protocol.as_ref().map_or(0, |p| p.queries.len());
                if val.is_empty() {
                    return Ok((cand, None, None, n, queries, None));
                }
                let judge = e.inner.gate.judge.clone();
                let c = match judge.judge(&cand, &val) {
                    Ok(j) => j,
                    Err(err) => {
                        tracing::warn!("judging candidate {candidate_id} failed: {err}");
                        Judgement {
                            score: f64::NAN,
                            ci95: None,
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
                Ok((cand, Some(c), a, n, queries, report))
            })
            .await?;
        // The report's pictures, for the model pages of every station of a plant.
        if let Some(files) = report.as_ref().and_then(|r| r["report_files"].as_array()) {
            let rels: Vec<&str> = files.iter().filter_map(|f| f.as_str()).collect();
            if let Err(e) = self.inner.ws.share(&self.inner.store, &rels).await {
                tracing::warn!("could not share the report of model {candidate_id}: {e}");
            }
        }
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
            m["validation_queries"] = json!(queries);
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
        let cand_ci = cand_j.as_ref().and_then(|j| j.ci95);
        let active_ci = active_j.as_ref().and_then(|j| j.ci95);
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
        let decided = |promoted: bool, reason: String| GateDecision {
            candidate_score: cand_score,
            active_score,
            candidate_ci95: cand_ci,
            active_ci95: active_ci,
            queries,
            ..GateDecision::new(candidate_id, promoted, reason)
        };
        let compared = |c: f64| {
            match active_score {
            Some(a) => format!(
                "validation accuracy {} against the active model's {} on {queries} queries (margin {margin})",
                figure(c, cand_ci),
                figure(a, active_ci)
            ),
            None => format!("validation accuracy {} on {queries} queries", figure(c, cand_ci)),
        }
        };
        let reason = match (cand_score, active_score) {
            (Some(c), _) if !c.is_finite() => {
                let d = self
                    .reject(
                        candidate_id,
                        "its validation metrics could not be computed (NaN or a failed evaluation)"
                            .into(),
                        cand_score,
                        active_score,
                    )
                    .await?;
                return Ok(decided(false, d.reason));
            }
            // Too little evidence either way: neither promoted nor rejected.
            _ if has_active && queries < self.inner.opts.min_validation_queries => {
                let need = self.inner.opts.min_validation_queries;
                let reason = format!(
                    "{queries} validation queries, {need} needed to replace the serving model \
                     (label more frames, or promote it by hand){}",
                    cand_score.map_or(String::new(), |c| format!("; {}", compared(c)))
                );
                return self.hold(candidate_id, reason, origin, decided).await;
            }
            (Some(c), Some(a)) if c < a - margin => {
                let d = self
                    .reject(
                        candidate_id,
                        format!("{change}below the active model: {}", compared(c)),
                        cand_score,
                        active_score,
                    )
                    .await?;
                return Ok(decided(false, d.reason));
            }
            (Some(c), Some(_)) => format!("{change}at least the active model: {}", compared(c)),
            (Some(c), None) if !has_active => {
                format!("first model of this workspace ({})", compared(c))
            }
            (Some(c), None) => format!(
                "{change}{}; the active model could not be judged on the validation split",
                compared(c)
            ),
            (None, _) if !has_active => "first model of this workspace".into(),
            (None, _) => {
                let d = self
                    .reject(
                        candidate_id,
                        "there are no labelled validation frames to compare it with the active model".into(),
                        None,
                        None,
                    )
                    .await?;
                return Ok(decided(false, d.reason));
            }
        };
        self.audit(
            "gate.pass",
            origin,
            &format!("model:{candidate_id}"),
            json!({ "candidate_score": cand_score, "active_score": active_score,
                    "candidate_ci95": cand_ci, "active_ci95": active_ci,
                    "margin": margin, "validation_frames": n, "validation_queries": queries,
                    "method_change": !change.is_empty() }),
        )
        .await;
        let promoted = self
            .promote_loaded_if(candidate_id, cand, origin, &reason, Some(judged_against))
            .await?;
        if promoted.is_none() {
            let now = self.inner.store.active_model().await?.map(|m| m.id);
            let reason = format!(
                "not promoted: the active model changed from {} to {} while it was judged, \
                 and that choice stands (it stays a candidate)",
                judged_against.map_or("the bundled model".into(), |i| format!("model {i}")),
                now.map_or("none".into(), |i| format!("model {i}")),
            );
            self.audit(
                "gate.superseded",
                origin,
                &format!("model:{candidate_id}"),
                json!({ "judged_against": judged_against, "active": now, "reason": reason }),
            )
            .await;
            return Ok(decided(false, reason));
        }
        Ok(decided(true, reason))
    }

    /// Leaves a candidate a candidate for too little evidence: the reason goes on its row
    /// (the front ends show it), into the audit log and to the subscribers.
    async fn hold(
        &self,
        candidate_id: i64,
        reason: String,
        origin: Origin,
        decided: impl Fn(bool, String) -> GateDecision,
    ) -> Result<GateDecision> {
        let row = self.inner.store.model(candidate_id).await?;
        let mut m = match &row.metrics {
            serde_json::Value::Object(o) => serde_json::Value::Object(o.clone()),
            _ => json!({}),
        };
        m["gate_hold"] = json!(reason);
        if let Err(e) = self
            .inner
            .store
            .set_model_metrics(candidate_id, &m.to_string())
            .await
        {
            tracing::warn!("could not store the gate's hold of model {candidate_id}: {e}");
        }
        self.audit(
            "gate.hold",
            origin,
            &format!("model:{candidate_id}"),
            json!({ "reason": reason }),
        )
        .await;
        self.emit(EngineEvent::Held {
            model_id: candidate_id,
            reason: reason.clone(),
        });
        let mut d = decided(false, reason);
        d.held = true;
        Ok(d)
    }

    pub(super) async fn reject(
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
            candidate_score,
            active_score,
            ..GateDecision::new(model_id, false, reason)
        })
    }
}
