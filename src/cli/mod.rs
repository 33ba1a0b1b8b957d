//! The subcommands, one file each: parse what clap did not (names, sizes), call the
//! library, render progress and results for people (a bar, a table) or for scripts
//! (`--json`), and map failures to one clear line and an exit code. The work itself is done
//! by the library; this file holds the command line's shape and what several subcommands
//! share (the runtime, the device, the progress bar, the engine of the front ends).

mod app;
mod bench;
mod eval;
mod export;
mod import;
mod plot_losses;
mod segment;
mod serve;
mod status;
mod synth;
mod train;
mod tui;
mod worker;

use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use needle::model::preset::Channels;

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
    /// The workspace folder: needle.db (SQLite), images, models, training runs. This and the
    /// options below also go after a command that uses them (`needle status --home DIR`).
    #[arg(long, env = "NEEDLE_HOME", default_value = "./needle-home")]
    pub home: PathBuf,
    /// A plant's shared store instead of the home's own needle.db: a postgres:// URL (the
    /// home then caches its files). Every station and the worker of a plant name the same.
    #[arg(long, env = "NEEDLE_STORE", hide_env_values = true)]
    pub store: Option<String>,
    /// Who trains the runs `t` (terminal app) and POST /api/training start: local (this
    /// process) or worker (queued in the shared store for `needle worker`).
    #[arg(long, env = "NEEDLE_TRAINER", default_value = "local")]
    pub trainer: String,
    /// How long a run this process trains stays its own without a renewal, in seconds (a
    /// shared store; a killed process's run is taken over after it).
    #[arg(long, env = "NEEDLE_LEASE_SECONDS", default_value_t = 30, hide = true)]
    pub lease_seconds: u64,
    /// The gate replaces a serving model only with a candidate judged on at least this many
    /// validation queries; below it the candidate stays a candidate (promote it by hand).
    #[arg(long, env = "NEEDLE_GATE_MIN_QUERIES", default_value_t = 20)]
    pub gate_min_queries: usize,
    /// More log output on stderr (also RUST_LOG).
    #[arg(long, short, global = true)]
    pub verbose: bool,
    #[command(subcommand)]
    pub command: Option<Command>,
}

/// The home's options on a command that opens one: the same as before the command
/// (`needle --home DIR status` or `needle status --home DIR`); given here, they win.
#[derive(clap::Args, Debug, Default, Clone)]
pub struct HomeArgs {
    /// The workspace folder (default ./needle-home, or NEEDLE_HOME).
    #[arg(long = "home", value_name = "DIR")]
    pub home: Option<PathBuf>,
    /// A plant's shared store (a postgres:// URL) instead of the home's needle.db (or
    /// NEEDLE_STORE).
    #[arg(long = "store", value_name = "URL")]
    pub store: Option<String>,
}

/// The gate's option on a command that trains or promotes.
#[derive(clap::Args, Debug, Default, Clone)]
pub struct GateArgs {
    /// The gate replaces a serving model only with a candidate judged on at least this many
    /// validation queries (default 20, or NEEDLE_GATE_MIN_QUERIES).
    #[arg(long = "gate-min-queries", value_name = "N")]
    pub gate_min_queries: Option<usize>,
}

