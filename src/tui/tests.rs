//! Tests of the terminal app: every flow through `App::update` alone (no terminal), the
//! keys of each mode, every screen drawn on ratatui's `TestBackend` at 80x24 and at a large
//! size, and the runner's effects against a real engine on a temp home (the versioned label
//! save that the web page shares, prototype capture, keeping a frame).

use std::sync::Arc;
use std::time::{Duration, Instant};

use image::{Rgb, RgbImage};
use ratatui::backend::TestBackend;
use ratatui::crossterm::event::{Event, KeyCode, KeyEvent, KeyModifiers};
use ratatui::Terminal;

use super::app::*;
use super::ui::{self, Graphics};
use super::{keys, Runner};
use crate::data::Frame;
use crate::engine::live::LiveStats;
use crate::engine::{
    CropBox, Detection, EngineEvent, Instance, LiveResult, PrototypeInfo, Segmentation,
};
use crate::store::{
    ClassRow, FrameLabels, ImageRow, ImageSource, LabelRow, LabelState, ModelRow, ModelState,
    NewCircle, Origin,
};
use crate::train::TrainEvent;

pub(super) fn frame(w: u32, h: u32) -> Arc<Frame> {
    let rgb = RgbImage::from_fn(w, h, |x, y| Rgb([(x * 3) as u8, (y * 5) as u8, 90]));
    Arc::new(Frame { rgb, depth: None })
}

pub(super) fn segmentation(class_id: i64, w: u32, h: u32) -> Segmentation {
    let (mw, mh) = (32, 24);
    let mut belief = vec![0.0f32; mw * mh];
    for y in 8..14 {
        for x in 10..16 {
            belief[y * mw + x] = 0.9;
        }
    }
    Segmentation {
        model_id: Some(3),
        model_sha256: "ab".repeat(32),
        generation: 1,
        width: w,
        height: h,
        detections: vec![Detection {
            class_id,
            class_name: "Widget".into(),
            prototype_image_id: 1,
            instances: vec![
                Instance {
                    x: 65.0,
                    y: 55.0,
                    area: 300.0,
                    score: 0.91,
                    peak: 0.97,
                    x_mm: None,
                    y_mm: None,
                    z_mm: None,
                },
                Instance {
                    x: 120.0,
                    y: 20.0,
                    area: 100.0,
                    score: 0.55,
                    peak: 0.6,
                    x_mm: None,
                    y_mm: None,
                    z_mm: None,
                },
            ],
            model_id: Some(3),
            belief: Arc::new(belief),
            belief_size: (mw, mh),
        }],
        elapsed_ms: 42.0,
        robot_frame: None,
    }
}

pub(super) fn live(seq: u64, ok: bool) -> Arc<LiveResult> {
    Arc::new(LiveResult {
        seq,
        frame_id: format!("synth-7-{seq}"),
        frame: frame(160, 120),
        result: if ok {
            Ok(segmentation(1, 160, 120))
        } else {
            Err("no class has a prototype yet: capture one first".into())
        },
    })
}

pub(super) fn live_msg(seq: u64, ok: bool, at: Instant) -> Action {
    Action::Msg(Msg::Live {
        result: live(seq, ok),
        stats: LiveStats::default(),
        at,
    })
}

pub(super) fn class(id: i64, name: &str) -> ClassRow {
    ClassRow {
        id,
        name: name.into(),
        prototype_image_id: Some(id),
        created_at: 0,
        threshold: None,
    }
}

pub(super) fn proto(id: i64, name: &str) -> PrototypeInfo {
    PrototypeInfo {
        class_id: id,
        class_name: name.into(),
        image_id: id,
    }
}

pub(super) fn image_row(id: i64, state: LabelState, confidence: Option<f64>) -> ImageRow {
    ImageRow {
        id,
        sha256: "cd".repeat(32),
        file: format!("images/x/{id}.png"),
        width: 160,
        height: 120,
        has_depth: false,
        depth_file: None,
        source: ImageSource::Camera,
        created_at: 0,
        label_state: state,
        labels_version: 1,
        confidence,
        draft_model_id: Some(3),
    }
}

pub(super) fn labels(image_id: i64, version: i64, circles: &[(i64, f64, f64)]) -> FrameLabels {
    FrameLabels {
        image_id,
        labels_version: version,
        label_state: LabelState::Draft,
        labels: circles
            .iter()
            .enumerate()
            .map(|(i, &(class_id, x, y))| LabelRow {
                id: i as i64 + 1,
                image_id,
                class_id,
                x,
                y,
                radius: 9.0,
                version: 1,
                updated_at: 0,
                origin: Origin::Model,
            })
            .collect(),
    }
}

