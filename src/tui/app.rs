//! The terminal app's state and the one place where it changes, [`App::update`].
//!
//! Keys become [`Action`]s (`keys`), answers of the engine come back as [`Msg`]s inside
//! an action, and `update` returns the [`Effect`]s (engine calls) that the runner carries
//! out off the UI thread. Nothing here touches a terminal, the engine or the clock: the
//! tests drive every flow through `update` alone.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Instant;

use image::RgbImage;

use super::picture;
use crate::data::Frame;
use crate::engine::live::{CameraStatus, LiveStats};
use crate::engine::{CropBox, EngineEvent, LiveResult, PrototypeInfo, Segmentation};
use crate::store::{ClassRow, FrameLabels, ImageRow, LabelState, ModelRow, ModelState, NewCircle};
use crate::train::TrainEvent;

/// The screens, in the order of their number keys.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Screen {
    Live,
    Capture,
    Labels,
    Training,
    Models,
}

impl Screen {
    pub const ALL: [Screen; 5] = [
        Screen::Live,
        Screen::Capture,
        Screen::Labels,
        Screen::Training,
        Screen::Models,
    ];

    pub fn title(self) -> &'static str {
        match self {
            Screen::Live => "Live",
            Screen::Capture => "Capture",
            Screen::Labels => "Labels",
            Screen::Training => "Training",
            Screen::Models => "Models",
        }
    }

    /// The number key that shows it.
    pub fn key(self) -> char {
        match self {
            Screen::Live => '1',
            Screen::Capture => '2',
            Screen::Labels => '3',
            Screen::Training => '4',
            Screen::Models => '5',
        }
    }
}

/// What the operator asked for (from a key or a click), or what came back from the engine.
#[derive(Debug, Clone)]
pub enum Action {
    /// `q`: quit, asking first when edits are unsaved or training runs.
    Quit,
    /// Ctrl-C: quit now.
    ForceQuit,
    Show(Screen),
    ToggleHelp,
    /// Esc: leave the current mode (naming, capture, a message).
    Cancel,
    /// The answer to a confirmation.
    Yes,
    No,
    Resize(u16, u16),
    // Live
    KeepFrame,
    /// Tint the next (+1) or previous (-1) prototype's segmentation.
    CyclePrototype(i32),
    /// Freeze the current frame for a prototype capture.
    StartCapture,
    // Capture
    /// Move the box by steps (Shift: big steps).
    MoveBox {
        dx: i32,
        dy: i32,
        big: bool,
    },
    /// Grow or shrink the box by steps.
    SizeBox {
        dw: i32,
        dh: i32,
        big: bool,
    },
    ToggleBoxMode,
    /// Enter: name the box, then confirm the name.
    Submit,
    TypeChar(char),
    Backspace,
    // Labels
    NextFrame,
    PrevFrame,
    CycleCircle(i32),
    MoveCircle {
        dx: i32,
        dy: i32,
        big: bool,
    },
    /// Grow (+1) or shrink (-1) the selected circle.
    SizeCircle(i32),
    AddCircle,
    DeleteCircle,
    CycleClass,
    ConfirmLabels,
    Undo,
    Reload,
    /// A mouse click at a terminal cell (column, row).
    Click(u16, u16),
    // Training
    StartTraining,
    CancelTraining,
    /// Change the iterations of the next run by steps of 500.
    AdjustIterations(i64),
    // Models
    SelectModel(i32),
    Promote,
    Rollback,
    /// An answer from the engine or the runner.
    Msg(Msg),
}

/// What comes back from the engine (events, query results, failures).
#[derive(Debug, Clone)]
pub enum Msg {
    Live {
        result: Arc<LiveResult>,
        stats: LiveStats,
        at: Instant,
    },
    /// The shared camera's description (None: no camera runs).
    Camera(Option<String>),
    /// The shared camera's health (rate, dropped frames, the newest frame's age, a loss).
    CameraStatus(Box<CameraStatus>),
    Engine(EngineEvent),
    Prototypes(Vec<PrototypeInfo>),
    Classes(Vec<ClassRow>),
    Models {
        rows: Vec<ModelRow>,
        active: Option<i64>,
        bundled: bool,
    },
    Queue(Vec<ImageRow>),
    FrameLoaded {
        row: ImageRow,
        frame: Arc<Frame>,
        labels: FrameLabels,
    },
    Saved(FrameLabels),
    /// The save named a stale version: the frame as it is now.
    Conflict(FrameLabels),
    Captured(PrototypeInfo),
    Kept {
        image_id: i64,
        instances: usize,
    },
    /// The run that is training now (at start), if any.
    TrainingRun(Option<i64>),
    /// An engine call failed: what was tried, and the engine's sentence.
    Failed {
        what: String,
        error: String,
    },
    /// A plain message for the status line.
    Info(String),
}

/// An engine call the runner makes for `update`, off the UI thread.
#[derive(Debug, Clone)]
pub enum Effect {
    Capture {
        name: String,
        frame: Arc<Frame>,
        crop: CropBox,
    },
    KeepFrame {
        frame: Arc<Frame>,
        segmentation: Box<Segmentation>,
    },
    LoadPrototypes,
    LoadClasses,
    LoadModels,
    LoadQueue,
    LoadFrame(i64),
    SaveLabels {
        image_id: i64,
        expected_version: i64,
        circles: Vec<NewCircle>,
        state: LabelState,
    },
    StartTraining {
        iterations: u64,
    },
    CancelTraining,
    Promote(i64),
    Rollback(i64),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    Info,
    Warn,
    Error,
}

/// A question the operator answers with y or n.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Confirm {
    Promote(i64),
    Rollback(i64),
    CancelTraining,
    Quit,
}

impl Confirm {
    pub fn question(&self) -> String {
        match self {
            Confirm::Promote(id) => format!("Make model {id} the active model?"),
            Confirm::Rollback(id) => format!("Roll back to model {id}?"),
            Confirm::CancelTraining => {
                "Cancel the training run? (it stops at a checkpoint and can be resumed)".into()
            }
            Confirm::Quit => "Quit? Unsaved label edits are lost; a running training job is interrupted (resumable).".into(),
        }
    }
}

