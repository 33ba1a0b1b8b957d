//! The floor terminal app (`needle tui`): ratatui over crossterm, keyboard first, for an
//! operator next to the robot cell, often over SSH.
//!
//! It owns the terminal while it runs and nothing else: every change of state goes through
//! the [`Engine`] (inference, prototypes, labels, training, models), so the terminal app and
//! the web page see the same workspace. Its parts:
//! - [`app`]: the state and `App::update(Action) -> Vec<Effect>`, the one place it changes;
//! - [`keys`]: terminal events to actions;
//! - [`ui`]: drawing, which only reads the app; [`picture`]: pixels and half blocks;
//!   [`layout`]: where the screen's parts are, which drawing and clicks share;
//! - this file: the terminal (raw mode, alternate screen, restored on exit and on panic) and
//!   the loop, which carries out effects as tasks on the runtime and feeds their answers,
//!   the engine's events and the camera's newest result back as messages.
//!
//! What it must not do: block its loop on inference, training or SQL (they run in the
//! engine, on the runtime or its blocking pool); hold logic of its own about labels,
//! models or training; import the web front end.

pub mod app;
pub mod keys;
pub mod layout;
pub mod picture;
pub mod ui;

#[cfg(test)]
mod tests;

use std::io::{self, Write};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use ratatui::backend::CrosstermBackend;
use ratatui::crossterm::{cursor, event, execute, terminal};
use ratatui::Terminal;
use tokio::runtime::Handle;

use crate::engine::{Engine, EngineError, PrototypeImage};
use crate::store::{ImageFilter, ImageOrder, LabelState, Origin, StoreError};

pub use app::{Action, App, Effect, Msg, Screen};

/// How the terminal app runs.
#[derive(Debug, Clone, Default)]
pub struct TuiOptions {
    /// The web page's address, shown in the status bar (when the default app runs both).
    pub web_url: Option<String>,
    pub graphics: GraphicsMode,
}

/// How the live frame is drawn.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum GraphicsMode {
    /// Ask the terminal: sixel or kitty graphics where it answers, half blocks otherwise.
    #[default]
    Auto,
    /// True-colour half blocks only (works in every terminal; no query at start).
    Halfblocks,
}

