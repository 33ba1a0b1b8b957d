//! The model registry side of the engine: the active model behind the lock-free swap, the
//! choice of a model at start (with fallback when a file is missing or corrupt), promote,
//! rollback and pruning of old files.
//!
//! Every change of the active model goes: load the file (sha256, shapes, NaN: through
//! `infer::Model::load_stored`) → change the store (one transaction, audit-logged) → swap
//! the pointer. A broken file therefore never becomes active, and a crash between the store and
//! the swap leaves a store whose active model loads.

use std::collections::HashMap;
use std::path::Path;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Instant, SystemTime};

use arc_swap::ArcSwapOption;
use serde::Serialize;
use serde_json::json;

use super::prototypes::Prototype;
use super::{unix_ms, CrashPoint, Engine, EngineError, EngineEvent, Result};
use crate::infer::{self, Model};
use crate::modelfile;
use crate::store::{ModelRow, ModelState, Origin};
use crate::workspace::HomeTask;

/// The registry's state: the active model behind the swap, the swap counter and history,
/// and the lock that serialises changes of the active model (so the store's order and the
/// pointer's order agree).
pub(super) struct Registry {
    model: ArcSwapOption<ModelHandle>,
    generation: AtomicU64,
    history: Mutex<Vec<ActiveRecord>>,
    swap_lock: tokio::sync::Mutex<()>,
    /// The store's active model that this process could not load when following it: not
    /// tried again (nor reported again) until the store names another.
    follow_failed: Mutex<Option<i64>>,
}

impl Registry {
    pub(super) fn new() -> Self {
        Self {
            model: ArcSwapOption::empty(),
            generation: AtomicU64::new(0),
            history: Mutex::new(Vec::new()),
            swap_lock: tokio::sync::Mutex::new(()),
            follow_failed: Mutex::new(None),
        }
    }

    fn active(&self) -> Option<Arc<ModelHandle>> {
        self.model.load_full()
    }

    /// Points readers at `model`. Requests in flight keep the model they started with.
    fn swap_in(&self, model: Model, id: Option<i64>) {
        let generation = self.generation.fetch_add(1, Ordering::SeqCst) + 1;
        let handle = Arc::new(ModelHandle::new(model, id, generation));
        let mut h = self.history.lock().unwrap_or_else(|p| p.into_inner());
        let at = Instant::now();
        self.model.store(Some(handle));
        h.push(ActiveRecord {
            generation,
            model_id: id,
            at,
            settled: Instant::now(),
            at_ms: unix_ms(SystemTime::now()),
        });
        if h.len() > HISTORY_LEN {
            let cut = h.len() - HISTORY_LEN;
            h.drain(..cut);
        }
    }
}

/// One loaded model as requests see it: the model, its store id (None for the bundled
/// model), and the prototypes computed with it.
pub struct ModelHandle {
    pub model: Model,
    /// The store's id; `None` for the bundled model.
    pub id: Option<i64>,
    pub sha256: String,
    /// Counts swaps: every model made active gets the next number.
    pub generation: u64,
    /// Prototypes by prototype image sha256, computed with this model.
    prototypes: Mutex<HashMap<String, infer::Prototype>>,
    prototypes_computed: AtomicUsize,
}

impl ModelHandle {
    fn new(model: Model, id: Option<i64>, generation: u64) -> Self {
        Self {
            sha256: model.sha256().to_string(),
            model,
            id,
            generation,
            prototypes: Mutex::new(HashMap::new()),
            prototypes_computed: AtomicUsize::new(0),
        }
    }

    /// How many prototypes (needle vectors) this model has computed (each prototype once).
    pub fn vectors_computed(&self) -> usize {
        self.prototypes_computed.load(Ordering::Relaxed)
    }

