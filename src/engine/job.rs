//! Background re-training: one job at a time, in its own thread, running
//! [`crate::train::execute_run`] (the same run as `needle train`) on the store's confirmed
//! labels. Progress events go to every subscriber (and the run's `events.jsonl`); the stop
//! flag ends it at a checkpoint (cancelled, resumable); an interrupted or cancelled run
//! resumes from its last checkpoint. A finished run's model goes through the gate
//! (`engine/gate.rs`).
//!
//! With a plant's worker (`Trainer::Worker`, a shared store) a station trains nothing
//! itself: starting, resuming and cancelling become the queue's (the store's `queue_run`,
//! `requeue_run`, `request_cancel`), and the worker runs the queued run through this same
//! job (`engine/worker.rs`). In a shared store every job also watches its run's row: a
//! cancel asked elsewhere stops it at its next checkpoint, and a lost lease (another worker
//! took the run over) stops it without a word to the store.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use serde::Serialize;
use serde_json::json;
use tokio::sync::watch;

use super::gate::GateDecision;
use super::{Engine, EngineError, EngineEvent, Result, Trainer};
use crate::model::preset::ModelConfig;
use crate::store::{Origin, RunRow, RunStatus};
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

/// Why a job was asked to stop, which decides what its run becomes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum StopKind {
    /// Cancelled (resumable), by whoever asked.
    Cancel(Origin),
    /// Back to the queue: a worker stopping cleanly; the next claim resumes it.
    Release,
    /// Someone else trains it now (its lease ran out and another worker claimed it):
    /// leave the store alone.
    Lost,
}

/// The running job, as the engine holds it.
struct Job {
    pub run_id: i64,
    stop: Arc<AtomicBool>,
    stop_kind: Arc<Mutex<StopKind>>,
    done: watch::Receiver<Option<JobEnd>>,
}