impl std::str::FromStr for GraphicsMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(GraphicsMode::Auto),
            "halfblocks" | "half-blocks" => Ok(GraphicsMode::Halfblocks),
            _ => Err(format!(
                "unknown graphics mode {s:?}: use auto or halfblocks"
            )),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum TuiError {
    #[error("the terminal failed: {0}")]
    Terminal(#[from] io::Error),
    #[error("the terminal app needs a terminal (stdin and stdout must be a TTY)")]
    NotATerminal,
}

/// The terminal's line settings as they were before the app touched them.
static SAVED_TERMIOS: std::sync::Mutex<Option<libc::termios>> = std::sync::Mutex::new(None);

fn save_termios() {
    // SAFETY: a zeroed termios is a valid out-parameter; fd 0 is only read.
    let mut t: libc::termios = unsafe { std::mem::zeroed() };
    if unsafe { libc::tcgetattr(0, &mut t) } == 0 {
        *SAVED_TERMIOS.lock().unwrap_or_else(|p| p.into_inner()) = Some(t);
    }
}

/// Puts the saved line settings back: whatever raw mode any library left (ratatui-image's
/// terminal query leaves raw mode on when the terminal does not answer).
fn restore_termios() {
    if let Some(t) = *SAVED_TERMIOS.lock().unwrap_or_else(|p| p.into_inner()) {
        // SAFETY: `t` came from tcgetattr on the same descriptor.
        unsafe {
            libc::tcsetattr(0, libc::TCSANOW, &t);
        }
    }
}

/// Puts the terminal back: raw mode off, mouse off, main screen, cursor shown. Safe to call
/// more than once, and from the panic hook.
pub fn restore_terminal() {
    let mut out = io::stdout();
    let _ = execute!(
        out,
        event::DisableMouseCapture,
        terminal::LeaveAlternateScreen,
        cursor::Show
    );
    let _ = out.flush();
    let _ = terminal::disable_raw_mode();
    restore_termios();
}

type PanicHook = Box<dyn Fn(&std::panic::PanicHookInfo<'_>) + Sync + Send + 'static>;

/// The terminal in raw mode on the alternate screen, restored when dropped (a return, an
/// error or an unwinding panic) and, through the panic hook, before a panic message prints.
struct TerminalGuard {
    terminal: Terminal<CrosstermBackend<io::Stdout>>,
    previous_hook: Option<Arc<PanicHook>>,
}

impl TerminalGuard {
    fn enter() -> Result<Self, TuiError> {
        let previous: Arc<PanicHook> = Arc::new(std::panic::take_hook());
        let chained = previous.clone();
        std::panic::set_hook(Box::new(move |info| {
            restore_terminal();
            chained(info);
        }));
        let guard = TerminalGuard {
            terminal: Terminal::new(CrosstermBackend::new(io::stdout()))?,
            previous_hook: Some(previous),
        };
        terminal::enable_raw_mode()?;
        // (Not `Terminal::clear`: it asks the terminal for the cursor position, and a slow
        // SSH link or a terminal that never answers would make that fail.)
        execute!(
            io::stdout(),
            terminal::EnterAlternateScreen,
            event::EnableMouseCapture,
            cursor::Hide,
            terminal::Clear(terminal::ClearType::All)
        )?;
        Ok(guard)
    }
}

impl Drop for TerminalGuard {
    fn drop(&mut self) {
        restore_terminal();
        if let Some(prev) = self.previous_hook.take() {
            if !std::thread::panicking() {
                let _ = std::panic::take_hook();
                std::panic::set_hook(Box::new(move |info| prev(info)));
            }
        }
    }
}

/// Carries out effects as tasks on the runtime; each answer comes back as a message.
struct Runner {
    engine: Engine,
    rt: Handle,
    tx: mpsc::Sender<Msg>,
}

fn failed(what: &str, e: impl std::fmt::Display) -> Msg {
    Msg::Failed {
        what: what.into(),
        error: e.to_string(),
    }
}

/// The label queue: drafts (the model's labels) least confident first, then the others,
/// newest first.
async fn label_queue(engine: &Engine) -> Result<Vec<crate::store::ImageRow>, StoreError> {
    let store = engine.store();
    let mut rows = store
        .list_images(&ImageFilter {
            label_state: Some(LabelState::Draft),
            order: ImageOrder::ConfidenceAsc,
            limit: Some(1000),
            ..Default::default()
        })
        .await?;
    let rest = store
        .list_images(&ImageFilter {
            order: ImageOrder::IdDesc,
            limit: Some(1000),
            ..Default::default()
        })
        .await?;
    rows.extend(
        rest.into_iter()
            .filter(|r| r.label_state != LabelState::Draft),
    );
    Ok(rows)
}

fn needle_serving(row: Option<&crate::store::ModelRow>) -> String {
    crate::engine::serving::describe(row)["summary"]
        .as_str()
        .unwrap_or("?")
        .to_string()
}

async fn models_msg(engine: &Engine) -> Msg {
    match engine.store().models().await {
        Ok(mut rows) => {
            rows.sort_by_key(|m| std::cmp::Reverse(m.id));
            let active = engine.active();
            let id = active.as_ref().and_then(|m| m.id);
            let serving = match &active {
                None => "no model serves yet".to_string(),
                Some(_) => needle_serving(rows.iter().find(|r| Some(r.id) == id)),
            };
            Msg::Models {
                rows,
                active: id,
                bundled: active.as_ref().is_some_and(|m| m.id.is_none()),
                serving,
            }
        }
        Err(e) => failed("listing the models", e),
    }
}

impl Runner {
    fn run(&self, effect: Effect) {
        let (engine, tx) = (self.engine.clone(), self.tx.clone());
        self.rt.spawn(async move {
            let msg = Self::execute(&engine, effect).await;
            let _ = tx.send(msg);
        });
    }

    async fn execute(engine: &Engine, effect: Effect) -> Msg {
        match effect {
            Effect::Capture { name, frame, crop } => {
                let image = PrototypeImage::Frame {
                    frame: (*frame).clone(),
                    crop: Some(crop),
                };
                match engine.capture_prototype(&name, image, Origin::Tui).await {
                    Ok(p) => Msg::Captured(p),
                    Err(e) => failed("capturing the prototype", e),
                }
            }
            Effect::KeepFrame {
                frame,
                segmentation,
            } => {
                let n = segmentation
                    .detections
                    .iter()
                    .map(|d| d.instances.len())
                    .sum();
                match engine.keep_frame(frame, &segmentation, Origin::Tui).await {
                    Ok(image_id) => Msg::Kept {
                        image_id,
                        instances: n,
                    },
                    Err(e) => failed("keeping the frame", e),
                }
            }
            Effect::LoadPrototypes => Msg::Prototypes(engine.prototypes()),
            Effect::LoadClasses => match engine.store().classes().await {
                Ok(c) => Msg::Classes(c),
                Err(e) => failed("listing the classes", e),
            },
            Effect::LoadModels => models_msg(engine).await,
            Effect::LoadQueue => match label_queue(engine).await {
                Ok(q) => Msg::Queue(q),
                Err(e) => failed("listing the kept frames", e),
            },
            Effect::LoadFrame(id) => {
                let load = async {
                    let row = engine.store().image(id).await?;
                    let labels = engine.store().frame_labels(id).await?;
                    engine.workspace().fetch_image(engine.store(), &row).await?;
                    let (e2, r2) = (engine.clone(), row.clone());
                    let frame =
                        tokio::task::spawn_blocking(move || e2.workspace().read_frame(&r2, false))
                            .await
                            .map_err(|e| {
                                EngineError::Io(format!("a worker thread failed: {e}"))
                            })??;
                    Ok::<_, EngineError>(Msg::FrameLoaded {
                        row,
                        frame: Arc::new(frame),
                        labels,
                    })
                };
                load.await
                    .unwrap_or_else(|e| failed(&format!("loading image {id}"), e))
            }
            Effect::SaveLabels {
                image_id,
                expected_version,
                circles,
                state,
            } => match engine
                .save_frame_labels(image_id, expected_version, &circles, state, Origin::Tui)
                .await
            {
                Ok(f) => Msg::Saved(f),
                Err(EngineError::Store(StoreError::Conflict { current, .. })) => match *current {
                    crate::store::Current::Frame(f) => Msg::Conflict(f),
                    crate::store::Current::Label(_) => {
                        match engine.store().frame_labels(image_id).await {
                            Ok(f) => Msg::Conflict(f),
                            Err(e) => failed("saving the labels", e),
                        }
                    }
                },
                Err(e) => failed("saving the labels", e),
            },
            Effect::StartTraining { iterations } => {
                let opts = crate::train::TrainSettings {
                    iterations,
                    ..Default::default()
                };
                match engine.start_training(opts, Origin::Tui).await {
                    Ok(run) if run.status == crate::store::RunStatus::Queued => Msg::Info(format!(
                        "training run {} queued for the plant's worker ({} iterations)",
                        run.id, run.iterations_total
                    )),
                    Ok(run) => Msg::Info(format!(
                        "training run {} started ({} iterations)",
                        run.id, run.iterations_total
                    )),
                    Err(e) => failed("training", e),
                }
            }
            Effect::CancelTraining => match engine.cancel_training(Origin::Tui).await {
                Ok(id) => Msg::Info(format!("run {id} stops at its next checkpoint")),
                Err(e) => failed("cancelling", e),
            },
            Effect::Promote(id) => {
                match engine
                    .promote(id, Origin::Tui, "promoted from the terminal app")
                    .await
                {
                    Ok(_) => models_msg(engine).await,
                    Err(e) => failed(&format!("promoting model {id}"), e),
                }
            }
            Effect::Rollback(id) => match engine.rollback(id, Origin::Tui).await {
                Ok(_) => models_msg(engine).await,
                Err(e) => failed(&format!("rolling back to model {id}"), e),
            },
            Effect::SetThreshold {
                class_id,
                threshold,
            } => match engine
                .set_threshold(class_id, Some(threshold), Origin::Tui)
                .await
            {
                // The engine's event says it (to every front end).
                Ok(_) => Msg::Info(format!("threshold set to {threshold:.2}")),
                Err(e) => failed("setting the threshold", e),
            },
            Effect::LoadProposals(frame) => match engine.proposals_async(frame.clone()).await {
                Ok(points) => Msg::Proposals { frame, points },
                // No model yet, or a method without candidates: the box stays where it is.
                Err(_) => Msg::Proposals {
                    frame,
                    points: Vec::new(),
                },
            },
            Effect::AdvanceCamera => match engine.camera() {
                Some(cam) => {
                    cam.advance();
                    Msg::Info("next frame asked for; the view holds it (f goes live)".into())
                }
                None => Msg::Info("no camera runs".into()),
            },
        }
    }
}

/// Picks the graphics protocol (before raw mode: the query manages the terminal itself).
fn graphics(mode: GraphicsMode) -> ui::Graphics {
    if mode == GraphicsMode::Halfblocks {
        return ui::Graphics::halfblocks();
    }
    let opts = ratatui_image::picker::cap_parser::QueryStdioOptions {
        timeout_ms: 1000,
        ..Default::default()
    };
    match ratatui_image::picker::Picker::from_query_stdio_with_options(opts) {
        Ok(p) => ui::Graphics::from_picker(p),
        Err(e) => {
            tracing::debug!("no terminal graphics: {e}");
            ui::Graphics::halfblocks()
        }
    }
}

/// How long the loop waits for a key before it looks at messages and the camera again.
const POLL: Duration = Duration::from_millis(30);
/// How often the camera's health is shown anew.
const STATUS_EVERY: Duration = Duration::from_millis(250);

/// Runs the terminal app on the calling thread until the operator quits. Engine calls run
/// on `rt` (tasks and its blocking pool), never on this thread.
pub fn run(engine: Engine, rt: Handle, opts: TuiOptions) -> Result<(), TuiError> {
    use std::io::IsTerminal;
    if !io::stdout().is_terminal() || !io::stdin().is_terminal() {
        return Err(TuiError::NotATerminal);
    }
    save_termios();
    let mut gfx = graphics(opts.graphics);
    restore_termios();
    let mut guard = TerminalGuard::enter()?;
    let size = guard.terminal.size()?;
    let (tx, rx) = mpsc::channel::<Msg>();

    // The engine's events, from now on, as messages.
    let mut events = engine.subscribe();
    let etx = tx.clone();
    let forward = rt.spawn(async move {
        use tokio::sync::broadcast::error::RecvError;
        loop {
            match events.recv().await {
                Ok(e) => {
                    if etx.send(Msg::Engine(e)).is_err() {
                        break;
                    }
                }
                Err(RecvError::Lagged(n)) => {
                    tracing::debug!("the terminal app skipped {n} engine events");
                }
                Err(RecvError::Closed) => break,
            }
        }
    });

    let mut app = App::new(opts.web_url.clone(), (size.width, size.height));
    app.graphics = gfx.name();
    app.default_threshold = engine.options().threshold;
    let runner = Runner {
        engine: engine.clone(),
        rt: rt.clone(),
        tx,
    };
    let mut effects = Vec::new();
    for e in engine.startup_events() {
        effects.extend(app.update(Action::Msg(Msg::Engine(e))));
    }
    effects.extend(app.update(Action::Msg(Msg::TrainingRun(engine.training_run()))));
    effects.extend(app.startup());
    let camera = engine.camera();
    effects.extend(app.update(Action::Msg(Msg::Camera(
        camera.as_ref().map(|c| c.describe().to_string()),
    ))));
    for e in effects.drain(..) {
        runner.run(e);
    }

    // For the pseudo-terminal test of the panic path only.
    let test_panic = std::env::var_os("NEEDLE_TUI_TEST_PANIC").is_some();
    let mut last_seq = 0;
    let mut last_status = Instant::now() - STATUS_EVERY;
    let mut dirty = true;
    let result = loop {
        if dirty {
            if let Err(e) = guard.terminal.draw(|f| ui::draw(f, &app, &mut gfx)) {
                break Err(TuiError::Terminal(e));
            }
            dirty = false;
            if test_panic {
                panic!("a deliberate panic (NEEDLE_TUI_TEST_PANIC is set)");
            }
        }
        match event::poll(POLL) {
            Ok(true) => match event::read() {
                Ok(ev) => {
                    if let Some(a) = keys::action(&app, &ev) {
                        effects.extend(app.update(a));
                    }
                    // A resize or any key redraws.
                    dirty = true;
                }
                Err(e) => break Err(TuiError::Terminal(e)),
            },
            Ok(false) => {}
            Err(e) => break Err(TuiError::Terminal(e)),
        }
        while let Ok(msg) = rx.try_recv() {
            effects.extend(app.update(Action::Msg(msg)));
            dirty = true;
        }
        // The store's outage, as the engine's calls and its monitor see it.
        let store_line = engine.store().health().line();
        if store_line != app.store_line {
            effects.extend(app.update(Action::Msg(Msg::Store(store_line))));
            dirty = true;
        }
        // The shared camera may be started or replaced by another front end.
        if let Some(cam) = engine.camera() {
            // Its health, a few times a second: a lost camera sends no results to show.
            if last_status.elapsed() >= STATUS_EVERY {
                last_status = Instant::now();
                effects.extend(app.update(Action::Msg(Msg::CameraStatus(Box::new(cam.status())))));
                dirty = true;
            }
            if let Some(r) = cam.latest() {
                if r.seq != last_seq || app.live.result.is_none() {
                    last_seq = r.seq;
                    effects.extend(app.update(Action::Msg(Msg::Live {
                        result: r,
                        stats: cam.stats(),
                        at: Instant::now(),
                    })));
                    if app.live.camera.is_none() {
                        effects.extend(
                            app.update(Action::Msg(Msg::Camera(Some(cam.describe().to_string())))),
                        );
                    }
                    dirty = true;
                }
            }
        }
        for e in effects.drain(..) {
            runner.run(e);
        }
        if app.quit {
            break Ok(());
        }
    };
    forward.abort();
    drop(guard);
    result
}