pub(super) fn model(id: i64, state: ModelState) -> ModelRow {
    ModelRow {
        id,
        file: format!("models/m{id}.safetensors"),
        sha256: "ef".repeat(32),
        preset: serde_json::json!({}),
        classes: serde_json::json!([]),
        metrics: serde_json::json!({"iterations": 4000, "final_losses": [0.31, 0.22, 0.1, 0.05]}),
        created_at: 0,
        state,
        reason: Some("it scored 0.61".into()),
        training_run_id: Some(id),
    }
}

pub(super) fn app() -> App {
    let mut a = App::new(Some("http://127.0.0.1:8080".into()), (80, 24));
    a.update(Action::Msg(Msg::Classes(vec![
        class(1, "Widget"),
        class(2, "Bolt"),
    ])));
    a.update(Action::Msg(Msg::Prototypes(vec![
        proto(1, "Widget"),
        proto(2, "Bolt"),
    ])));
    a.update(Action::Msg(Msg::Camera(Some(
        "synthetic scenes, seed 7".into(),
    ))));
    a
}

/// An app on the labels screen editing image 10 (two circles, version 4).
pub(super) fn editing_app() -> App {
    let mut a = app();
    a.update(Action::Show(Screen::Labels));
    let fx = a.update(Action::Msg(Msg::Queue(vec![
        image_row(10, LabelState::Draft, Some(0.2)),
        image_row(11, LabelState::Draft, Some(0.7)),
    ])));
    assert!(matches!(fx[..], [Effect::LoadFrame(10)]), "{fx:?}");
    a.update(Action::Msg(Msg::FrameLoaded {
        row: image_row(10, LabelState::Draft, Some(0.2)),
        frame: frame(160, 120),
        labels: labels(10, 4, &[(1, 40.0, 30.0), (2, 100.0, 80.0)]),
    }));
    a
}

pub(super) fn render(a: &App, w: u16, h: u16) -> String {
    let mut t = Terminal::new(TestBackend::new(w, h)).unwrap();
    t.draw(|f| ui::draw(f, a, &mut Graphics::halfblocks()))
        .unwrap();
    let buf = t.backend().buffer().clone();
    let mut s = String::new();
    for y in 0..h {
        for x in 0..w {
            s.push_str(buf[(x, y)].symbol());
        }
        s.push('\n');
    }
    s
}

pub(super) fn status(a: &App) -> String {
    a.status.as_ref().map(|s| s.1.clone()).unwrap_or_default()
}

pub(super) fn key(code: KeyCode) -> Event {
    Event::Key(KeyEvent::new(code, KeyModifiers::NONE))
}

// ---------------------------------------------------------------- flows through update

#[test]
fn quit_asks_when_something_would_be_lost() {
    let mut a = app();
    a.update(Action::Quit);
    assert!(a.quit);

    let mut a = editing_app();
    a.update(Action::DeleteCircle);
    a.update(Action::Quit);
    assert!(!a.quit);
    assert_eq!(a.confirm, Some(Confirm::Quit));
    a.update(Action::No);
    assert!(!a.quit);
    a.update(Action::Quit);
    a.update(Action::Yes);
    assert!(a.quit);

    let mut a = app();
    a.update(Action::Msg(Msg::TrainingRun(Some(3))));
    a.update(Action::Quit);
    assert_eq!(a.confirm, Some(Confirm::Quit));
    a.update(Action::ForceQuit);
    assert!(a.quit);
}

#[test]
fn screens_help_and_startup_messages() {
    let mut a = app();
    assert_eq!(
        a.startup().len(),
        4,
        "prototypes, classes, models and the label queue"
    );
    assert!(matches!(
        a.update(Action::Show(Screen::Models))[..],
        [Effect::LoadModels]
    ));
    assert!(matches!(
        a.update(Action::Show(Screen::Labels))[..],
        [Effect::LoadQueue]
    ));
    // The capture screen needs a frame.
    a.update(Action::Show(Screen::Capture));
    assert_eq!(a.screen, Screen::Labels);
    a.update(Action::ToggleHelp);
    assert!(a.help);
    a.update(Action::Cancel);
    assert!(!a.help);
    a.update(Action::Msg(Msg::Engine(EngineEvent::Ready {
        model_id: None,
        bundled: true,
        interrupted_runs: vec![],
    })));
    assert!(a.models.bundled);
    a.update(Action::Msg(Msg::Engine(EngineEvent::NoModel {
        message: "no model yet".into(),
    })));
    assert_eq!(a.status.as_ref().unwrap().0, Level::Warn);
    a.update(Action::Resize(120, 40));
    assert_eq!(a.size, (120, 40));
    // Another front end's capture refreshes the prototypes.
    let fx = a.update(Action::Msg(Msg::Engine(EngineEvent::PrototypeCaptured {
        class_id: 4,
        class_name: "Nut".into(),
        image_id: 9,
        origin: Origin::Web,
    })));
    assert!(matches!(
        fx[..],
        [Effect::LoadPrototypes, Effect::LoadClasses]
    ));
}

// ---------------------------------------------------------------- keys