/// Who trains, on a front end.
#[derive(clap::Args, Debug, Default, Clone)]
pub struct TrainerArgs {
    /// Who trains the runs started here: local (this process) or worker (queued in the
    /// shared store for `needle worker`); default local, or NEEDLE_TRAINER.
    #[arg(long = "trainer", value_name = "WHO")]
    pub trainer: Option<String>,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Render a synthetic RoboCup@Work-like RGB-D dataset (needles and haystacks).
    Synth(synth::SynthArgs),
    /// Bring a dataset folder into the workspace (images + labels).
    Import(import::ImportArgs),
    /// Write the workspace's labels to a file (COCO: circles as polygons and keypoints).
    Export(export::ExportArgs),
    /// Train or re-train the one-shot network.
    Train(Box<train::TrainArgs>),
    /// What the workspace holds: images, labels, models, training runs.
    Status(status::StatusArgs),
    /// Measure this machine: training iteration, inference per frame, GFLOP/s.
    Bench(bench::BenchArgs),
    /// Plot per-task training losses from run logs (events.jsonl or `train --json` output).
    PlotLosses(plot_losses::PlotLossesArgs),
    /// The paper's evaluation of a model: accuracy, IoU, pickup, controls; table, JSON, report.
    Eval(eval::EvalArgs),
    /// One-shot segmentation of two files: every instance of the needle's part in the haystack.
    Segment(segment::SegmentArgs),
    /// The floor terminal app: live view, prototype capture, label fixing, training, models.
    Tui(tui::TuiArgs),
    /// The browser labeling page and the robot's JSON API (see API.md).
    Serve(serve::ServeArgs),
    /// The whole app in one process (what `needle` alone runs): the terminal app and the
    /// web page sharing one engine, the shared camera and the model.
    App(app::AppArgs),
    /// A plant's training worker: trains the runs stations queue in the shared store
    /// (--store), on this machine's device, and promotes what the gate passes.
    Worker(worker::WorkerArgs),
}

/// The home folder and where its store lives, as the global flags say: what every
/// subcommand opens.
#[derive(Debug, Clone)]
pub struct Home {
    pub dir: PathBuf,
    /// A plant's shared store (`--store`), else the home's own needle.db.
    pub store: Option<String>,
    pub shared: needle::store::SharedOptions,
    pub trainer: needle::engine::Trainer,
    /// The gate's minimum evidence (`EngineOptions::min_validation_queries`).
    pub gate_min_queries: usize,
}

impl Command {
    /// The home's, the gate's and the trainer's options given after the command, where it
    /// takes them.
    fn after(&self) -> (Option<&HomeArgs>, Option<&GateArgs>, Option<&TrainerArgs>) {
        match self {
            Command::Import(a) => (Some(&a.place), None, None),
            Command::Export(a) => (Some(&a.place), None, None),
            Command::Status(a) => (Some(&a.place), None, None),
            Command::Eval(a) => (Some(&a.place), None, None),
            Command::Segment(a) => (Some(&a.place), None, None),
            Command::Train(a) => (Some(&a.place), Some(&a.gate), None),
            Command::Worker(a) => (Some(&a.place), Some(&a.gate), None),
            Command::Tui(a) => (Some(&a.place), Some(&a.gate), Some(&a.trainer_args)),
            Command::Serve(a) => (Some(&a.place), Some(&a.gate), Some(&a.trainer_args)),
            Command::App(a) => (Some(&a.place), Some(&a.gate), Some(&a.trainer_args)),
            Command::Synth(_) | Command::Bench(_) | Command::PlotLosses(_) => (None, None, None),
        }
    }
}

impl Cli {
    /// The home folder: after the command, else before it (or NEEDLE_HOME, or the default).
    fn home_dir(&self) -> PathBuf {
        self.command
            .as_ref()
            .and_then(|c| c.after().0)
            .and_then(|p| p.home.clone())
            .unwrap_or_else(|| self.home.clone())
    }
}