/// The live view: the newest result and its picture.
#[derive(Debug, Default)]
pub struct Live {
    pub result: Option<Arc<LiveResult>>,
    /// The frame with the selected prototype's belief tinted on it (frame pixels).
    pub picture: Option<Arc<RgbImage>>,
    pub stats: LiveStats,
    arrivals: VecDeque<Instant>,
    pub fps: f64,
    pub camera: Option<String>,
    /// The camera's own health, polled by the loop.
    pub status: Option<CameraStatus>,
}

impl Live {
    pub fn segmentation(&self) -> Option<&Segmentation> {
        self.result.as_ref().and_then(|r| r.result.as_ref().ok())
    }

    pub fn error(&self) -> Option<&str> {
        self.result
            .as_ref()
            .and_then(|r| r.result.as_ref().err())
            .map(String::as_str)
    }
}

/// Whether the arrow keys move the capture box or size it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BoxMode {
    Move,
    Size,
}

/// A prototype capture in progress: the frozen frame and the box around the part.
#[derive(Debug, Clone)]
pub struct Capture {
    pub frame: Arc<Frame>,
    pub crop: CropBox,
    pub mode: BoxMode,
    /// The class name being typed (Some once the box is accepted).
    pub naming: Option<String>,
    pub busy: bool,
}

pub const MAX_CLASS_NAME: usize = 64;

/// One frame of the label queue.
#[derive(Debug, Clone)]
pub struct QueueItem {
    pub image_id: i64,
    pub state: LabelState,
    pub confidence: Option<f64>,
}

/// The frame being fixed: the editor's working copy of its circles.
#[derive(Debug, Clone)]
pub struct Editing {
    pub image_id: i64,
    pub frame: Arc<Frame>,
    /// The labels_version the edits are based on (what a save names).
    pub base_version: i64,
    pub state: LabelState,
    pub circles: Vec<NewCircle>,
    pub selected: Option<usize>,
    pub undo: Vec<(Vec<NewCircle>, Option<usize>)>,
    pub dirty: bool,
    pub saving: bool,
    /// A save ran into a newer version: the frame as it is now.
    pub conflict: Option<FrameLabels>,
    /// Someone else saved this frame meanwhile (its new labels_version).
    pub changed_elsewhere: Option<i64>,
    pub confidence: Option<f64>,
    pub draft_model_id: Option<i64>,
}

#[derive(Debug, Default)]
pub struct Labels {
    pub queue: Vec<QueueItem>,
    pub pos: usize,
    pub loaded: bool,
    pub current: Option<Editing>,
    /// The image id wanted next (loading).
    pub loading: Option<i64>,
    /// A second "next frame" discards unsaved edits.
    discard_armed: bool,
}

/// How a finished run ended at the gate.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Outcome {
    pub model_id: Option<i64>,
    /// None: not decided yet.
    pub promoted: Option<bool>,
    pub reason: String,
    pub candidate_score: Option<f64>,
    pub active_score: Option<f64>,
    /// The evaluation summaries the gate compared (accuracy, baseline, switch test, ...).
    pub candidate_metrics: Option<serde_json::Value>,
    pub active_metrics: Option<serde_json::Value>,
    pub previous: Option<i64>,
}

/// The most loss points kept per task for the sparklines.
pub const LOSS_HISTORY: usize = 600;

#[derive(Debug)]
pub struct Training {
    pub run_id: Option<i64>,
    pub running: bool,
    pub starting: bool,
    pub iteration: u64,
    pub total: u64,
    pub eta_seconds: f32,
    pub per_second: f32,
    pub losses: [VecDeque<f32>; 4],
    pub last_losses: [Option<f32>; 4],
    /// What the run's method calls its four loss slots (its `started` event).
    pub loss_names: [String; 4],
    /// The iterations of the next run.
    pub iterations: u64,
    pub outcome: Option<Outcome>,
    pub last: String,
}

impl Default for Training {
    fn default() -> Self {
        Self {
            run_id: None,
            running: false,
            starting: false,
            iteration: 0,
            total: 0,
            eta_seconds: 0.0,
            per_second: 0.0,
            losses: Default::default(),
            last_losses: [None; 4],
            loss_names: Default::default(),
            iterations: 4000,
            outcome: None,
            last: String::new(),
        }
    }
}

#[derive(Debug, Default)]
pub struct Models {
    pub rows: Vec<ModelRow>,
    pub selected: usize,
    pub active: Option<i64>,
    pub bundled: bool,
    pub loaded: bool,
}

/// The whole state of the terminal app.
#[derive(Debug)]
pub struct App {
    pub screen: Screen,
    pub help: bool,
    pub confirm: Option<Confirm>,
    pub quit: bool,
    pub size: (u16, u16),
    pub web_url: Option<String>,
    pub status: Option<(Level, String)>,
    pub live: Live,
    /// The prototype whose segmentation the live view tints (None: the first).
    pub selected_class: Option<i64>,
    pub prototypes: Vec<PrototypeInfo>,
    pub classes: Vec<ClassRow>,
    pub capture: Option<Capture>,
    pub labels: Labels,
    pub training: Training,
    pub models: Models,
    /// Whether the graphics protocol in use draws the live frame (status line).
    pub graphics: &'static str,
}

impl App {
    pub fn new(web_url: Option<String>, size: (u16, u16)) -> Self {
        Self {
            screen: Screen::Live,
            help: false,
            confirm: None,
            quit: false,
            size,
            web_url,
            status: None,
            live: Live::default(),
            selected_class: None,
            prototypes: Vec::new(),
            classes: Vec::new(),
            capture: None,
            labels: Labels::default(),
            training: Training::default(),
            models: Models::default(),
            graphics: "half blocks",
        }
    }

    /// The effects to run once at start.
    pub fn startup(&self) -> Vec<Effect> {
        vec![
            Effect::LoadPrototypes,
            Effect::LoadClasses,
            Effect::LoadModels,
            Effect::LoadQueue,
        ]
    }

