//! `needle worker`: a plant's training worker on the shared store (`--store`): an engine
//! with no front end that works the queue (`Engine::work`) until Ctrl-C or SIGTERM, which
//! give a run in progress back to the queue at its next checkpoint.

use std::time::Duration;

use anyhow::{bail, Result};
use clap::Args;

use needle::engine::WorkerOptions;

use super::{open_engine, runtime, stop_signal, BadInput, Home};

#[derive(Args, Debug)]
pub struct WorkerArgs {
    #[command(flatten)]
    pub place: super::HomeArgs,
    #[command(flatten)]
    pub gate: super::GateArgs,
    /// How often to look for work without an announcement, in seconds (a dead worker's
    /// run is found this way once its lease runs out).
    #[arg(long, default_value_t = 2.0)]
    pub poll_seconds: f64,
    /// Stop after this many runs (default: until stopped).
    #[arg(long)]
    pub runs: Option<usize>,
}

pub(super) fn run(home: &Home, a: WorkerArgs) -> Result<()> {
    if home.store.is_none() {
        bail!(BadInput(
            "needle worker needs the plant's shared store: --store postgres://... (or NEEDLE_STORE)"
                .into()
        ));
    }
    if !(a.poll_seconds.is_finite() && (0.05..=3600.0).contains(&a.poll_seconds)) {
        bail!(BadInput(
            "--poll-seconds must be between 0.05 and 3600".into()
        ));
    }
    needle::model::kernels::tune_allocator();
    // The worker trains: its own engine never queues.
    let home = Home {
        trainer: needle::engine::Trainer::Local,
        ..home.clone()
    };
    let rt = runtime()?;
    rt.block_on(async {
        let engine = open_engine(&home).await?;
        println!(
            "needle worker on {} (session {}, device {:?})",
            engine.store().describe(),
            engine.store().session().unwrap_or("-"),
            engine.device()
        );
        use std::io::Write;
        let _ = std::io::stdout().flush();
        let opts = WorkerOptions {
            poll: Duration::from_secs_f64(a.poll_seconds),
            max_runs: a.runs,
        };
        engine.work(opts, stop_signal()).await?;
        engine.store().close().await;
        anyhow::Ok(())
    })
}