    /// The prototype of a class's needle image with this model: computed once, then cached.
    /// The engine keeps needles at the active model's input size; a model of another size
    /// computes its vector from the stored file (`reload`), once.
    pub(super) fn prototype(
        &self,
        proto: &Prototype,
        reload: impl FnOnce() -> Result<crate::data::Frame>,
    ) -> Result<infer::Prototype> {
        if let Some(p) = self
            .prototypes
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(&proto.cache_key())
        {
            return Ok(p.clone());
        }
        let spec = self.model.input_spec();
        // A method that cuts the needle around the box does so from the stored frame, at its
        // full resolution (the kept needle is reduced to the input size); the others take
        // the frame at the input size, which the kept needle is.
        let crops = self.model.needle_from_full_frame(proto.part.is_some());
        let p = if proto.is_at((spec.width, spec.height)) && !crops {
            self.model
                .prototype(&proto.frame, proto.part_in(&proto.frame).as_ref())?
        } else {
            let full = reload()?;
            self.model.prototype(&full, proto.part_in(&full).as_ref())?
        };
        let mut cache = self.prototypes.lock().unwrap_or_else(|p| p.into_inner());
        let p = cache
            .entry(proto.cache_key())
            .or_insert_with(|| {
                self.prototypes_computed.fetch_add(1, Ordering::Relaxed);
                p
            })
            .clone();
        Ok(p)
    }
}

/// One entry of the active-model history: which model became active, when.
#[derive(Debug, Clone, Serialize)]
pub struct ActiveRecord {
    pub generation: u64,
    pub model_id: Option<i64>,
    /// Just before the pointer changed.
    #[serde(skip)]
    pub at: Instant,
    /// Just after it changed.
    #[serde(skip)]
    pub settled: Instant,
    pub at_ms: i64,
}

const HISTORY_LEN: usize = 10_000;

impl Engine {
    /// The active model now (one atomic load; keep the `Arc` for the whole request).
    pub fn active(&self) -> Option<Arc<ModelHandle>> {
        self.inner.models.active()
    }

    /// The store id of the active model (None: the bundled model, or none).
    pub fn active_model_id(&self) -> Option<i64> {
        self.inner.models.model.load().as_ref().and_then(|m| m.id)
    }