    fn info(&mut self, s: impl Into<String>) {
        self.status = Some((Level::Info, s.into()));
    }

    fn warn(&mut self, s: impl Into<String>) {
        self.status = Some((Level::Warn, s.into()));
    }

    fn error(&mut self, s: impl Into<String>) {
        self.status = Some((Level::Error, s.into()));
    }

    /// The class's name, or its id.
    pub fn class_name(&self, id: i64) -> String {
        self.classes
            .iter()
            .find(|c| c.id == id)
            .map(|c| c.name.clone())
            .or_else(|| {
                self.prototypes
                    .iter()
                    .find(|p| p.class_id == id)
                    .map(|p| p.class_name.clone())
            })
            .unwrap_or_else(|| format!("class {id}"))
    }

    /// The detection the live view shows: the selected prototype's, else the first.
    pub fn shown_detection(&self) -> Option<&crate::engine::Detection> {
        let seg = self.live.segmentation()?;
        self.selected_class
            .and_then(|id| seg.detections.iter().find(|d| d.class_id == id))
            .or_else(|| seg.detections.first())
    }

    /// Whether leaving would lose something.
    fn has_unsaved(&self) -> bool {
        self.labels.current.as_ref().is_some_and(|e| e.dirty)
    }

    /// The one place the state changes. Returns the engine calls to make.
    pub fn update(&mut self, action: Action) -> Vec<Effect> {
        let mut fx = Vec::new();
        // A confirmation takes every key until answered.
        if let Some(c) = self.confirm {
            match action {
                Action::Yes => {
                    self.confirm = None;
                    self.confirmed(c, &mut fx);
                }
                Action::No | Action::Cancel => {
                    self.confirm = None;
                    self.info("cancelled");
                }
                Action::ForceQuit => self.quit = true,
                Action::Msg(m) => self.message(m, &mut fx),
                Action::Resize(w, h) => self.size = (w, h),
                _ => {}
            }
            return fx;
        }
        match action {
            Action::Quit => {
                if self.has_unsaved() || self.training.running {
                    self.confirm = Some(Confirm::Quit);
                } else {
                    self.quit = true;
                }
            }
            Action::ForceQuit => self.quit = true,
            Action::Show(s) => self.show(s, &mut fx),
            Action::ToggleHelp => self.help = !self.help,
            Action::Cancel => {
                if self.help {
                    self.help = false;
                } else if self.screen == Screen::Capture {
                    self.cancel_capture();
                } else {
                    self.status = None;
                }
            }
            Action::Yes | Action::No => {}
            Action::Resize(w, h) => self.size = (w, h),
            Action::KeepFrame => self.keep(&mut fx),
            Action::CyclePrototype(d) => self.cycle_prototype(d),
            Action::StartCapture => self.start_capture(),
            Action::MoveBox { dx, dy, big } => self.move_box(dx, dy, big),
            Action::SizeBox { dw, dh, big } => self.size_box(dw, dh, big),
            Action::ToggleBoxMode => {
                if let Some(c) = &mut self.capture {
                    c.mode = match c.mode {
                        BoxMode::Move => BoxMode::Size,
                        BoxMode::Size => BoxMode::Move,
                    };
                }
            }
            Action::Submit => self.submit_capture(&mut fx),
            Action::TypeChar(ch) => {
                if let Some(name) = self.capture.as_mut().and_then(|c| c.naming.as_mut()) {
                    if !ch.is_control() && name.chars().count() < MAX_CLASS_NAME {
                        name.push(ch);
                    }
                }
            }
            Action::Backspace => {
                if let Some(name) = self.capture.as_mut().and_then(|c| c.naming.as_mut()) {
                    name.pop();
                }
            }
            Action::NextFrame => self.step_frame(1, &mut fx),
            Action::PrevFrame => self.step_frame(-1, &mut fx),
            Action::CycleCircle(d) => {
                if let Some(e) = &mut self.labels.current {
                    let n = e.circles.len();
                    if n > 0 {
                        let cur = e.selected.map_or(if d > 0 { n - 1 } else { 0 }, |s| s);
                        e.selected = Some((cur as i64 + d as i64).rem_euclid(n as i64) as usize);
                    }
                }
            }
            Action::MoveCircle { dx, dy, big } => self.move_circle(dx, dy, big),
            Action::SizeCircle(d) => self.size_circle(d),
            Action::AddCircle => self.add_circle(),
            Action::DeleteCircle => self.delete_circle(),
            Action::CycleClass => self.cycle_class(),
            Action::ConfirmLabels => self.save_labels(&mut fx),
            Action::Undo => {
                if let Some(e) = &mut self.labels.current {
                    if let Some((circles, sel)) = e.undo.pop() {
                        e.circles = circles;
                        e.selected = sel;
                        e.dirty = true;
                        self.status = Some((Level::Info, "undone".into()));
                    } else {
                        self.status = Some((Level::Info, "nothing to undo".into()));
                    }
                }
            }
            Action::Reload => match self.screen {
                Screen::Labels => {
                    if let Some(e) = &self.labels.current {
                        self.labels.loading = Some(e.image_id);
                        fx.push(Effect::LoadFrame(e.image_id));
                    }
                    fx.push(Effect::LoadQueue);
                }
                Screen::Models => fx.push(Effect::LoadModels),
                _ => {}
            },
            Action::Click(col, row) => self.click(col, row),
            Action::StartTraining => {
                if self.training.running || self.training.starting {
                    self.warn(format!(
                        "run {} is already training: cancel it first (x)",
                        self.training.run_id.unwrap_or_default()
                    ));
                } else {
                    self.training.starting = true;
                    self.info(format!(
                        "starting a training run of {} iterations",
                        self.training.iterations
                    ));
                    fx.push(Effect::StartTraining {
                        iterations: self.training.iterations,
                    });
                }
            }
            Action::CancelTraining => {
                if self.training.running {
                    self.confirm = Some(Confirm::CancelTraining);
                } else {
                    self.info("no training run to cancel");
                }
            }
            Action::AdjustIterations(d) => {
                let v = self.training.iterations as i64 + d * 500;
                self.training.iterations = v.clamp(500, 100_000) as u64;
            }
            Action::SelectModel(d) => {
                let n = self.models.rows.len();
                if n > 0 {
                    let s = self.models.selected as i64 + d as i64;
                    self.models.selected = s.clamp(0, n as i64 - 1) as usize;
                }
            }
            Action::Promote => self.ask_model(true),
            Action::Rollback => self.ask_model(false),
            Action::Msg(m) => self.message(m, &mut fx),
        }
        fx
    }