#[test]
fn keys_depend_on_the_screen_and_the_mode() {
    let mut a = app();
    let act = |a: &App, e: Event| keys::action(a, &e);
    assert!(matches!(
        act(&a, key(KeyCode::Char('k'))),
        Some(Action::KeepFrame)
    ));
    assert!(matches!(
        act(&a, key(KeyCode::Char('3'))),
        Some(Action::Show(Screen::Labels))
    ));
    assert!(matches!(
        act(&a, key(KeyCode::Char('q'))),
        Some(Action::Quit)
    ));
    let ctrl_c = Event::Key(KeyEvent::new(KeyCode::Char('c'), KeyModifiers::CONTROL));
    assert!(matches!(act(&a, ctrl_c.clone()), Some(Action::ForceQuit)));
    assert!(matches!(
        act(&a, Event::Resize(100, 30)),
        Some(Action::Resize(100, 30))
    ));

    a.update(live_msg(1, true, Instant::now()));
    a.update(Action::StartCapture);
    assert!(matches!(
        act(&a, key(KeyCode::Left)),
        Some(Action::MoveBox {
            dx: -1,
            dy: 0,
            big: false
        })
    ));
    let shift_up = Event::Key(KeyEvent::new(KeyCode::Up, KeyModifiers::SHIFT));
    assert!(matches!(
        act(&a, shift_up.clone()),
        Some(Action::MoveBox {
            dx: 0,
            dy: -1,
            big: true
        })
    ));
    a.update(Action::ToggleBoxMode);
    assert!(matches!(
        act(&a, shift_up),
        Some(Action::SizeBox {
            dw: 0,
            dh: 1,
            big: true
        })
    ));
    a.update(Action::Submit);
    // Naming: letters, digits and q are text.
    for c in ['q', '3', 'k', '?'] {
        assert!(
            matches!(act(&a, key(KeyCode::Char(c))), Some(Action::TypeChar(x)) if x == c),
            "{c}"
        );
    }
    assert!(matches!(act(&a, key(KeyCode::Enter)), Some(Action::Submit)));
    assert!(matches!(act(&a, ctrl_c), Some(Action::ForceQuit)));

    let mut a = editing_app();
    assert!(matches!(
        act(&a, key(KeyCode::Right)),
        Some(Action::MoveCircle {
            dx: 1,
            dy: 0,
            big: false
        })
    ));
    assert!(matches!(
        act(&a, key(KeyCode::Tab)),
        Some(Action::CycleCircle(1))
    ));
    assert!(matches!(
        act(&a, key(KeyCode::Enter)),
        Some(Action::ConfirmLabels)
    ));
    assert!(matches!(
        act(&a, key(KeyCode::Char('u'))),
        Some(Action::Undo)
    ));
    a.update(Action::DeleteCircle);
    a.update(Action::Quit);
    // A question takes y and n only.
    assert!(matches!(
        act(&a, key(KeyCode::Char('y'))),
        Some(Action::Yes)
    ));
    assert!(matches!(act(&a, key(KeyCode::Esc)), Some(Action::No)));
    assert!(act(&a, key(KeyCode::Char('k'))).is_none());

    let mut a = app();
    a.update(Action::Show(Screen::Models));
    assert!(matches!(
        act(&a, key(KeyCode::Char('p'))),
        Some(Action::Promote)
    ));
    assert!(matches!(
        act(&a, key(KeyCode::Char('b'))),
        Some(Action::Rollback)
    ));
    a.update(Action::Show(Screen::Training));
    assert!(matches!(
        act(&a, key(KeyCode::Char('t'))),
        Some(Action::StartTraining)
    ));
    a.update(Action::ToggleHelp);
    assert!(matches!(
        act(&a, key(KeyCode::Char('x'))),
        Some(Action::ToggleHelp)
    ));
}

/// A station whose runs go to the plant's worker: `t` queues, and the station may queue
/// again (nothing trains here, so nothing is "already training").
#[test]
fn a_queued_run_frees_the_training_key() {
    let mut a = app();
    a.update(Action::Show(Screen::Training));
    assert!(matches!(
        a.update(Action::StartTraining)[..],
        [Effect::StartTraining { .. }]
    ));
    a.update(Action::Msg(Msg::Engine(EngineEvent::JobQueued {
        run_id: 12,
        iterations: 4000,
        origin: Origin::Tui,
    })));
    assert!(!a.training.starting && !a.training.running);
    assert!(
        a.training.last.contains("run 12 is queued"),
        "{}",
        a.training.last
    );
    a.update(Action::Msg(Msg::Engine(EngineEvent::RunChanged {
        run_id: 12,
        status: crate::store::RunStatus::Running,
    })));
    assert!(
        a.training.last.contains("worker: running"),
        "{}",
        a.training.last
    );
    assert!(matches!(
        a.update(Action::StartTraining)[..],
        [Effect::StartTraining { .. }]
    ));
}

// ---------------------------------------------------------------- screens