impl Home {
    fn from_cli(cli: &Cli) -> Result<Home> {
        let (place, gate, who) = cli
            .command
            .as_ref()
            .map(Command::after)
            .unwrap_or((None, None, None));
        let store = place
            .and_then(|p| p.store.clone())
            .or_else(|| cli.store.clone());
        let trainer = who
            .and_then(|t| t.trainer.clone())
            .unwrap_or_else(|| cli.trainer.clone());
        let gate_min_queries = gate
            .and_then(|g| g.gate_min_queries)
            .unwrap_or(cli.gate_min_queries);
        let store = match store.as_deref().map(str::trim) {
            None | Some("") => None,
            Some(url) => {
                needle::store::Location::parse(url).map_err(|e| BadInput(e.to_string()))?;
                Some(url.to_string())
            }
        };
        let trainer: needle::engine::Trainer = trainer
            .parse()
            .map_err(|e: String| BadInput(format!("--trainer: {e}")))?;
        if trainer == needle::engine::Trainer::Worker && store.is_none() {
            bail!(BadInput(
                "--trainer worker needs a shared store: --store postgres://... (or NEEDLE_STORE)"
                    .into()
            ));
        }
        if cli.lease_seconds == 0 || cli.lease_seconds > 3600 {
            bail!(BadInput(
                "--lease-seconds must be between 1 and 3600".into()
            ));
        }
        Ok(Home {
            dir: cli.home_dir(),
            store,
            shared: needle::store::SharedOptions {
                lease: std::time::Duration::from_secs(cli.lease_seconds),
                ..Default::default()
            },
            trainer,
            gate_min_queries,
        })
    }

    /// The home's workspace, on the store the flags name.
    pub fn workspace(&self) -> Result<needle::workspace::Workspace> {
        Ok(needle::workspace::Workspace::open_at(
            &self.dir,
            self.store.as_deref(),
            self.shared.clone(),
        )?)
    }
}

/// A failure caused by the user's input (a bad file, an unknown name): exit code 2.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct BadInput(pub String);

/// The run was stopped by Ctrl-C after saving its state: exit code 130.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct Interrupted(pub String);

pub(crate) fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start the async runtime")
}

pub(crate) fn device() -> Result<candle_core::Device> {
    #[cfg(feature = "cuda")]
    {
        Ok(candle_core::Device::cuda_if_available(0)?)
    }
    #[cfg(not(feature = "cuda"))]
    {
        Ok(candle_core::Device::Cpu)
    }
}

pub(crate) fn bar(total: u64, what: &str) -> ProgressBar {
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
    // Before any thread starts: the tensor code's allocator and thread count.
    needle::model::kernels::tune_runtime();
    let home = Home::from_cli(&cli)?;
    match cli.command {
        None => app::run(&home, app::AppArgs::embedded_default()),
        Some(Command::App(a)) => app::run(&home, a),
        Some(Command::Synth(a)) => synth::run(a),
        Some(Command::Import(a)) => import::run(&home, a),
        Some(Command::Export(a)) => export::run(&home, a),
        Some(Command::Train(a)) => train::run(&home, *a),
        Some(Command::Status(a)) => status::run(&home, a),
        Some(Command::PlotLosses(a)) => plot_losses::run(a),
        Some(Command::Bench(a)) => bench::run(a),
        Some(Command::Eval(a)) => eval::run(&home, a),
        Some(Command::Segment(a)) => segment::run(&home, a),
        Some(Command::Tui(a)) => tui::run(&home, a),
        Some(Command::Serve(a)) => serve::run(&home, a),
        Some(Command::Worker(a)) => worker::run(&home, a),
    }
}

/// Where the log goes instead of stderr while a command owns the terminal (the TUI): a
/// file in the home folder.
pub fn log_file(cli: &Cli) -> Option<PathBuf> {
    let home = cli.home_dir();
    match &cli.command {
        Some(Command::Tui(_)) => Some(home.join("needle-tui.log")),
        Some(Command::App(a)) if a.with_tui() => Some(home.join("needle-tui.log")),
        None if app::AppArgs::embedded_default().with_tui() => Some(home.join("needle-tui.log")),
        _ => None,
    }
}

