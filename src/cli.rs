//! The subcommands: one function each. They parse nothing (clap did), render progress and
//! results for people (a bar, a table) or for scripts (`--json`), and map failures to one
//! clear line. The work itself is done by the library.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use needle::data::image_io::DecodeLimits;
use needle::data::import::{self, Format};
use needle::data::synth::{self, SynthConfig};
use needle::model::preset::{Channels, Preset};
use needle::modelfile::{self, ModelCard};
use needle::store::{ImageSource, NewModel, Origin, RunStatus, Store};
use needle::train::{self, TrainConfig, TrainEvent, TrainSet};
use needle::workspace::Workspace;

#[derive(Parser, Debug)]
#[command(
    name = "needle",
    version,
    about = "Find a part from one example image, then learn it properly in the background.",
    long_about = "needle: one-shot object segmentation for picking robots (Schnieders et al., AAMAS 2019).\n\
                  Show it one image of a new part (the needle) and it finds that part among others\n\
                  (the haystack) with a pickup point, then re-trains in the background."
)]
pub struct Cli {
    /// The workspace folder: needle.db (SQLite), images, models, training runs.
    #[arg(
        long,
        global = true,
        env = "NEEDLE_HOME",
        default_value = "./needle-home"
    )]
    pub home: PathBuf,
    /// More log output on stderr (also RUST_LOG).
    #[arg(long, short, global = true)]
    pub verbose: bool,
    #[command(subcommand)]
    pub command: Option<Command>,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Render a synthetic RoboCup@Work-like RGB-D dataset (needles and haystacks).
    Synth(SynthArgs),
    /// Bring a dataset folder into the workspace (images + labels).
    Import(ImportArgs),
    /// Write the workspace's labels to a file (COCO: circles as polygons and keypoints).
    Export(ExportArgs),
    /// Train or re-train the one-shot network.
    Train(TrainArgs),
    /// What the workspace holds: images, labels, models, training runs.
    Status(StatusArgs),
    /// Measure this machine: training iteration, inference per frame, GFLOP/s.
    Bench(BenchArgs),
    /// Plot per-task training losses from run logs (events.jsonl or `train --json` output).
    PlotLosses(PlotLossesArgs),
}

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Presets to measure, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "cpu")]
    pub preset: Vec<String>,
    #[arg(long, default_value = "rgb")]
    pub channels: String,
    /// Timed training iterations (after one warm-up).
    #[arg(long, default_value_t = 5)]
    pub iterations: usize,
    /// Timed inference frames.
    #[arg(long, default_value_t = 20)]
    pub frames: usize,
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct PlotLossesArgs {
    /// Training event logs; each becomes one group of lines, named by its file name.
    #[arg(required = true)]
    pub logs: Vec<PathBuf>,
    #[arg(long)]
    pub out: PathBuf,
    /// Moving-average window in iterations.
    #[arg(long, default_value_t = 50)]
    pub smooth: usize,
    /// Only these tasks (e.g. 1 or 1,2).
    #[arg(long, value_delimiter = ',')]
    pub task: Vec<usize>,
    #[arg(long, default_value = "Training loss per task")]
    pub title: String,
}

#[derive(Args, Debug)]
pub struct SynthArgs {
    /// Output folder (created; must be empty or not exist).
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Number of scenes (needles and haystacks together).
    #[arg(long, default_value_t = 1000)]
    pub scenes: usize,
    #[arg(long, default_value_t = 640)]
    pub width: u32,
    #[arg(long, default_value_t = 480)]
    pub height: u32,
    /// Share of single-part scenes (needles), 0..1.
    #[arg(long, default_value_t = 0.5)]
    pub needle_share: f32,
    /// Do not write depth images.
    #[arg(long)]
    pub no_depth: bool,
}

#[derive(Args, Debug)]
pub struct ImportArgs {
    /// The dataset folder.
    pub dir: PathBuf,
    /// needle (dataset.json), robocup (the authors' RGBD PNG + coords .npy), folder (plain images, unlabelled).
    #[arg(long, default_value = "needle")]
    pub format: String,
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// The file to write.
    pub file: PathBuf,
    #[arg(long, default_value = "coco")]
    pub format: String,
}