const SIZES: [(u16, u16); 2] = [(80, 24), (160, 48)];

fn assert_has(screen: &str, texts: &[&str]) {
    for t in texts {
        assert!(screen.contains(t), "{t:?} missing from\n{screen}");
    }
}

#[test]
fn live_screen_shows_the_frame_instances_model_and_keys() {
    let mut a = app();
    let t0 = Instant::now();
    a.update(live_msg(1, true, t0));
    a.update(live_msg(2, true, t0 + Duration::from_millis(100)));
    for (w, h) in SIZES {
        let s = render(&a, w, h);
        assert_has(
            &s,
            &[
                "1 Live",
                "5 Models",
                "synthetic scenes, seed 7",
                "▀",
                "Prototypes",
                "▶ ■ Widget",
                "model 3",
                "Widget: 2 found",
                "(  65,   55)  0.91",
                "web http://127.0.0.1:8080",
                "10.0 fps",
                "model 3",
                "keep frame",
                "capture prototype",
                "all keys",
            ],
        );
    }
    // Half blocks carry the picture's colours.
    let mut t = Terminal::new(TestBackend::new(80, 24)).unwrap();
    t.draw(|f| ui::draw(f, &a, &mut Graphics::halfblocks()))
        .unwrap();
    let colours: std::collections::HashSet<_> = t
        .backend()
        .buffer()
        .content()
        .iter()
        .filter(|c| c.symbol() == "▀")
        .map(|c| c.fg)
        .collect();
    assert!(colours.len() > 50, "{}", colours.len());

    // Without a segmentation the reason is shown on the frame.
    a.update(live_msg(3, false, t0 + Duration::from_millis(200)));
    assert_has(&render(&a, 80, 24), &["capture one first"]);
    // Before the first frame.
    let a = app();
    assert_has(&render(&a, 80, 24), &["waiting for the first frame"]);
}

#[test]
fn live_screen_says_frozen_fits_long_names_and_shows_an_alert_until_dismissed() {
    let mut a = app();
    a.update(Action::Msg(Msg::Prototypes(vec![proto(
        1,
        "quad_washer_with_a_long_name",
    )])));
    a.update(live_msg(1, true, Instant::now()));
    a.update(Action::ToggleFreeze);
    let stats = LiveStats {
        frames_dropped: 4,
        ..Default::default()
    };
    a.update(Action::Msg(Msg::Live {
        result: live(2, true),
        stats,
        at: Instant::now(),
    }));
    let s = render(&a, 80, 24);
    assert_has(
        &s,
        &[
            "FROZEN",
            "quad_washer_with_a_long…",
            "4 frames skipped: they came",
            "segmented",
            "1 newer result held back",
            "score above 0.50",
        ],
    );
    // Never a name cut without the mark.
    assert!(!s.contains("quad_washer_with_a_lon "), "{s}");
    a.update(Action::Msg(Msg::Failed {
        what: "training".into(),
        error: "there are no confirmed labels".into(),
    }));
    a.update(Action::Show(Screen::Training));
    assert_has(
        &render(&a, 80, 24),
        &[
            "Failed",
            "training: there are no confirmed labels",
            "dismiss",
        ],
    );
    a.update(Action::Dismiss);
    assert!(!render(&a, 80, 24).contains("no confirmed labels"));
}

#[test]
fn a_store_outage_shows_on_every_screen_until_it_ends() {
    let mut a = app();
    let line = "store unreachable for 3 s: the workspace database cannot be reached";
    a.update(Action::Msg(Msg::Store(Some(line.into()))));
    for screen in Screen::ALL {
        a.update(Action::Show(screen));
        assert_has(&render(&a, 100, 24), &["store unreachable for 3 s"]);
    }
    a.update(Action::Msg(Msg::Store(None)));
    let s = render(&a, 100, 24);
    assert!(!s.contains("store unreachable"), "{s}");
    assert_has(&s, &["Live"]);
}

#[test]
fn capture_screen_shows_the_box_and_the_name() {
    let mut a = app();
    a.update(live_msg(1, true, Instant::now()));
    a.update(Action::StartCapture);
    for (w, h) in SIZES {
        assert_has(
            &render(&a, w, h),
            &[
                "Capture · frozen frame",
                "box 53x40 at (53, 40)",
                "arrows: move",
                "Enter: name the part",
                "name / confirm",
            ],
        );
    }
    a.update(Action::Submit);
    for c in "Gear".chars() {
        a.update(Action::TypeChar(c));
    }
    for (w, h) in SIZES {
        assert_has(
            &render(&a, w, h),
            &[
                "class name:",
                "Gear▏",
                "known:",
                "Widget, Bolt",
                "confirm name",
            ],
        );
    }
}

