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
use needle::store::{ImageSource, Origin};
use needle::train::{self, TrainConfig, TrainEvent};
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
    /// The paper's evaluation of a model: accuracy, IoU, pickup, controls; table, JSON, report.
    Eval(EvalArgs),
    /// One-shot segmentation of two files: every instance of the needle's part in the haystack.
    Segment(SegmentArgs),
    /// The floor terminal app: live view, prototype capture, label fixing, training, models.
    Tui(TuiArgs),
    /// The browser labeling page and the robot's JSON API (see API.md).
    Serve(ServeArgs),
    /// The whole app in one process (what `needle` alone runs): the terminal app and the
    /// web page sharing one engine, the shared camera and the model.
    App(AppArgs),
}

#[derive(Args, Debug)]
pub struct AppArgs {
    /// Where the web page listens (loopback by default; elsewhere it needs the token). When
    /// the default port is taken, a free one is used and shown in the status bar.
    #[arg(long, default_value = needle::web::DEFAULT_ADDR)]
    pub addr: std::net::SocketAddr,
    /// The camera: synth (demo scenes), synth:SEED, folder:DIR, sequence:DIR[@FPS].
    #[arg(long, default_value = "synth")]
    pub camera: String,
    /// The web page only, even on a terminal.
    #[arg(long)]
    pub no_tui: bool,
    /// How the terminal app draws the frame: auto or halfblocks.
    #[arg(long, default_value = "auto")]
    pub graphics: String,
}

impl AppArgs {
    /// What `needle` with no subcommand runs: the embedded default.
    fn embedded_default() -> Self {
        Self {
            addr: std::net::SocketAddr::from(([127, 0, 0, 1], 8080)),
            camera: "synth".into(),
            no_tui: false,
            graphics: "auto".into(),
        }
    }

    /// The terminal app runs when asked and when there is a terminal to run it in.
    fn with_tui(&self) -> bool {
        !self.no_tui && std::io::stdout().is_terminal() && std::io::stdin().is_terminal()
    }
}

#[derive(Args, Debug)]
pub struct TuiArgs {
    /// The camera: synth (demo scenes), synth:SEED, folder:DIR (a camera program writes
    /// into DIR), sequence:DIR or sequence:DIR@FPS (DIR's images in a loop).
    #[arg(long, default_value = "synth")]
    pub camera: String,
    /// How the live frame is drawn: auto (sixel or kitty where the terminal answers, else
    /// half blocks) or halfblocks.
    #[arg(long, default_value = "auto")]
    pub graphics: String,
}

#[derive(Args, Debug)]
pub struct ServeArgs {
    /// Where to listen. Loopback by default; any other address requires the access token.
    #[arg(long, default_value = needle::web::DEFAULT_ADDR)]
    pub addr: std::net::SocketAddr,
    /// The shared camera: synth, synth:SEED, folder:DIR, sequence:DIR[@FPS], or none.
    #[arg(long, default_value = "synth")]
    pub camera: String,
    /// The access token (16+ characters); without it, off loopback, the home's web-token
    /// file is used (created on first start).
    #[arg(long, env = "NEEDLE_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// The largest upload in MB.
    #[arg(long, default_value_t = 20)]
    pub max_upload_mb: usize,
    /// Further host names the server answers to (the machine's name on the network).
    #[arg(long, value_delimiter = ',')]
    pub allow_host: Vec<String>,
}

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Presets to measure, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "cpu")]
    pub preset: Vec<String>,
    #[arg(long, default_value = "rgb")]
    pub channels: String,
    /// Also scaled variants of the paper's table, as WIDTH@WxH (e.g. 0.125@128x96), to choose
    /// a preset by measurement.
    #[arg(long, value_delimiter = ',')]
    pub scaled: Vec<String>,
    /// Timed training iterations (after one warm-up).
    #[arg(long, default_value_t = 5)]
    pub iterations: usize,
    /// Timed inference frames.
    #[arg(long, default_value_t = 20)]
    pub frames: usize,
    /// Instead: the live engine's frame rate and a front end's request latency, alone and
    /// while a training job runs (the bundled model, the synthetic camera, a throw-away home).
    #[arg(long)]
    pub live: bool,
    /// Seconds per phase of --live.
    #[arg(long, default_value_t = 15.0)]
    pub live_seconds: f64,
    /// The model --live serves (default the bundled one).
    #[arg(long)]
    pub model: Option<PathBuf>,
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
    /// Needle/haystack pairs per batch (default: the preset's, 6). A batch draws its needle
    /// kinds without replacement, so it holds min(batch, trainable kinds) different kinds.
    #[arg(long)]
    pub batch: Option<usize>,
    /// Adam's learning rate (default: the preset's).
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
    /// Without --holdout, the seed of the 4:1 split: training uses the 4/5, evaluation the 1/5.
    #[arg(long, default_value_t = 1)]
    pub split_seed: u64,
    /// Train on every image (no 1/5 kept back for evaluation).
    #[arg(long)]
    pub all_data: bool,
    /// Evaluate every N iterations on a small fixed validation set (learning curves).
    #[arg(long, default_value_t = 0)]
    pub eval_every: u64,
    /// Crop each needle around its part, F circle diameters high (at most the frame's height),
    /// centred on it, as a prototype box does (6.4 keeps the haystack's scale at 640x480);
    /// default: the whole single-part image, as in the paper.
    #[arg(long, value_name = "F")]
    pub needle_crop: Option<f32>,
    /// Ask every haystack of a batch for two kinds it holds (the switch test as a training
    /// signal); default: the paper's independent pairs.
    #[arg(long)]
    pub switch_pairs: bool,
    /// How the needle vector's gates are scaled: unit_rms (default), per_stack (each
    /// stack's slice to unit RMS) or code (the authors' code: they compound over stacks).
    #[arg(long)]
    pub gate_norm: Option<String>,
    /// Add the similarity gate (needs --needle-crop): the haystack's features at
    /// --similarity-stack are multiplied by their cosine similarity to the needle part's own
    /// (an SG-One-style prototype); default: the paper's gates only.
    #[arg(long)]
    pub similarity_gate: bool,
    /// The stack (1 to 4) whose output the similarity gate compares: lower stacks see a
    /// smaller neighbourhood of each pixel (finer, less context).
    #[arg(long, value_name = "N", default_value_t = needle::model::preset::SIMILARITY_STACK)]
    pub similarity_stack: usize,
    /// Add W times a similarity loss to the training loss (needs --similarity-gate): in
    /// Task 1's haystack pass, the binary cross-entropy of sigmoid(10·(cos − 0.5)), cos the
    /// gate's cosine map at --similarity-stack, against the queried kind's circles at the
    /// map's resolution (cells at least half inside a circle are positives; positives and
    /// negatives weigh equally); default: off.
    #[arg(long, value_name = "W")]
    pub similarity_loss: Option<f32>,
    /// Multiply the final belief map by the similarity gate's cosine map, negatives set to 0,
    /// each cell spread over the pixels it covers (needs --similarity-gate): wherever the
    /// haystack does not resemble the needle's part, the map is pushed to 0. Applies to every
    /// pass with a needle (Tasks 1 and 3, and later eval and inference, from the model file),
    /// not to Task 2's needle-agnostic map; default: off.
    #[arg(long)]
    pub similarity_output: bool,
    /// The network's input size WxH instead of the preset's (the same layer table at another
    /// resolution; the model file keeps it), e.g. 256x192 for the `cpu` table at the
    /// paper's resolution.
    #[arg(long, value_name = "WxH")]
    pub input: Option<String>,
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
        None => app_cmd(&cli.home, AppArgs::embedded_default()),
        Some(Command::App(a)) => app_cmd(&cli.home, a),
        Some(Command::Synth(a)) => synth_cmd(a),
        Some(Command::Import(a)) => import_cmd(&cli.home, a),
        Some(Command::Export(a)) => export_cmd(&cli.home, a),
        Some(Command::Train(a)) => train_cmd(&cli.home, a),
        Some(Command::Status(a)) => status_cmd(&cli.home, a),
        Some(Command::PlotLosses(a)) => plot_losses_cmd(a),
        Some(Command::Bench(a)) => bench_cmd(a),
        Some(Command::Eval(a)) => eval_cmd(&cli.home, a),
        Some(Command::Segment(a)) => segment_cmd(&cli.home, a),
        Some(Command::Tui(a)) => tui_cmd(&cli.home, a),
        Some(Command::Serve(a)) => serve_cmd(&cli.home, a),
    }
}