#[derive(Args, Debug)]
pub struct TrainArgs {
    #[arg(long)]
    pub iterations: Option<u64>,
    /// paper (GPU only), cpu (the CPU default), tiny (tests).
    #[arg(long, default_value = "cpu")]
    pub preset: String,
    /// rgb (the paper's headline) or rgbd.
    #[arg(long, default_value = "rgb")]
    pub channels: String,
    /// Classes held out of training, comma separated (e.g. Distance_Tube,M20).
    #[arg(long, value_delimiter = ',')]
    pub holdout: Vec<String>,
    /// Tasks to train: 1, 1-3 or 1-4 (the paper's ablation), or a list like 1,2,4.
    #[arg(long, default_value = "1-4")]
    pub tasks: String,
    /// aux (the paper's auxiliary network), kgc (the code's variance weighting), equal.
    #[arg(long, default_value = "aux")]
    pub weighting: String,
    #[arg(long)]
    pub batch: Option<usize>,
    #[arg(long)]
    pub lr: Option<f64>,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Train on a dataset folder instead of the workspace's labels.
    #[arg(long)]
    pub data: Option<PathBuf>,
    #[arg(long, default_value_t = 500)]
    pub checkpoint_every: u64,
    /// Continue the last interrupted or stopped run from its last checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// One JSON object per line on stdout instead of a progress bar.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct StatusArgs {
    #[arg(long)]
    pub json: bool,
}

/// A failure caused by the user's input (a bad file, an unknown name): exit code 2.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct BadInput(pub String);

/// The run was stopped by Ctrl-C after saving its state: exit code 130.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct Interrupted(pub String);

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start the async runtime")
}

fn device() -> Result<candle_core::Device> {
    #[cfg(feature = "cuda")]
    {
        Ok(candle_core::Device::cuda_if_available(0)?)
    }
    #[cfg(not(feature = "cuda"))]
    {
        Ok(candle_core::Device::Cpu)
    }
}

fn bar(total: u64, what: &str) -> ProgressBar {
    if !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(total);
    pb.set_style(
        ProgressStyle::with_template(&format!(
            "{what} {{bar:40}} {{pos}}/{{len}} {{msg}} [{{elapsed_precise}}, ETA {{eta}}]"
        ))
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    pb
}

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        None => {
            use clap::CommandFactory;
            Cli::command().print_help()?;
            println!();
            Ok(())
        }
        Some(Command::Synth(a)) => synth_cmd(a),
        Some(Command::Import(a)) => import_cmd(&cli.home, a),
        Some(Command::Export(a)) => export_cmd(&cli.home, a),
        Some(Command::Train(a)) => train_cmd(&cli.home, a),
        Some(Command::Status(a)) => status_cmd(&cli.home, a),
        Some(Command::PlotLosses(a)) => plot_losses_cmd(a),
        Some(Command::Bench(a)) => bench_cmd(a),
    }
}