#[test]
fn labels_screen_shows_the_circles_state_and_conflicts() {
    let mut a = app();
    a.update(Action::Show(Screen::Labels));
    assert_has(&render(&a, 80, 24), &["loading"]);
    a.update(Action::Msg(Msg::Queue(vec![])));
    assert_has(&render(&a, 80, 24), &["no kept frames yet"]);

    let mut a = editing_app();
    for (w, h) in SIZES {
        assert_has(
            &render(&a, w, h),
            &[
                "Labels · frame 1/2 · image 10",
                "draft · v4 · conf 0.20",
                "draft by model 3",
                "Widget",
                "( 40, 30) r9",
                "Bolt",
                "confirm",
                "move",
            ],
        );
    }
    a.update(Action::DeleteCircle);
    a.update(Action::ConfirmLabels);
    a.update(Action::Msg(Msg::Conflict(labels(10, 7, &[]))));
    for (w, h) in SIZES {
        assert_has(
            &render(&a, w, h),
            &["changed elsewhere: v7", "r: load theirs", "not saved"],
        );
    }
}

#[test]
fn training_screen_shows_the_gauge_sparklines_and_outcome() {
    let mut a = app();
    a.update(Action::Show(Screen::Training));
    assert_has(
        &render(&a, 80, 24),
        &[
            "idle",
            "next run: 4000 iterations",
            "no run finished",
            "start re-training",
        ],
    );
    a.update(Action::Msg(Msg::Engine(EngineEvent::JobStarted {
        run_id: 8,
        iterations: 4000,
        resumed: false,
        origin: Origin::Tui,
    })));
    // The run names its loss slots (the compare method's terms here).
    a.update(Action::Msg(Msg::Engine(EngineEvent::Training {
        run_id: 8,
        progress: TrainEvent::Started {
            preset: "compare".into(),
            iterations: 4000,
            start_iteration: 0,
            pairs: 0,
            classes: Vec::new(),
            parameters: 1,
            loss_names: ["match", "centre", "needle centre", "offset"].map(String::from),
        },
    })));
    for i in 1..=40u64 {
        a.update(Action::Msg(Msg::Engine(EngineEvent::Training {
            run_id: 8,
            progress: TrainEvent::Iteration {
                iteration: i * 50,
                total: 4000,
                losses: [
                    Some(1.0 / i as f32),
                    Some(0.5 + (i % 3) as f32 * 0.1),
                    Some(0.2),
                    Some(0.05),
                ],
                weights: [1.0; 4],
                total_loss: 1.0,
                similarity_loss: None,
                pickup_px: 3.0,
                iterations_per_second: 2.5,
                eta_seconds: 800.0,
            },
        })));
    }
    for (w, h) in SIZES {
        assert_has(
            &render(&a, w, h),
            &[
                "run 8 training",
                "iteration 2000/4000",
                "2.5 it/s",
                "ETA 13m20s",
                "match",
                "offset",
                "0.025",
                "training 50%",
                "cancel",
            ],
        );
    }
    a.update(Action::Msg(Msg::Models {
        rows: vec![model(4, ModelState::Active), model(3, ModelState::Retired)],
        active: Some(3),
        bundled: false,
        serving: String::new(),
    }));
    a.update(Action::Msg(Msg::Engine(EngineEvent::JobFinished {
        run_id: 8,
        model_id: 4,
        seconds: 1600.0,
    })));
    a.update(Action::Msg(Msg::Engine(EngineEvent::Judged {
        model_id: 4,
        candidate_score: Some(0.61),
        active_score: Some(0.55),
        candidate_metrics: Some(serde_json::json!({"accuracy": 0.61, "switch": 0.7})),
        active_metrics: Some(serde_json::json!({"accuracy": 0.55, "switch": 0.4})),
        validation_frames: 6,
    })));
    a.update(Action::Msg(Msg::Engine(EngineEvent::Promoted {
        model_id: 4,
        previous: Some(3),
        reason: "it scored 0.6100".into(),
        origin: Origin::Engine,
    })));
    for (w, h) in SIZES {
        assert_has(
            &render(&a, w, h),
            &[
                "PROMOTED",
                "model 4",
                "candidate 4",
                "previous 3",
                "accuracy",
                "0.6100",
                "0.5500",
                "switch test",
                "0.7000",
                "0.4000",
            ],
        );
    }
}

#[test]
fn models_screen_marks_the_active_model_and_asks_before_a_swap() {
    let mut a = app();
    a.update(Action::Show(Screen::Models));
    assert_has(&render(&a, 80, 24), &["loading"]);
    a.update(Action::Msg(Msg::Models {
        rows: vec![],
        active: None,
        bundled: true,
        serving: "the bundled model (match, preset match, 1500 iterations)".into(),
    }));
    assert_has(
        &render(&a, 80, 24),
        &[
            "no trained models",
            "Serving now",
            "the bundled model (match, preset",
        ],
    );
    a.update(Action::Msg(Msg::Models {
        rows: vec![
            model(3, ModelState::Candidate),
            model(2, ModelState::Active),
            model(1, ModelState::Retired),
        ],
        active: Some(2),
        bundled: false,
        serving: String::new(),
    }));
    for (w, h) in SIZES {
        assert_has(
            &render(&a, w, h),
            &[
                "Models · active: model 2",
                "candidate",
                "● 2",
                "retired",
                "final_losses 0.310",
                "p promotes it",
                "roll back",
            ],
        );
    }
    a.update(Action::SelectModel(2));
    a.update(Action::Rollback);
    for (w, h) in SIZES {
        assert_has(&render(&a, w, h), &["Roll back to model 1?", "yes", "no"]);
    }
}

