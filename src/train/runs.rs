//! A training run in the workspace, from start to model file: the shared use case of
//! `needle train` and the engine's background jobs. A run is prepared (its folder locked,
//! its row started: [`prepare_new_run`], or an interrupted one taken up again:
//! [`prepare_resume`]), executed on the store's labels or a dataset folder
//! ([`execute_run`]: the training loop, its event log, checkpoints' progress in the
//! store), and ends as a model file registered as a candidate ([`register_file`]). What
//! happens to the candidate (the engine's gate, or the CLI's "first model is active") is
//! the caller's.

use std::path::Path;
use std::sync::atomic::AtomicBool;

use candle_core::Device;
use serde_json::json;
use tokio::runtime::Handle;

use super::{EvalHook, TrainConfig, TrainError, TrainEvent, TrainSet};
use crate::data::Frame;
use crate::domain::Circle;
use crate::model::preset::{Channels, ModelConfig};
use crate::modelfile::{self, ModelCard};
use crate::store::{ModelRow, NewModel, Origin, RunRow, RunStatus, Store, StoreError};
use crate::workspace::{RunLock, Workspace};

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
) -> Result<(RunRow, RunLock), TrainError> {
    cfg.validate()?;
    let dir = format!("runs/run-{}-{}", modelfile::now_ms(), std::process::id());
    let lock = ws.lock_run(&dir)?;
    let cfg_json = serde_json::to_string(cfg)
        .map_err(|e| TrainError::Config(format!("cannot encode the settings: {e}")))?;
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
) -> Result<(RunRow, TrainConfig, RunLock), TrainError> {
    ws.recover_runs(store).await?;
    let resumable = |r: &RunRow| matches!(r.status, RunStatus::Interrupted | RunStatus::Cancelled);
    let run = match run_id {
        Some(id) => {
            let r = store.run(id).await?;
            if !resumable(&r) {
                return Err(TrainError::Config(format!(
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
                TrainError::Config(
                    "there is no interrupted or stopped training run to resume".into(),
                )
            })?,
    };
    let mut cfg: TrainConfig = serde_json::from_value(run.config.clone()).map_err(|e| {
        TrainError::Config(format!(
            "the stored settings of training run {} are unreadable: {e}",
            run.id
        ))
    })?;
    if let Some(n) = iterations {
        cfg.iterations = n;
    }
    let lock = ws.lock_run(&run.checkpoint_dir)?;
    // Trained elsewhere (a shared store): its checkpoints come from the store.
    super::shared::pull_checkpoints(ws, store, &run).await?;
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

/// A prepared run and where it runs: what [`execute_run`] needs.
pub struct RunParams<'a> {
    /// Runs the store calls: the caller is a thread that is not an async worker.
    pub rt: &'a Handle,
    pub ws: &'a Workspace,
    pub store: &'a Store,
    pub run: &'a RunRow,
    pub cfg: &'a TrainConfig,
    /// Continue from the run's last checkpoint.
    pub resume: bool,
    pub data: TrainData<'a>,
    /// Set to stop at the next iteration (after a checkpoint).
    pub stop: &'a AtomicBool,
    pub device: &'a Device,
    /// Who asked for the run (the store's audit log).
    pub origin: Origin,
}

/// Runs a prepared run to its end, blocking: loads the frames, trains (every event goes to
/// `on_event` and the run's `events.jsonl`; checkpoints update the run's progress), then
/// writes the model file and registers it as a candidate and finishes the run; a stop
/// leaves the run to the caller to cancel (resumable); an error fails it.
pub fn execute_run(
    p: RunParams<'_>,
    eval: Option<EvalHook<'_>>,
    on_event: &mut dyn FnMut(TrainEvent),
) -> Result<RunEnd, TrainError> {
    let (rt, store, run, origin) = (p.rt, p.store, p.run, p.origin);
    let r = execute_inner(p, eval, on_event);
    match &r {
        // The run is another trainer's now: nothing more is written for it here.
        Err(e) if e.is_fenced() => {}
        Err(e) => {
            let msg = e.to_string();
            match rt.block_on(store.fail_run(run.fence(), &msg, origin)) {
                // The store cannot take it now (a full disk, an outage): marked as soon
                // as it can, so that the run does not stay "running" with no trainer.
                Err(err) if err.is_outage() => {
                    let (store, fence) = (store.clone(), run.fence());
                    rt.spawn(async move {
                        for _ in 0..300 {
                            tokio::time::sleep(std::time::Duration::from_secs(2)).await;
                            match store.fail_run(fence, &msg, origin).await {
                                Err(e) if e.is_outage() => continue,
                                _ => return,
                            }
                        }
                    });
                }
                _ => {}
            }
        }
        Ok(_) => {}
    }
    r
}

fn execute_inner(
    p: RunParams<'_>,
    eval: Option<EvalHook<'_>>,
    on_event: &mut dyn FnMut(TrainEvent),
) -> Result<RunEnd, TrainError> {
    let RunParams {
        rt,
        ws,
        store,
        run,
        cfg,
        resume,
        data,
        stop,
        device,
        origin,
    } = p;
    // A stream run renders its own episodes: no labelled set to read.
    let set = match data {
        _ if cfg.stream.is_some() => None,
        TrainData::Dataset(dir) => Some(TrainSet::from_dataset(
            dir,
            &cfg.preset,
            cfg.channels,
            cfg.needle_crop,
            device,
        )?),
        TrainData::Store { exclude } => {
            let with_depth = cfg.channels == Channels::Rgbd;
            let (classes, frames) = rt.block_on(ws.labeled_frames(store, with_depth))?;
            if frames.is_empty() {
                return Err(TrainError::Data(format!(
                    "the workspace {} has no labelled images: import some (needle import DIR) or confirm some labels",
                    ws.root.display()
                )));
            }
            let frames: Vec<(String, Frame, Vec<Circle>)> = frames
                .into_iter()
                .filter(|(id, _, _)| !exclude.contains(id))
                .map(|(id, f, c)| (format!("image {id}"), f, c))
                .collect();
            Some(TrainSet::from_frames(
                classes,
                &frames,
                &cfg.preset,
                cfg.channels,
                cfg.needle_crop,
                device,
            )?)
        }
    };
    let run_dir = ws.path(&run.checkpoint_dir)?;
    std::fs::create_dir_all(&run_dir)
        .map_err(|e| TrainError::Io(format!("cannot create {}: {e}", run_dir.display())))?;
    let log_path = run_dir.join(super::EVENTS_FILE);
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(|e| TrainError::Io(format!("cannot open {}: {e}", log_path.display())))?;
    // Set when a write for the run is refused because another trainer holds its lease
    // now: the loop stops at once and the run is left to that trainer.
    let fenced: std::cell::RefCell<Option<StoreError>> = Default::default();
    let mut events = |e: TrainEvent| {
        if let Ok(s) = serde_json::to_string(&e) {
            use std::io::Write;
            let _ = writeln!(log, "{s}");
        }
        if let TrainEvent::Checkpoint { iteration, file } = &e {
            if fenced.borrow().is_some() {
                // The stop's own checkpoint: the run is not this trainer's any more.
                on_event(e);
                return;
            }
            // Into a shared store first, so that the progress it records can be resumed.
            let pushed =
                super::shared::push_checkpoint(store, run, Path::new(file), cfg.keep_checkpoints);
            let progress = match rt.block_on(pushed) {
                Err(TrainError::Store(f @ StoreError::Fenced { .. })) => Err(f),
                Err(err) => {
                    tracing::warn!("could not copy checkpoint {iteration} into the store: {err}");
                    Ok(())
                }
                Ok(()) => rt
                    .block_on(store.update_run_progress(run.fence(), *iteration as i64, 0.0))
                    .or_else(|e| match e {
                        f @ StoreError::Fenced { .. } => Err(f),
                        other => {
                            tracing::warn!("could not record iteration {iteration}: {other}");
                            Ok(())
                        }
                    }),
            };
            if let Err(f) = progress {
                tracing::warn!("{f}");
                *fenced.borrow_mut() = Some(f);
                stop.store(true, std::sync::atomic::Ordering::SeqCst);
            }
        }
        on_event(e);
    };
    let mut trainer = super::methods::trainer(cfg, set.as_ref(), device)?;
    let init = match &cfg.init_weights {
        Some(file) if !resume => Some(init_bytes(ws, file, cfg)?),
        _ => None,
    };
    let outcome = super::train(
        cfg,
        &mut *trainer,
        init.as_deref(),
        &run_dir,
        resume,
        stop,
        device,
        eval,
        &mut events,
    )?;
    if let Some(f) = fenced.take() {
        return Err(f.into());
    }
    if outcome.stopped {
        rt.block_on(store.update_run_progress(
            run.fence(),
            outcome.iterations_done as i64,
            outcome.seconds,
        ))?;
        return Ok(RunEnd::Stopped {
            iteration: outcome.iterations_done,
        });
    }
    let weights = &outcome.weights;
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
    let path = modelfile::write(&ws.models_dir(), weights, card)?;
    let row = rt.block_on(register_file(ws, store, &path, &metrics, Some(run)))?;
    rt.block_on(store.finish_run(run.fence(), Some(row.id), outcome.seconds, origin))?;
    Ok(RunEnd::Model {
        row: Box::new(row),
        iterations: outcome.iterations_done,
        seconds: outcome.seconds,
        classes: outcome.classes,
    })
}

/// The weights of the model file a run starts from, checked (sha256) and of the run's own
/// network (the loop's loader checks every tensor's shape).
fn init_bytes(ws: &Workspace, file: &str, cfg: &TrainConfig) -> Result<Vec<u8>, TrainError> {
    let path = ws.resolve(file)?;
    let m = modelfile::load(&path)?;
    if m.card.config.preset != cfg.preset || m.card.config.channels != cfg.channels {
        return Err(TrainError::Config(format!(
            "the model {} to start from is another network (preset {}, {}) than this run's ({}, {})",
            path.display(),
            m.card.config.preset.name,
            m.card.config.channels,
            cfg.preset.name,
            cfg.channels
        )));
    }
    Ok(m.weights)
}

/// Registers a model file under the home as a candidate (its card gives the rest).
pub async fn register_file(
    ws: &Workspace,
    store: &Store,
    path: &Path,
    metrics: &serde_json::Value,
    run: Option<&RunRow>,
) -> Result<ModelRow, TrainError> {
    let rel = path
        .strip_prefix(&ws.root)
        .map_err(|_| {
            TrainError::Config(format!(
                "the model {} is not inside the home {}",
                path.display(),
                ws.root.display()
            ))
        })?
        .to_string_lossy()
        .into_owned();
    let card = modelfile::read_card(path)?;
    // Every home of a shared store must be able to load it: the files go in first.
    let card_rel = modelfile::card_path(Path::new(&rel))
        .to_string_lossy()
        .into_owned();
    ws.share_for(store, &[&rel, &card_rel], run.map(RunRow::fence))
        .await?;
    let enc = |v: serde_json::Result<String>| {
        v.map_err(|e| TrainError::Config(format!("cannot encode the model card: {e}")))
    };
    Ok(store
        .register_model(NewModel {
            file: rel,
            sha256: card.sha256.clone(),
            preset_json: enc(serde_json::to_string(&card.config))?,
            classes_json: enc(serde_json::to_string(&card.classes))?,
            metrics_json: metrics.to_string(),
            training_run_id: run.map(|r| r.id),
            run_epoch: run.map(|r| r.lease_epoch),
        })
        .await?)
}
