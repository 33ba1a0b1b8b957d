//! The terminal app's state and the one place where it changes, [`App::update`].
//!
//! Keys become [`Action`]s (`keys`), answers of the engine come back as [`Msg`]s inside
//! an action, and `update` returns the [`Effect`]s (engine calls) that the runner carries
//! out off the UI thread. Nothing here touches a terminal, the engine or the clock: the
//! tests drive every flow through `update` alone.
//!
//! One module per screen ([`live`], [`capture`], [`labels`], [`training`], [`models`])
//! holds that screen's state, the actions and messages that change it, and the engine
//! events it follows. This file holds what the screens share (the status line, the
//! confirmation, the classes and prototypes) and routes each action, message and event to
//! the screen that owns it. The screens are children of the app, not its siblings: each
//! adds its part of `impl App`, and a child may use its parent's private state.

mod capture;
mod labels;
mod live;
mod models;
mod training;

#[cfg(test)]
mod capture_tests;
#[cfg(test)]
mod labels_tests;
#[cfg(test)]
mod live_tests;
#[cfg(test)]
mod models_tests;
#[cfg(test)]
mod training_tests;

use std::sync::Arc;
use std::time::Instant;

use crate::data::Frame;
use crate::engine::live::{CameraStatus, LiveStats};
use crate::engine::{CropBox, EngineEvent, LiveResult, PrototypeInfo, Segmentation};
use crate::store::{ClassRow, FrameLabels, ImageRow, LabelState, ModelRow, NewCircle};