    fn confirmed(&mut self, c: Confirm, fx: &mut Vec<Effect>) {
        match c {
            Confirm::Promote(id) => {
                self.info(format!("promoting model {id}…"));
                fx.push(Effect::Promote(id));
            }
            Confirm::Rollback(id) => {
                self.info(format!("rolling back to model {id}…"));
                fx.push(Effect::Rollback(id));
            }
            Confirm::CancelTraining => {
                self.info("cancelling: the run stops at its next checkpoint");
                fx.push(Effect::CancelTraining);
            }
            Confirm::Quit => self.quit = true,
        }
    }

    fn show(&mut self, s: Screen, fx: &mut Vec<Effect>) {
        self.help = false;
        if s == Screen::Capture && self.capture.is_none() {
            self.start_capture();
            if self.capture.is_none() {
                return;
            }
        }
        self.screen = s;
        match s {
            Screen::Labels if self.labels.current.is_none() && self.labels.loading.is_none() => {
                fx.push(Effect::LoadQueue)
            }
            Screen::Models => fx.push(Effect::LoadModels),
            _ => {}
        }
    }

    fn keep(&mut self, fx: &mut Vec<Effect>) {
        let Some(r) = self.live.result.clone() else {
            self.warn("no frame yet to keep");
            return;
        };
        match &r.result {
            Ok(seg) => {
                self.info(format!("keeping frame {}…", r.frame_id));
                fx.push(Effect::KeepFrame {
                    frame: r.frame.clone(),
                    segmentation: Box::new(seg.clone()),
                });
            }
            Err(e) => self.warn(format!("this frame has no segmentation to keep: {e}")),
        }
    }

    fn cycle_prototype(&mut self, d: i32) {
        let ids: Vec<i64> = self.prototypes.iter().map(|p| p.class_id).collect();
        if ids.is_empty() {
            self.warn("no prototype yet: capture one (c)");
            return;
        }
        let cur = self
            .selected_class
            .and_then(|id| ids.iter().position(|&i| i == id))
            .unwrap_or(0);
        let next = (cur as i64 + d as i64).rem_euclid(ids.len() as i64) as usize;
        self.selected_class = Some(ids[next]);
        self.refresh_picture();
        let name = self.class_name(ids[next]);
        self.info(format!("showing {name}"));
    }

    /// Recomputes the live picture from the result and the selected prototype.
    fn refresh_picture(&mut self) {
        let Some(r) = &self.live.result else {
            self.live.picture = None;
            return;
        };
        let pic = match self.shown_detection() {
            Some(d) => crate::data::draw::tint(
                &r.frame.rgb,
                &d.belief,
                d.belief_size,
                crate::data::draw::store_class_color(d.class_id),
            ),
            None => r.frame.rgb.clone(),
        };
        self.live.picture = Some(Arc::new(pic));
    }

    fn start_capture(&mut self) {
        let Some(r) = &self.live.result else {
            self.warn("no camera frame yet to capture from");
            return;
        };
        let frame = r.frame.clone();
        let (w, h) = (frame.width().max(1), frame.height().max(1));
        let (bw, bh) = ((w / 3).max(1), (h / 3).max(1));
        self.capture = Some(Capture {
            crop: CropBox {
                x: (w - bw) / 2,
                y: (h - bh) / 2,
                width: bw,
                height: bh,
            },
            frame,
            mode: BoxMode::Move,
            naming: None,
            busy: false,
        });
        self.screen = Screen::Capture;
        self.info("frame frozen: put the box around the new part, then Enter");
    }

    fn cancel_capture(&mut self) {
        let Some(c) = &mut self.capture else {
            self.screen = Screen::Live;
            return;
        };
        if c.busy {
            return;
        }
        if c.naming.is_some() {
            c.naming = None;
        } else {
            self.capture = None;
            self.screen = Screen::Live;
            self.info("capture cancelled");
        }
    }

    fn box_step(frame: &Frame, big: bool) -> (i64, i64) {
        let sx = (frame.width() as i64 / 80).max(1);
        let sy = (frame.height() as i64 / 60).max(1);
        if big {
            (sx * 5, sy * 5)
        } else {
            (sx, sy)
        }
    }

    fn move_box(&mut self, dx: i32, dy: i32, big: bool) {
        let Some(c) = &mut self.capture else { return };
        if c.naming.is_some() || c.busy {
            return;
        }
        let (sx, sy) = Self::box_step(&c.frame, big);
        let (w, h) = (c.frame.width() as i64, c.frame.height() as i64);
        let b = &mut c.crop;
        b.x = (b.x as i64 + dx as i64 * sx).clamp(0, w - b.width as i64) as u32;
        b.y = (b.y as i64 + dy as i64 * sy).clamp(0, h - b.height as i64) as u32;
    }

    fn size_box(&mut self, dw: i32, dh: i32, big: bool) {
        let Some(c) = &mut self.capture else { return };
        if c.naming.is_some() || c.busy {
            return;
        }
        let (sx, sy) = Self::box_step(&c.frame, big);
        let (w, h) = (c.frame.width() as i64, c.frame.height() as i64);
        let b = &mut c.crop;
        // At least 4 pixels (or what is left of a tiny frame), never past the frame's edge.
        let (max_w, max_h) = (w - b.x as i64, h - b.y as i64);
        let nw = (b.width as i64 + dw as i64 * sx).clamp(4.min(max_w), max_w);
        let nh = (b.height as i64 + dh as i64 * sy).clamp(4.min(max_h), max_h);
        b.width = nw.max(1) as u32;
        b.height = nh.max(1) as u32;
    }

