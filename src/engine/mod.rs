//! The live engine: the one object that the terminal app, the web page and the robot API
//! share. It owns the workspace and its store, the device, the active model behind a
//! lock-free swap, the prototypes and their needle vectors (computed once per model), the
//! live frame sources, the one background training job, the gate that decides whether a
//! freshly trained model replaces the active one, and a broadcast of [`EngineEvent`]s that
//! every front end renders.
//!
//! Each concern keeps its state beside its methods: `registry` (the active model, its
//! swaps and history, promote, rollback, the model at start, pruning), `prototypes` (the
//! classes' needle images, capture), `segment` (a frame's answer through `infer`, keeping a
//! frame), [`job`] (the background training job), `gate` (judging a candidate) and
//! [`live`] (the live loops and the shared camera), `follow` (on a plant's shared store:
//! what other processes change, followed as it commits) and [`worker`] (a plant's training
//! worker: the queue worked through the same job). This file holds what they share: the
//! workspace, the store, the options, the events.
//!
//! What it must not do:
//! - run heavy work (inference, training, image decoding, model loading) on the async
//!   executor: that work runs on dedicated threads or `spawn_blocking`, and store calls made
//!   from those threads go through the runtime handle captured at [`Engine::open`];
//! - make a model active that has not loaded: every swap loads (sha256, shapes, NaN) first,
//!   then changes the store, then swaps the in-memory pointer;
//! - block readers: a request takes one snapshot of the active model ([`ModelHandle`]) and
//!   finishes on it, whatever swaps happen meanwhile;
//! - hold front-end logic, SQL (that is `store`'s), inference steps (that is `infer`'s) or
//!   copies of the training run (it calls [`crate::train::execute_run`]).
//!
//! Threads, channels and locks:
//! - the active model: `ArcSwapOption<ModelHandle>`; readers `load_full()` once per request;
//! - prototypes: `ArcSwap` of an immutable table; captures replace the table;
//! - needle vectors: a small mutex-guarded map inside each [`ModelHandle`] (a new model
//!   starts with an empty cache, so vectors are recomputed when the model changes);
//! - state changes of the active model (promote, rollback, fallback) are serialised by one
//!   async mutex, so the store's order and the pointer's order agree;
//! - the training job: one `std::thread`, its stop flag an `AtomicBool`, its end a `watch`;
//! - live inference: a frame-source thread feeding a single-slot mailbox (the latest frame
//!   wins) and an inference thread publishing the newest result on a `watch` ([`live`]).

mod follow;
mod gate;
#[cfg(feature = "camera-gst")]
pub mod gst;
pub mod job;
pub mod live;
pub mod livebench;
pub mod locate;
mod prototypes;
mod registry;
mod segment;
pub mod serving;
pub mod source;
pub mod worker;

#[cfg(test)]
mod tests;
#[cfg(test)]
mod tests_shared_home;

use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Instant, SystemTime};

use candle_core::Device;
use serde::Serialize;
use tokio::runtime::Handle;
use tokio::sync::broadcast;

use crate::data::{DataError, Frame};
use crate::infer::{BundledModel, InferError};
use crate::modelfile::ModelFileError;
use crate::store::{Origin, Store, StoreError};
use crate::train::{TrainError, TrainEvent};
use crate::workspace::{Workspace, WorkspaceError};

pub use crate::infer::CropBox;
pub use gate::{EvalJudge, GateDecision, Judge, Judgement, ValidationSet};
pub use job::JobEnd;
pub use live::{CameraStatus, LiveHandle, LiveResult};
pub use prototypes::{PrototypeImage, PrototypeInfo};
pub use registry::{ActiveRecord, ModelHandle};
pub use segment::{Detection, Instance, Segmentation};
pub use source::{
    from_spec as camera_from_spec, FolderSource, FrameSource, SequenceSource, SourceFrame,
    SynthSource, GST_MISSING,
};
pub use worker::WorkerOptions;

/// A GStreamer camera, or the one line that says how to get them into this build.
#[cfg(feature = "camera-gst")]
fn gst_source(spec: source::GstSpec) -> Result<Box<dyn FrameSource>> {
    Ok(Box::new(gst::GstSource::new(spec)?))
}

#[cfg(not(feature = "camera-gst"))]
fn gst_source(_: source::GstSpec) -> Result<Box<dyn FrameSource>> {
    Err(EngineError::Invalid(GST_MISSING.into()))
}