pub use capture::{BoxMode, Capture, MAX_CLASS_NAME};
pub use labels::{Editing, Labels, QueueItem};
pub use live::Live;
pub use models::Models;
pub use training::{Outcome, Training, LOSS_HISTORY};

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
    /// `f`: hold the live view on its frame (results keep coming; none is shown), or go on.
    ToggleFreeze,
    /// `n`: show the next frame and hold it (asks a synthetic camera for its next scene).
    StepFrame,
    /// `]` / `[`: raise or lower the shown class's confidence threshold by one step.
    NudgeThreshold(i32),
    /// Enter or Esc on an alert: it goes.
    Dismiss,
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
    /// `p`: the box goes round the next part the model proposes.
    NextProposal,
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
    /// The proposals in a capture's frame (frame pixels, best first).
    Proposals {
        frame: Arc<Frame>,
        points: Vec<(f32, f32)>,
    },
    /// The shared camera's health (rate, dropped frames, the newest frame's age, a loss).
    CameraStatus(Box<CameraStatus>),
    /// The store's outage in one line ("store unreachable for 4 s: …", "disk full …"),
    /// None while it answers.
    Store(Option<String>),
    Engine(EngineEvent),
    Prototypes(Vec<PrototypeInfo>),
    Classes(Vec<ClassRow>),
    Models {
        rows: Vec<ModelRow>,
        active: Option<i64>,
        bundled: bool,
        /// What serves, in one sentence (`engine::serving::describe`).
        serving: String,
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
    /// Ask the shared camera for its next scene.
    AdvanceCamera,
    /// The model's class-agnostic proposals in a capture's frame.
    LoadProposals(Arc<Frame>),
    /// Set a class's confidence threshold (kept in the home).
    SetThreshold {
        class_id: i64,
        threshold: f32,
    },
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
    /// A failure the operator must see (a failed start, a failed run, a refused call): a box
    /// over the screen until dismissed (Enter or Esc), never a status line that sticks.
    pub alert: Option<String>,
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
    /// The engine's confidence threshold for a class without its own.
    pub default_threshold: f32,
    /// The store's outage, shown in red on the top bar of every screen while it lasts.
    pub store_line: Option<String>,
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
            alert: None,
            live: Live::default(),
            selected_class: None,
            prototypes: Vec::new(),
            classes: Vec::new(),
            capture: None,
            labels: Labels::default(),
            training: Training::default(),
            models: Models::default(),
            graphics: "half blocks",
            default_threshold: 0.5,
            store_line: None,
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

    /// A failure: an alert, dismissed by the operator (the status line says how).
    fn error(&mut self, s: impl Into<String>) {
        self.alert = Some(s.into());
        self.status = Some((
            Level::Error,
            "see the alert: Enter or Esc dismisses it".into(),
        ));
    }

    /// The confidence threshold a class's instances must pass: its own, else the default.
    pub fn threshold_of(&self, class_id: i64) -> f32 {
        self.classes
            .iter()
            .find(|c| c.id == class_id)
            .and_then(|c| c.threshold)
            .map_or(self.default_threshold, |t| t as f32)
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
                if self.labels.has_unsaved() || self.training.running {
                    self.confirm = Some(Confirm::Quit);
                } else {
                    self.quit = true;
                }
            }
            Action::ForceQuit => self.quit = true,
            Action::Show(s) => self.show(s, &mut fx),
            Action::ToggleHelp => self.help = !self.help,
            Action::Dismiss => {
                self.alert = None;
                self.status = None;
            }
            Action::Cancel => {
                if self.alert.is_some() {
                    self.alert = None;
                    self.status = None;
                } else if self.help {
                    self.help = false;
                } else if self.screen == Screen::Capture {
                    self.cancel_capture();
                } else {
                    self.status = None;
                }
            }
            Action::Yes | Action::No => {}
            Action::Resize(w, h) => self.size = (w, h),
            Action::Reload => match self.screen {
                Screen::Labels => self.labels_action(action, &mut fx),
                Screen::Models => self.models_action(action, &mut fx),
                _ => {}
            },
            Action::KeepFrame
            | Action::CyclePrototype(_)
            | Action::StartCapture
            | Action::ToggleFreeze
            | Action::StepFrame
            | Action::NudgeThreshold(_) => self.live_action(action, &mut fx),
            Action::MoveBox { .. }
            | Action::SizeBox { .. }
            | Action::ToggleBoxMode
            | Action::NextProposal
            | Action::Submit
            | Action::TypeChar(_)
            | Action::Backspace => self.capture_action(action, &mut fx),
            Action::NextFrame
            | Action::PrevFrame
            | Action::CycleCircle(_)
            | Action::MoveCircle { .. }
            | Action::SizeCircle(_)
            | Action::AddCircle
            | Action::DeleteCircle
            | Action::CycleClass
            | Action::ConfirmLabels
            | Action::Undo
            | Action::Click(..) => self.labels_action(action, &mut fx),
            Action::StartTraining | Action::CancelTraining | Action::AdjustIterations(_) => {
                self.training_action(action, &mut fx)
            }
            Action::SelectModel(_) | Action::Promote | Action::Rollback => {
                self.models_action(action, &mut fx)
            }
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
            self.start_capture(fx);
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

    /// An answer from the engine or the runner, to the screen that asked or follows it.
    fn message(&mut self, m: Msg, fx: &mut Vec<Effect>) {
        match m {
            Msg::Engine(e) => self.engine_event(e, fx),
            Msg::Classes(c) => self.classes = c,
            Msg::Store(line) => self.store_line = line,
            Msg::Live { .. }
            | Msg::Camera(_)
            | Msg::CameraStatus(_)
            | Msg::Prototypes(_)
            | Msg::Kept { .. } => self.live_message(m, fx),
            Msg::Captured(_) | Msg::Proposals { .. } => self.capture_message(m, fx),
            Msg::Queue(_) | Msg::FrameLoaded { .. } | Msg::Saved(_) | Msg::Conflict(_) => {
                self.labels_message(m, fx)
            }
            Msg::TrainingRun(_) => self.training_message(m),
            Msg::Models { .. } => self.models_message(m),
            Msg::Failed { what, error } => {
                // Whichever screen waited on the call may act again.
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

    /// An engine event, to the screens that follow it.
    fn engine_event(&mut self, e: EngineEvent, fx: &mut Vec<Effect>) {
        match e {
            EngineEvent::Ready { .. }
            | EngineEvent::NoModel { .. }
            | EngineEvent::ModelLoadFailed { .. }
            | EngineEvent::FellBack { .. }
            | EngineEvent::RolledBack { .. }
            | EngineEvent::Followed { .. } => self.models_event(e, fx),
            // The run's outcome learns its model was promoted; the models screen, that it is
            // active.
            EngineEvent::Promoted { .. } => {
                self.training_event(e.clone(), fx);
                self.models_event(e, fx);
            }
            EngineEvent::Training { .. }
            | EngineEvent::JobStarted { .. }
            | EngineEvent::JobFinished { .. }
            | EngineEvent::JobCancelled { .. }
            | EngineEvent::JobFailed { .. }
            | EngineEvent::Judged { .. }
            | EngineEvent::Rejected { .. }
            | EngineEvent::Held { .. }
            | EngineEvent::JobQueued { .. }
            | EngineEvent::RunChanged { .. } => self.training_event(e, fx),
            EngineEvent::PrototypeCaptured { .. }
            | EngineEvent::PrototypesReloaded { .. }
            | EngineEvent::ThresholdChanged { .. } => self.live_event(e, fx),
            EngineEvent::FrameKept { .. } | EngineEvent::LabelChanged { .. } => {
                self.labels_event(e, fx)
            }
            EngineEvent::Pruned { .. } => {}
        }
    }
}

/// The keys of each screen: (key, what it does), for the help bar and `?`.
pub fn keys(screen: Screen) -> &'static [(&'static str, &'static str)] {
    match screen {
        Screen::Live => live::KEYS,
        Screen::Capture => capture::KEYS,
        Screen::Labels => labels::KEYS,
        Screen::Training => training::KEYS,
        Screen::Models => models::KEYS,
    }
}

/// The keys that work on every screen.
pub const GLOBAL_KEYS: &[(&str, &str)] = &[
    ("1-5", "screens"),
    ("?", "all keys"),
    ("Esc", "back"),
    ("q", "quit"),
];