    fn submit_capture(&mut self, fx: &mut Vec<Effect>) {
        if self.screen != Screen::Capture {
            return;
        }
        let Some(c) = &mut self.capture else { return };
        if c.busy {
            return;
        }
        match &c.naming {
            None => {
                c.naming = Some(String::new());
                self.info("type the part's class name, then Enter");
            }
            Some(name) => {
                let name = name.trim().to_string();
                if name.is_empty() {
                    self.warn("the class name must not be empty");
                    return;
                }
                c.busy = true;
                fx.push(Effect::Capture {
                    name: name.clone(),
                    frame: c.frame.clone(),
                    crop: c.crop,
                });
                self.info(format!("capturing the prototype of {name}…"));
            }
        }
    }

    fn current_item(&self) -> Option<&QueueItem> {
        self.labels.queue.get(self.labels.pos)
    }

    fn step_frame(&mut self, d: i64, fx: &mut Vec<Effect>) {
        if self.labels.queue.is_empty() {
            self.info("no kept frames yet: keep some on the live screen (k)");
            fx.push(Effect::LoadQueue);
            return;
        }
        if self.has_unsaved() && !self.labels.discard_armed {
            self.labels.discard_armed = true;
            self.warn("unsaved edits: Enter confirms them; press again to discard them");
            return;
        }
        self.labels.discard_armed = false;
        let n = self.labels.queue.len() as i64;
        let next = self.labels.pos as i64 + d;
        if !(0..n).contains(&next) {
            self.info(if d > 0 {
                "that was the last frame of the queue"
            } else {
                "this is the first frame of the queue"
            });
            if d > 0 {
                fx.push(Effect::LoadQueue);
            }
            return;
        }
        self.labels.pos = next as usize;
        self.load_current(fx);
    }

    fn load_current(&mut self, fx: &mut Vec<Effect>) {
        if let Some(id) = self.current_item().map(|i| i.image_id) {
            self.labels.loading = Some(id);
            fx.push(Effect::LoadFrame(id));
        }
    }

    fn editing(&mut self) -> Option<&mut Editing> {
        let e = self.labels.current.as_mut()?;
        if e.saving {
            return None;
        }
        Some(e)
    }

    /// Saves the working copy for undo, before a change.
    fn checkpoint(e: &mut Editing) {
        e.undo.push((e.circles.clone(), e.selected));
        if e.undo.len() > 200 {
            e.undo.remove(0);
        }
        e.dirty = true;
    }

    fn move_circle(&mut self, dx: i32, dy: i32, big: bool) {
        let Some(e) = self.editing() else { return };
        let Some(i) = e.selected else { return };
        let (w, h) = (e.frame.width() as f64, e.frame.height() as f64);
        let step = (w / 100.0).max(1.0).round() * if big { 5.0 } else { 1.0 };
        Self::checkpoint(e);
        let c = &mut e.circles[i];
        c.x = (c.x + dx as f64 * step).clamp(0.0, w);
        c.y = (c.y + dy as f64 * step).clamp(0.0, h);
    }

    fn size_circle(&mut self, d: i32) {
        let Some(e) = self.editing() else { return };
        let Some(i) = e.selected else { return };
        let max = e.frame.width().max(e.frame.height()) as f64;
        let step = (e.frame.width() as f64 / 128.0).max(1.0);
        Self::checkpoint(e);
        let c = &mut e.circles[i];
        c.radius = (c.radius + d as f64 * step).clamp(1.0, max);
    }

    fn default_class(&self) -> Option<i64> {
        let e = self.labels.current.as_ref()?;
        e.selected
            .and_then(|i| e.circles.get(i))
            .map(|c| c.class_id)
            .or(self.selected_class)
            .or_else(|| self.prototypes.first().map(|p| p.class_id))
            .or_else(|| self.classes.first().map(|c| c.id))
    }

    fn add_circle(&mut self) {
        let Some(class_id) = self.default_class() else {
            self.warn("no class yet: capture a prototype first");
            return;
        };
        let Some(e) = self.editing() else { return };
        let (w, h) = (e.frame.width() as f64, e.frame.height() as f64);
        let (x, y) = match e.selected.and_then(|i| e.circles.get(i)) {
            Some(c) => ((c.x + c.radius * 2.0).min(w), c.y),
            None => (w / 2.0, h / 2.0),
        };
        Self::checkpoint(e);
        e.circles.push(NewCircle {
            class_id,
            x,
            y,
            radius: crate::domain::Circle::default_radius(e.frame.width()).max(1.0) as f64,
        });
        e.selected = Some(e.circles.len() - 1);
    }

    fn delete_circle(&mut self) {
        let Some(e) = self.editing() else { return };
        let Some(i) = e.selected else { return };
        Self::checkpoint(e);
        e.circles.remove(i);
        e.selected = if e.circles.is_empty() {
            None
        } else {
            Some(i.min(e.circles.len() - 1))
        };
    }

    fn cycle_class(&mut self) {
        let ids: Vec<i64> = self.classes.iter().map(|c| c.id).collect();
        if ids.is_empty() {
            self.warn("no classes yet");
            return;
        }
        let Some(e) = self.editing() else { return };
        let Some(i) = e.selected else { return };
        let cur = ids.iter().position(|&id| id == e.circles[i].class_id);
        let next = ids[cur.map_or(0, |p| (p + 1) % ids.len())];
        Self::checkpoint(e);
        e.circles[i].class_id = next;
        let name = self.class_name(next);
        self.info(format!("class: {name}"));
    }

