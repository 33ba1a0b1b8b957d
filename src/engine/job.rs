//! Background re-training: one job at a time, in its own thread, running
//! [`crate::train::execute_run`] (the same run as `needle train`) on the store's confirmed
//! labels. Progress events go to every subscriber (and the run's `events.jsonl`); the stop
//! flag ends it at a checkpoint (cancelled, resumable); an interrupted or cancelled run
//! resumes from its last checkpoint. A finished run's model goes through the gate
//! (`engine/gate.rs`).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use serde::Serialize;
use serde_json::json;
use tokio::sync::watch;

use super::gate::GateDecision;
use super::{Engine, EngineError, EngineEvent, Result};
use crate::model::preset::{Method, ModelConfig};
use crate::store::{Origin, RunRow};
use crate::train::{
    execute_run, prepare_new_run, prepare_resume, RunEnd, RunParams, TrainConfig, TrainData,
    TrainEvent, TrainSettings,
};
use crate::workspace::{HomeLock, HomeTask, RunLock};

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

/// The running job, as the engine holds it.
struct Job {
    pub run_id: i64,
    stop: Arc<AtomicBool>,
    cancel_origin: Arc<Mutex<Origin>>,
    done: watch::Receiver<Option<JobEnd>>,
}

/// The jobs' state: the one running job, if any.
#[derive(Default)]
pub(super) struct Jobs {
    slot: Mutex<Option<Job>>,
}

impl Engine {
    /// The running job's run id, if any.
    pub fn training_run(&self) -> Option<i64> {
        self.inner
            .jobs
            .slot
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .as_ref()
            .map(|j| j.run_id)
    }

    /// Starts a background training job on the store's labels (one at a time). Settings
    /// without a preset take the active model's, else the engine's default preset; the
    /// run always leaves the gate's validation fifth out (`validation_seed`).
    pub async fn start_training(&self, settings: TrainSettings, origin: Origin) -> Result<RunRow> {
        if let Some(id) = self.training_run() {
            return Err(EngineError::Busy(id));
        }
        let default_preset = self
            .active()
            .map(|a| a.model.config().preset.name.clone())
            .unwrap_or_else(|| self.inner.opts.default_preset.clone());
        let mut cfg = settings.config(&default_preset)?;
        cfg.split_seed = Some(self.inner.opts.validation_seed);
        // Re-training the compare method fine-tunes the active model (its embeddings and
        // objectness on the station's kinds) when it is the same network.
        if cfg.init_weights.is_none() && cfg.preset.method() == Method::Compare {
            if let Some(active) = self.active() {
                let same = active.model.config().preset == cfg.preset
                    && active.model.config().channels == cfg.channels;
                if same {
                    cfg.init_weights = self.weights_file(&active.model)?;
                }
            }
        }
        // One training per home, across processes (a scripted `needle train` included).
        let home = self.inner.ws.lock_home(HomeTask::Training)?;
        let (run, lock) = prepare_new_run(&self.inner.ws, &self.inner.store, &cfg, origin).await?;
        self.spawn_job(run.clone(), cfg, false, (home, lock), origin)?;
        Ok(run)
    }

    /// A file holding `model`'s weights for a run to start from: its own file, or for the
    /// model built into the binary a copy written into the home's models folder.
    fn weights_file(&self, model: &crate::infer::Model) -> Result<Option<String>> {
        use crate::infer::Source;
        let ws = &self.inner.ws;
        Ok(match model.source() {
            Source::Stored { file, .. } => Some(ws.path(file)?.to_string_lossy().into_owned()),
            Source::File(p) | Source::Bundled(Some(p)) => Some(p.to_string_lossy().into_owned()),
            Source::Bundled(None) => {
                let card = crate::infer::bundled::check(
                    crate::infer::bundled::WEIGHTS,
                    crate::infer::bundled::CARD,
                )?;
                let path = crate::modelfile::write(
                    &ws.models_dir(),
                    crate::infer::bundled::WEIGHTS,
                    card,
                )?;
                Some(path.to_string_lossy().into_owned())
            }
            Source::Unsaved => None,
        })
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
        let home = self.inner.ws.lock_home(HomeTask::Training)?;
        let (run, cfg, lock) = prepare_resume(
            &self.inner.ws,
            &self.inner.store,
            run_id,
            iterations,
            origin,
        )
        .await?;
        self.spawn_job(run.clone(), cfg, true, (home, lock), origin)?;
        Ok(run)
    }

    /// Asks the job to stop: it saves a checkpoint and ends as cancelled (resumable).
    pub async fn cancel_training(&self, origin: Origin) -> Result<i64> {
        let run_id = {
            let job = self
                .inner
                .jobs
                .slot
                .lock()
                .unwrap_or_else(|p| p.into_inner());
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
            let job = self
                .inner
                .jobs
                .slot
                .lock()
                .unwrap_or_else(|p| p.into_inner());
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
        lock: (HomeLock, RunLock),
        origin: Origin,
    ) -> Result<()> {
        let stop = Arc::new(AtomicBool::new(false));
        let cancel_origin = Arc::new(Mutex::new(origin));
        let (tx, rx) = watch::channel(None);
        {
            let mut slot = self
                .inner
                .jobs
                .slot
                .lock()
                .unwrap_or_else(|p| p.into_inner());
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
                    .jobs
                    .slot
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .take();
                let _ = tx.send(Some(end));
            });
        if let Err(e) = spawned {
            self.inner
                .jobs
                .slot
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
            RunParams {
                rt: &rt,
                ws: &self.inner.ws,
                store: &self.inner.store,
                run,
                cfg,
                resume,
                data: TrainData::Store { exclude: &[] },
                stop,
                device: self.device(),
                origin,
            },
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