    /// Which models were active, in order (the newest `HISTORY_LEN`).
    pub fn active_history(&self) -> Vec<ActiveRecord> {
        self.inner
            .models
            .history
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// Loads a store row's model off the executor (its file, checked, and its hash the
    /// one the store recorded; from a shared store when this home lacks it).
    pub(super) async fn load_row(&self, row: &ModelRow) -> Result<Model> {
        infer::fetch_stored(&self.inner.ws, &self.inner.store, row).await?;
        let row = row.clone();
        self.blocking(move |e| Ok(Model::load_stored(&e.inner.ws, &row, e.device())?))
            .await
    }

    fn swap_in(&self, model: Model, id: Option<i64>) {
        self.inner.models.swap_in(model, id)
    }

    /// Makes a candidate or retired model active: load, store, swap.
    pub async fn promote(&self, model_id: i64, origin: Origin, reason: &str) -> Result<ModelRow> {
        let row = self.inner.store.model(model_id).await?;
        let model = self.load_row(&row).await?;
        // A candidate the gate held for too little evidence, promoted by a person: said so
        // in the reason and the audit log, so nobody later reads it as the gate's choice.
        let held = row.metrics.get("gate_hold").and_then(|h| h.as_str());
        let reason = match held {
            Some(h) if row.state == crate::store::ModelState::Candidate => {
                self.audit(
                    "gate.manual_promote",
                    origin,
                    &format!("model:{model_id}"),
                    serde_json::json!({ "held_because": h, "reason": reason }),
                )
                .await;
                format!("{reason} (a manual promote; the gate had held it: {h})")
            }
            _ => reason.to_string(),
        };
        self.promote_loaded(model_id, model, origin, &reason).await
    }

    /// Promote with the model already loaded.
    pub(super) async fn promote_loaded(
        &self,
        model_id: i64,
        model: Model,
        origin: Origin,
        reason: &str,
    ) -> Result<ModelRow> {
        self.promote_loaded_if(model_id, model, origin, reason, None)
            .await?
            .ok_or_else(|| EngineError::Invalid("the active model changed meanwhile".into()))
    }

    /// Promote with the model already loaded, and with `expected_active: Some(x)` only
    /// while the store's active model is still `x` (the gate's path: it judged the
    /// candidate against `x`). Checked under the swap lock and inside the store's
    /// transaction, so a promote by an operator (here or in another process) during the
    /// gate's evaluation stands: `None`, nothing changed.
    pub(super) async fn promote_loaded_if(
        &self,
        model_id: i64,
        model: Model,
        origin: Origin,
        reason: &str,
        expected_active: Option<Option<i64>>,
    ) -> Result<Option<ModelRow>> {
        let _g = self.inner.models.swap_lock.lock().await;
        let previous = self.inner.store.active_model().await?.map(|m| m.id);
        let row = match expected_active {
            Some(expected) => {
                match self
                    .inner
                    .store
                    .promote_if_active_is(model_id, expected, origin, Some(reason))
                    .await?
                {
                    Some(row) => row,
                    None => return Ok(None),
                }
            }
            None => {
                self.inner
                    .store
                    .promote(model_id, origin, Some(reason))
                    .await?
            }
        };
        if self.inner.opts.crash_point == CrashPoint::AbortAfterStorePromote {
            std::process::abort();
        }
        if self.inner.opts.crash_point == CrashPoint::AfterStorePromote {
            return Err(EngineError::Injected(
                "after the store promoted, before the swap",
            ));
        }
        self.swap_in(model, Some(model_id));
        drop(_g);
        self.emit(EngineEvent::Promoted {
            model_id,
            previous,
            reason: reason.to_string(),
            origin,
        });
        self.prune().await;
        Ok(Some(row))
    }

    /// Follows the store: when its active model is not the one this process serves (a
    /// promote or rollback made by another process on the same home), loads it and swaps
    /// it in; the classes' prototypes likewise. Called by the engine's watch on the store
    /// (every [`super::EngineOptions::follow_every`]) when the store changed.
    pub async fn follow_store(&self) -> Result<()> {
        if !self.prototypes_current().await? {
            self.load_prototypes().await?;
            self.emit(EngineEvent::PrototypesReloaded {
                classes: self.inner.prototypes.snapshot().len(),
            });
        }
        let Some(row) = self.inner.store.active_model().await? else {
            // No stored model is active: what serves (the bundled model, or none) stays.
            return Ok(());
        };
        if self.active_model_id() == Some(row.id) {
            return Ok(());
        }
        {
            let mut failed = self
                .inner
                .models
                .follow_failed
                .lock()
                .unwrap_or_else(|p| p.into_inner());
            if *failed == Some(row.id) {
                // Reported once; the report itself is a store change, so retrying on every
                // change would never end.
                return Ok(());
            }
            *failed = None;
        }
        let model = match self.load_row(&row).await {
            Ok(m) => m,
            Err(e) => {
                *self
                    .inner
                    .models
                    .follow_failed
                    .lock()
                    .unwrap_or_else(|p| p.into_inner()) = Some(row.id);
                self.load_failed(Some(row.id), &row.file, &e.to_string())
                    .await;
                return Ok(());
            }
        };
        let _g = self.inner.models.swap_lock.lock().await;
        // Loading took a while: swap only if that is still the store's choice.
        let now = self.inner.store.active_model().await?.map(|m| m.id);
        let previous = self.active_model_id();
        if now != Some(row.id) || previous == Some(row.id) {
            return Ok(());
        }
        self.swap_in(model, Some(row.id));
        drop(_g);
        self.emit(EngineEvent::Followed {
            model_id: row.id,
            previous,
        });
        Ok(())
    }

    /// Makes a previously active (retired) model active again: load, store, swap.
    pub async fn rollback(&self, to_model_id: i64, origin: Origin) -> Result<ModelRow> {
        let row = self.inner.store.model(to_model_id).await?;
        if row.state != ModelState::Retired {
            return Err(EngineError::Invalid(format!(
                "model {to_model_id} is {}; only a retired (previously active) model can be rolled back to",
                row.state
            )));
        }
        let model = self.load_row(&row).await?;
        let _g = self.inner.models.swap_lock.lock().await;
        let previous = self.inner.store.active_model().await?.map(|m| m.id);
        let row = self.inner.store.rollback(to_model_id, origin).await?;
        self.swap_in(model, Some(to_model_id));
        drop(_g);
        self.emit(EngineEvent::RolledBack {
            model_id: to_model_id,
            previous,
            origin,
        });
        Ok(row)
    }

    /// At start: the store's active model; if its file is missing or corrupt, the newest
    /// retired model that loads (the store rolls back to it and the broken one is
    /// rejected, so the next start does not try it again); then the bundled model; then
    /// none. Each step is an event and an audit entry.
    pub(super) async fn choose_startup_model(&self) -> Result<()> {
        let _g = self.inner.models.swap_lock.lock().await;
        let store = &self.inner.store;
        let active = store.active_model().await?;
        let mut failed: Option<(i64, String)> = None;
        if let Some(row) = &active {
            match self.load_row(row).await {
                Ok(m) => {
                    self.swap_in(m, Some(row.id));
                    return Ok(());
                }
                Err(e) => {
                    let msg = e.to_string();
                    self.load_failed(Some(row.id), &row.file, &msg).await;
                    failed = Some((row.id, msg));
                }
            }
        }
        if let Some((broken, why)) = &failed {
            let retired: Vec<ModelRow> = store
                .models()
                .await?
                .into_iter()
                .filter(|m| m.state == ModelState::Retired)
                .collect();
            for row in retired {
                match self.load_row(&row).await {
                    Ok(m) => {
                        store.rollback(row.id, Origin::Engine).await?;
                        let reason = format!(
                            "the active model {broken} could not be loaded ({why}); fell back to model {}",
                            row.id
                        );
                        store
                            .reject(
                                *broken,
                                &format!("its file could not be loaded: {why}"),
                                Origin::Engine,
                            )
                            .await?;
                        self.swap_in(m, Some(row.id));
                        self.audit(
                            "model.fallback",
                            Origin::Engine,
                            &format!("model:{}", row.id),
                            json!({ "from": broken, "to": row.id, "reason": reason }),
                        )
                        .await;
                        self.emit(EngineEvent::FellBack {
                            from: Some(*broken),
                            to: Some(row.id),
                            bundled: false,
                            reason,
                        });
                        return Ok(());
                    }
                    Err(e) => {
                        self.load_failed(Some(row.id), &row.file, &e.to_string())
                            .await
                    }
                }
            }
        }
        let bundled = self.inner.opts.bundled_model.clone();
        match self.blocking(move |e| Ok(bundled.load(e.device())?)).await {
            Ok(Some(m)) => {
                self.swap_in(m, None);
                if let Some((broken, why)) = failed {
                    let reason = format!(
                        "the active model {broken} could not be loaded ({why}) and no earlier model loads; serving the bundled model"
                    );
                    self.audit(
                        "model.fallback",
                        Origin::Engine,
                        &format!("model:{broken}"),
                        json!({ "from": broken, "to": "bundled", "reason": reason }),
                    )
                    .await;
                    self.emit(EngineEvent::FellBack {
                        from: Some(broken),
                        to: None,
                        bundled: true,
                        reason,
                    });
                }
                return Ok(());
            }
            Ok(None) => {}
            Err(e) => {
                let what = self.inner.opts.bundled_model.describe();
                self.load_failed(None, &what, &e.to_string()).await
            }
        }
        let message = match failed {
            Some((broken, why)) => format!(
                "no model loads: the active model {broken} failed ({why}) and there is no earlier or bundled model; inference is off until a model is trained"
            ),
            None => "no model yet: inference is off until a model is trained (needle train) or bundled".into(),
        };
        self.audit(
            "engine.no_model",
            Origin::Engine,
            "engine:0",
            json!({ "message": message }),
        )
        .await;
        self.emit(EngineEvent::NoModel { message });
        Ok(())
    }

    async fn load_failed(&self, model_id: Option<i64>, file: &str, error: &str) {
        tracing::warn!("model {model_id:?} ({file}) could not be loaded: {error}");
        self.audit(
            "model.load_failed",
            Origin::Engine,
            &model_id.map_or("model:bundled".to_string(), |i| format!("model:{i}")),
            json!({ "file": file, "error": error }),
        )
        .await;
        self.emit(EngineEvent::ModelLoadFailed {
            model_id,
            file: file.to_string(),
            error: error.to_string(),
        });
    }

    /// Deletes old models: keeps the active model and the newest retired ones up to
    /// `keep_models` in all (older retired ones lose their row and file), and the files of
    /// the newest `keep_models` rejected ones (older rejected rows keep their reason, not
    /// their file). Never a candidate (a gate may be judging it), never the serving model.
    /// Failures are logged, not raised.
    pub async fn prune(&self) {
        // Once per home: a second process pruning at the same time could delete a file
        // the first just decided to keep.
        let lock = match self.inner.ws.lock_home(HomeTask::Pruning) {
            Ok(l) => l,
            Err(e) => {
                tracing::info!("pruning skipped: {e}");
                return;
            }
        };
        if let Err(e) = self.prune_inner().await {
            tracing::warn!("pruning old models failed: {e}");
        }
        drop(lock);
    }

    async fn prune_inner(&self) -> Result<()> {
        let keep = self.inner.opts.keep_models.max(1);
        let models = self.inner.store.models().await?; // newest first
        let retired: Vec<&ModelRow> = models
            .iter()
            .filter(|m| m.state == ModelState::Retired)
            .collect();
        let rejected: Vec<&ModelRow> = models
            .iter()
            .filter(|m| m.state == ModelState::Rejected)
            .collect();
        let serving = self.active_model_id();
        // Retired beyond the count: row and file go (a rollback to them could not load).
        for row in retired.iter().skip(keep - 1) {
            if Some(row.id) == serving {
                continue;
            }
            self.inner.store.delete_model_row(row.id).await?;
            self.remove_unshared(&row.file).await?;
            self.emit(EngineEvent::Pruned {
                model_id: row.id,
                file: row.file.clone(),
            });
        }
        // Rejected beyond the count: the file goes, the row stays with its reason.
        for row in rejected.iter().skip(keep) {
            if self.remove_unshared(&row.file).await? {
                self.emit(EngineEvent::Pruned {
                    model_id: row.id,
                    file: row.file.clone(),
                });
            }
        }
        Ok(())
    }
}

impl Engine {
    /// Deletes a model file unless a live (not rejected) row still names it. True when
    /// the file was there.
    async fn remove_unshared(&self, file: &str) -> Result<bool> {
        let shared = self
            .inner
            .store
            .models()
            .await?
            .iter()
            .any(|m| m.file == file && m.state != ModelState::Rejected);
        if shared {
            return Ok(false);
        }
        let Ok(path) = self.inner.ws.path(file) else {
            return Ok(false);
        };
        let existed = path.exists();
        remove_model_files(&path);
        if self.inner.store.is_shared() {
            // Nobody in the plant loads it any more: its stored copy goes too.
            let card = modelfile::card_path(std::path::Path::new(file));
            let card = card.to_string_lossy();
            if let Err(e) = self.inner.store.delete_files(&[file, &card]).await {
                tracing::warn!("cannot remove {file} from the shared store: {e}");
            }
        }
        Ok(existed)
    }
}

fn remove_model_files(weights: &Path) {
    for p in [modelfile::card_path(weights), weights.to_path_buf()] {
        if let Err(e) = std::fs::remove_file(&p) {
            if e.kind() != std::io::ErrorKind::NotFound {
                tracing::warn!("cannot remove {}: {e}", p.display());
            }
        }
    }
}