    fn save_labels(&mut self, fx: &mut Vec<Effect>) {
        let Some(e) = self.labels.current.as_mut() else {
            self.info("no frame to confirm");
            return;
        };
        if e.saving {
            return;
        }
        if e.conflict.is_some() {
            self.warn("this frame was changed elsewhere: r loads the current labels (u then brings yours back)");
            return;
        }
        e.saving = true;
        fx.push(Effect::SaveLabels {
            image_id: e.image_id,
            expected_version: e.base_version,
            circles: e.circles.clone(),
            state: LabelState::Confirmed,
        });
        let id = e.image_id;
        self.info(format!("saving frame {id}…"));
    }

    /// Maps a click to the nearest circle of the frame on the labels screen.
    fn click(&mut self, col: u16, row: u16) {
        if self.screen != Screen::Labels {
            return;
        }
        let area = super::layout::labels_image_area(ratatui::layout::Rect::new(
            0,
            0,
            self.size.0,
            self.size.1,
        ));
        let Some(e) = self.editing() else { return };
        let (fw, fh) = (e.frame.width(), e.frame.height());
        let (pw, ph) = picture::fit(area.width, area.height, fw, fh);
        let at = picture::placement(area, pw, ph);
        if pw == 0 || !at.contains(ratatui::layout::Position::new(col, row)) {
            return;
        }
        // The cell's centre, in frame pixels (a cell is one pixel wide and two tall).
        let px = (col - at.x) as f64 + 0.5;
        let py = ((row - at.y) as f64 * 2.0) + 1.0;
        let (fx_, fy_) = (px * fw as f64 / pw as f64, py * fh as f64 / ph as f64);
        let best = e
            .circles
            .iter()
            .enumerate()
            .map(|(i, c)| (i, (c.x - fx_).hypot(c.y - fy_) - c.radius))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((i, _)) = best {
            e.selected = Some(i);
        }
    }

    fn ask_model(&mut self, promote: bool) {
        let Some(m) = self.models.rows.get(self.models.selected) else {
            self.info("no model selected");
            return;
        };
        if Some(m.id) == self.models.active {
            self.info(format!("model {} is already active", m.id));
            return;
        }
        if promote {
            match m.state {
                ModelState::Candidate | ModelState::Retired => {
                    self.confirm = Some(Confirm::Promote(m.id))
                }
                s => self.warn(format!(
                    "model {} is {s}: only a candidate or retired model can be promoted",
                    m.id
                )),
            }
        } else if m.state == ModelState::Retired {
            self.confirm = Some(Confirm::Rollback(m.id));
        } else {
            self.warn(format!(
                "model {} is {}: only a retired (previously active) model can be rolled back to",
                m.id, m.state
            ));
        }
    }

    fn message(&mut self, m: Msg, fx: &mut Vec<Effect>) {
        match m {
            Msg::Live { result, stats, at } => {
                let a = &mut self.live.arrivals;
                a.push_back(at);
                while a.len() > 2 && at.duration_since(a[0]).as_secs_f64() > 3.0 {
                    a.pop_front();
                }
                self.live.fps = if a.len() >= 2 {
                    let span = at.duration_since(a[0]).as_secs_f64();
                    if span > 0.0 {
                        (a.len() - 1) as f64 / span
                    } else {
                        0.0
                    }
                } else {
                    0.0
                };
                self.live.stats = stats;
                self.live.result = Some(result);
                self.refresh_picture();
            }
            Msg::Camera(c) => self.live.camera = c,
            Msg::CameraStatus(st) => self.live.status = Some(*st),
            Msg::Engine(e) => self.engine_event(e, fx),
            Msg::Prototypes(p) => {
                self.prototypes = p;
                if self
                    .selected_class
                    .is_some_and(|id| !self.prototypes.iter().any(|p| p.class_id == id))
                {
                    self.selected_class = None;
                }
                self.refresh_picture();
            }
            Msg::Classes(c) => self.classes = c,
            Msg::Models {
                rows,
                active,
                bundled,
            } => {
                let keep = self.models.rows.get(self.models.selected).map(|m| m.id);
                self.models.rows = rows;
                self.models.active = active;
                self.models.bundled = bundled;
                self.models.loaded = true;
                self.models.selected = keep
                    .and_then(|id| self.models.rows.iter().position(|m| m.id == id))
                    .unwrap_or(0);
            }
            Msg::Queue(rows) => {
                let cur = self.current_item().map(|i| i.image_id);
                // Drafts first (least confident first, as the store ordered them), then the rest.
                self.labels.queue = rows
                    .into_iter()
                    .map(|r| QueueItem {
                        image_id: r.id,
                        state: r.label_state,
                        confidence: r.confidence,
                    })
                    .collect();
                self.labels.loaded = true;
                self.labels.pos = cur
                    .and_then(|id| self.labels.queue.iter().position(|i| i.image_id == id))
                    .unwrap_or(0)
                    .min(self.labels.queue.len().saturating_sub(1));
                if self.labels.current.is_none() && self.labels.loading.is_none() {
                    self.load_current(fx);
                }
            }
            Msg::FrameLoaded { row, frame, labels } => {
                if self.labels.loading.is_some_and(|id| id != row.id) {
                    return; // an older request
                }
                self.labels.loading = None;
                // Reloading the same frame keeps the operator's circles one undo away.
                let mut undo = Vec::new();
                if let Some(old) = self.labels.current.take() {
                    if old.image_id == row.id {
                        undo = old.undo;
                        if old.dirty {
                            undo.push((old.circles, old.selected));
                        }
                    }
                }
                let circles: Vec<NewCircle> = labels
                    .labels
                    .iter()
                    .map(|l| NewCircle {
                        class_id: l.class_id,
                        x: l.x,
                        y: l.y,
                        radius: l.radius,
                    })
                    .collect();
                self.labels.current = Some(Editing {
                    image_id: row.id,
                    frame,
                    base_version: labels.labels_version,
                    state: labels.label_state,
                    selected: if circles.is_empty() { None } else { Some(0) },
                    circles,
                    undo,
                    dirty: false,
                    saving: false,
                    conflict: None,
                    changed_elsewhere: None,
                    confidence: row.confidence,
                    draft_model_id: row.draft_model_id,
                });
                self.labels.discard_armed = false;
                if let Some(pos) = self.labels.queue.iter().position(|i| i.image_id == row.id) {
                    self.labels.pos = pos;
                }
            }
            Msg::Saved(f) => {
                if let Some(e) = self.labels.current.as_mut() {
                    if e.image_id == f.image_id {
                        e.saving = false;
                        e.dirty = false;
                        e.base_version = f.labels_version;
                        e.state = f.label_state;
                        e.conflict = None;
                        e.changed_elsewhere = None;
                    }
                }
                if let Some(item) = self
                    .labels
                    .queue
                    .iter_mut()
                    .find(|i| i.image_id == f.image_id)
                {
                    item.state = f.label_state;
                }
                self.info(format!(
                    "frame {} confirmed (version {})",
                    f.image_id, f.labels_version
                ));
                // On to the next frame of the queue.
                if self.labels.pos + 1 < self.labels.queue.len() {
                    self.labels.pos += 1;
                    self.load_current(fx);
                }
            }
            Msg::Conflict(f) => {
                if let Some(e) = self.labels.current.as_mut() {
                    if e.image_id == f.image_id {
                        e.saving = false;
                        e.changed_elsewhere = Some(f.labels_version);
                        let v = f.labels_version;
                        e.conflict = Some(f);
                        let base = e.base_version;
                        self.error(format!(
                            "not saved: this frame was changed elsewhere (version {base} → {v}); r loads the current labels, then u brings yours back"
                        ));
                    }
                }
            }
            Msg::Captured(p) => {
                self.selected_class = Some(p.class_id);
                if !self.prototypes.iter().any(|x| x.class_id == p.class_id) {
                    self.prototypes.push(p.clone());
                    self.prototypes.sort_by_key(|x| x.class_id);
                } else if let Some(x) = self
                    .prototypes
                    .iter_mut()
                    .find(|x| x.class_id == p.class_id)
                {
                    *x = p.clone();
                }
                self.capture = None;
                self.screen = Screen::Live;
                self.refresh_picture();
                self.info(format!(
                    "captured the prototype of {} (class {}): the live view looks for it now",
                    p.class_name, p.class_id
                ));
                fx.push(Effect::LoadClasses);
            }
            Msg::Kept {
                image_id,
                instances,
            } => {
                self.info(format!(
                    "kept frame as image {image_id} with {instances} draft label(s)"
                ));
                fx.push(Effect::LoadQueue);
            }
            Msg::TrainingRun(r) => {
                self.training.run_id = r;
                self.training.running = r.is_some();
                if let Some(id) = r {
                    self.training.last = format!("run {id} is training");
                }
            }
            Msg::Failed { what, error } => {
                if let Some(c) = &mut self.capture {
                    c.busy = false;
                }
                if let Some(e) = &mut self.labels.current {
                    e.saving = false;
                }
                if what == "training" {
                    self.training.starting = false;
                }
                self.labels.loading = None;
                self.error(format!("{what}: {error}"));
            }
            Msg::Info(s) => self.info(s),
        }
    }