/// The engine's errors: one clear sentence each.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error("no model yet: train one (needle train) or add the bundled model")]
    NoModel,
    #[error("{0}")]
    NoPrototype(String),
    #[error("a training job is already running (run {0}); cancel it or wait for it to finish")]
    Busy(i64),
    #[error("no training job is running")]
    NoJob,
    #[error("{0}")]
    Invalid(String),
    #[error("{0}")]
    Model(String),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Workspace(#[from] WorkspaceError),
    #[error(transparent)]
    Data(#[from] DataError),
    #[error("{0}")]
    Train(TrainError),
    /// Inference refused the input (no depth for an RGB-D model, a crop outside the frame)
    /// or failed.
    #[error(transparent)]
    Infer(#[from] InferError),
    #[error("{0}")]
    Io(String),
    /// The camera cannot give a frame fresh enough now (lost, or silent): the robot's
    /// live request answers 503 with this.
    #[error("{0}")]
    CameraUnavailable(String),
    /// A test hook stopped the operation where a crash would have.
    #[error("simulated crash: {0}")]
    Injected(&'static str),
}

impl From<ModelFileError> for EngineError {
    fn from(e: ModelFileError) -> Self {
        EngineError::Model(e.to_string())
    }
}

impl From<TrainError> for EngineError {
    /// The store's and the workspace's errors stay what they are (a missing row is the
    /// same "not found" wherever it was met); the rest is training's.
    fn from(e: TrainError) -> Self {
        match e {
            TrainError::Store(e) => EngineError::Store(e),
            TrainError::Workspace(e) => EngineError::Workspace(e),
            e => EngineError::Train(e),
        }
    }
}

impl From<crate::model::ModelError> for EngineError {
    fn from(e: crate::model::ModelError) -> Self {
        EngineError::Model(e.to_string())
    }
}

impl From<candle_core::Error> for EngineError {
    fn from(e: candle_core::Error) -> Self {
        EngineError::Model(format!("tensor error: {e}"))
    }
}

pub type Result<T, E = EngineError> = std::result::Result<T, E>;

/// What the engine tells every subscriber. Serialised with an `event` tag (JSON lines for
/// the log and the web page).
#[derive(Debug, Clone, Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum EngineEvent {
    /// The engine opened: which model serves (None: none) and what recovery found.
    Ready {
        model_id: Option<i64>,
        bundled: bool,
        interrupted_runs: Vec<i64>,
    },
    /// The engine runs without a model; inference answers "no model yet".
    NoModel {
        message: String,
    },
    /// A model file could not be loaded (missing, corrupt, wrong shapes, NaN).
    ModelLoadFailed {
        model_id: Option<i64>,
        file: String,
        error: String,
    },
    /// After a load failure at start, another model serves.
    FellBack {
        from: Option<i64>,
        to: Option<i64>,
        bundled: bool,
        reason: String,
    },
    /// One training progress event of the running job.
    Training {
        run_id: i64,
        progress: TrainEvent,
    },
    JobStarted {
        run_id: i64,
        iterations: u64,
        resumed: bool,
        origin: Origin,
    },
    /// A run was queued for a plant's worker (this engine does not train it).
    JobQueued {
        run_id: i64,
        iterations: u64,
        origin: Origin,
    },
    /// A run elsewhere in the plant changed (a worker claimed, trained, finished it).
    RunChanged {
        run_id: i64,
        status: crate::store::RunStatus,
    },
    JobFinished {
        run_id: i64,
        model_id: i64,
        seconds: f64,
    },
    JobCancelled {
        run_id: i64,
        iteration: u64,
    },
    JobFailed {
        run_id: i64,
        error: String,
    },
    /// The gate's scores (candidate and active model on the same validation split).
    Judged {
        model_id: i64,
        candidate_score: Option<f64>,
        active_score: Option<f64>,
        /// The evaluation summaries (`EvalReport::summary`) side by side.
        candidate_metrics: Option<serde_json::Value>,
        active_metrics: Option<serde_json::Value>,
        validation_frames: usize,
    },
    Promoted {
        model_id: i64,
        previous: Option<i64>,
        reason: String,
        origin: Origin,
    },
    Rejected {
        model_id: i64,
        reason: String,
    },
    /// The gate left a candidate a candidate: too little evidence to replace the serving
    /// model (the operator may promote it by hand).
    Held {
        model_id: i64,
        reason: String,
    },
    RolledBack {
        model_id: i64,
        previous: Option<i64>,
        origin: Origin,
    },
    /// Another process on the same home changed the store's active model; this one now
    /// serves it too.
    Followed {
        model_id: i64,
        previous: Option<i64>,
    },
    /// Another process changed the classes' prototypes; this one read them again.
    PrototypesReloaded {
        classes: usize,
    },
    /// The operator set (None: cleared) a class's confidence threshold; `effective` is the
    /// one used now.
    ThresholdChanged {
        class_id: i64,
        threshold: Option<f32>,
        effective: f32,
        origin: Origin,
    },
    Pruned {
        model_id: i64,
        file: String,
    },
    PrototypeCaptured {
        class_id: i64,
        class_name: String,
        image_id: i64,
        origin: Origin,
    },
    FrameKept {
        image_id: i64,
        model_id: Option<i64>,
        instances: usize,
        draft_written: bool,
    },
    LabelChanged {
        image_id: i64,
        labels_version: i64,
        origin: Origin,
    },
}

/// Test hooks: where to stop as if the process had died.
#[doc(hidden)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum CrashPoint {
    #[default]
    Never,
    /// After the store made a model active, before the in-memory swap.
    AfterStorePromote,
    /// The same point, but the process dies there at once (`abort`: no destructors, no
    /// flush; to the store, the same as SIGKILL). Set in the binary by the hidden
    /// `NEEDLE_TEST_CRASH=after-store-promote`, for the real-process fault test.
    AbortAfterStorePromote,
}

impl CrashPoint {
    /// The test hook named by `NEEDLE_TEST_CRASH` (unset or unknown: none).
    #[doc(hidden)]
    pub fn from_env() -> CrashPoint {
        match std::env::var("NEEDLE_TEST_CRASH").as_deref() {
            Ok("after-store-promote") => CrashPoint::AbortAfterStorePromote,
            _ => CrashPoint::Never,
        }
    }
}

/// Where a station's training runs go.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Trainer {
    /// The engine trains them itself, in its background job (the embedded default).
    #[default]
    Local,
    /// They are queued in the shared store for a plant's worker (`needle worker`).
    Worker,
}