#[test]
fn help_lists_every_screens_keys_and_tiny_terminals_do_not_panic() {
    let mut a = editing_app();
    a.update(Action::ToggleHelp);
    for (w, h) in SIZES {
        assert_has(
            &render(&a, w, h),
            &[
                "Keys",
                "Live",
                "keep frame",
                "Capture",
                "move⇄size",
                "Labels",
                "undo",
                "Training",
                "start re-training",
                "Models",
                "promote",
                "Anywhere",
                "Ctrl-C",
            ],
        );
    }
    a.update(Action::ToggleHelp);
    for screen in Screen::ALL {
        a.screen = screen;
        for (w, h) in [(1, 1), (20, 6), (80, 24), (300, 100)] {
            render(&a, w, h);
        }
    }
}

// ---------------------------------------------------------------- effects on a real engine

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn effects_keep_capture_and_save_through_the_engine_with_versions() {
    use crate::engine::{Engine, EngineOptions};
    let home = tempfile::tempdir().unwrap();
    let engine = Engine::open(
        home.path(),
        EngineOptions {
            bundled_model: crate::infer::BundledModel::Off,
            ..Default::default()
        },
    )
    .await
    .unwrap();
    let run = |e: Effect| {
        let engine = engine.clone();
        async move { Runner::execute(&engine, e).await }
    };
    // Capture a prototype from a frame (another frame than the one kept below: a prototype
    // keeps its whole frame).
    let f = frame(160, 120);
    let mut pf = (*f).clone();
    pf.rgb.put_pixel(0, 0, Rgb([1, 2, 3]));
    let pf = Arc::new(pf);
    let msg = run(Effect::Capture {
        name: "Gear".into(),
        frame: pf.clone(),
        crop: CropBox {
            x: 10,
            y: 10,
            width: 40,
            height: 30,
        },
    })
    .await;
    let p = match msg {
        Msg::Captured(p) => p,
        other => panic!("{other:?}"),
    };
    assert_eq!(engine.prototypes().len(), 1);
    // A crop outside the frame is the engine's clear refusal.
    match run(Effect::Capture {
        name: "Gear".into(),
        frame: f.clone(),
        crop: CropBox {
            x: 150,
            y: 10,
            width: 40,
            height: 30,
        },
    })
    .await
    {
        Msg::Failed { error, .. } => assert!(error.contains("does not lie inside"), "{error}"),
        other => panic!("{other:?}"),
    }

    // Keep a frame with draft labels from a segmentation.
    let seg = segmentation(p.class_id, 160, 120);
    let image_id = match run(Effect::KeepFrame {
        frame: f.clone(),
        segmentation: Box::new(seg),
    })
    .await
    {
        Msg::Kept {
            image_id,
            instances,
        } => {
            assert_eq!(instances, 2);
            image_id
        }
        other => panic!("{other:?}"),
    };

    // The queue and the frame, into the app.
    let mut a = App::new(None, (80, 24));
    a.update(Action::Show(Screen::Labels));
    let Msg::Queue(q) = run(Effect::LoadQueue).await else {
        panic!()
    };
    assert_eq!(q.len(), 2, "the kept frame and the prototype image");
    assert_eq!(q[0].id, image_id, "drafts first");
    let fx = a.update(Action::Msg(Msg::Queue(q)));
    let [Effect::LoadFrame(id)] = fx[..] else {
        panic!("{fx:?}")
    };
    let loaded = run(Effect::LoadFrame(id)).await;
    a.update(Action::Msg(loaded));
    let e = a.labels.current.as_ref().unwrap();
    assert_eq!(e.circles.len(), 2);
    assert_eq!(e.frame.width(), 160);

    // The web page saves first; the terminal's save on the old version is a conflict.
    let web = engine
        .save_frame_labels(
            image_id,
            e.base_version,
            &[NewCircle {
                class_id: p.class_id,
                x: 5.0,
                y: 5.0,
                radius: 9.0,
            }],
            LabelState::Draft,
            Origin::Web,
        )
        .await
        .unwrap();
    a.update(Action::DeleteCircle);
    let mut fx = a.update(Action::ConfirmLabels);
    let msg = run(fx.remove(0)).await;
    assert!(matches!(&msg, Msg::Conflict(f) if f.labels_version == web.labels_version));
    a.update(Action::Msg(msg));
    // Reload theirs, bring ours back, save on the new version.
    let fx = a.update(Action::Reload);
    let loaded = run(fx[0].clone()).await;
    a.update(Action::Msg(loaded));
    assert_eq!(a.labels.current.as_ref().unwrap().circles[0].x, 5.0);
    a.update(Action::Undo);
    let mut fx = a.update(Action::ConfirmLabels);
    let msg = run(fx.remove(0)).await;
    let Msg::Saved(saved) = &msg else {
        panic!("{msg:?}")
    };
    assert_eq!(saved.label_state, LabelState::Confirmed);
    assert_eq!(saved.labels.len(), 1);
    assert!(saved.labels.iter().all(|l| l.origin == Origin::Tui));
    let stored = engine.store().frame_labels(image_id).await.unwrap();
    assert_eq!(stored.labels_version, saved.labels_version);

    // Models and training through the engine: none trained, so the list is empty.
    let Msg::Models { rows, active, .. } = run(Effect::LoadModels).await else {
        panic!()
    };
    assert!(rows.is_empty() && active.is_none());
    assert!(matches!(
        run(Effect::CancelTraining).await,
        Msg::Failed { .. }
    ));
    assert!(matches!(run(Effect::Promote(99)).await, Msg::Failed { .. }));
}