/// How often a job in a shared store reads its run's row (a cancel asked elsewhere, a
/// lost lease).
const WATCH_EVERY: std::time::Duration = std::time::Duration::from_secs(1);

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
    ///
    /// With a plant's worker the run is queued instead (`JobQueued`): the worker trains it,
    /// and every station follows the model it promotes.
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
        // Re-training a method that fine-tunes starts from the active model (its
        // embeddings and objectness on the station's kinds) when it is the same network.
        if cfg.init_weights.is_none() && crate::infer::method::info(&cfg.preset).fine_tunes {
            if let Some(active) = self.active() {
                let same = active.model.config().preset == cfg.preset
                    && active.model.config().channels == cfg.channels;
                if same {
                    cfg.init_weights = self.weights_file(&active.model)?;
                }
            }
        }
        if self.inner.opts.trainer == Trainer::Worker {
            // The worker is another machine: it starts from the same model through the
            // shared store, named relative to a home (a model from outside the home is
            // not the plant's: the worker starts fresh).
            let ws = &self.inner.ws;
            let rel = cfg
                .init_weights
                .take()
                .filter(|name| std::path::Path::new(name).is_relative());
            if let Some(rel) = rel {
                ws.share(&self.inner.store, &[rel.as_str()]).await?;
                cfg.init_weights = Some(rel);
            }
            let cfg_json = serde_json::to_string(&cfg)
                .map_err(|e| EngineError::Invalid(format!("cannot encode the settings: {e}")))?;
            let run = self
                .inner
                .store
                .queue_run(cfg.iterations as i64, &cfg_json, origin)
                .await?;
            self.emit(EngineEvent::JobQueued {
                run_id: run.id,
                iterations: cfg.iterations,
                origin,
            });
            return Ok(run);
        }
        // One training per home, across processes (a scripted `needle train` included).
        let home = self.inner.ws.lock_home(HomeTask::Training)?;
        let (run, lock) = prepare_new_run(&self.inner.ws, &self.inner.store, &cfg, origin).await?;
        self.spawn_job(run.clone(), cfg, false, (home, lock), origin)?;
        Ok(run)
    }

    /// A file holding `model`'s weights for a run to start from, named as the home names
    /// its files (relative to it; absolute when it lies elsewhere): its own file, or for the
    /// model built into the binary a copy written into the home's models folder.
    fn weights_file(&self, model: &crate::infer::Model) -> Result<Option<String>> {
        use crate::infer::Source;
        let ws = &self.inner.ws;
        Ok(match model.source() {
            Source::Stored { file, .. } => Some(ws.name_of(&ws.path(file)?)),
            Source::File(p) | Source::Bundled(Some(p)) => {
                Some(ws.name_of(&std::path::absolute(p).unwrap_or_else(|_| p.clone())))
            }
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
                Some(ws.name_of(&path))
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
        if self.inner.opts.trainer == Trainer::Worker {
            return self.requeue(run_id, origin).await;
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

    /// Asks the job to stop: it saves a checkpoint and ends as cancelled (resumable). With
    /// a plant's worker and no job here: the newest queued or running worker run (the
    /// worker stops it at its next checkpoint).
    pub async fn cancel_training(&self, origin: Origin) -> Result<i64> {
        if self.inner.opts.trainer == Trainer::Worker && self.training_run().is_none() {
            let run = self
                .inner
                .store
                .runs()
                .await?
                .into_iter()
                .find(|r| {
                    r.for_worker && matches!(r.status, RunStatus::Queued | RunStatus::Running)
                })
                .ok_or(EngineError::NoJob)?;
            self.inner.store.request_cancel(run.id, origin).await?;
            return Ok(run.id);
        }
        let run_id = self
            .stop_job(StopKind::Cancel(origin))
            .ok_or(EngineError::NoJob)?;
        self.audit(
            "train.cancel_request",
            origin,
            &format!("run:{run_id}"),
            json!({}),
        )
        .await;
        Ok(run_id)
    }

    /// Sets the running job's stop flag with why; its run id, or `None` without a job.
    pub(super) fn stop_job(&self, kind: StopKind) -> Option<i64> {
        self.stop_job_if(None, kind)
    }

    /// [`Engine::stop_job`] only if the running job trains `run_id`.
    fn stop_job_of(&self, run_id: i64, kind: StopKind) -> Option<i64> {
        self.stop_job_if(Some(run_id), kind)
    }

    fn stop_job_if(&self, run_id: Option<i64>, kind: StopKind) -> Option<i64> {
        let job = self
            .inner
            .jobs
            .slot
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        let job = job
            .as_ref()
            .filter(|j| run_id.is_none_or(|id| id == j.run_id))?;
        let mut k = job.stop_kind.lock().unwrap_or_else(|p| p.into_inner());
        // A lost lease outranks any request: the run is someone else's now.
        if *k != StopKind::Lost {
            *k = kind;
        }
        job.stop.store(true, Ordering::SeqCst);
        Some(job.run_id)
    }

    /// The worker's queue takes an interrupted or cancelled run again (`run_id`, or the
    /// newest such).
    async fn requeue(&self, run_id: Option<i64>, origin: Origin) -> Result<RunRow> {
        let id = match run_id {
            Some(id) => id,
            None => self
                .inner
                .store
                .runs()
                .await?
                .into_iter()
                .find(|r| matches!(r.status, RunStatus::Interrupted | RunStatus::Cancelled))
                .map(|r| r.id)
                .ok_or_else(|| {
                    EngineError::Invalid(
                        "there is no interrupted or stopped training run to resume".into(),
                    )
                })?,
        };
        let run = self.inner.store.requeue_run(id, origin).await?;
        self.emit(EngineEvent::JobQueued {
            run_id: run.id,
            iterations: run.iterations_total.max(0) as u64,
            origin,
        });
        Ok(run)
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

    pub(super) fn spawn_job(
        &self,
        run: RunRow,
        cfg: TrainConfig,
        resume: bool,
        lock: (HomeLock, RunLock),
        origin: Origin,
    ) -> Result<()> {
        let run_id = run.id;
        let stop = Arc::new(AtomicBool::new(false));
        let stop_kind = Arc::new(Mutex::new(StopKind::Cancel(origin)));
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
                stop_kind: stop_kind.clone(),
                done: rx.clone(),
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
                    this.job_body(&run, &cfg, resume, &stop, &stop_kind, origin)
                }))
                .unwrap_or_else(|_| {
                    let error = "the training thread failed unexpectedly (a panic inside training); start a new run".to_string();
                    let _ = this.inner.rt.block_on(this.inner.store.fail_run(run.fence(), &error, origin));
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
        if self.inner.store.is_shared() {
            self.watch_run(run_id, rx);
        }
        Ok(())
    }

    /// Reads the job's run row every `WATCH_EVERY` until the job ends: a cancel asked in
    /// another process stops it (cancelled, resumable); a lease that is no longer this
    /// session's stops it as lost.
    fn watch_run(&self, run_id: i64, mut done: watch::Receiver<Option<JobEnd>>) {
        let this = self.clone();
        self.inner.rt.spawn(async move {
            let me = this.inner.store.session().map(str::to_string);
            loop {
                tokio::select! {
                    _ = tokio::time::sleep(WATCH_EVERY) => {}
                    r = done.changed() => if r.is_err() || done.borrow().is_some() { return },
                }
                let row = match this.inner.store.run(run_id).await {
                    Ok(r) => r,
                    Err(e) => {
                        tracing::warn!("cannot read training run {run_id}: {e}");
                        continue;
                    }
                };
                if row.status != RunStatus::Running {
                    // It ended (the job is judging its model now, or was ended elsewhere).
                    return;
                }
                if row.lease_owner != me {
                    tracing::warn!(
                        "training run {run_id} is trained by {:?} now: stopping it here",
                        row.lease_owner
                    );
                    this.stop_job_of(run_id, StopKind::Lost);
                    return;
                }
                if row.cancel_requested {
                    this.stop_job_of(run_id, StopKind::Cancel(Origin::Engine));
                }
            }
        });
    }

    fn job_body(
        &self,
        run: &RunRow,
        cfg: &TrainConfig,
        resume: bool,
        stop: &AtomicBool,
        stop_kind: &Mutex<StopKind>,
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
                let kind = *stop_kind.lock().unwrap_or_else(|p| p.into_inner());
                let store = &self.inner.store;
                let ended = match kind {
                    StopKind::Cancel(by) => {
                        rt.block_on(store.cancel_run(run.fence(), by)).map(|_| ())
                    }
                    StopKind::Release => rt.block_on(store.release_run(run.fence())).map(|_| ()),
                    StopKind::Lost => Ok(()),
                };
                if let Err(e) = ended {
                    tracing::warn!("cannot end run {run_id} ({kind:?}): {e}");
                }
                self.emit(EngineEvent::JobCancelled { run_id, iteration });
                JobEnd::Cancelled { run_id, iteration }
            }
            Err(e) if e.is_fenced() => {
                // One line, and nothing written: the run is the other worker's.
                let error = e.to_string();
                tracing::warn!("{error}");
                self.emit(EngineEvent::JobFailed {
                    run_id,
                    error: error.clone(),
                });
                JobEnd::Failed { run_id, error }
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