impl std::str::FromStr for Trainer {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        match s {
            "local" => Ok(Trainer::Local),
            "worker" => Ok(Trainer::Worker),
            o => Err(format!("unknown trainer {o:?} (expected local or worker)")),
        }
    }
}

/// How the engine behaves. `EngineOptions::default()` is the embedded default.
#[derive(Debug, Clone)]
pub struct EngineOptions {
    /// A plant's shared store (a `postgres://` URL) instead of the home's own needle.db.
    pub shared_store: Option<String>,
    /// The shared store's session (its leases).
    pub shared: crate::store::SharedOptions,
    /// Who trains this engine's runs; `Worker` needs a shared store.
    pub trainer: Trainer,
    pub device: Device,
    /// The model that serves when the workspace has none that loads.
    pub bundled_model: BundledModel,
    /// Models kept on disk: the active one and the newest retired ones up to this count;
    /// older retired and rejected files are pruned.
    pub keep_models: usize,
    /// A candidate is promoted when its score is at least the active one's minus this.
    pub gate_margin: f64,
    /// The seed of the fixed 4:1 split (`domain::split`): training jobs train on the 4/5,
    /// the gate judges on the 1/5, the same cut `needle train` and `needle eval` make.
    pub validation_seed: u64,
    /// At most this many (haystack, needle) pairs per evaluation.
    pub max_validation_pairs: usize,
    /// The gate promotes a candidate over a serving model only on at least this many
    /// validation queries; below it the candidate stays a candidate, with the reason (an
    /// operator can still promote it by hand). A model replaces nothing without it only
    /// when nothing serves.
    pub min_validation_queries: usize,
    /// Belief above this is part of an instance.
    pub threshold: f32,
    /// The preset a training job uses when none is given and no model is active.
    pub default_preset: String,
    /// The camera's calibration (`--calibration FILE`, or the home's calibration.yaml):
    /// with it, instances carry their pickup point in millimetres in the robot's frame.
    /// A synthetic camera's frames carry their own, which wins.
    pub calibration: Option<Arc<crate::domain::camera::Calibration>>,
    /// The newest camera frame the robot's live request (`/api/segment` with `live`) may
    /// be answered from; an older one is refused (503) with the reason. Also the age at
    /// which a network camera that sends nothing counts as lost (needle's own watchdog).
    pub max_frame_age: std::time::Duration,
    /// How often the engine looks whether another process changed the store (a promote
    /// by a scripted `needle train`, a second server on the home), to follow its active
    /// model and prototypes; `None`: never.
    pub follow_every: Option<std::time::Duration>,
    #[doc(hidden)]
    pub crash_point: CrashPoint,
}