/// The camera flags of the front ends (`needle`, `app`, `serve`, `tui`).
#[derive(clap::Args, Debug, Clone)]
pub struct CameraArgs {
    /// The camera: synth (demo scenes, a new one every 2 s), synth:SEED[@SCENES_PER_S] (@0:
    /// each held until `n` or the step asks), folder:DIR (a camera program writes into DIR),
    /// sequence:DIR[@FPS] (DIR's images in a loop); with the camera-gst build,
    /// gst:'PIPELINE', rtsp://HOST/PATH or v4l2:/dev/videoN.
    #[arg(long, default_value = "synth")]
    pub camera: String,
    /// The camera's calibration (ROS camera_info YAML plus camera_to_robot): pickup points
    /// then carry millimetres in the robot's frame. Default: the home's calibration.yaml.
    #[arg(long, value_name = "FILE")]
    pub calibration: Option<PathBuf>,
    /// The oldest camera frame, in seconds, that the robot's live request is answered
    /// from (older: 503 with the reason); also how long a network camera may be silent
    /// before it counts as lost.
    #[arg(long, value_name = "SECONDS", default_value_t = 1.0)]
    pub max_frame_age: f64,
}

impl CameraArgs {
    pub(super) fn embedded_default() -> Self {
        Self {
            camera: "synth".into(),
            calibration: None,
            max_frame_age: 1.0,
        }
    }
}

/// The calibration named by `--calibration`, else the home's `calibration.yaml` when
/// there is one; a bad file is one line and exit code 2.
pub(crate) fn load_calibration(
    home: &Home,
    given: Option<&std::path::Path>,
) -> Result<Option<std::sync::Arc<needle::domain::camera::Calibration>>> {
    use needle::data::calibration;
    let path = match given {
        Some(p) => p.to_path_buf(),
        None => {
            let p = home.dir.join(calibration::HOME_FILE);
            if !p.is_file() {
                return Ok(None);
            }
            p
        }
    };
    let c = calibration::read(&path).map_err(|e| BadInput(e.to_string()))?;
    Ok(Some(std::sync::Arc::new(c)))
}

/// The engine the front-end commands (tui, serve, the default app, the worker) share:
/// the store, who trains, the device, the test crash hook, and what happened while
/// opening, logged.
pub(crate) async fn open_engine(home: &Home) -> Result<needle::engine::Engine> {
    open_engine_with(home, needle::engine::EngineOptions::default()).await
}

/// [`open_engine`] with the camera flags: the calibration and the frame age.
pub(crate) async fn open_camera_engine(
    home: &Home,
    cam: &CameraArgs,
) -> Result<needle::engine::Engine> {
    let age = cam.max_frame_age;
    if !(age.is_finite() && (0.05..=3600.0).contains(&age)) {
        bail!(BadInput(
            "--max-frame-age must be between 0.05 and 3600 seconds".into()
        ));
    }
    let calibration = load_calibration(home, cam.calibration.as_deref())?;
    open_engine_with(
        home,
        needle::engine::EngineOptions {
            calibration,
            max_frame_age: std::time::Duration::from_secs_f64(age),
            ..Default::default()
        },
    )
    .await
}

async fn open_engine_with(
    home: &Home,
    base: needle::engine::EngineOptions,
) -> Result<needle::engine::Engine> {
    use needle::engine::{CrashPoint, Engine, EngineOptions};
    let engine = Engine::open(
        &home.dir,
        EngineOptions {
            shared_store: home.store.clone(),
            shared: home.shared.clone(),
            trainer: home.trainer,
            device: device()?,
            crash_point: CrashPoint::from_env(),
            min_validation_queries: home.gate_min_queries,
            ..base
        },
    )
    .await?;
    for e in engine.startup_events() {
        tracing::info!("{}", serde_json::to_string(&e).unwrap_or_default());
    }
    Ok(engine)
}

pub(crate) fn parse_channels(s: &str) -> Result<Channels> {
    match s {
        "rgb" => Ok(Channels::Rgb),
        "rgbd" => Ok(Channels::Rgbd),
        o => bail!(BadInput(format!(
            "unknown --channels {o:?} (expected rgb or rgbd)"
        ))),
    }
}