/// Where the log goes instead of stderr while a command owns the terminal (the TUI): a
/// file in the home folder.
pub fn log_file(cli: &Cli) -> Option<PathBuf> {
    match &cli.command {
        Some(Command::Tui(_)) => Some(cli.home.join("needle-tui.log")),
        Some(Command::App(a)) if a.with_tui() => Some(cli.home.join("needle-tui.log")),
        None if AppArgs::embedded_default().with_tui() => Some(cli.home.join("needle-tui.log")),
        _ => None,
    }
}

/// The engine the front-end commands (tui, serve, the default app) share: the device,
/// the test crash hook, and what happened while opening, logged.
async fn open_engine(home: &std::path::Path) -> Result<needle::engine::Engine> {
    use needle::engine::{CrashPoint, Engine, EngineOptions};
    let engine = Engine::open(
        home,
        EngineOptions {
            device: device()?,
            crash_point: CrashPoint::from_env(),
            ..EngineOptions::default()
        },
    )
    .await?;
    for e in engine.startup_events() {
        tracing::info!("{}", serde_json::to_string(&e).unwrap_or_default());
    }
    Ok(engine)
}

fn tui_cmd(home: &std::path::Path, a: TuiArgs) -> Result<()> {
    use needle::engine::camera_from_spec;
    use needle::tui::{GraphicsMode, TuiOptions};
    let graphics: GraphicsMode = a.graphics.parse().map_err(BadInput)?;
    let source = camera_from_spec(&a.camera).map_err(|e| BadInput(e.to_string()))?;
    if !std::io::stdout().is_terminal() || !std::io::stdin().is_terminal() {
        bail!(BadInput(
            "needle tui needs a terminal (stdin and stdout must be a TTY)".into()
        ));
    }
    let rt = runtime()?;
    let engine = rt.block_on(open_engine(home))?;
    engine.start_camera(source, vec![])?;
    let res = needle::tui::run(
        engine.clone(),
        rt.handle().clone(),
        TuiOptions {
            web_url: None,
            graphics,
        },
    );
    engine.stop_camera();
    rt.block_on(engine.store().close());
    res?;
    Ok(())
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
    let summary = rt.block_on(async {
        let store = ws.store().await?;
        let mut shown = 0usize;
        let s = ws
            .import(&store, items, ImageSource::Import, &mut |s| {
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
    use needle::engine::job::{execute_run, prepare_new_run, prepare_resume, RunEnd, TrainData};
    use needle::engine::EngineError;

    let ws = Workspace::open(home)?;
    let rt = runtime()?;
    let store = rt.block_on(ws.store())?;
    rt.block_on(ws.recover_runs(&store))?;
    let dev = device()?;
    needle::model::kernels::tune_allocator();
    // Input errors (a bad flag, no data, an unknown class) exit 2; the rest exit 1.
    let bad = |e: EngineError| -> anyhow::Error {
        match e {
            EngineError::Invalid(m)
            | EngineError::Train(train::TrainError::Config(m))
            | EngineError::Train(train::TrainError::Data(m)) => BadInput(m).into(),
            e => e.into(),
        }
    };

    // The run: a new one, or the last one that did not finish.
    let (run, cfg, resume, _lock) = if a.resume {
        let (run, cfg, lock) = rt
            .block_on(prepare_resume(&ws, &store, None, a.iterations, Origin::Cli))
            .map_err(bad)?;
        (run, cfg, true, lock)
    } else {
        let preset = Preset::by_name(&a.preset).ok_or_else(|| {
            BadInput(format!(
                "unknown preset {:?} (known: {})",
                a.preset,
                Preset::names().join(", ")
            ))
        })?;
        let mut preset = preset;
        if let Some(g) = &a.gate_norm {
            preset.gate_norm = g
                .parse()
                .map_err(|e| BadInput(format!("--gate-norm: {e}")))?;
        }
        if let Some(spec) = &a.input {
            let (w, h) = parse_wxh(spec)
                .ok_or_else(|| BadInput(format!("--input {spec:?}: expected WxH, e.g. 256x192")))?;
            (preset.input_width, preset.input_height) = (w, h);
            preset
                .validate()
                .map_err(|e| BadInput(format!("--input: {e}")))?;
        }
        if let Some(w) = a.similarity_loss {
            if !a.similarity_gate {
                bail!(BadInput(
                    "--similarity-loss needs --similarity-gate: it trains the gate's cosine map"
                        .into()
                ));
            }
            if !(w.is_finite() && w > 0.0) {
                bail!(BadInput(format!(
                    "--similarity-loss {w}: must be a positive number"
                )));
            }
            preset.similarity_loss = Some(w);
        }
        if a.similarity_output {
            if !a.similarity_gate {
                bail!(BadInput(
                    "--similarity-output needs --similarity-gate: it multiplies the map by the gate's cosine map"
                        .into()
                ));
            }
            preset.similarity_output = true;
        }
        if a.similarity_gate {
            let f = a.needle_crop.ok_or_else(|| {
                BadInput("--similarity-gate needs --needle-crop F: the prototype is pooled over the part at the needle's centre".into())
            })?;
            if f.is_nan() || f < 1.0 {
                return Err(BadInput(format!("--needle-crop {f}: must be at least 1")).into());
            }
            preset.similarity = Some(1.0 / f);
            preset.similarity_stack = a.similarity_stack;
            preset
                .validate()
                .map_err(|e| BadInput(format!("--similarity-stack: {e}")))?;
        }
        let mut cfg = TrainConfig::new(preset, parse_channels(&a.channels)?);
        cfg.iterations = a.iterations.unwrap_or(4000);
        cfg.holdout = a.holdout.clone();
        cfg.tasks = a.tasks.clone();
        cfg.weighting = a.weighting.clone();
        cfg.seed = a.seed;
        cfg.checkpoint_every = a.checkpoint_every;
        cfg.split_seed = (!a.all_data).then_some(a.split_seed);
        cfg.needle_crop = a.needle_crop;
        cfg.switch_pairs = a.switch_pairs;
        if let Some(b) = a.batch {
            cfg.batch = b;
        }
        if let Some(lr) = a.lr {
            cfg.lr = lr;
        }
        cfg.validate().map_err(|e| BadInput(e.to_string()))?;
        let (run, lock) = rt
            .block_on(prepare_new_run(&ws, &store, &cfg, Origin::Cli))
            .map_err(bad)?;
        (run, cfg, false, lock)
    };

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
    let mut on_event = |e: TrainEvent| {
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
                        cfg.preset.name,
                        parameters,
                        pairs,
                        classes.len(),
                        start_iteration
                    );
                }
            }
            TrainEvent::Iteration {
                iteration,
                total,
                losses,
                total_loss,
                similarity_loss,
                eta_seconds,
                ..
            } => {
                pb.set_position(*iteration);
                let l: Vec<String> = losses
                    .iter()
                    .enumerate()
                    .filter_map(|(k, v)| v.map(|v| format!("T{} {v:.3}", k + 1)))
                    .chain(similarity_loss.map(|v| format!("sim {v:.3}")))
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
            TrainEvent::Eval { iteration, metrics } if !json => {
                pb.println(format!("evaluation at iteration {iteration}: {metrics}"));
            }
            _ => {}
        }
    };

    let hook_state = if a.eval_every > 0 {
        let data = match a.data.as_deref() {
            Some(dir) => needle::eval::EvalData::open_dataset(dir)?,
            None => {
                let (classes, frames) =
                    rt.block_on(ws.labeled_frames(&store, cfg.channels == Channels::Rgbd))?;
                needle::eval::EvalData::Frames {
                    classes,
                    frames: frames
                        .into_iter()
                        .map(|(id, f, c)| (format!("image {id}"), f, c))
                        .collect(),
                }
            }
        };
        let holdout: Vec<_> = cfg
            .holdout
            .iter()
            .filter_map(|n| data.classes().id(n))
            .collect();
        Some(
            needle::eval::HookState::new(
                &data,
                &holdout,
                cfg.split_seed.unwrap_or(1),
                48,
                cfg.preset.input_width,
                cfg.preset.input_height,
                cfg.channels,
                cfg.needle_crop,
                &dev,
            )
            .map_err(|e| BadInput(format!("--eval-every: {e}")))?,
        )
    } else {
        None
    };
    let mut hook_fn = |it: u64, net: &needle::model::net::OneShotNet| {
        hook_state
            .as_ref()
            .map(|h| h.run(it, net))
            .unwrap_or(Ok(serde_json::Value::Null))
            .map_err(|e| train::TrainError::Data(e.to_string()))
    };
    let hook = hook_state.is_some().then_some(train::EvalHook {
        every: a.eval_every,
        run: &mut hook_fn,
    });
    let data = match a.data.as_deref() {
        Some(dir) => TrainData::Dataset(dir),
        None => TrainData::Store { exclude: &[] },
    };
    let end = execute_run(
        rt.handle(),
        &ws,
        &store,
        &run,
        &cfg,
        resume,
        data,
        &stop,
        &dev,
        Origin::Cli,
        hook,
        &mut on_event,
    );
    pb.finish_and_clear();
    let (row, iterations, seconds) = match end.map_err(bad)? {
        RunEnd::Stopped { iteration } => {
            rt.block_on(store.cancel_run(run.id, Origin::Cli))?;
            bail!(Interrupted(format!(
                "stopped at iteration {iteration} after saving a checkpoint; continue with: needle train --resume"
            )));
        }
        RunEnd::Model {
            row,
            iterations,
            seconds,
            ..
        } => (row, iterations, seconds),
    };
    // A fresh workspace gets its first model active at once; later models wait for the
    // gate (the engine's comparison against the active one).
    let promoted = rt.block_on(async {
        if store.active_model().await?.is_none() {
            store
                .promote(row.id, Origin::Cli, Some("first model of this workspace"))
                .await?;
            anyhow::Ok(true)
        } else {
            anyhow::Ok(false)
        }
    })?;
    let state = if promoted { "active" } else { "candidate" };
    if json {
        println!(
            "{}",
            serde_json::json!({"event": "model", "id": row.id, "file": row.file, "sha256": row.sha256, "state": state})
        );
    } else {
        println!(
            "trained {iterations} iterations in {seconds:.0} s; model {} ({state}) saved as {}",
            row.id,
            ws.root.join(&row.file).display()
        );
    }
    Ok(())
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
    if a.live {
        return bench_live_cmd(a);
    }
    let channels = parse_channels(&a.channels)?;
    let dev = device()?;
    needle::model::kernels::tune_allocator();
    let mut presets = Vec::new();
    for name in &a.preset {
        presets.push(Preset::by_name(name).ok_or_else(|| {
            BadInput(format!(
                "unknown preset {name:?} (known: {})",
                Preset::names().join(", ")
            ))
        })?);
    }
    for spec in &a.scaled {
        let bad = || {
            BadInput(format!(
                "--scaled {spec:?}: expected WIDTH@WxH, e.g. 0.125@128x96"
            ))
        };
        let (m, size) = spec.split_once('@').ok_or_else(bad)?;
        let (w, h) = parse_wxh(size).ok_or_else(bad)?;
        let m: f64 = m.parse().map_err(|_| bad())?;
        let mut p = Preset::scaled(&format!("scaled-{spec}"), m, w, h);
        p.lr = Preset::cpu().lr;
        p.validate().map_err(|e| BadInput(e.to_string()))?;
        presets.push(p);
    }
    // The machine's f32 matrix-product ceiling, measured now, beside the achieved figures.
    let ceiling = needle::model::kernels::bench::matmul_ceiling_gflops();
    if a.json {
        println!("{}", serde_json::json!({"matmul_ceiling_gflops": ceiling}));
    } else {
        println!("f32 matrix-product ceiling of this machine (2048³, gemm): {ceiling:.0} GFLOP/s");
    }
    for preset in presets {
        let r = needle::bench::run(&preset, channels, a.iterations.max(1), a.frames, &dev)?;

        if a.json {
            println!("{}", serde_json::to_string(&r)?);
        } else {
            println!(
                "{} ({}x{}, {}, {} parameters, batch {}, {} kernels):\n  training iteration  {:>9.3} s   ({:.1} GFLOP/s, {:.2} of the ceiling)\n  one haystack frame  {:>9.2} ms  ({:.1} GFLOP/s, {:.2} of the ceiling; needle vector cached)\n  4000 iterations     {:>9.1} min",
                r.preset, r.input.0, r.input.1, r.channels, r.parameters, r.batch, r.kernels,
                r.train_iteration_s, r.train_gflops, r.train_gflops / ceiling, r.inference_ms,
                r.inference_gflops, r.inference_gflops / ceiling,
                r.train_iteration_s * 4000.0 / 60.0
            );
        }
    }
    Ok(())
}

fn bench_live_cmd(a: BenchArgs) -> Result<()> {
    let model = a
        .model
        .clone()
        .unwrap_or_else(|| PathBuf::from(BUNDLED_MODEL));
    if !model.is_file() {
        return Err(BadInput(format!(
            "{} not found: run needle bench --live from the source tree, or name a model with --model",
            model.display()
        ))
        .into());
    }
    let fixture = PathBuf::from("datasets/fixture");
    if !fixture.join("dataset.json").is_file() {
        return Err(BadInput(
            "datasets/fixture not found: run needle bench --live from the source tree".into(),
        )
        .into());
    }
    needle::model::kernels::tune_allocator();
    let home = std::env::temp_dir().join(format!("needle-bench-live-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&home);
    let rt = runtime()?;
    let secs = a.live_seconds.clamp(1.0, 600.0);
    let r = rt.block_on(needle::engine::livebench::live_bench(
        &home, &model, &fixture, secs,
    ));
    drop(rt);
    let _ = std::fs::remove_dir_all(&home);
    let r = r?;
    if a.json {
        println!("{}", serde_json::to_string(&r)?);
        return Ok(());
    }
    println!(
        "live engine: {} ({} preset), synthetic camera {}x{}, one prototype",
        r.model, r.preset, r.frame.0, r.frame.1
    );
    for p in &r.phases {
        let train = p
            .train_iterations_per_s
            .map(|t| format!(", training {t:.2} it/s"))
            .unwrap_or_default();
        println!(
            "  {:<20} {:>6.1} frames/s segmented, {:.1} ms each ({} in, {} dropped as stale){train}\n  {:<20} front-end request p50 {:.2} ms, p99 {:.2} ms, max {:.1} ms ({} requests)",
            p.name, p.fps, p.segment_p50_ms, p.frames_in, p.frames_dropped, "", p.probe_p50_ms, p.probe_p99_ms, p.probe_max_ms, p.probes
        );
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------
// needle eval, needle segment

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// A model: a store id (see needle status) or a model file; default the home's active
    /// model, then the bundled one.
    #[arg(long)]
    pub model: Option<String>,
    /// Two held-out classes (A,B: the paper's one-shot protocol), or `all` (every pair's
    /// registered model). Default: the model's own training hold-out, else the 4:1 split.
    #[arg(long)]
    pub holdout: Option<String>,
    /// A needle dataset folder; default the workspace's labelled images.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Write report.md, metrics.json and pictures into this folder.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// The protocol's seed (needle draws, split, haystack order).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// At most this many queries (whole haystacks are kept together).
    #[arg(long)]
    pub max_queries: Option<usize>,
    /// Needles drawn per (haystack, kind).
    #[arg(long, default_value_t = 1)]
    pub needles_per_query: usize,
    /// Images per forward pass.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// The hard IoU's and the instances' threshold.
    #[arg(long, default_value_t = 0.5)]
    pub threshold: f32,
    /// The training run's event log for the learning curves; default the model's run
    /// (runs/run-N/events.jsonl in the home) when the model is a registered one.
    #[arg(long)]
    pub run_log: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct SegmentArgs {
    /// The example image of the part (PNG or JPEG, any size).
    #[arg(long)]
    pub needle: PathBuf,
    /// The image to search (PNG or JPEG, any size).
    #[arg(long)]
    pub haystack: PathBuf,
    /// 16-bit depth PNG (mm) of the needle, for RGB-D models.
    #[arg(long)]
    pub needle_depth: Option<PathBuf>,
    /// 16-bit depth PNG (mm) of the haystack, for RGB-D models.
    #[arg(long)]
    pub haystack_depth: Option<PathBuf>,
    /// A model: a store id or a model file; default the active model, then the bundled one.
    #[arg(long)]
    pub model: Option<String>,
    #[arg(long)]
    pub json: bool,
    /// Write the belief map at the haystack's size as an 8-bit grey PNG.
    #[arg(long)]
    pub mask_out: Option<PathBuf>,
    /// Write the haystack with the map tinted on it and the pickup points.
    #[arg(long)]
    pub overlay_out: Option<PathBuf>,
    /// Belief above which a pixel belongs to an instance.
    #[arg(long, default_value_t = 0.5)]
    pub threshold: f32,
}

/// The bundled model, for a fresh machine with nothing trained.
const BUNDLED_MODEL: &str = "datasets/bundled/model.safetensors";

/// A loaded model and how it was found.
struct Resolved {
    model: modelfile::LoadedModel,
    /// For people and reports: "model 3 (models/model-ab12.safetensors)" or a path.
    label: String,
    run_id: Option<i64>,
}

/// `--model` (a store id or a path), then the home's active model, then the bundled one.
/// The store is opened only when the home already has one (segment must not create a
/// workspace as a side effect).
fn resolve_model(
    home: &std::path::Path,
    model: Option<&str>,
    dev: &candle_core::Device,
) -> Result<Resolved> {
    let load = |path: &std::path::Path| {
        modelfile::load(path, dev).map_err(|e| anyhow::Error::from(BadInput(e.to_string())))
    };
    let has_store = home.join("needle.db").exists();
    let from_row = |id: Option<i64>| -> Result<Option<Resolved>> {
        if !has_store {
            return Ok(None);
        }
        let ws = Workspace::open(home)?;
        let rt = runtime()?;
        let row = rt.block_on(async {
            let store = ws.store().await?;
            anyhow::Ok(match id {
                Some(id) => Some(store.model(id).await.map_err(|e| BadInput(e.to_string()))?),
                None => store.active_model().await?,
            })
        })?;
        match row {
            Some(r) => {
                let path = ws.path(&r.file)?;
                Ok(Some(Resolved {
                    model: load(&path)?,
                    label: format!("model {} ({})", r.id, r.file),
                    run_id: r.training_run_id,
                }))
            }
            None => Ok(None),
        }
    };
    if let Some(m) = model {
        let path = PathBuf::from(m);
        if !path.exists() {
            if let Ok(id) = m.parse::<i64>() {
                if let Some(r) = from_row(Some(id))? {
                    return Ok(r);
                }
                bail!(BadInput(format!(
                    "there is no model {id}: the home {} has no store",
                    home.display()
                )));
            }
            bail!(BadInput(format!(
                "the model file {} does not exist",
                path.display()
            )));
        }
        return Ok(Resolved {
            model: load(&path)?,
            label: path.display().to_string(),
            run_id: None,
        });
    }
    if let Some(r) = from_row(None)? {
        return Ok(r);
    }
    for p in [
        PathBuf::from(BUNDLED_MODEL),
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(BUNDLED_MODEL),
    ] {
        if p.exists() {
            return Ok(Resolved {
                model: load(&p)?,
                label: format!("bundled ({})", p.display()),
                run_id: None,
            });
        }
    }
    bail!(BadInput(
        "no model: train one with needle train (or pass --model)".into()
    ))
}

fn eval_err(e: needle::eval::EvalError) -> anyhow::Error {
    use needle::eval::EvalError as E;
    match e {
        E::BadInput(m) | E::Data(m) => BadInput(m).into(),
        e => anyhow::Error::from(e),
    }
}

/// The evaluation data: `--data DIR` or the workspace's labelled images.
fn eval_data(
    home: &std::path::Path,
    data: Option<&std::path::Path>,
) -> Result<(needle::eval::EvalData, String)> {
    use needle::eval::EvalData;
    if let Some(dir) = data {
        return Ok((
            EvalData::open_dataset(dir).map_err(eval_err)?,
            dir.display().to_string(),
        ));
    }
    let ws = Workspace::open(home)?;
    let rt = runtime()?;
    let (classes, frames) = rt.block_on(async {
        let store = ws.store().await?;
        anyhow::Ok(ws.labeled_frames(&store, true).await?)
    })?;
    if frames.is_empty() {
        bail!(BadInput(format!(
            "the workspace {} has no labelled images: import some (needle import DIR) or pass --data DIR",
            ws.root.display()
        )));
    }
    let frames = frames
        .into_iter()
        .map(|(id, f, c)| (format!("image {id}"), f, c))
        .collect();
    Ok((
        EvalData::Frames { classes, frames },
        format!("workspace {}", ws.root.display()),
    ))
}

/// The hold-out a model was trained with (its card's training settings), by name.
fn trained_holdout(card: &ModelCard) -> Vec<String> {
    card.training["holdout"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|v| v.as_str().map(str::to_string))
                .collect()
        })
        .unwrap_or_default()
}

fn eval_one(
    resolved: &Resolved,
    data: &needle::eval::EvalData,
    data_label: &str,
    spec: &needle::eval::HoldoutSpec,
    a: &EvalArgs,
    dev: &candle_core::Device,
) -> Result<needle::eval::EvalOutcome> {
    use needle::eval::{self as ev, HoldoutSpec};
    let infos = data.scene_classes().map_err(eval_err)?;
    let popts = ev::ProtocolOptions {
        needles_per_query: a.needles_per_query.max(1),
        max_queries: a.max_queries,
        ..Default::default()
    };
    let protocol = match spec {
        HoldoutSpec::Pair(x, y) => {
            ev::holdout_protocol(&infos, &[*x, *y], a.seed, &popts, data.classes())
        }
        _ => ev::split_protocol(&infos, &data.ids(), a.seed, &popts),
    }
    .map_err(eval_err)?;
    let cfg = resolved.model.net.config().clone();
    let (w, h) = (cfg.preset.input_width, cfg.preset.input_height);
    let scenes = data
        .load(
            &protocol.scenes(),
            w,
            h,
            cfg.channels,
            resolved.model.card.needle_crop(),
            dev,
        )
        .map_err(eval_err)?;
    let opts = ev::EvalOptions {
        batch: a.batch.max(1),
        threshold: a.threshold,
        examples: 6,
    };
    let mut out = ev::evaluate(
        &resolved.model.net,
        &scenes,
        &protocol,
        data.classes(),
        &opts,
    )
    .map_err(eval_err)?;
    let s = &mut out.report.settings;
    s.model = resolved.label.clone();
    s.data = data_label.to_string();
    s.max_queries = a.max_queries;
    s.preset = cfg.preset.name.clone();
    s.channels = cfg.channels.to_string();
    Ok(out)
}

/// "WxH" (e.g. 256x192) → (W, H).
fn parse_wxh(s: &str) -> Option<(usize, usize)> {
    let (w, h) = s.split_once(['x', 'X'])?;
    Some((w.trim().parse().ok()?, h.trim().parse().ok()?))
}

fn eval_cmd(home: &std::path::Path, a: EvalArgs) -> Result<()> {
    use needle::eval::{self as ev, HoldoutSpec};
    if !(a.threshold.is_finite() && (0.0..1.0).contains(&a.threshold)) {
        bail!(BadInput(
            "--threshold must be at least 0 and below 1".into()
        ));
    }
    let dev = device()?;
    let (data, data_label) = eval_data(home, a.data.as_deref())?;
    let mut spec = ev::parse_holdout(a.holdout.as_deref(), data.classes()).map_err(eval_err)?;
    if spec == HoldoutSpec::All {
        return eval_all_cmd(home, &a, &data, &data_label, &dev);
    }
    let resolved = resolve_model(home, a.model.as_deref(), &dev)?;
    if spec == HoldoutSpec::None {
        // A model trained with a hold-out is judged on it unless told otherwise.
        let trained = trained_holdout(&resolved.model.card);
        if trained.len() == 2 {
            spec = ev::parse_holdout(Some(&trained.join(",")), data.classes()).map_err(eval_err)?;
        }
    }
    let out = eval_one(&resolved, &data, &data_label, &spec, &a, &dev)?;
    if let Some(dir) = &a.report {
        let log = a.run_log.clone().or_else(|| {
            resolved
                .run_id
                .map(|id| home.join(format!("runs/run-{id}")).join(train::EVENTS_FILE))
        });
        let curves = match log {
            Some(p) if p.exists() => Some(ev::report::read_curves(&p).map_err(eval_err)?),
            Some(p) if a.run_log.is_some() => {
                bail!(BadInput(format!(
                    "the run log {} does not exist",
                    p.display()
                )))
            }
            _ => None,
        };
        ev::report::write_dir(dir, &out, data.classes(), curves.as_deref()).map_err(eval_err)?;
        if !a.json {
            eprintln!("wrote the report to {}", dir.display());
        }
    }
    if a.json {
        println!("{}", serde_json::to_string(&out.report)?);
    } else {
        print!("{}", ev::report::text_table(&out.report));
    }
    Ok(())
}

/// `--holdout all`: every pair's newest registered model trained with that hold-out.
fn eval_all_cmd(
    home: &std::path::Path,
    a: &EvalArgs,
    data: &needle::eval::EvalData,
    data_label: &str,
    dev: &candle_core::Device,
) -> Result<()> {
    use needle::eval::{self as ev, HoldoutSpec};
    let classes = data.classes();
    let pairs = ev::all_pairs(classes);
    let ws = Workspace::open(home)?;
    let rt = runtime()?;
    let rows = rt.block_on(async {
        let store = ws.store().await?;
        anyhow::Ok(store.models().await?)
    })?;
    let key = |names: &[String]| {
        let mut v: Vec<String> = names.iter().map(|n| n.to_ascii_lowercase()).collect();
        v.sort();
        v
    };
    let mut evaluated = Vec::new();
    let mut missing = Vec::new();
    let mut pooled = needle::domain::metrics::Confusion::new(classes.len());
    for (x, y) in pairs {
        let names = vec![
            classes.name(x).unwrap_or("?").to_string(),
            classes.name(y).unwrap_or("?").to_string(),
        ];
        let want = key(&names);
        let found = rows.iter().rev().find(|r| {
            ws.path(&r.file)
                .ok()
                .and_then(|p| modelfile::read_card(&p).ok())
                .is_some_and(|c| key(&trained_holdout(&c)) == want)
        });
        let Some(row) = found else {
            missing.push(names);
            continue;
        };
        let path = ws.path(&row.file)?;
        let resolved = Resolved {
            model: modelfile::load(&path, dev).map_err(|e| BadInput(e.to_string()))?,
            label: format!("model {} ({})", row.id, row.file),
            run_id: row.training_run_id,
        };
        let out = eval_one(
            &resolved,
            data,
            data_label,
            &HoldoutSpec::Pair(x, y),
            a,
            dev,
        )?;
        if let Some(g) = &out.report.one_shot {
            for (i, r) in g.confusion.matrix.iter().enumerate() {
                for (j, &v) in r.iter().enumerate() {
                    pooled.matrix[i][j] += v;
                }
            }
        }
        if !a.json {
            eprintln!(
                "{}: accuracy {} (baseline {}), switch {}",
                names.join(","),
                out.report
                    .one_shot
                    .as_ref()
                    .and_then(|g| g.accuracy)
                    .map(|v| format!("{:.1} %", 100.0 * v))
                    .unwrap_or("–".into()),
                out.report
                    .one_shot
                    .as_ref()
                    .and_then(|g| g.baseline_accuracy)
                    .map(|v| format!("{:.1} %", 100.0 * v))
                    .unwrap_or("–".into()),
                out.report
                    .switch
                    .share
                    .map(|v| format!("{:.1} %", 100.0 * v))
                    .unwrap_or("–".into()),
            );
        }
        evaluated.push(serde_json::json!({
            "holdout": names,
            "model": resolved.label,
            "summary": out.report.summary(),
            "report": out.report,
        }));
    }
    let mean_of = |k: &str| {
        needle::domain::metrics::mean(evaluated.iter().filter_map(|e| e["summary"][k].as_f64()))
    };
    let means = serde_json::json!({
        "accuracy": mean_of("accuracy"),
        "baseline_accuracy": mean_of("baseline_accuracy"),
        "iou": mean_of("iou"),
        "pickup_success": mean_of("pickup_success"),
        "switch": mean_of("switch"),
        "known_accuracy": mean_of("known_accuracy"),
    });
    let per_class: Vec<serde_json::Value> = pooled
        .scores()
        .into_iter()
        .map(|s| serde_json::json!({"class": classes.name(s.class), "precision": s.precision, "recall": s.recall, "support": s.support}))
        .collect();
    let doc = serde_json::json!({
        "mode": "all",
        "pairs_total": evaluated.len() + missing.len(),
        "evaluated": evaluated.len(),
        "missing": missing,
        "mean_over_pairs": means,
        "confusion": pooled,
        "per_class": per_class,
        "pairs": evaluated,
    });
    if let Some(dir) = &a.report {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        needle::data::write_atomic(
            &dir.join("metrics.json"),
            serde_json::to_string_pretty(&doc)?.as_bytes(),
        )?;
        let mut md = format!(
            "# needle evaluation: all hold-out pairs\n\n{} of {} pairs evaluated on {data_label}.\n\n| held out | model | accuracy | baseline | IoU | pickup success | switch |\n|---|---|---|---|---|---|---|\n",
            evaluated.len(),
            evaluated.len() + missing.len()
        );
        let f = |v: &serde_json::Value| {
            v.as_f64()
                .map(|x| format!("{:.3}", x))
                .unwrap_or("–".into())
        };
        for e in &evaluated {
            let s = &e["summary"];
            md += &format!(
                "| {} | {} | {} | {} | {} | {} | {} |\n",
                e["holdout"]
                    .as_array()
                    .map(|v| v
                        .iter()
                        .filter_map(|x| x.as_str())
                        .collect::<Vec<_>>()
                        .join(", "))
                    .unwrap_or_default(),
                e["model"].as_str().unwrap_or(""),
                f(&s["accuracy"]),
                f(&s["baseline_accuracy"]),
                f(&s["iou"]),
                f(&s["pickup_success"]),
                f(&s["switch"])
            );
        }
        md += &format!(
            "| **mean** | | {} | {} | {} | {} | {} |\n\nThe paper (mean over 78 pairs, RGB): accuracy 0.731, IoU 0.45, pickup success 0.8753.\n\n",
            f(&means["accuracy"]), f(&means["baseline_accuracy"]), f(&means["iou"]), f(&means["pickup_success"]), f(&means["switch"])
        );
        if !missing.is_empty() {
            md += "Missing (no registered model trained with this hold-out):\n\n";
            for m in &missing {
                md += &format!("- {}\n", m.join(", "));
            }
        }
        if pooled.total() > 0 {
            ev::report::confusion_png(
                &dir.join("confusion.png"),
                &pooled,
                classes,
                "Confusion over all pairs, held-out kinds",
            )
            .map_err(eval_err)?;
            md += "\n![confusion](confusion.png)\n";
        }
        needle::data::write_atomic(&dir.join("report.md"), md.as_bytes())?;
    }
    if a.json {
        println!("{doc}");
    } else {
        println!(
            "{} of {} hold-out pairs evaluated; mean accuracy {}, baseline {}, IoU {}, switch {}",
            evaluated.len(),
            evaluated.len() + missing.len(),
            means["accuracy"],
            means["baseline_accuracy"],
            means["iou"],
            means["switch"]
        );
        if !missing.is_empty() {
            println!(
                "missing ({}): {}",
                missing.len(),
                missing
                    .iter()
                    .map(|m| m.join("+"))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
    }
    if evaluated.is_empty() {
        bail!(BadInput(
            "no registered model was trained with any of the hold-out pairs: train them with needle train --holdout A,B".into()
        ));
    }
    Ok(())
}

/// A frame from a colour file and an optional 16-bit depth file of the same size.
fn read_frame_files(
    rgb: &std::path::Path,
    depth: Option<&std::path::Path>,
) -> Result<needle::data::Frame> {
    use needle::data::image_io;
    let limits = DecodeLimits::default();
    let img = image_io::read_rgb(rgb, &limits).map_err(|e| BadInput(e.to_string()))?;
    let depth = match depth {
        Some(p) => {
            let (w, h, d) =
                image_io::read_depth(p, &limits).map_err(|e| BadInput(e.to_string()))?;
            if (w, h) != img.dimensions() {
                bail!(BadInput(format!(
                    "{} is {w}x{h} but {} is {}x{}: depth and colour must be the same size",
                    p.display(),
                    rgb.display(),
                    img.width(),
                    img.height()
                )));
            }
            Some(d)
        }
        None => None,
    };
    Ok(needle::data::Frame { rgb: img, depth })
}

fn png_bytes(img: &image::DynamicImage) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .context("cannot encode the PNG")?;
    Ok(out)
}

/// An f32 as the nearest f64 with a few decimals (0.3, not 0.30000001192092896).
fn round_to(v: f32, per_unit: f64) -> f64 {
    (v as f64 * per_unit).round() / per_unit
}

fn segment_cmd(home: &std::path::Path, a: SegmentArgs) -> Result<()> {
    use needle::data::prepare::prepare;
    use needle::domain::geometry::Map;
    use needle::domain::instances::{find_instances, InstanceParams};
    if !(a.threshold.is_finite() && (0.0..1.0).contains(&a.threshold)) {
        bail!(BadInput(
            "--threshold must be at least 0 and below 1".into()
        ));
    }
    // Inputs first: a bad file is reported before a model is looked for.
    let needle_frame = read_frame_files(&a.needle, a.needle_depth.as_deref())?;
    let hay_frame = read_frame_files(&a.haystack, a.haystack_depth.as_deref())?;
    let dev = device()?;
    let resolved = resolve_model(home, a.model.as_deref(), &dev)?;
    let net = &resolved.model.net;
    let cfg = net.config().clone();
    let (w, h) = (cfg.preset.input_width, cfg.preset.input_height);
    if cfg.channels == Channels::Rgbd && (needle_frame.depth.is_none() || hay_frame.depth.is_none())
    {
        bail!(BadInput(
            "this model needs depth: pass --needle-depth and --haystack-depth (16-bit PNG, mm)"
                .into()
        ));
    }
    let tensor = |f: &needle::data::Frame| -> Result<(candle_core::Tensor, needle::data::prepare::Prepared)> {
        let p = prepare(f, w, h);
        let depth = if cfg.channels == Channels::Rgbd { p.depth.as_deref() } else { None };
        let t = needle::model::net::input_tensor(&p.rgb, depth, p.width, p.height, cfg.channels, &dev)?;
        Ok((t, p))
    };
    let (nx, _) = tensor(&needle_frame)?;
    let (hx, hp) = tensor(&hay_frame)?;
    let gate = net.needle_vector(&nx, None)?;
    let out = net.segment(&hx, Some(&gate), None)?;
    let data = out.flatten_all()?.to_vec1::<f32>()?;
    let map = Map {
        width: w,
        height: h,
        data,
    };
    let mut params = InstanceParams::for_map(w, h);
    params.threshold = a.threshold;
    let found = find_instances(&map, &params);
    let (fw, fh) = (hay_frame.width(), hay_frame.height());
    let instances: Vec<serde_json::Value> = found
        .iter()
        .map(|i| {
            let (x, y) = hp.to_frame(i.x, i.y);
            let area = i.area as f64 / (hp.sx as f64 * hp.sy as f64);
            serde_json::json!({
                "x": round_to(x.clamp(0.0, fw as f32 - 1.0), 100.0),
                "y": round_to(y.clamp(0.0, fh as f32 - 1.0), 100.0),
                "area": area.round(),
                "score": round_to(i.score, 1000.0),
                "peak": round_to(i.peak, 1000.0),
            })
        })
        .collect();
    // The belief map at the haystack's size.
    let small = image::GrayImage::from_raw(
        w as u32,
        h as u32,
        map.data
            .iter()
            .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
            .collect(),
    )
    .context("belief map buffer")?;
    let big = image::imageops::resize(&small, fw, fh, image::imageops::FilterType::Triangle);
    if let Some(p) = &a.mask_out {
        needle::data::write_atomic(
            p,
            &png_bytes(&image::DynamicImage::ImageLuma8(big.clone()))?,
        )?;
    }
    if let Some(p) = &a.overlay_out {
        let big_map = Map {
            width: fw as usize,
            height: fh as usize,
            data: big.as_raw().iter().map(|&v| v as f32 / 255.0).collect(),
        };
        let mut img = needle::eval::report::tinted(&hay_frame.rgb, &big_map, [255, 0, 0]);
        let pts: Vec<(f32, f32)> = instances
            .iter()
            .filter_map(|i| Some((i["x"].as_f64()? as f32, i["y"].as_f64()? as f32)))
            .collect();
        let size = ((fw.max(fh) as f32 / 60.0).round() as i32).clamp(4, 40);
        needle::eval::report::draw_points(&mut img, &pts, size)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        needle::data::write_atomic(p, &png_bytes(&image::DynamicImage::ImageRgb8(img))?)?;
    }
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "model": resolved.label,
                "width": fw,
                "height": fh,
                "threshold": round_to(a.threshold, 1000.0),
                "instances": instances,
            })
        );
    } else if instances.is_empty() {
        println!(
            "no instance of the part found in {} ({fw}x{fh})",
            a.haystack.display()
        );
    } else {
        println!(
            "{} instance(s) in {} ({fw}x{fh}), best first:",
            instances.len(),
            a.haystack.display()
        );
        for (k, i) in instances.iter().enumerate() {
            println!(
                "  {:>2}. pickup at ({}, {}), area {} px, score {}",
                k + 1,
                i["x"],
                i["y"],
                i["area"],
                i["score"]
            );
        }
    }
    Ok(())
}