impl Default for EngineOptions {
    fn default() -> Self {
        Self {
            shared_store: None,
            shared: crate::store::SharedOptions::default(),
            trainer: Trainer::Local,
            device: Device::Cpu,
            bundled_model: BundledModel::Embedded,
            keep_models: 3,
            gate_margin: 0.01,
            validation_seed: 1,
            max_validation_pairs: 64,
            min_validation_queries: 20,
            threshold: 0.5,
            default_preset: "match".into(),
            follow_every: Some(std::time::Duration::from_millis(500)),
            calibration: None,
            max_frame_age: std::time::Duration::from_secs(1),
            crash_point: CrashPoint::Never,
        }
    }
}

const EVENT_CAPACITY: usize = 4096;

/// The live engine. Cheap to clone (an `Arc`); `Send + Sync`.
#[derive(Clone)]
pub struct Engine {
    inner: Arc<Inner>,
}

struct Inner {
    ws: Workspace,
    store: Store,
    rt: Handle,
    opts: EngineOptions,
    /// The active model, its swaps and history (`registry`).
    models: registry::Registry,
    /// The classes' needle images (`prototypes`).
    prototypes: prototypes::Prototypes,
    /// The one background training job (`job`).
    jobs: job::Jobs,
    /// Who judges a candidate (`gate`).
    gate: gate::Gate,
    /// The shared camera (`live`).
    camera: live::Camera,
    events: broadcast::Sender<EngineEvent>,
    /// What happened while opening (before anyone could subscribe): load failures,
    /// fallbacks, "no model", recovery.
    startup: Mutex<Vec<EngineEvent>>,
    opening: std::sync::atomic::AtomicBool,
    started: Instant,
}

impl Engine {
    /// Opens the home: the store, recovery of runs whose process died (they become
    /// interrupted and resumable), the prototypes, and the active model (with fallback:
    /// see [`registry`]). Never fails because of a bad model file: it says so and serves
    /// another, or none.
    pub async fn open(home: &Path, opts: EngineOptions) -> Result<Engine> {
        Self::open_with_judge(home, opts, Arc::new(EvalJudge)).await
    }

    /// [`Engine::open`] with another [`Judge`] for the gate.
    pub async fn open_with_judge(
        home: &Path,
        opts: EngineOptions,
        judge: Arc<dyn Judge>,
    ) -> Result<Engine> {
        let ws = Workspace::open_at(home, opts.shared_store.as_deref(), opts.shared.clone())?;
        let store = ws.store().await?;
        if opts.trainer == Trainer::Worker && !store.is_shared() {
            return Err(EngineError::Invalid(
                "training on a plant's worker needs a shared PostgreSQL store (--store postgres://... or NEEDLE_STORE)".into(),
            ));
        }
        // A home's own file is watched (PRAGMA data_version); a shared store announces its
        // changes (LISTEN), see `follow.rs`. The baseline before anything is read: a change
        // made by another process while this one opens is seen by the first poll.
        let mut watch = match opts.follow_every {
            Some(_) if !store.is_shared() => Some(store.watch().await?),
            _ => None,
        };
        if let Some(w) = watch.as_mut() {
            w.changed().await?;
        }
        let interrupted = ws.recover_runs(&store).await?;
        let (events, _) = broadcast::channel(EVENT_CAPACITY);
        let engine = Engine {
            inner: Arc::new(Inner {
                ws,
                store,
                rt: Handle::current(),
                opts,
                models: registry::Registry::new(),
                prototypes: prototypes::Prototypes::new(),
                jobs: job::Jobs::default(),
                gate: gate::Gate { judge },
                camera: live::Camera::default(),
                events,
                startup: Mutex::new(Vec::new()),
                opening: std::sync::atomic::AtomicBool::new(true),
                started: Instant::now(),
            }),
        };
        // Listening before choosing: a promotion elsewhere meanwhile is heard, not missed.
        let feed = engine.inner.store.changes();
        // The model first: prototypes are kept at its input size.
        engine.choose_startup_model().await?;
        engine.load_prototypes().await?;
        let active = engine.active();
        engine.emit(EngineEvent::Ready {
            model_id: active.as_ref().and_then(|m| m.id),
            bundled: active.as_ref().is_some_and(|m| m.id.is_none()),
            interrupted_runs: interrupted.iter().map(|r| r.id).collect(),
        });
        engine
            .inner
            .opening
            .store(false, std::sync::atomic::Ordering::SeqCst);
        if let (Some(w), Some(every)) = (watch, engine.inner.opts.follow_every) {
            engine.spawn_follower(w, every);
        }
        if let Some(feed) = feed {
            engine.follow(feed);
        }
        engine.monitor_store();
        Ok(engine)
    }

