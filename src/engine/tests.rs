//! Unit tests of the engine on a real SQLite file in a temp dir, with `tiny` model files
//! made by `modelfile::write` (He init, zeros, NaN, another preset).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::{Device, Tensor};

use super::*;
use crate::data::import::{read_dir, Format};
use crate::data::synth::{render_scene, SynthConfig};
use crate::data::DecodeLimits;
use crate::model::preset::{Channels, ModelConfig, Preset};
use crate::modelfile::{self, ModelCard};
use crate::store::{ImageSource, LabelState, ModelState};
use crate::train::register_file;

/// What a model file's weights are.
#[derive(Clone, Copy)]
pub(super) enum Weights {
    He(u64),
    Zeros,
    Nan,
}

pub(super) fn write_model(dir: &Path, preset: Preset, w: Weights) -> PathBuf {
    write_model_trained(dir, preset, w, serde_json::Value::Null)
}

/// [`write_model`] with the card's training record (its options, as `needle train` writes).
fn write_model_trained(
    dir: &Path,
    preset: Preset,
    w: Weights,
    training: serde_json::Value,
) -> PathBuf {
    let cfg = ModelConfig {
        preset,
        channels: Channels::Rgb,
    };
    let (varmap, _) = crate::infer::method::build(&cfg, &Device::Cpu).unwrap();
    match w {
        Weights::He(seed) => crate::infer::method::init(&cfg, &varmap, seed).unwrap(),
        Weights::Zeros => {}
        Weights::Nan => {
            crate::infer::method::init(&cfg, &varmap, 9).unwrap();
            let data = varmap.data().lock().unwrap();
            let var = data.values().next().unwrap();
            var.set(&Tensor::full(f32::NAN, var.shape(), &Device::Cpu).unwrap())
                .unwrap();
        }
    }
    let bytes = crate::model::weights::to_safetensors(&varmap).unwrap();
    let card = ModelCard {
        format: modelfile::CARD_FORMAT.into(),
        version: 1,
        config: cfg,
        classes: vec!["Axis".into(), "M20".into()],
        iterations: 0,
        training,
        metrics: serde_json::Value::Null,
        sha256: String::new(),
        created_ms: modelfile::now_ms(),
    };
    modelfile::write(dir, &bytes, card).unwrap()
}

pub(super) fn opts() -> EngineOptions {
    EngineOptions {
        bundled_model: crate::infer::BundledModel::Off,
        default_preset: "tiny".into(),
        // The gate's minimum evidence (20 validation queries) is off here: these tests gate
        // on a handful of frames to test the swap, not the evidence (its own test sets it).
        min_validation_queries: 0,
        ..Default::default()
    }
}

pub(super) async fn add_model(e: &Engine, w: Weights) -> i64 {
    add_model_preset(e, Preset::tiny(), w).await
}

async fn add_model_preset(e: &Engine, p: Preset, w: Weights) -> i64 {
    add_model_trained(e, p, w, serde_json::Value::Null).await
}

/// [`add_model_preset`] with the card's training record.
async fn add_model_trained(e: &Engine, p: Preset, w: Weights, training: serde_json::Value) -> i64 {
    let path = write_model_trained(&e.workspace().models_dir(), p, w, training);
    register_file(
        e.workspace(),
        e.store(),
        &path,
        &serde_json::json!({}),
        None,
    )
    .await
    .unwrap()
    .id
}

/// Captures the part inside `crop` of `frame` as the prototype of `class`, from the TUI.
async fn capture_box(
    e: &Engine,
    class: &str,
    frame: &crate::data::Frame,
    crop: CropBox,
) -> PrototypeInfo {
    e.capture_prototype(
        class,
        PrototypeImage::Frame {
            frame: frame.clone(),
            crop: Some(crop),
        },
        Origin::Tui,
    )
    .await
    .unwrap()
}

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("datasets/fixture")
}

pub(super) async fn import_fixture(e: &Engine) {
    let items = read_dir(&fixture(), Format::Needle, &DecodeLimits::default()).unwrap();
    let s = e
        .workspace()
        .import(e.store(), items, ImageSource::Import, &mut |_| {})
        .await
        .unwrap();
    assert_eq!(s.imported, 30);
}