fn synth_cmd(a: SynthArgs) -> Result<()> {
    if a.scenes == 0 {
        bail!(BadInput("--scenes must be at least 1".into()));
    }
    if !(32..=4096).contains(&a.width) || !(24..=4096).contains(&a.height) {
        bail!(BadInput(
            "--width must be 32..4096 and --height 24..4096".into()
        ));
    }
    if !(0.0..=1.0).contains(&a.needle_share) {
        bail!(BadInput("--needle-share must be between 0 and 1".into()));
    }
    if a.out.join(needle::data::dataset::DATASET_FILE).exists() {
        bail!(BadInput(format!(
            "{} already holds a dataset; choose an empty folder",
            a.out.display()
        )));
    }
    let cfg = SynthConfig {
        width: a.width,
        height: a.height,
        needle_share: a.needle_share,
        depth: !a.no_depth,
    };
    let pb = bar(a.scenes as u64, "rendering");
    let t0 = std::time::Instant::now();
    let meta = synth::write_dataset(&a.out, &cfg, a.seed, a.scenes, &mut |done, _| {
        pb.set_position(done as u64)
    })?;
    pb.finish_and_clear();
    let needles = meta.scenes.iter().filter(|s| s.is_needle()).count();
    println!(
        "wrote {} scenes ({} needles, {} haystacks) to {} in {:.1} s",
        meta.scenes.len(),
        needles,
        meta.scenes.len() - needles,
        a.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

fn import_cmd(home: &std::path::Path, a: ImportArgs) -> Result<()> {
    let format: Format = a.format.parse().map_err(BadInput)?;
    let items = import::read_dir(&a.dir, format, &DecodeLimits::default())
        .map_err(|e| BadInput(e.to_string()))?;
    let ws = Workspace::open(home)?;
    let rt = runtime()?;
    let source = match format {
        Format::Needle => ImageSource::Import,
        _ => ImageSource::Import,
    };
    let summary = rt.block_on(async {
        let store = ws.store().await?;
        let mut shown = 0usize;
        let s = ws
            .import(&store, items, source, &mut |s| {
                for p in &s.problems[shown..] {
                    eprintln!("needle: {p}");
                }
                shown = s.problems.len();
            })
            .await?;
        store
            .append_event(
                "import",
                Origin::Cli,
                &format!("dir:{}", a.dir.display()),
                serde_json::to_value(&s)?,
            )
            .await?;
        anyhow::Ok(s)
    })?;
    if a.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        println!(
            "imported {} images with {} labels into {}; {} duplicates skipped, {} problems",
            summary.imported,
            summary.labels,
            ws.root.display(),
            summary.duplicates,
            summary.problems.len()
        );
    }
    if summary.imported == 0 && summary.duplicates == 0 && !summary.problems.is_empty() {
        bail!(BadInput(format!(
            "nothing could be imported from {}",
            a.dir.display()
        )));
    }
    Ok(())
}

fn export_cmd(home: &std::path::Path, a: ExportArgs) -> Result<()> {
    if a.format != "coco" {
        bail!(BadInput(format!(
            "unknown export format {:?} (expected coco)",
            a.format
        )));
    }
    let ws = Workspace::open(home)?;
    let rt = runtime()?;
    let (classes, images) = rt.block_on(async {
        let store = ws.store().await?;
        anyhow::Ok(ws.export_images(&store).await?)
    })?;
    let doc = needle::data::export::coco(&images, &classes);
    let n = doc["annotations"].as_array().map(|a| a.len()).unwrap_or(0);
    needle::data::write_atomic(&a.file, serde_json::to_string_pretty(&doc)?.as_bytes())?;
    println!(
        "wrote {} images and {} circles to {}",
        images.len(),
        n,
        a.file.display()
    );
    Ok(())
}

fn parse_channels(s: &str) -> Result<Channels> {
    match s {
        "rgb" => Ok(Channels::Rgb),
        "rgbd" => Ok(Channels::Rgbd),
        o => bail!(BadInput(format!(
            "unknown --channels {o:?} (expected rgb or rgbd)"
        ))),
    }
}

fn train_cmd(home: &std::path::Path, a: TrainArgs) -> Result<()> {
    let ws = Workspace::open(home)?;
    let rt = runtime()?;
    let store = rt.block_on(ws.store())?;
    rt.block_on(ws.recover_runs(&store))?;
    let dev = device()?;

    // The run: a new one, or the last one that did not finish.
    let (run, mut cfg, resume, _lock) = if a.resume {
        let run = rt
            .block_on(store.runs())?
            .into_iter()
            .find(|r| matches!(r.status, RunStatus::Interrupted | RunStatus::Cancelled))
            .ok_or_else(|| {
                BadInput("there is no interrupted or stopped training run to resume".into())
            })?;
        let cfg: TrainConfig = serde_json::from_value(run.config.clone())
            .context("the run's stored settings are unreadable")?;
        let lock = ws.lock_run(&run.checkpoint_dir)?;
        let run = rt.block_on(store.resume_run(run.id, Origin::Cli))?;
        (run, cfg, true, lock)
    } else {
        let preset = Preset::by_name(&a.preset).ok_or_else(|| {
            BadInput(format!(
                "unknown preset {:?} (known: {})",
                a.preset,
                Preset::names().join(", ")
            ))
        })?;
        let mut cfg = TrainConfig::new(preset, parse_channels(&a.channels)?);
        cfg.iterations = a.iterations.unwrap_or(4000);
        cfg.holdout = a.holdout.clone();
        cfg.tasks = a.tasks.clone();
        cfg.weighting = a.weighting.clone();
        cfg.seed = a.seed;
        cfg.checkpoint_every = a.checkpoint_every;
        if let Some(b) = a.batch {
            cfg.batch = b;
        }
        if let Some(lr) = a.lr {
            cfg.lr = lr;
        }
        cfg.validate().map_err(|e| BadInput(e.to_string()))?;
        // Named before the run row exists, so the row records where its checkpoints go.
        let dir = format!("runs/run-{}-{}", modelfile::now_ms(), std::process::id());
        // Locked before the row exists: no other process may take it for a dead run.
        let lock = ws.lock_run(&dir)?;
        let run = rt.block_on(store.start_run(
            cfg.iterations as i64,
            &serde_json::to_string(&cfg)?,
            &dir,
            Origin::Cli,
        ))?;
        (run, cfg, false, lock)
    };
    if resume {
        if let Some(n) = a.iterations {
            cfg.iterations = n;
        }
    }
    let run_dir = ws.path(&run.checkpoint_dir)?;
    let outcome = (|| -> Result<train::TrainOutcome> {
        let set = load_train_set(&ws, &store, &rt, a.data.as_deref(), &cfg, &dev)?;
        let stop = Arc::new(AtomicBool::new(false));
        install_ctrlc(stop.clone());
        let json = a.json;
        let pb = if json {
            ProgressBar::hidden()
        } else {
            bar(cfg.iterations, "training")
        };
        let plain = !json && pb.is_hidden();
        let step_print = (cfg.iterations / 20).max(1);
        // Every event also goes to the run's log: learning curves and reports read it.
        std::fs::create_dir_all(&run_dir)
            .with_context(|| format!("cannot create {}", run_dir.display()))?;
        let log_path = run_dir.join(train::EVENTS_FILE);
        let mut log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .with_context(|| format!("cannot open {}", log_path.display()))?;
        let mut on_event = |e: TrainEvent| {
            if let Ok(s) = serde_json::to_string(&e) {
                use std::io::Write;
                let _ = writeln!(log, "{s}");
            }
            if json {
                if let Ok(s) = serde_json::to_string(&e) {
                    println!("{s}");
                }
            }
            match &e {
                TrainEvent::Started {
                    start_iteration,
                    pairs,
                    classes,
                    parameters,
                    ..
                } => {
                    pb.set_position(*start_iteration);
                    if !json {
                        eprintln!(
                            "training {} ({} parameters) on {} pairs of {} classes, from iteration {}",
                            cfg.preset.name, parameters, pairs, classes.len(), start_iteration
                        );
                    }
                }
                TrainEvent::Iteration {
                    iteration,
                    total,
                    losses,
                    total_loss,
                    eta_seconds,
                    ..
                } => {
                    pb.set_position(*iteration);
                    let l: Vec<String> = losses
                        .iter()
                        .enumerate()
                        .filter_map(|(k, v)| v.map(|v| format!("T{} {v:.3}", k + 1)))
                        .collect();
                    pb.set_message(format!("loss {total_loss:.3} ({})", l.join(" ")));
                    if plain && (iteration % step_print == 0 || iteration == total) {
                        eprintln!(
                            "iteration {iteration}/{total}: loss {total_loss:.4} ({}), ETA {:.0} s",
                            l.join(", "),
                            eta_seconds
                        );
                    }
                }
                TrainEvent::Checkpoint { iteration, .. } => {
                    let _ = rt.block_on(store.update_run_progress(run.id, *iteration as i64, 0.0));
                }
                _ => {}
            }
        };
        let r = train::train(
            &cfg,
            &set,
            &run_dir,
            resume,
            &stop,
            &dev,
            None,
            &mut on_event,
        );
        pb.finish_and_clear();
        Ok(r?)
    })();
    let outcome = match outcome {
        Ok(o) => o,
        Err(e) => {
            let _ = rt.block_on(store.fail_run(run.id, &format!("{e:#}"), Origin::Cli));
            let bad = e.downcast_ref::<train::TrainError>().is_some_and(|t| {
                matches!(t, train::TrainError::Config(_) | train::TrainError::Data(_))
            });
            return Err(if bad {
                BadInput(format!("{e:#}")).into()
            } else {
                e
            });
        }
    };
    if outcome.stopped {
        rt.block_on(store.update_run_progress(
            run.id,
            outcome.iterations_done as i64,
            outcome.seconds,
        ))?;
        rt.block_on(store.cancel_run(run.id, Origin::Cli))?;
        bail!(Interrupted(format!(
            "stopped at iteration {} after saving a checkpoint; continue with: needle train --resume",
            outcome.iterations_done
        )));
    }
    let weights = needle::model::weights::to_safetensors(&outcome.varmap)?;
    let metrics = serde_json::json!({
        "final_losses": outcome.last_losses,
        "iterations": outcome.iterations_done,
        "train_seconds": outcome.seconds,
    });
    let card = ModelCard {
        format: modelfile::CARD_FORMAT.into(),
        version: 1,
        config: needle::model::preset::ModelConfig {
            preset: cfg.preset.clone(),
            channels: cfg.channels,
        },
        classes: outcome.classes.clone(),
        iterations: outcome.iterations_done,
        training: serde_json::to_value(&cfg)?,
        metrics: metrics.clone(),
        sha256: String::new(),
        created_ms: modelfile::now_ms(),
    };
    let path = modelfile::write(&ws.models_dir(), &weights, card)?;
    let rel = path
        .strip_prefix(&ws.root)
        .map(|p| p.to_string_lossy().into_owned())
        .unwrap_or_else(|_| path.display().to_string());
    let card = modelfile::read_card(&path)?;
    let (model, promoted) = rt.block_on(async {
        let m = store
            .register_model(NewModel {
                file: rel.clone(),
                sha256: card.sha256.clone(),
                preset_json: serde_json::to_string(&card.config)?,
                classes_json: serde_json::to_string(&card.classes)?,
                metrics_json: metrics.to_string(),
                training_run_id: Some(run.id),
            })
            .await?;
        store
            .finish_run(run.id, Some(m.id), outcome.seconds, Origin::Cli)
            .await?;
        // A fresh workspace gets its first model active at once; later models wait for
        // the gate (evaluation against the active one).
        let promoted = if store.active_model().await?.is_none() {
            store
                .promote(m.id, Origin::Cli, Some("first model of this workspace"))
                .await?;
            true
        } else {
            false
        };
        anyhow::Ok((m, promoted))
    })?;
    let state = if promoted { "active" } else { "candidate" };
    if a.json {
        println!(
            "{}",
            serde_json::json!({"event": "model", "id": model.id, "file": rel, "sha256": card.sha256, "state": state})
        );
    } else {
        println!(
            "trained {} iterations in {:.0} s; model {} ({state}) saved as {}",
            outcome.iterations_done,
            outcome.seconds,
            model.id,
            path.display()
        );
    }
    Ok(())
}

fn load_train_set(
    ws: &Workspace,
    store: &Store,
    rt: &tokio::runtime::Runtime,
    data: Option<&std::path::Path>,
    cfg: &TrainConfig,
    dev: &candle_core::Device,
) -> Result<TrainSet> {
    let with_depth = cfg.channels == Channels::Rgbd;
    match data {
        Some(dir) => TrainSet::from_dataset(dir, &cfg.preset, cfg.channels, dev)
            .map_err(|e| BadInput(e.to_string()).into()),
        None => {
            let (classes, frames) = rt.block_on(ws.labeled_frames(store, with_depth))?;
            if frames.is_empty() {
                bail!(BadInput(format!(
                    "the workspace {} has no labelled images: import some (needle import DIR) or pass --data DIR",
                    ws.root.display()
                )));
            }
            let frames: Vec<_> = frames
                .into_iter()
                .map(|(id, f, c)| (format!("image {id}"), f, c))
                .collect();
            Ok(TrainSet::from_frames(
                classes,
                &frames,
                &cfg.preset,
                cfg.channels,
                dev,
            )?)
        }
    }
}

/// The first Ctrl-C asks the loop to stop at the next iteration and save; a second one
/// ends the process at once.
fn install_ctrlc(stop: Arc<AtomicBool>) {
    static PRESSES: AtomicUsize = AtomicUsize::new(0);
    let _ = ctrlc::set_handler(move || {
        if PRESSES.fetch_add(1, Ordering::SeqCst) > 0 {
            std::process::exit(130);
        }
        eprintln!("\nneedle: stopping after this iteration (Ctrl-C again to quit at once)");
        stop.store(true, Ordering::SeqCst);
    });
}

fn status_cmd(home: &std::path::Path, a: StatusArgs) -> Result<()> {
    let ws = Workspace::open(home)?;
    let rt = runtime()?;
    let (images, classes, models, runs) = rt.block_on(async {
        let store = ws.store().await?;
        ws.recover_runs(&store).await?;
        anyhow::Ok((
            store.count_images().await?,
            store.classes().await?,
            store.models().await?,
            store.runs().await?,
        ))
    })?;
    if a.json {
        println!(
            "{}",
            serde_json::json!({"home": ws.root, "images": images, "classes": classes,
                               "models": models, "runs": runs})
        );
        return Ok(());
    }
    println!("workspace {}", ws.root.display());
    println!("  images:  {images}");
    println!(
        "  classes: {}",
        classes
            .iter()
            .map(|c| c.name.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    );
    println!("  models:");
    for m in &models {
        println!("    {:>4}  {:<9}  {}", m.id, m.state.as_str(), m.file);
    }
    println!("  training runs:");
    for r in runs.iter().take(10) {
        println!(
            "    {:>4}  {:<11}  {}/{} iterations",
            r.id,
            r.status.as_str(),
            r.iterations_done,
            r.iterations_total
        );
    }
    Ok(())
}

fn plot_losses_cmd(a: PlotLossesArgs) -> Result<()> {
    use needle::plot::{line_chart, smooth, Series};
    let mut series = Vec::new();
    for log in &a.logs {
        let text = std::fs::read_to_string(log)
            .map_err(|e| BadInput(format!("cannot read {}: {e}", log.display())))?;
        let name = log
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let mut per_task: [Vec<(f64, f64)>; 4] = Default::default();
        for line in text.lines() {
            let Ok(TrainEvent::Iteration {
                iteration, losses, ..
            }) = serde_json::from_str::<TrainEvent>(line)
            else {
                continue;
            };
            for (k, l) in losses.iter().enumerate() {
                if let Some(l) = l {
                    per_task[k].push((iteration as f64, *l as f64));
                }
            }
        }
        for (k, pts) in per_task.iter().enumerate() {
            if pts.is_empty() || (!a.task.is_empty() && !a.task.contains(&(k + 1))) {
                continue;
            }
            series.push(Series {
                name: format!("{name}: T{}", k + 1),
                points: smooth(pts, a.smooth),
            });
        }
    }
    if series.is_empty() {
        bail!(BadInput("the logs hold no training iterations".into()));
    }
    line_chart(&a.out, &a.title, "iteration", "loss", &series, (960, 600))?;
    println!("wrote {} ({} lines)", a.out.display(), series.len());
    Ok(())
}

fn bench_cmd(a: BenchArgs) -> Result<()> {
    let channels = parse_channels(&a.channels)?;
    let dev = device()?;
    for name in &a.preset {
        let preset = Preset::by_name(name).ok_or_else(|| {
            BadInput(format!(
                "unknown preset {name:?} (known: {})",
                Preset::names().join(", ")
            ))
        })?;
        let r = needle::bench::run(&preset, channels, a.iterations.max(1), a.frames, &dev)?;
        if a.json {
            println!("{}", serde_json::to_string(&r)?);
        } else {
            println!(
                "{} ({}x{}, {}, {} parameters, batch {}):\n  training iteration  {:>9.3} s   ({:.1} GFLOP/s)\n  one haystack frame  {:>9.2} ms  ({:.1} GFLOP/s, needle vector cached)\n  4000 iterations     {:>9.1} min",
                r.preset, r.input.0, r.input.1, r.channels, r.parameters, r.batch,
                r.train_iteration_s, r.train_gflops, r.inference_ms, r.inference_gflops,
                r.train_iteration_s * 4000.0 / 60.0
            );
        }
    }
    Ok(())
}