/// Prints every screen at 80x24 (`cargo test --release --lib tui::tests::print_screens --
/// --ignored --nocapture`): the README's screenshot comes from here.
#[test]
#[ignore]
fn print_screens() {
    let mut a = app();
    let t0 = Instant::now();
    a.update(live_msg(1, true, t0));
    a.update(live_msg(2, true, t0 + Duration::from_millis(100)));
    a.update(Action::Msg(Msg::Models {
        rows: vec![model(3, ModelState::Active), model(2, ModelState::Retired)],
        active: Some(3),
        bundled: false,
        serving: String::new(),
    }));
    println!("{}", render(&a, 80, 24));
    a.update(Action::StartCapture);
    a.update(Action::Submit);
    println!("{}", render(&a, 80, 24));
    let mut b = editing_app();
    println!("{}", render(&b, 80, 24));
    b.update(Action::Show(Screen::Training));
    println!("{}", render(&b, 80, 24));
    b.update(Action::Show(Screen::Models));
    b.update(Action::Msg(Msg::Models {
        rows: vec![
            model(3, ModelState::Candidate),
            model(2, ModelState::Active),
            model(1, ModelState::Retired),
        ],
        active: Some(2),
        bundled: false,
        serving: String::new(),
    }));
    println!("{}", render(&b, 80, 24));
    b.update(Action::ToggleHelp);
    println!("{}", render(&b, 80, 24));
}

// ---------------------------------------------------------------- the README's screenshot

/// A terminal colour as RGB (the xterm defaults for the named ones).
fn rgb_of(c: ratatui::style::Color, fg: bool) -> [u8; 3] {
    use ratatui::style::Color as C;
    match c {
        C::Rgb(r, g, b) => [r, g, b],
        C::Reset if fg => [220, 220, 220],
        C::Reset => [24, 24, 24],
        C::Black => [0, 0, 0],
        C::Red => [205, 49, 49],
        C::Green => [13, 188, 121],
        C::Yellow => [229, 229, 16],
        C::Blue => [36, 114, 200],
        C::Magenta => [188, 63, 188],
        C::Cyan => [17, 168, 205],
        C::Gray => [200, 200, 200],
        C::DarkGray => [118, 118, 118],
        C::White => [255, 255, 255],
        _ => [160, 160, 160],
    }
}

/// A line from one point to another, in pixels.
type Segment = ((i32, i32), (i32, i32));