    /// Polls the store's watch; on a change, [`Engine::follow_store`]. The task holds the
    /// engine weakly: it ends (and closes its connection) once the engine is dropped.
    fn spawn_follower(&self, mut watch: crate::store::StoreWatch, every: std::time::Duration) {
        let weak = Arc::downgrade(&self.inner);
        self.inner.rt.spawn(async move {
            let mut tick = tokio::time::interval(every);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            loop {
                tick.tick().await;
                let Some(inner) = weak.upgrade() else { break };
                let engine = Engine { inner };
                match watch.changed().await {
                    Ok(true) => {
                        if let Err(e) = engine.follow_store().await {
                            tracing::warn!("following the store's active model failed: {e}");
                        }
                    }
                    Ok(false) => {}
                    Err(e) => tracing::debug!("watching the store failed: {e}"),
                }
            }
        });
    }

    pub fn workspace(&self) -> &Workspace {
        &self.inner.ws
    }

    pub fn store(&self) -> &Store {
        &self.inner.store
    }

    pub fn options(&self) -> &EngineOptions {
        &self.inner.opts
    }

    pub fn device(&self) -> &Device {
        &self.inner.opts.device
    }

    /// A new subscriber to the engine's events (from now on).
    pub fn subscribe(&self) -> broadcast::Receiver<EngineEvent> {
        self.inner.events.subscribe()
    }

    /// What happened while the engine opened, before anyone could subscribe (model load
    /// failures, the fallback, "no model", runs found interrupted), ending with `Ready`:
    /// front ends show these first.
    pub fn startup_events(&self) -> Vec<EngineEvent> {
        self.inner
            .startup
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    fn emit(&self, e: EngineEvent) {
        tracing::debug!(?e, "engine event");
        if self.inner.opening.load(std::sync::atomic::Ordering::SeqCst) {
            self.inner
                .startup
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .push(e.clone());
        }
        let _ = self.inner.events.send(e);
    }

    /// Appends an engine-level audit event; a failure to log is reported, not fatal.
    async fn audit(&self, kind: &str, origin: Origin, subject: &str, detail: serde_json::Value) {
        if let Err(e) = self
            .inner
            .store
            .append_event(kind, origin, subject, detail)
            .await
        {
            tracing::warn!("could not write the audit event {kind}: {e}");
        }
    }

    /// Runs blocking work off the executor.
    async fn blocking<T: Send + 'static>(
        &self,
        f: impl FnOnce(Engine) -> Result<T> + Send + 'static,
    ) -> Result<T> {
        let this = self.clone();
        tokio::task::spawn_blocking(move || f(this))
            .await
            .map_err(|e| EngineError::Io(format!("a worker thread failed: {e}")))?
    }

    /// Saves a frame's labels (the editors' whole-frame save) and tells every subscriber.
    pub async fn save_frame_labels(
        &self,
        image_id: i64,
        expected_version: i64,
        circles: &[crate::store::NewCircle],
        state: crate::store::LabelState,
        origin: Origin,
    ) -> Result<crate::store::FrameLabels> {
        let f = self
            .inner
            .store
            .save_frame_labels(image_id, expected_version, circles, state, origin)
            .await?;
        self.emit(EngineEvent::LabelChanged {
            image_id,
            labels_version: f.labels_version,
            origin,
        });
        Ok(f)
    }

    /// Seconds since the engine opened.
    pub fn uptime_s(&self) -> f64 {
        self.inner.started.elapsed().as_secs_f64()
    }
}

fn unix_ms(t: SystemTime) -> i64 {
    t.duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

/// A frame as PNG bytes (and its depth as a 16-bit PNG when it has one).
pub(crate) fn encode_frame(frame: &Frame) -> Result<(Vec<u8>, Option<Vec<u8>>)> {
    use image::codecs::png::PngEncoder;
    use image::{ExtendedColorType, ImageEncoder};
    let (w, h) = (frame.width(), frame.height());
    let mut rgb = Vec::new();
    PngEncoder::new(&mut rgb)
        .write_image(frame.rgb.as_raw(), w, h, ExtendedColorType::Rgb8)
        .map_err(|e| EngineError::Io(format!("cannot encode the frame as PNG: {e}")))?;
    let depth = match &frame.depth {
        Some(d) if d.len() == (w * h) as usize => {
            let img = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, d.clone())
                .ok_or_else(|| EngineError::Io("the depth buffer has the wrong length".into()))?;
            let mut out = std::io::Cursor::new(Vec::new());
            image::DynamicImage::ImageLuma16(img)
                .write_to(&mut out, image::ImageFormat::Png)
                .map_err(|e| EngineError::Io(format!("cannot encode the depth as PNG: {e}")))?;
            Some(out.into_inner())
        }
        _ => None,
    };
    Ok((rgb, depth))
}