fn serve_cmd(home: &std::path::Path, a: ServeArgs) -> Result<()> {
    use needle::engine::camera_from_spec;
    use needle::web::{self, ServeOptions};
    if a.max_upload_mb == 0 || a.max_upload_mb > 1024 {
        bail!(BadInput(
            "--max-upload-mb must be between 1 and 1024".into()
        ));
    }
    let rt = runtime()?;
    rt.block_on(async {
        let engine = open_engine(home).await?;
        if a.camera != "none" {
            let source = camera_from_spec(&a.camera).map_err(|e| BadInput(e.to_string()))?;
            engine.start_camera(source, vec![])?;
        }
        let opts = ServeOptions {
            addr: a.addr,
            token: a.token.clone(),
            max_upload_bytes: a.max_upload_mb * 1024 * 1024,
            allowed_hosts: a.allow_host.clone(),
            ..ServeOptions::default()
        };
        let server = web::bind(engine.clone(), opts).await.map_err(|e| match e {
            web::WebError::Token(_) | web::WebError::Invalid(_) => {
                anyhow::Error::new(BadInput(e.to_string()))
            }
            e => anyhow::Error::new(e),
        })?;
        println!("needle serves {}", server.url());
        if let Some(t) = server.token() {
            if a.token.is_some() {
                println!("access token: the one given with --token / NEEDLE_TOKEN");
            } else {
                println!(
                    "access token: {t} (stored in {})",
                    home.join(web::TOKEN_FILE).display()
                );
            }
        }
        use std::io::Write;
        let _ = std::io::stdout().flush();
        server.run(stop_signal()).await?;
        engine.stop_camera();
        engine.store().close().await;
        Ok(())
    })
}