/// Draws a ratatui buffer as an image: each cell 9x18 pixels, half blocks as two colour
/// halves, other symbols with the bundled DejaVu Sans (through plotters, as the charts).
fn buffer_png(buf: &ratatui::buffer::Buffer, out: &std::path::Path) {
    use plotters::prelude::*;
    crate::plot::ensure_font();
    let (cw, ch) = (9u32, 18u32);
    let (w, h) = (buf.area.width as u32 * cw, buf.area.height as u32 * ch);
    let mut pixels = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, (w, h)).into_drawing_area();
        let font = ("sans-serif", 15).into_font();
        for y in 0..buf.area.height {
            for x in 0..buf.area.width {
                let cell = &buf[(x, y)];
                let reversed = cell.modifier.contains(ratatui::style::Modifier::REVERSED);
                let (mut fg, mut bg) = (rgb_of(cell.fg, true), rgb_of(cell.bg, false));
                if reversed {
                    std::mem::swap(&mut fg, &mut bg);
                }
                let (x0, y0) = ((x as u32 * cw) as i32, (y as u32 * ch) as i32);
                let rect = |c: [u8; 3], top: i32, bottom: i32| {
                    Rectangle::new(
                        [(x0, top), (x0 + cw as i32, bottom)],
                        RGBColor(c[0], c[1], c[2]).filled(),
                    )
                };
                let mid = y0 + ch as i32 / 2;
                if cell.symbol() == "▀" {
                    root.draw(&rect(fg, y0, mid)).unwrap();
                    root.draw(&rect(bg, mid, y0 + ch as i32)).unwrap();
                    continue;
                }
                root.draw(&rect(bg, y0, y0 + ch as i32)).unwrap();
                let sym = cell.symbol();
                let line = RGBColor(fg[0], fg[1], fg[2]);
                let (cx, right, bottom) = (x0 + cw as i32 / 2, x0 + cw as i32, y0 + ch as i32);
                // Box drawing as lines, so that the frame joins up.
                let segs: &[Segment] = match sym {
                    "─" => &[((x0, mid), (right, mid))],
                    "│" => &[((cx, y0), (cx, bottom))],
                    "┌" => &[((cx, mid), (right, mid)), ((cx, mid), (cx, bottom))],
                    "┐" => &[((x0, mid), (cx, mid)), ((cx, mid), (cx, bottom))],
                    "└" => &[((cx, y0), (cx, mid)), ((cx, mid), (right, mid))],
                    "┘" => &[((cx, y0), (cx, mid)), ((x0, mid), (cx, mid))],
                    _ => &[],
                };
                if !segs.is_empty() {
                    for &(a, b) in segs {
                        root.draw(&PathElement::new(vec![a, b], line)).unwrap();
                    }
                    continue;
                }
                if sym.trim().is_empty() {
                    continue;
                }
                let style = TextStyle::from(font.clone()).color(&line);
                root.draw(&Text::new(sym.to_string(), (x0, y0 + 1), style))
                    .unwrap();
            }
        }
        root.present().unwrap();
    }
    image::RgbImage::from_raw(w, h, pixels)
        .unwrap()
        .save_with_format(out, image::ImageFormat::Png)
        .unwrap();
}

/// Renders the live screen with the bundled model on a synthetic scene and writes the
/// README's screenshot (`cargo test --release --lib tui::tests::readme_screenshot --
/// --ignored`).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore]
async fn readme_screenshot() {
    use crate::data::synth::{render_scene, SynthConfig};
    use crate::engine::{Engine, EngineOptions, PrototypeImage};
    let home = tempfile::tempdir().unwrap();
    let engine = Engine::open(home.path(), EngineOptions::default())
        .await
        .unwrap();
    let cfg = SynthConfig {
        width: 320,
        height: 240,
        needle_share: 0.0,
        depth: true,
    };
    let hay = render_scene(&cfg, 2019, 3);
    // The prototype: the first part of the haystack, cut out with the capture box.
    let o = &hay.objects[0];
    let r = (o.radius * 2.2) as u32;
    let crop = CropBox {
        x: (o.x as u32).saturating_sub(r),
        y: (o.y as u32).saturating_sub(r),
        width: (2 * r).min(320 - (o.x as u32).saturating_sub(r)),
        height: (2 * r).min(240 - (o.y as u32).saturating_sub(r)),
    };
    let frame = Arc::new(Frame {
        rgb: hay.rgb.clone(),
        depth: hay.depth.clone(),
    });
    let p = engine
        .capture_prototype(
            &o.class,
            PrototypeImage::Frame {
                frame: (*frame).clone(),
                crop: Some(crop),
            },
            Origin::Tui,
        )
        .await
        .unwrap();
    let seg = engine.segment_async(frame.clone(), vec![]).await.unwrap();
    let mut a = App::new(Some("http://127.0.0.1:8080".into()), (80, 24));
    a.update(Action::Msg(Msg::Prototypes(engine.prototypes())));
    a.update(Action::Msg(Msg::Camera(Some(
        "synthetic scenes, seed 2019".into(),
    ))));
    a.update(Action::Msg(Msg::Engine(EngineEvent::Ready {
        model_id: None,
        bundled: true,
        interrupted_runs: vec![],
    })));
    let t0 = Instant::now();
    for k in 0..3u64 {
        a.update(Action::Msg(Msg::Live {
            result: Arc::new(LiveResult {
                seq: k + 1,
                frame_id: "synth-2019-3".into(),
                frame: frame.clone(),
                result: Ok(seg.clone()),
            }),
            stats: LiveStats::default(),
            at: t0 + Duration::from_millis(104 * k),
        }));
    }
    a.update(Action::Msg(Msg::Info(format!(
        "captured the prototype of {}: the live view looks for it now",
        p.class_name
    ))));
    let mut t = Terminal::new(TestBackend::new(80, 24)).unwrap();
    t.draw(|f| ui::draw(f, &a, &mut Graphics::halfblocks()))
        .unwrap();
    let out = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/tui-live.png");
    std::fs::create_dir_all(out.parent().unwrap()).unwrap();
    buffer_png(t.backend().buffer(), &out);
    println!("{}", render(&a, 80, 24));
}