    fn engine_event(&mut self, e: EngineEvent, fx: &mut Vec<Effect>) {
        match e {
            EngineEvent::Ready {
                model_id, bundled, ..
            } => {
                self.models.active = model_id;
                self.models.bundled = bundled;
            }
            EngineEvent::NoModel { message } => self.warn(message),
            EngineEvent::ModelLoadFailed { error, .. } => {
                self.warn(format!("a model did not load: {error}"))
            }
            EngineEvent::FellBack { reason, .. } => self.warn(reason),
            EngineEvent::Training { run_id, progress } => {
                let t = &mut self.training;
                t.run_id = Some(run_id);
                match progress {
                    TrainEvent::Started {
                        iterations,
                        start_iteration,
                        loss_names,
                        ..
                    } => {
                        t.loss_names = loss_names;
                        t.running = true;
                        t.total = iterations;
                        t.iteration = start_iteration;
                    }
                    TrainEvent::Iteration {
                        iteration,
                        total,
                        losses,
                        iterations_per_second,
                        eta_seconds,
                        ..
                    } => {
                        t.running = true;
                        t.iteration = iteration;
                        t.total = total;
                        t.per_second = iterations_per_second;
                        t.eta_seconds = eta_seconds;
                        t.last_losses = losses;
                        for (k, l) in losses.iter().enumerate() {
                            if let Some(v) = l.filter(|v| v.is_finite()) {
                                t.losses[k].push_back(v);
                                if t.losses[k].len() > LOSS_HISTORY {
                                    t.losses[k].pop_front();
                                }
                            }
                        }
                    }
                    TrainEvent::Checkpoint { iteration, .. } => {
                        t.last = format!("checkpoint at iteration {iteration}")
                    }
                    TrainEvent::Stopped { iteration } => {
                        t.last = format!("stopped at iteration {iteration}")
                    }
                    TrainEvent::Finished { iterations, .. } => {
                        t.iteration = iterations;
                        t.last = format!("trained {iterations} iterations: judging…");
                    }
                    TrainEvent::Eval { .. } => {}
                }
            }
            EngineEvent::JobStarted {
                run_id,
                iterations,
                resumed,
                ..
            } => {
                let t = &mut self.training;
                t.run_id = Some(run_id);
                t.running = true;
                t.starting = false;
                t.total = iterations;
                if !resumed {
                    t.iteration = 0;
                }
                t.losses = Default::default();
                t.last_losses = [None; 4];
                t.outcome = None;
                t.last = format!(
                    "run {run_id} {} ({iterations} iterations)",
                    if resumed { "resumed" } else { "started" }
                );
            }
            EngineEvent::JobFinished {
                run_id,
                model_id,
                seconds,
            } => {
                let t = &mut self.training;
                t.running = false;
                t.last = format!("run {run_id} finished in {seconds:.0} s: model {model_id}");
                let o = t.outcome.get_or_insert_with(Outcome::default);
                o.model_id = Some(model_id);
                fx.push(Effect::LoadModels);
            }
            EngineEvent::JobCancelled { run_id, iteration } => {
                self.training.running = false;
                self.training.starting = false;
                self.training.last =
                    format!("run {run_id} cancelled at iteration {iteration} (resumable)");
                self.info(self.training.last.clone());
            }
            EngineEvent::JobFailed { run_id, error } => {
                self.training.running = false;
                self.training.starting = false;
                self.training.last = format!("run {run_id} failed: {error}");
                self.error(self.training.last.clone());
            }
            EngineEvent::Judged {
                model_id,
                candidate_score,
                active_score,
                candidate_metrics,
                active_metrics,
                ..
            } => {
                let o = self.training.outcome.get_or_insert_with(Outcome::default);
                o.model_id = Some(model_id);
                o.candidate_score = candidate_score;
                o.active_score = active_score;
                o.candidate_metrics = candidate_metrics;
                o.active_metrics = active_metrics;
            }
            EngineEvent::Promoted {
                model_id,
                previous,
                reason,
                ..
            } => {
                self.models.active = Some(model_id);
                self.models.bundled = false;
                if self
                    .training
                    .outcome
                    .as_ref()
                    .is_some_and(|o| o.model_id == Some(model_id) && o.promoted.is_none())
                {
                    let o = self.training.outcome.as_mut().expect("checked");
                    o.promoted = Some(true);
                    o.reason = reason.clone();
                    o.previous = previous;
                }
                self.info(format!("model {model_id} is active: {reason}"));
                fx.push(Effect::LoadModels);
            }
            EngineEvent::Rejected { model_id, reason } => {
                if let Some(o) = self
                    .training
                    .outcome
                    .as_mut()
                    .filter(|o| o.model_id == Some(model_id))
                {
                    o.promoted = Some(false);
                    o.reason = reason.clone();
                }
                self.warn(format!("model {model_id} rejected: {reason}"));
                fx.push(Effect::LoadModels);
            }
            EngineEvent::Held { model_id, reason } => {
                if let Some(o) = self
                    .training
                    .outcome
                    .as_mut()
                    .filter(|o| o.model_id == Some(model_id))
                {
                    o.promoted = Some(false);
                    o.reason = reason.clone();
                }
                self.warn(format!("model {model_id} stays a candidate: {reason}"));
                fx.push(Effect::LoadModels);
            }
            EngineEvent::RolledBack { model_id, .. } => {
                self.models.active = Some(model_id);
                self.models.bundled = false;
                self.info(format!("rolled back: model {model_id} is active"));
                fx.push(Effect::LoadModels);
            }
            EngineEvent::Followed { model_id, .. } => {
                self.models.active = Some(model_id);
                self.models.bundled = false;
                self.info(format!(
                    "model {model_id} is active (made so by another process or station)"
                ));
                fx.push(Effect::LoadModels);
            }
            EngineEvent::Pruned { .. } => {}
            EngineEvent::JobQueued { run_id, .. } => {
                // Nothing trains here: the station is free to queue another run.
                self.training.starting = false;
                self.training.last = format!("run {run_id} is queued for the plant's worker");
                self.info(self.training.last.clone());
            }
            EngineEvent::RunChanged { run_id, status } => {
                if !self.training.running {
                    self.training.last = format!("run {run_id} on the plant's worker: {status}");
                }
                self.info(format!(
                    "training run {run_id} (the plant's worker): {status}"
                ));
            }
            EngineEvent::PrototypeCaptured { .. } | EngineEvent::PrototypesReloaded { .. } => {
                fx.push(Effect::LoadPrototypes);
                fx.push(Effect::LoadClasses);
            }
            EngineEvent::FrameKept { .. } => {
                if self.screen == Screen::Labels || self.labels.loaded {
                    fx.push(Effect::LoadQueue);
                }
            }
            EngineEvent::LabelChanged {
                image_id,
                labels_version,
                origin,
            } => {
                let Some(ed) = self.labels.current.as_mut() else {
                    return;
                };
                if ed.image_id != image_id || ed.saving || labels_version <= ed.base_version {
                    return;
                }
                if ed.dirty {
                    ed.changed_elsewhere = Some(labels_version);
                    self.warn(format!(
                        "frame {image_id} was changed by {origin} (version {labels_version}): saving your edits will be refused; r loads theirs"
                    ));
                } else {
                    self.labels.loading = Some(image_id);
                    fx.push(Effect::LoadFrame(image_id));
                    self.info(format!(
                        "frame {image_id} was changed by {origin}: reloaded"
                    ));
                }
            }
        }
    }
}

