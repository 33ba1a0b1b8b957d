//! A plant's training worker (`needle worker`): an engine with no front end that takes the
//! runs stations queue in the shared store and trains them on its own device.
//!
//! The loop: claim the oldest run a worker may take (the store's `claim_run`, `FOR UPDATE
//! SKIP LOCKED`: a queued run, or one whose worker died and whose lease ran out), bring its
//! checkpoints from the store (a run another worker began resumes where it stopped), train
//! it as the engine's own background job does (`job.rs`: the same
//! [`crate::train::execute_run`], so whatever method the run's settings name is what
//! trains, with its checkpoints copied into the store as they are written), then the same
//! gate: the candidate is promoted or rejected here, and every station follows the
//! promotion. Between runs it waits for a queued run to be announced, or polls.
//!
//! A stop (Ctrl-C, SIGTERM) during a run stops it at its next checkpoint and gives it back
//! to the queue; a kill -9 leaves its lease to run out, and the next claim resumes it.
//! It must not train two runs at once (one job per engine) nor copy the job's code.

use std::future::Future;
use std::time::Duration;

use super::{Engine, EngineError, EngineEvent, JobEnd, Result};
use crate::store::{Change, Origin, RunRow};
use crate::train::TrainConfig;

/// How the worker waits for work.
#[derive(Debug, Clone)]
pub struct WorkerOptions {
    /// How often it looks for a claimable run without an announcement (a dead worker's
    /// lease runs out silently).
    pub poll: Duration,
    /// Stop after this many runs (tests; `None`: until stopped).
    pub max_runs: Option<usize>,
}

impl Default for WorkerOptions {
    fn default() -> Self {
        Self {
            poll: Duration::from_secs(2),
            max_runs: None,
        }
    }
}

impl Engine {
    /// Works the queue until `stop` resolves (then a run in progress goes back to the
    /// queue at its next checkpoint) or `max_runs` runs ended. Needs a shared store.
    pub async fn work(&self, opts: WorkerOptions, stop: impl Future<Output = ()>) -> Result<()> {
        let store = self.inner.store.clone();
        let mut feed = store.changes().ok_or_else(|| {
            EngineError::Invalid(
                "a worker needs a shared PostgreSQL store (--store postgres://... or NEEDLE_STORE)"
                    .into(),
            )
        })?;
        tokio::pin!(stop);
        let mut done_runs = 0usize;
        loop {
            if opts.max_runs.is_some_and(|m| done_runs >= m) {
                return Ok(());
            }
            // One training per home: taken before claiming, so a worker that cannot train
            // here says so in one line and never holds a run it cannot work.
            let home = self
                .inner
                .ws
                .lock_home(crate::workspace::HomeTask::Training)?;
            let claimed = tokio::select! {
                r = store.claim_run() => r,
                _ = &mut stop => return Ok(()),
            };
            match claimed {
                Ok(Some(run)) => {
                    let run_id = run.id;
                    tracing::info!(
                        "claimed training run {run_id} ({} of {} iterations done)",
                        run.iterations_done,
                        run.iterations_total
                    );
                    let end = tokio::select! {
                        end = self.train_claimed(run, home) => end,
                        _ = &mut stop => {
                            // Back to the queue at the next checkpoint, then leave.
                            self.stop_job(super::job::StopKind::Release);
                            let _ = self.wait_training().await;
                            return Ok(());
                        }
                    };
                    match end {
                        Ok(end) => tracing::info!(
                            "training run {run_id} ended: {}",
                            serde_json::to_string(&end).unwrap_or_default()
                        ),
                        Err(e) => tracing::warn!("training run {run_id} could not run: {e}"),
                    }
                    done_runs += 1;
                }
                Ok(None) => {
                    // Nothing to do: wait for a queued run, a dead worker's lease, or stop.
                    let wake = async {
                        let until = tokio::time::sleep(opts.poll);
                        tokio::pin!(until);
                        loop {
                            tokio::select! {
                                c = feed.next() => match c {
                                    Some(Change::Run { .. }) | Some(Change::Lost) | None => return,
                                    Some(_) => continue,
                                },
                                _ = &mut until => return,
                            }
                        }
                    };
                    tokio::select! {
                        _ = wake => {}
                        _ = &mut stop => return Ok(()),
                    }
                }
                Err(e) => {
                    tracing::warn!("cannot claim a training run: {e}");
                    tokio::select! {
                        _ = tokio::time::sleep(opts.poll) => {}
                        _ = &mut stop => return Ok(()),
                    }
                }
            }
        }
    }

    /// Trains one claimed run to its end as the engine's background job.
    async fn train_claimed(&self, run: RunRow, home: crate::workspace::HomeLock) -> Result<JobEnd> {
        let ws = &self.inner.ws;
        let store = &self.inner.store;
        let prepared = async {
            let cfg: TrainConfig = serde_json::from_value(run.config.clone()).map_err(|e| {
                EngineError::Invalid(format!(
                    "the stored settings of training run {} are unreadable: {e}",
                    run.id
                ))
            })?;
            // Locked before its checkpoints are replaced: no other process of this home
            // trains in that folder.
            let lock = ws.lock_run(&run.checkpoint_dir)?;
            // The station's model to start from, from the shared store.
            if let Some(init) = cfg.init_weights.as_deref() {
                if std::path::Path::new(init).is_relative() {
                    ws.fetch(store, init).await?;
                }
            }
            let resume = crate::train::shared::pull_checkpoints(ws, store, &run).await?;
            Ok::<_, EngineError>((cfg, lock, resume))
        };
        let (cfg, lock, resume) = match prepared.await {
            Ok(p) => p,
            Err(e) => {
                // A run that cannot even start here fails, rather than being claimed in a loop.
                let error = format!("the worker could not start it: {e}");
                let _ = store.fail_run(run.fence(), &error, Origin::Engine).await;
                self.emit(EngineEvent::JobFailed {
                    run_id: run.id,
                    error: error.clone(),
                });
                return Err(e);
            }
        };
        self.spawn_job(run, cfg, resume, (home, lock), Origin::Engine)?;
        self.wait_training()
            .await
            .ok_or_else(|| EngineError::Io("the training job ended without an outcome".into()))
    }
}