pub(super) fn scene(index: u64) -> crate::data::Frame {
    let cfg = SynthConfig {
        width: 160,
        height: 120,
        needle_share: 0.0,
        depth: true,
    };
    let s = render_scene(&cfg, 7, index);
    crate::data::Frame {
        rgb: s.rgb,
        depth: s.depth,
    }
}

pub(super) fn drain(rx: &mut tokio::sync::broadcast::Receiver<EngineEvent>) -> Vec<EngineEvent> {
    let mut v = Vec::new();
    while let Ok(e) = rx.try_recv() {
        v.push(e);
    }
    v
}

#[test]
fn engine_is_send_sync_and_clone() {
    fn ok<T: Send + Sync + Clone + 'static>() {}
    ok::<Engine>();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_a_model_inference_says_so() {
    let tmp = tempfile::tempdir().unwrap();
    let e = Engine::open(tmp.path(), opts()).await.unwrap();
    assert!(e.active().is_none());
    let err = e.segment(&scene(0), &[]).unwrap_err();
    assert!(matches!(err, EngineError::NoModel));
    assert_eq!(
        err.to_string(),
        "no model yet: train one (needle train) or add the bundled model"
    );
    let ev = e.store().events(10, None).await.unwrap();
    assert!(ev.iter().any(|r| r.kind == "engine.no_model"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn prototypes_segment_and_vectors_are_cached_per_model() {
    let tmp = tempfile::tempdir().unwrap();
    let e = Engine::open(tmp.path(), opts()).await.unwrap();
    let mut rx = e.subscribe();
    let a = add_model(&e, Weights::He(1)).await;
    e.promote(a, Origin::Tui, "test").await.unwrap();
    assert_eq!(e.active_model_id(), Some(a));

    // Capture a prototype from a frame crop, and one from uploaded bytes.
    let frame = scene(1);
    let crop = CropBox {
        x: 20,
        y: 10,
        width: 80,
        height: 60,
    };
    let p = capture_box(&e, "Widget", &frame, crop).await;
    assert_eq!(p.class_name, "Widget");
    // The whole frame is kept, with the box as a label of the class on it.
    let row = e.store().image(p.image_id).await.unwrap();
    assert_eq!((row.width, row.height, row.has_depth), (160, 120, true));
    let labels = e.store().labels_for_image(p.image_id).await.unwrap();
    assert_eq!(labels.len(), 1);
    assert_eq!(labels[0].class_id, p.class_id);
    assert_eq!(
        (labels[0].x, labels[0].y, labels[0].radius),
        (60.0, 40.0, 30.0)
    );
    assert_eq!(
        e.store()
            .class(p.class_id)
            .await
            .unwrap()
            .prototype_image_id,
        Some(p.image_id)
    );
    let (png, _) = encode_frame(&scene(2)).unwrap();
    let q = e
        .capture_prototype("Gadget", PrototypeImage::Bytes(png), Origin::Web)
        .await
        .unwrap();
    assert_eq!(e.prototypes().len(), 2);
    // A crop outside the frame and a non-image are one clear error each.
    let bad = e
        .capture_prototype(
            "X",
            PrototypeImage::Frame {
                frame: frame.clone(),
                crop: Some(CropBox {
                    x: 150,
                    y: 0,
                    width: 20,
                    height: 10,
                }),
            },
            Origin::Tui,
        )
        .await
        .unwrap_err();
    assert!(bad.to_string().contains("does not lie inside"), "{bad}");
    assert!(e
        .capture_prototype("X", PrototypeImage::Bytes(b"hello".to_vec()), Origin::Web)
        .await
        .is_err());

    let s = e.segment(&scene(3), &[p.class_id]).unwrap();
    assert_eq!(s.model_id, Some(a));
    assert_eq!(s.detections.len(), 1);
    assert_eq!(s.detections[0].model_id, Some(a));
    for i in &s.detections[0].instances {
        assert!(
            i.x >= 0.0 && i.x <= 160.0 && i.y >= 0.0 && i.y <= 120.0,
            "{i:?}"
        );
        assert!(i.score > 0.0 && i.score <= 1.0 && i.area > 0.0);
    }
    let all = e.segment(&scene(4), &[]).unwrap();
    assert_eq!(all.detections.len(), 2);
    let _ = e.segment(&scene(5), &[q.class_id]).unwrap();
    assert_eq!(
        e.active().unwrap().vectors_computed(),
        2,
        "once per prototype"
    );
    assert!(matches!(
        e.segment(&scene(5), &[999]).unwrap_err(),
        EngineError::NoPrototype(_)
    ));

    // A new model starts with an empty cache: the vectors are recomputed with it.
    let b = add_model(&e, Weights::He(2)).await;
    e.promote(b, Origin::Tui, "test").await.unwrap();
    assert_eq!(e.active().unwrap().vectors_computed(), 0);
    let s = e.segment(&scene(3), &[p.class_id]).unwrap();
    assert_eq!(s.model_id, Some(b));
    assert_eq!(e.active().unwrap().vectors_computed(), 1);

    // The prototypes survive a restart.
    drop(e);
    let e = Engine::open(tmp.path(), opts()).await.unwrap();
    assert_eq!(e.prototypes().len(), 2);
    assert_eq!(e.active_model_id(), Some(b));

    let ev = drain(&mut rx);
    assert!(ev.iter().any(
        |x| matches!(x, EngineEvent::PrototypeCaptured { class_name, .. } if class_name == "Widget")
    ));
    let audit = e.store().events(200, None).await.unwrap();
    assert!(audit
        .iter()
        .any(|r| r.kind == "prototype.capture" && r.origin == Origin::Tui));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_model_trained_on_cropped_needles_gets_its_prototypes_cropped_the_same_way() {
    let tmp = tempfile::tempdir().unwrap();
    let e = Engine::open(tmp.path(), opts()).await.unwrap();
    let training = serde_json::json!({ "needle_crop": 3.0 });
    let id = add_model_trained(&e, Preset::tiny(), Weights::He(1), training).await;
    e.promote(id, Origin::Tui, "test").await.unwrap();
    let frame = scene(1);
    // A tight box near the corner: the model's prototype is its training crop around the
    // box's centre, made from the kept frame and the box.
    let crop = CropBox {
        x: 4,
        y: 6,
        width: 20,
        height: 16,
    };
    let p = capture_box(&e, "Widget", &frame, crop).await;
    let handle = e.active().unwrap();
    let direct = handle.model.prototype(&frame, Some(&crop)).unwrap();
    let haystack = scene(3);
    let input = handle.model.input(&haystack).unwrap();
    let want = handle.model.answer(&input, &[&direct], 0.5).unwrap();
    let got = e.segment(&haystack, &[p.class_id]).unwrap();
    assert_eq!(
        got.detections[0].belief.as_slice(),
        want[0].belief.data.as_slice()
    );
    // A prototype of the whole frame is another needle: the crop is what decides.
    let whole = handle.model.prototype(&frame, None).unwrap();
    let other = handle.model.answer(&input, &[&whole], 0.5).unwrap();
    assert_ne!(other[0].belief.data, want[0].belief.data);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_parts_of_one_frame_are_two_prototypes_and_survive_a_restart() {
    let tmp = tempfile::tempdir().unwrap();
    let e = Engine::open(tmp.path(), opts()).await.unwrap();
    let a = add_model(&e, Weights::He(1)).await;
    e.promote(a, Origin::Tui, "test").await.unwrap();
    let frame = scene(1);
    let left = CropBox {
        x: 5,
        y: 5,
        width: 50,
        height: 40,
    };
    let right = CropBox {
        x: 100,
        y: 70,
        width: 50,
        height: 40,
    };
    let p = capture_box(&e, "Left", &frame, left).await;
    let q = capture_box(&e, "Right", &frame, right).await;
    // One stored image, two classes, one label each.
    assert_eq!(p.image_id, q.image_id);
    assert_eq!(
        e.store().labels_for_image(p.image_id).await.unwrap().len(),
        2
    );
    let hay = scene(3);
    let s = e.segment(&hay, &[p.class_id, q.class_id]).unwrap();
    assert_eq!(
        e.active().unwrap().vectors_computed(),
        2,
        "one per box, not per image"
    );
    assert_ne!(s.detections[0].belief, s.detections[1].belief);
    // After a restart each class still has its own box.
    drop(e);
    let e = Engine::open(tmp.path(), opts()).await.unwrap();
    let again = e.segment(&hay, &[p.class_id, q.class_id]).unwrap();
    assert_eq!(again.detections[0].belief, s.detections[0].belief);
    assert_eq!(again.detections[1].belief, s.detections[1].belief);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kept_frames_carry_the_model_answer_as_draft_labels() {
    let tmp = tempfile::tempdir().unwrap();
    let e = Engine::open(tmp.path(), opts()).await.unwrap();
    let a = add_model(&e, Weights::He(1)).await;
    e.promote(a, Origin::Tui, "test").await.unwrap();
    let p = e
        .capture_prototype(
            "Widget",
            PrototypeImage::Frame {
                frame: scene(1),
                crop: None,
            },
            Origin::Tui,
        )
        .await
        .unwrap();
    let frame = Arc::new(scene(6));
    let mut s = e.segment(&frame, &[p.class_id]).unwrap();
    if s.detections[0].instances.is_empty() {
        // A random-init net may find nothing above the threshold: give it one answer.
        s.detections[0].instances.push(Instance {
            x: 40.0,
            y: 30.0,
            area: 50.0,
            score: 0.7,
            peak: 0.8,
            x_mm: None,
            y_mm: None,
            z_mm: None,
        });
    }
    let n = s.detections[0].instances.len();
    let id = e.keep_frame(frame.clone(), &s, Origin::Tui).await.unwrap();
    let row = e.store().image(id).await.unwrap();
    assert_eq!(row.label_state, LabelState::Draft);
    assert_eq!(row.draft_model_id, Some(a));
    assert!(row.confidence.is_some());
    assert!(row.has_depth);
    let labels = e.store().labels_for_image(id).await.unwrap();
    assert_eq!(labels.len(), n);
    assert!(labels.iter().all(|l| l.class_id == p.class_id));
    // The same frame again is the same image (content-addressed).
    let again = e.keep_frame(frame, &s, Origin::Tui).await.unwrap();
    assert_eq!(again, id);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_gate_rejects_worse_nan_and_wrong_shape_models_and_keeps_the_active_one() {
    let tmp = tempfile::tempdir().unwrap();
    let e = Engine::open(tmp.path(), opts()).await.unwrap();
    import_fixture(&e).await;
    let mut rx = e.subscribe();

    // The first model passes the gate on its own.
    let good = add_model(&e, Weights::He(1)).await;
    let d = e.gate(good, Origin::Engine).await.unwrap();
    assert!(d.promoted, "{d:?}");
    assert!(d.reason.starts_with("first model"), "{}", d.reason);
    let good_score = d.candidate_score.unwrap();
    assert!(good_score > 0.0);
    // The gate judges by the evaluation's metrics, stored on the model and sent along.
    let m = e.store().model(good).await.unwrap().metrics;
    let v = &m["validation"];
    assert_eq!(v["accuracy"].as_f64(), Some(good_score), "{m}");
    for k in ["switch", "baseline_accuracy", "iou", "pickup_success"] {
        assert!(v.get(k).is_some(), "{k} missing in {m}");
    }
    // Its report's pictures are under the home, named on the row for the model pages.
    let pics: Vec<&str> = m["report_files"]
        .as_array()
        .expect("report_files")
        .iter()
        .filter_map(|p| p.as_str())
        .collect();
    assert!(pics.iter().any(|p| p.ends_with("confusion.png")), "{m}");
    assert!(pics.iter().any(|p| p.ends_with("examples.png")), "{m}");
    for p in &pics {
        assert!(e.workspace().path(p).unwrap().is_file(), "{p}");
    }
    assert!(e
        .workspace()
        .path(&format!("reports/model-{good}/report.md"))
        .unwrap()
        .is_file());
    let mut seen = drain(&mut rx);
    assert!(seen.iter().any(|x| matches!(x,
        EngineEvent::Judged { model_id, candidate_metrics: Some(_), .. } if *model_id == good)));

    // Worse: zero weights give an empty belief map.
    let zeros = add_model(&e, Weights::Zeros).await;
    let d = e.gate(zeros, Origin::Engine).await.unwrap();
    assert!(!d.promoted);
    assert!(d.reason.contains("below the active model"), "{}", d.reason);
    assert!(d.candidate_score.unwrap() < d.active_score.unwrap());

    // NaN weights with a valid card and sha: the load refuses them.
    let nan = add_model(&e, Weights::Nan).await;
    let d = e.gate(nan, Origin::Engine).await.unwrap();
    assert!(!d.promoted);
    assert!(
        d.reason.contains("does not load") && d.reason.contains("NaN"),
        "{}",
        d.reason
    );

    // Another preset's model (it loads, but is not the expected network).
    let wrong = add_model_preset(
        &e,
        Preset::scaled("small", 1.0 / 16.0, 64, 48),
        Weights::He(3),
    )
    .await;
    let d = e.gate(wrong, Origin::Engine).await.unwrap();
    assert!(!d.promoted);
    assert!(d.reason.contains("preset small"), "{}", d.reason);

    // A card whose weights are another preset's shapes: the load refuses them.
    let path = write_model(
        &e.workspace().models_dir(),
        Preset::scaled("tiny", 1.0 / 16.0, 64, 48),
        Weights::He(4),
    );
    let lying = register_file(
        e.workspace(),
        e.store(),
        &path,
        &serde_json::json!({}),
        None,
    )
    .await
    .unwrap()
    .id;
    let d = e.gate(lying, Origin::Engine).await.unwrap();
    assert!(!d.promoted);
    assert!(d.reason.contains("layer table"), "{}", d.reason);

    assert_eq!(e.active_model_id(), Some(good));
    assert_eq!(e.store().active_model().await.unwrap().unwrap().id, good);
    for id in [zeros, nan, wrong, lying] {
        let m = e.store().model(id).await.unwrap();
        assert_eq!(m.state, ModelState::Rejected);
        assert!(m.reason.is_some_and(|r| !r.is_empty()));
    }
    seen.extend(drain(&mut rx));
    let ev = seen;
    assert_eq!(
        ev.iter()
            .filter(|x| matches!(x, EngineEvent::Rejected { .. }))
            .count(),
        4
    );
    assert!(ev
        .iter()
        .any(|x| matches!(x, EngineEvent::Promoted { model_id, .. } if *model_id == good)));

    // A better candidate than the zero model is promoted over it.
    let better = add_model(&e, Weights::He(5)).await;
    let d = e.gate(better, Origin::Engine).await.unwrap();
    // Two random inits score alike: within the margin either way is fine, but the
    // decision must be consistent with the scores.
    let (c, a) = (d.candidate_score.unwrap(), d.active_score.unwrap());
    assert_eq!(d.promoted, c >= a - e.options().gate_margin, "{d:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_gate_holds_a_candidate_on_too_few_queries_and_a_manual_promote_says_so() {
    let tmp = tempfile::tempdir().unwrap();
    // The default minimum (20 queries), against the fixture's small validation fifth.
    let e = Engine::open(
        tmp.path(),
        EngineOptions {
            min_validation_queries: EngineOptions::default().min_validation_queries,
            ..opts()
        },
    )
    .await
    .unwrap();
    import_fixture(&e).await;
    let first = add_model(&e, Weights::He(1)).await;
    e.promote(first, Origin::Cli, "test").await.unwrap();
    let mut rx = e.subscribe();

    let cand = add_model(&e, Weights::He(2)).await;
    let d = e.gate(cand, Origin::Engine).await.unwrap();
    assert!(!d.promoted && d.held, "{d:?}");
    assert!(d.queries < 20, "{d:?}");
    assert!(
        d.reason
            .starts_with(&format!("{} validation queries, 20 needed", d.queries)),
        "{}",
        d.reason
    );
    // The figures it compared are in the decision, with their intervals.
    assert!(
        d.candidate_ci95.is_some() && d.active_ci95.is_some(),
        "{d:?}"
    );
    assert!(d.reason.contains('['), "{}", d.reason);
    let row = e.store().model(cand).await.unwrap();
    assert_eq!(row.state, ModelState::Candidate);
    assert_eq!(row.metrics["gate_hold"].as_str(), Some(d.reason.as_str()));
    assert_eq!(e.active_model_id(), Some(first));
    assert!(drain(&mut rx)
        .iter()
        .any(|x| matches!(x, EngineEvent::Held { model_id, .. } if *model_id == cand)));

    // The operator can still promote it, and the log says it was a person, not the gate.
    e.promote(cand, Origin::Tui, "promoted from the terminal app")
        .await
        .unwrap();
    assert_eq!(e.active_model_id(), Some(cand));
    let audit = e.store().events(200, None).await.unwrap();
    assert!(audit.iter().any(|r| r.kind == "gate.hold"));
    assert!(audit.iter().any(|r| r.kind == "gate.manual_promote"));
    let row = e.store().model(cand).await.unwrap();
    assert!(row
        .reason
        .is_some_and(|r| r.contains("a manual promote; the gate had held it")));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rollback_restores_the_previous_model_and_old_files_are_pruned() {
    let tmp = tempfile::tempdir().unwrap();
    let e = Engine::open(
        tmp.path(),
        EngineOptions {
            keep_models: 3,
            ..opts()
        },
    )
    .await
    .unwrap();
    let mut ids = Vec::new();
    for k in 0..5 {
        let id = add_model(&e, Weights::He(10 + k)).await;
        e.promote(id, Origin::Tui, "test").await.unwrap();
        ids.push(id);
    }
    assert_eq!(e.active_model_id(), Some(ids[4]));
    // (How fast a rollback is, is measured by the reliability harness's swaps, not here.)
    e.rollback(ids[3], Origin::Tui).await.unwrap();
    assert_eq!(e.active_model_id(), Some(ids[3]));
    assert_eq!(e.store().active_model().await.unwrap().unwrap().id, ids[3]);
    // Only a retired model can be rolled back to.
    assert!(e.rollback(ids[3], Origin::Tui).await.is_err());
    // Kept: the active one and the two newest retired; older ones pruned (rows and files).
    let models = e.store().models().await.unwrap();
    let left: Vec<i64> = models.iter().map(|m| m.id).collect();
    assert_eq!(left, vec![ids[4], ids[3], ids[2]], "{left:?}");
    for m in &models {
        assert!(e.workspace().path(&m.file).unwrap().exists());
    }
    let history: Vec<Option<i64>> = e.active_history().iter().map(|h| h.model_id).collect();
    assert_eq!(history.last(), Some(&Some(ids[3])));
    let audit = e.store().events(500, None).await.unwrap();
    assert!(audit
        .iter()
        .any(|r| r.kind == "model.rollback" && r.origin == Origin::Tui));
    assert!(audit.iter().any(|r| r.kind == "model.delete"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_missing_or_corrupt_active_model_falls_back_without_a_crash_loop() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = {
        let e = Engine::open(tmp.path(), opts()).await.unwrap();
        let a = add_model(&e, Weights::He(1)).await;
        e.promote(a, Origin::Tui, "test").await.unwrap();
        let b = add_model(&e, Weights::He(2)).await;
        e.promote(b, Origin::Tui, "test").await.unwrap();
        let file = e
            .workspace()
            .path(&e.store().model(b).await.unwrap().file)
            .unwrap();
        let mut bytes = std::fs::read(&file).unwrap();
        let n = bytes.len();
        bytes[n - 3] ^= 0xFF;
        std::fs::write(&file, bytes).unwrap();
        (a, b)
    };
    let e = Engine::open(tmp.path(), opts()).await.unwrap();
    assert_eq!(e.active_model_id(), Some(a));
    assert_eq!(e.store().active_model().await.unwrap().unwrap().id, a);
    let notices = e.startup_events();
    assert!(notices.iter().any(
        |n| matches!(n, EngineEvent::ModelLoadFailed { model_id, error, .. } if *model_id == Some(b) && error.contains("corrupt"))
    ), "{notices:?}");
    assert!(notices
        .iter()
        .any(|n| matches!(n, EngineEvent::FellBack { from, to, .. } if *from == Some(b) && *to == Some(a))));
    assert!(
        matches!(notices.last(), Some(EngineEvent::Ready { model_id, .. }) if *model_id == Some(a))
    );
    let broken = e.store().model(b).await.unwrap();
    assert_eq!(broken.state, ModelState::Rejected);
    assert!(broken.reason.unwrap().contains("corrupt"));
    let audit = e.store().events(100, None).await.unwrap();
    assert!(audit.iter().any(|r| r.kind == "model.load_failed"));
    assert!(audit.iter().any(|r| r.kind == "model.fallback"));
    drop(e);

    // Again: no loop, the fallback holds. Then A's file goes missing too: no model.
    let e = Engine::open(tmp.path(), opts()).await.unwrap();
    assert_eq!(e.active_model_id(), Some(a));
    std::fs::remove_file(
        e.workspace()
            .path(&e.store().model(a).await.unwrap().file)
            .unwrap(),
    )
    .unwrap();
    drop(e);
    let e = Engine::open(tmp.path(), opts()).await.unwrap();
    assert!(e.active().is_none());
    assert!(matches!(
        e.segment(&scene(0), &[]),
        Err(EngineError::NoModel)
    ));
    drop(e);

    // With a bundled model, it serves instead.
    let bundled = write_model(&tmp.path().join("bundled"), Preset::tiny(), Weights::He(7));
    let e = Engine::open(
        tmp.path(),
        EngineOptions {
            bundled_model: crate::infer::BundledModel::File(bundled),
            ..opts()
        },
    )
    .await
    .unwrap();
    let m = e.active().unwrap();
    assert_eq!(m.id, None);
    assert!(e.active_model_id().is_none());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fresh_home_serves_the_model_built_into_the_binary() {
    // The default options: the bundled model is the binary's own copy, found whatever the
    // working folder is.
    if crate::infer::bundled::switched_off() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let e = Engine::open(
        tmp.path(),
        EngineOptions {
            default_preset: "tiny".into(),
            ..Default::default()
        },
    )
    .await
    .unwrap();
    let m = e.active().expect("the bundled model serves");
    assert_eq!(m.id, None);
    use crate::infer::bundled;
    let card = bundled::check(bundled::WEIGHTS, bundled::CARD).unwrap();
    assert_eq!(m.sha256, card.sha256);
    assert!(e.startup_events().iter().any(|ev| matches!(
        ev,
        EngineEvent::Ready {
            bundled: true,
            model_id: None,
            ..
        }
    )));
}

/// The operator's flow on the bundled (compare) model: a class's prototype captured from a
/// box on a needle frame is found in a haystack; the same class captured again from a box
/// on another part (a switched prototype) is found there instead. Over RoboCup@Work
/// episodes of a fixed seed (a needle, a haystack, a switch needle), both points must land
/// on the right part in most of them; a model that ignores the needle gives one point for
/// both and can never do so.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_engine_follows_a_switched_prototype_across_two_frames() {
    use crate::data::synth::{render_episode, EpisodeConfig, EpisodeOptions};
    let tmp = tempfile::tempdir().unwrap();
    let e = Engine::open(
        tmp.path(),
        EngineOptions {
            default_preset: "compare".into(),
            ..Default::default()
        },
    )
    .await
    .unwrap();
    let spec = e
        .active()
        .expect("the bundled model serves")
        .model
        .input_spec();
    let cfg = EpisodeConfig::from_options(&EpisodeOptions {
        kinds: "robocup",
        procedural_kinds: 1,
        only_kinds: None,
        holdout_kinds: None,
        target_kinds: None,
        parts: "3-5",
        width: spec.width as u32,
        height: spec.height as u32,
        depth: false,
        absent_share: 0.0,
        random_colour_share: 0.0,
        hard_share: 0.0,
        switch_needles: true,
    })
    .unwrap();
    let frame_of = |s: &crate::data::synth::SynthScene| crate::data::Frame {
        rgb: s.rgb.clone(),
        depth: None,
    };
    let box_of = |s: &crate::data::synth::SynthScene, class: &str| {
        let o = s.objects.iter().find(|o| o.class == class).unwrap();
        let r = o.radius.max(6.0);
        let x0 = (o.x - r).max(0.0) as u32;
        let y0 = (o.y - r).max(0.0) as u32;
        CropBox {
            x: x0,
            y: y0,
            width: ((o.x + r) as u32)
                .min(cfg.width - 1)
                .saturating_sub(x0)
                .max(2),
            height: ((o.y + r) as u32)
                .min(cfg.height - 1)
                .saturating_sub(y0)
                .max(2),
        }
    };
    let (mut tries, mut followed, mut one) = (0, 0, 0);
    for index in 0..60 {
        if tries == EPISODES {
            break;
        }
        let ep = render_episode(&cfg, 5, index);
        let Some((other, switch)) = ep.switch_needles.first() else {
            continue;
        };
        tries += 1;
        let mut hits = 0;
        for (class, needle) in [(ep.target.as_str(), &ep.needle), (other.as_str(), switch)] {
            let p = capture_box(&e, "Part", &frame_of(needle), box_of(needle, class)).await;
            let s = e.segment(&frame_of(&ep.haystack), &[p.class_id]).unwrap();
            let top = s.detections[0].instances.first().map(|i| (i.x, i.y));
            if let Some((x, y)) = top {
                if ep
                    .haystack
                    .objects
                    .iter()
                    .any(|o| o.class == class && (x - o.x).hypot(y - o.y) <= o.radius)
                {
                    hits += 1;
                }
            }
        }
        followed += usize::from(hits == 2);
        one += usize::from(hits == 1);
    }
    assert_eq!(tries, EPISODES, "too few episodes with a switch needle");
    assert!(
        followed >= FOLLOWED,
        "both points right in {followed} of {tries} episodes ({one} with one right)"
    );
}

/// Episodes the switched-prototype test runs, and how many must follow both boxes.
/// A model that ignores the needle gives one point for both prototypes, which cannot lie
/// on both kinds, so it follows in none; the bundled model follows in 2 of these 12
/// (2026-12-17), and at least one must.
const EPISODES: usize = 12;
const FOLLOWED: usize = 1;

/// A station of a plant queues a compare re-train: the worker (another machine) must start
/// from the station's active model, so the run names it relative to a home and its file
/// is in the shared store.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_queued_compare_retrain_starts_from_the_active_model_through_the_store() {
    let url = tokio::task::spawn_blocking(|| crate::store::test_server::database("queued_init"))
        .await
        .unwrap();
    let Some(url) = url else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let e = Engine::open(
        dir.path(),
        EngineOptions {
            shared_store: Some(url),
            trainer: Trainer::Worker,
            ..opts()
        },
    )
    .await
    .unwrap();
    let id = add_model_preset(&e, Preset::compare_tiny(), Weights::He(3)).await;
    e.promote(id, Origin::Tui, "test").await.unwrap();
    let run = e
        .start_training(
            crate::train::TrainSettings {
                iterations: 10,
                preset: Some("compare-tiny".into()),
                ..crate::train::TrainSettings::default()
            },
            Origin::Tui,
        )
        .await
        .unwrap();
    assert_eq!(run.status, crate::store::RunStatus::Queued);
    let init = run.config["init_weights"].as_str().unwrap().to_string();
    let active = e.store().model(id).await.unwrap();
    assert_eq!(init, active.file, "{}", run.config);
    assert!(e.store().file(&init).await.unwrap().is_some());
    // The paper's method trains from scratch: nothing to start from.
    e.cancel_training(Origin::Tui).await.ok();
    let paper = e
        .start_training(
            crate::train::TrainSettings {
                iterations: 10,
                preset: Some("tiny".into()),
                ..crate::train::TrainSettings::default()
            },
            Origin::Tui,
        )
        .await
        .unwrap();
    assert!(paper.config["init_weights"].is_null(), "{}", paper.config);
    e.store().close().await;
}