/// `needle` alone: the terminal app and the web page in one process sharing one engine,
/// on the home's SQLite file, the shared camera and the active (else the bundled) model.
/// Without a terminal (a service, a pipe) it serves the web page only, until Ctrl-C or
/// SIGTERM.
fn app_cmd(home: &std::path::Path, a: AppArgs) -> Result<()> {
    use needle::engine::camera_from_spec;
    use needle::tui::{GraphicsMode, TuiOptions};
    use needle::web::{self, ServeOptions};
    let graphics: GraphicsMode = a.graphics.parse().map_err(BadInput)?;
    let source = camera_from_spec(&a.camera).map_err(|e| BadInput(e.to_string()))?;
    let with_tui = a.with_tui();
    let rt = runtime()?;
    let engine = rt.block_on(open_engine(home))?;
    engine.start_camera(source, vec![])?;
    let bind = |addr| {
        web::bind(
            engine.clone(),
            ServeOptions {
                addr,
                ..ServeOptions::default()
            },
        )
    };
    let server = match rt.block_on(bind(a.addr)) {
        Ok(s) => s,
        // Another app (or a second needle) holds the default port: any free one will do,
        // the status bar says which.
        Err(web::WebError::Bind { source, .. })
            if source.kind() == std::io::ErrorKind::AddrInUse && a.addr.ip().is_loopback() =>
        {
            rt.block_on(bind(std::net::SocketAddr::new(a.addr.ip(), 0)))?
        }
        Err(e @ (web::WebError::Token(_) | web::WebError::Invalid(_))) => {
            return Err(BadInput(e.to_string()).into())
        }
        Err(e) => return Err(e.into()),
    };
    let url = server.url();
    if let Some(t) = server.token() {
        tracing::info!("web page access token: {t}");
    }
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let serving = rt.spawn(server.run(async move {
        let _ = stop_rx.await;
    }));
    let res: Result<()> = if with_tui {
        needle::tui::run(
            engine.clone(),
            rt.handle().clone(),
            TuiOptions {
                web_url: Some(url),
                graphics,
            },
        )
        .map_err(Into::into)
    } else {
        println!("needle serves {url} (no terminal for the terminal app here: the web page only; Ctrl-C stops)");
        use std::io::Write;
        let _ = std::io::stdout().flush();
        rt.block_on(stop_signal());
        Ok(())
    };
    // A training job stops at a checkpoint (resumable) rather than dying with the process.
    if engine.training_run().is_some() {
        let _ = rt.block_on(engine.cancel_training(Origin::Tui));
        let _ = rt.block_on(engine.wait_training());
    }
    let _ = stop_tx.send(());
    if let Ok(Err(e)) = rt.block_on(serving) {
        tracing::warn!("the web page stopped with an error: {e}");
    }
    engine.stop_camera();
    rt.block_on(engine.store().close());
    res
}

/// Ctrl-C, or (on Unix) SIGTERM from a service manager.
async fn stop_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        if let Ok(mut term) = signal(SignalKind::terminate()) {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
            return;
        }
    }
    let _ = tokio::signal::ctrl_c().await;
}