/// The keys of each screen: (key, what it does), for the help bar and `?`.
pub fn keys(screen: Screen) -> &'static [(&'static str, &'static str)] {
    match screen {
        Screen::Live => &[
            ("k", "keep frame"),
            ("c", "capture prototype"),
            ("↑↓", "prototype"),
        ],
        Screen::Capture => &[
            ("←↑→↓", "move/size"),
            ("Tab", "move⇄size"),
            ("Enter", "name / confirm"),
            ("Shift", "bigger steps"),
            ("+-", "size"),
            ("c", "new frame"),
            ("Esc", "back"),
        ],
        Screen::Labels => &[
            ("Enter", "confirm"),
            ("←↑→↓", "move"),
            ("Tab", "circle"),
            ("n/p", "frame"),
            ("a/d", "add/del"),
            ("c", "class"),
            ("u", "undo"),
            ("+-", "radius"),
            ("Shift", "bigger steps"),
            ("r", "reload"),
        ],
        Screen::Training => &[
            ("t", "start re-training"),
            ("x", "cancel"),
            ("+-", "iterations"),
        ],
        Screen::Models => &[
            ("↑↓", "select"),
            ("p", "promote"),
            ("b", "roll back"),
            ("r", "refresh"),
        ],
    }
}

/// The keys that work on every screen.
pub const GLOBAL_KEYS: &[(&str, &str)] = &[
    ("1-5", "screens"),
    ("?", "all keys"),
    ("Esc", "back"),
    ("q", "quit"),
];