/// "WxH" (e.g. 256x192) → (W, H).
pub(crate) fn parse_wxh(s: &str) -> Option<(usize, usize)> {
    let (w, h) = s.split_once(['x', 'X'])?;
    Some((w.trim().parse().ok()?, h.trim().parse().ok()?))
}

/// A belief threshold flag: at least 0 and below 1.
pub(crate) fn check_threshold(t: f32) -> Result<()> {
    if !(t.is_finite() && (0.0..1.0).contains(&t)) {
        bail!(BadInput(
            "--threshold must be at least 0 and below 1".into()
        ));
    }
    Ok(())
}

/// Inference's errors: what the user named or gave exits 2, the rest 1.
pub(crate) fn infer_err(e: needle::infer::InferError) -> anyhow::Error {
    if e.is_bad_input() {
        BadInput(e.to_string()).into()
    } else {
        e.into()
    }
}

/// Ctrl-C, or (on Unix) SIGTERM from a service manager.
pub(crate) async fn stop_signal() {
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

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    fn without_help(cmd: &clap::Command, path: &str, out: &mut Vec<String>) {
        for a in cmd.get_arguments() {
            let id = a.get_id().as_str();
            if a.is_hide_set() || id == "help" || id == "version" {
                continue;
            }
            if a.get_help().is_none() && a.get_long_help().is_none() {
                out.push(format!("{path} {id}"));
            }
        }
        for s in cmd.get_subcommands() {
            without_help(s, &format!("{path} {}", s.get_name()), out);
        }
    }

    #[test]
    fn every_flag_has_help_text() {
        let mut cmd = Cli::command();
        cmd.build();
        let mut missing = Vec::new();
        without_help(&cmd, "needle", &mut missing);
        assert!(missing.is_empty(), "options without help text: {missing:?}");
    }

    #[test]
    fn commands_list_only_the_options_that_apply_to_them() {
        let mut cmd = Cli::command();
        cmd.build();
        let longs = |sub: &str| -> Vec<String> {
            cmd.find_subcommand(sub)
                .unwrap()
                .get_arguments()
                .filter_map(|a| a.get_long().map(str::to_string))
                .collect()
        };
        let lists = |sub: &str, flag: &str| longs(sub).iter().any(|l| l == flag);
        for sub in ["synth", "bench", "plot-losses"] {
            for flag in ["home", "store", "trainer", "gate-min-queries"] {
                assert!(!lists(sub, flag), "`needle {sub} --help` lists --{flag}");
            }
        }
        for sub in ["import", "export", "status", "eval", "segment"] {
            assert!(lists(sub, "home") && lists(sub, "store"), "{sub}");
            assert!(
                !lists(sub, "trainer") && !lists(sub, "gate-min-queries"),
                "{sub}"
            );
        }
        assert!(lists("train", "gate-min-queries") && !lists("train", "trainer"));
        for sub in ["tui", "serve", "app"] {
            assert!(
                lists(sub, "trainer") && lists(sub, "gate-min-queries"),
                "{sub}"
            );
        }
        assert!(Cli::try_parse_from(["needle", "synth", "--store", "x"]).is_err());
        // Before the command or after it; after it wins.
        let home = |args: &[&str]| {
            let cli = Cli::try_parse_from(args).unwrap();
            let h = Home::from_cli(&cli).unwrap();
            (h.dir, h.gate_min_queries)
        };
        assert_eq!(
            home(&["needle", "--home", "a", "--gate-min-queries", "3", "train"]),
            ("a".into(), 3)
        );
        assert_eq!(
            home(&[
                "needle",
                "--home",
                "a",
                "train",
                "--home",
                "b",
                "--gate-min-queries",
                "0"
            ]),
            ("b".into(), 0)
        );
        assert_eq!(
            home(&["needle", "status", "--home", "c"]).0,
            PathBuf::from("c")
        );
    }
}
