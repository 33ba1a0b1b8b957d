//! The measuring code on hand-made cases whose answers are known: a model that copies the
//! truth scores 1.0, a model that ignores the needle scores exactly its own baseline.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor};

use super::*;
use crate::domain::geometry::class_map;
use crate::domain::Circle;
use crate::eval::controls::ControlFigure;
use crate::eval::protocol::{holdout_protocol, ProtocolOptions};
use crate::model::preset::Channels;

const W: usize = 48;
const H: usize = 36;

fn circle(class: u32, x: f32, y: f32) -> Circle {
    Circle {
        class: ClassId(class),
        x,
        y,
        radius: 4.0,
    }
}

/// One colour per class, far apart in every channel's 4 bins.
const CLASS_COLOURS: [[u8; 3]; 5] = [
    [230, 20, 20],
    [20, 230, 20],
    [20, 20, 230],
    [230, 230, 20],
    [20, 230, 230],
];

fn scene(id: &str, circles: Vec<Circle>, with_mask: bool) -> EvalScene {
    let instances = with_mask.then(|| {
        let mut owner = vec![0u8; W * H];
        for (k, c) in circles.iter().enumerate() {
            let m = crate::domain::geometry::disk_mask(c, W, H);
            for (o, v) in owner.iter_mut().zip(&m.data) {
                if *v > 0.0 {
                    *o = k as u8 + 1;
                }
            }
        }
        owner
    });
    // Grey, each part's circle in its class's colour (what the histogram matcher sees).
    let mut rgb = vec![128u8; W * H * 3];
    for c in &circles {
        let m = crate::domain::geometry::disk_mask(c, W, H);
        let colour = CLASS_COLOURS[c.class.index()];
        for (i, v) in m.data.iter().enumerate() {
            if *v > 0.0 {
                rgb[3 * i..3 * i + 3].copy_from_slice(&colour);
            }
        }
    }
    EvalScene {
        id: id.into(),
        input: Input::from_tensor(
            Tensor::zeros((1, 3, 1, 1), DType::F32, &Device::Cpu).unwrap(),
            (0.5, 0.5),
        ),
        rgb,
        width: W,
        height: H,
        depth_cm: vec![Some(60.0); circles.len()],
        circles,
        instances,
        scale: (0.5, 0.5),
    }
}

/// 5 classes; 0 and 1 held out. Needles: two of each class. Haystacks: three.
fn data() -> (Vec<EvalScene>, ClassTable) {
    let mut v = Vec::new();
    for k in 0..5u32 {
        for n in 0..2 {
            v.push(scene(
                &format!("n{k}{n}"),
                vec![circle(k, 24.0, 18.0)],
                false,
            ));
        }
    }
    v.push(scene(
        "h0",
        vec![
            circle(0, 8.0, 8.0),
            circle(1, 30.0, 8.0),
            circle(2, 20.0, 26.0),
        ],
        true,
    ));
    v.push(scene(
        "h1",
        vec![
            circle(2, 8.0, 8.0),
            circle(0, 38.0, 28.0),
            circle(3, 30.0, 8.0),
            circle(1, 10.0, 28.0),
        ],
        false,
    ));
    v.push(scene(
        "h2",
        vec![
            circle(4, 8.0, 8.0),
            circle(1, 38.0, 8.0),
            circle(0, 24.0, 28.0),
            circle(4, 40.0, 28.0),
        ],
        true,
    ));
    (
        v,
        ClassTable::new((0..5).map(|k| format!("C{k}")).collect()),
    )
}

fn setup(needles_per_query: usize) -> (BTreeMap<usize, EvalScene>, Protocol, ClassTable) {
    let (v, classes) = data();
    let infos: Vec<Vec<ClassId>> = v.iter().map(|s| s.classes()).collect();
    let opts = ProtocolOptions {
        needles_per_query,
        ..Default::default()
    };
    let p = holdout_protocol(&infos, &[ClassId(0), ClassId(1)], 1, &opts, &classes).unwrap();
    (v.into_iter().enumerate().collect(), p, classes)
}

/// Copies the truth: the needle vector is the one-hot of its class, the gated map is the
/// haystack's mask of that class, the ungated map every part.
struct Oracle;

impl Segmenter for Oracle {
    fn prototypes(&self, needles: &[&EvalScene]) -> Result<Vec<Prototype>, EvalError> {
        needles
            .iter()
            .map(|s| {
                let mut v = vec![0.0; 5];
                v[s.circles[0].class.index()] = 1.0;
                Ok(Prototype::from_vector(v)?)
            })
            .collect()
    }
    fn maps(&self, hs: &[&EvalScene], ps: &[&Prototype]) -> Result<Vec<Map>, EvalError> {
        hs.iter()
            .zip(ps)
            .map(|(h, p)| {
                let k = p.vector()?.iter().position(|&x| x > 0.5).unwrap() as u32;
                Ok(target_mask(&h.circles, W, H, |c| c == ClassId(k)))
            })
            .collect()
    }
    fn baselines(&self, hs: &[&EvalScene]) -> Result<Vec<Map>, EvalError> {
        Ok(hs
            .iter()
            .map(|h| target_mask(&h.circles, W, H, |_| true))
            .collect())
    }
}

/// Ignores the needle: always lights class 2 where present, else the first part.
struct Blind;

impl Blind {
    fn map(h: &EvalScene) -> Map {
        let want = if h.classes().contains(&ClassId(2)) {
            ClassId(2)
        } else {
            h.circles[0].class
        };
        let mut m = target_mask(&h.circles, W, H, |c| c == want);
        // a faint glow elsewhere, so the map is not binary
        for v in m.data.iter_mut() {
            *v = v.max(0.05);
        }
        m
    }
}

impl Segmenter for Blind {
    fn prototypes(&self, needles: &[&EvalScene]) -> Result<Vec<Prototype>, EvalError> {
        needles
            .iter()
            .map(|_| Ok(Prototype::from_vector(vec![1.0, 0.0])?))
            .collect()
    }
    fn maps(&self, hs: &[&EvalScene], _: &[&Prototype]) -> Result<Vec<Map>, EvalError> {
        Ok(hs.iter().map(|h| Blind::map(h)).collect())
    }
    fn baselines(&self, hs: &[&EvalScene]) -> Result<Vec<Map>, EvalError> {
        Ok(hs.iter().map(|h| Blind::map(h)).collect())
    }
}

#[test]
fn a_model_that_copies_the_truth_scores_one() {
    let (scenes, p, classes) = setup(2);
    let out = evaluate(&Oracle, &scenes, &p, &classes, &EvalOptions::default()).unwrap();
    let r = &out.report;
    let g = r.one_shot.as_ref().unwrap();
    assert_eq!(g.queries, 12); // 3 haystacks x 2 held-out kinds x 2 needles
    assert_eq!(g.accuracy, Some(1.0));
    assert_eq!(g.accuracy_code, Some(1.0));
    assert!((g.soft_iou.unwrap() - 1.0).abs() < 1e-9);
    assert!((g.hard_iou.unwrap() - 1.0).abs() < 1e-9);
    assert_eq!(g.mask_queries, 8);
    assert!((g.soft_iou_mask.unwrap() - 1.0).abs() < 1e-9);
    assert!(g.pickup_px.unwrap() < 1e-4, "{:?}", g.pickup_px);
    assert_eq!(g.pickup_success, Some(1.0));
    assert_eq!(g.point_hit, Some(1.0));
    let k = r.known.as_ref().unwrap();
    assert_eq!(k.accuracy, Some(1.0));
    assert_eq!(r.switch.share, Some(1.0));
    assert_eq!(r.switch.all_hit_share, Some(1.0));
    assert_eq!(r.switch.gated.queries as usize, r.counts.queries);
    // The ungated map lights every part: the paper's rule cannot pick one class.
    assert_eq!(g.baseline_accuracy, Some(0.0));
    assert_eq!(r.retrieval.held_out.as_ref().unwrap().share, Some(1.0));
    assert_eq!(r.retrieval.all.share, Some(1.0));
    // confusion: only the diagonal
    for (i, row) in g.confusion.matrix.iter().enumerate() {
        for (j, &v) in row.iter().enumerate() {
            assert!(i == j || v == 0);
        }
    }
    let c0 = g.per_class.iter().find(|c| c.class == "C0").unwrap();
    assert_eq!(
        (c0.precision, c0.recall, c0.support),
        (Some(1.0), Some(1.0), 6)
    );
    assert!(!out.examples.is_empty() && out.examples.len() <= 6);
    // metrics.json has no NaN and names every definition
    let json = serde_json::to_string(r).unwrap();
    assert!(!json.contains("NaN"));
    for key in [
        "accuracy",
        "baseline_accuracy",
        "switch",
        "retrieval",
        "pickup_success",
    ] {
        assert!(r.definitions.contains_key(key), "{key}");
    }
}

#[test]
fn a_needle_ignoring_model_scores_exactly_its_baseline() {
    let (scenes, p, classes) = setup(1);
    let out = evaluate(
        &Blind,
        &scenes,
        &p,
        &classes,
        &EvalOptions {
            batch: 3,
            ..Default::default()
        },
    )
    .unwrap();
    let r = &out.report;
    for g in [r.one_shot.as_ref().unwrap(), r.known.as_ref().unwrap()] {
        assert_eq!(g.accuracy, g.baseline_accuracy);
        assert_eq!(g.accuracy_code, g.baseline_accuracy_code);
        assert_eq!(g.point_hit, g.baseline_point_hit);
        assert_eq!(g.gap, Some(0.0));
    }
    assert_eq!(r.switch.share, r.switch.baseline_share);
    // Held-out kinds are never the lit one (class 2 or the first part): h2's first is 4.
    assert_eq!(r.one_shot.as_ref().unwrap().accuracy, Some(0.0));
    // Known queries: C2 in h0 and h1 and C4 in h2 are right; C3 in h1 is wrong.
    let k = r.known.as_ref().unwrap();
    assert_eq!(k.queries, 4);
    assert_eq!(k.accuracy, Some(0.75));
    // switch: 3 hits out of 10 queries
    assert_eq!((r.switch.gated.hits, r.switch.gated.queries), (3, 10));
    assert_eq!(r.switch.all_hit_share, Some(0.0));
    // every needle vector is the same: retrieval picks the lowest other index
    assert!(r.retrieval.all.share.is_some());
}

#[test]
fn batch_size_does_not_change_the_report() {
    let (scenes, p, classes) = setup(1);
    let a = evaluate(
        &Blind,
        &scenes,
        &p,
        &classes,
        &EvalOptions {
            batch: 1,
            ..Default::default()
        },
    )
    .unwrap();
    let b = evaluate(
        &Blind,
        &scenes,
        &p,
        &classes,
        &EvalOptions {
            batch: 7,
            ..Default::default()
        },
    )
    .unwrap();
    let (mut ra, mut rb) = (a.report, b.report);
    ra.settings.batch = 0;
    rb.settings.batch = 0;
    assert_eq!(ra, rb);
}

#[test]
fn empty_maps_are_never_correct_and_missing_scenes_are_errors() {
    struct Dark;
    impl Segmenter for Dark {
        fn prototypes(&self, n: &[&EvalScene]) -> Result<Vec<Prototype>, EvalError> {
            n.iter()
                .map(|_| Ok(Prototype::from_vector(vec![0.0])?))
                .collect()
        }
        fn maps(&self, hs: &[&EvalScene], _: &[&Prototype]) -> Result<Vec<Map>, EvalError> {
            Ok(hs.iter().map(|_| Map::zeros(W, H)).collect())
        }
        fn baselines(&self, hs: &[&EvalScene]) -> Result<Vec<Map>, EvalError> {
            Ok(hs.iter().map(|_| Map::zeros(W, H)).collect())
        }
    }
    let (mut scenes, p, classes) = setup(1);
    let r = evaluate(&Dark, &scenes, &p, &classes, &EvalOptions::default())
        .unwrap()
        .report;
    let g = r.one_shot.as_ref().unwrap();
    assert_eq!(
        (g.accuracy, g.accuracy_code, g.point_hit),
        (Some(0.0), Some(0.0), Some(0.0))
    );
    assert_eq!(g.pickup_px, None);
    assert_eq!(g.pickup_success, None);
    assert_eq!(g.soft_iou, Some(0.0));
    assert!(g.per_class.iter().all(|c| c.precision.is_none()));
    assert!(!serde_json::to_string(&r).unwrap().contains("NaN"));
    scenes.remove(&p.haystacks[0]);
    let e = evaluate(&Dark, &scenes, &p, &classes, &EvalOptions::default())
        .err()
        .unwrap();
    assert!(e.to_string().contains("not loaded"), "{e}");
}

#[test]
fn score_map_by_hand() {
    let (v, classes) = data();
    let h = &v[10]; // h0: C0 at (8,8), C1 at (30,8), C2 at (20,26)
                    // a map exactly on C1's disk, asked for C0: wrong, predicted C1
    let m = target_mask(&h.circles, W, H, |c| c == ClassId(1));
    let s = score_map(&m, h, ClassId(0), 0.5, &classes, None);
    assert_eq!(s.predicted.as_deref(), Some("C1"));
    assert!(!s.correct && !s.correct_code && !s.point_hit);
    assert_eq!(s.soft_iou, 0.0);
    // centroid at (30, 8), nearest C0 point (8, 8): 22 px at 48 wide = 22 * 256/48 at 256
    assert!((s.pickup_px.unwrap() - 22.0).abs() < 1e-4);
    assert!((s.pickup_px_image.unwrap() - 44.0).abs() < 1e-3); // scale 0.5
    let cm = 60.0 * (22.0f64 * 256.0 / 48.0 * 0.00477238).tan();
    assert!((s.pickup_cm.unwrap() - cm).abs() < 1e-3);
    assert_eq!(s.best_point, Some([30.0, 8.0]));
    // the same map asked for C1: right
    let s = score_map(&m, h, ClassId(1), 0.5, &classes, None);
    assert!(s.correct && s.correct_code && s.point_hit);
    assert_eq!(s.soft_iou_mask, Some(1.0));
    // a class missing from the haystack: never correct, no pickup error
    let s = score_map(&m, h, ClassId(4), 0.5, &classes, None);
    assert!(!s.correct && !s.point_hit && s.pickup_px.is_none());
    let _ = class_map;
}

#[test]
fn the_network_runs_through_the_trait_deterministically() {
    use crate::model::preset::{ModelConfig, Preset};
    let cfg = ModelConfig {
        preset: Preset::tiny(),
        channels: Channels::Rgb,
    };
    let weights = crate::infer::method::random_weights(&cfg, 3, &Device::Cpu).unwrap();
    let (w, h) = (cfg.preset.input_width, cfg.preset.input_height);
    let mut rng = crate::domain::Rng::new(5);
    let (v, classes) = data();
    let scenes: BTreeMap<usize, EvalScene> = v
        .into_iter()
        .map(|mut s| {
            let rgb: Vec<u8> = (0..w * h * 3).map(|_| rng.below(256) as u8).collect();
            let (sx, sy) = (w as f32 / W as f32, h as f32 / H as f32);
            let prepared = crate::data::prepare::Prepared {
                width: w,
                height: h,
                rgb: rgb.clone(),
                depth: None,
                sx,
                sy,
            };
            s.input = Input::from_prepared(&prepared, &InputSpec::of(&cfg), &Device::Cpu).unwrap();
            s.circles = s.circles.iter().map(|c| c.scaled(sx, sy)).collect();
            s.instances = None;
            s.rgb = rgb;
            s.width = w;
            s.height = h;
            s
        })
        .enumerate()
        .collect();
    let infos: Vec<Vec<ClassId>> = scenes.values().map(|s| s.classes()).collect();
    let p = holdout_protocol(
        &infos,
        &[ClassId(0), ClassId(1)],
        1,
        &Default::default(),
        &classes,
    )
    .unwrap();
    let model = Model::from_weights(&cfg, &weights, &Device::Cpu).unwrap();
    let a = evaluate(
        &model,
        &scenes,
        &p,
        &classes,
        &EvalOptions {
            batch: 4,
            ..Default::default()
        },
    )
    .unwrap();
    let b = evaluate(
        &model,
        &scenes,
        &p,
        &classes,
        &EvalOptions {
            batch: 4,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(a.report, b.report);
    let g = a.report.one_shot.as_ref().unwrap();
    assert!((0.0..=1.0).contains(&g.soft_iou.unwrap()));
    assert_eq!(a.report.counts.queries, 10);
    assert_eq!(a.examples[0].map.width, w);
}

#[test]
fn the_report_folder_holds_every_file() {
    let (scenes, p, classes) = setup(1);
    let out = evaluate(&Blind, &scenes, &p, &classes, &EvalOptions::default()).unwrap();
    let dir = std::env::var("NEEDLE_KEEP_REPORT")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|_| tempfile::tempdir().unwrap().keep());
    let curves = vec![
        crate::eval::report::CurvePoint {
            iteration: 500,
            accuracy: Some(0.3),
            iou: Some(0.2),
            baseline_accuracy: Some(0.25),
            switch: Some(0.4),
        },
        crate::eval::report::CurvePoint {
            iteration: 1000,
            accuracy: Some(0.5),
            iou: Some(0.3),
            baseline_accuracy: Some(0.3),
            switch: Some(0.6),
        },
    ];
    let files = crate::eval::report::write_dir(&dir, &out, &classes, Some(&curves)).unwrap();
    for f in [
        "report.md",
        "metrics.json",
        "confusion.png",
        "learning_curves.png",
        "examples.png",
    ] {
        assert!(files.iter().any(|p| p.ends_with(f)), "{f}");
        assert!(dir.join(f).exists());
    }
    let md = std::fs::read_to_string(dir.join("report.md")).unwrap();
    assert!(md.contains("73.1 %") && md.contains("Switch test") && md.contains("## Definitions"));
    let back: EvalReport =
        serde_json::from_slice(&std::fs::read(dir.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(back.counts, out.report.counts);
    let table = crate::eval::report::text_table(&out.report);
    assert!(table.contains("switch test") && table.contains("baseline"));
}

fn control<'a>(r: &'a EvalReport, name: &str, group: &str) -> Option<&'a ControlFigure> {
    r.controls
        .iter()
        .find(|c| c.control == name && c.group == group)
}

#[test]
fn needle_shuffle_drops_a_needle_follower_and_leaves_a_needle_ignorer() {
    let (scenes, p, classes) = setup(1);
    let truth = evaluate(&Oracle, &scenes, &p, &classes, &EvalOptions::default()).unwrap();
    let r = &truth.report;
    // Every query with another kind's needle lights that kind's parts: never right.
    for group in ["held_out", "known"] {
        let c = control(r, "needle_shuffle", group).unwrap();
        assert_eq!(c.accuracy, Some(0.0), "{group}");
        assert_eq!(c.point_hit, Some(0.0), "{group}");
    }
    let held = control(r, "needle_shuffle", "held_out").unwrap();
    assert_eq!(held.queries, r.one_shot.as_ref().unwrap().queries);
    let [lo, hi] = held.ci95.unwrap();
    assert!(lo == 0.0 && hi > 0.0 && hi < 0.5, "{lo} {hi}");
    // A model that ignores the needle scores its own accuracy whatever the needle.
    let blind = evaluate(&Blind, &scenes, &p, &classes, &EvalOptions::default()).unwrap();
    let r = &blind.report;
    assert_eq!(
        control(r, "needle_shuffle", "held_out").unwrap().accuracy,
        r.one_shot.as_ref().unwrap().accuracy
    );
    assert_eq!(
        control(r, "needle_shuffle", "known").unwrap().accuracy,
        Some(0.75)
    );
}

#[test]
fn the_histogram_matcher_ranks_the_models_own_candidates_by_colour() {
    let (scenes, p, classes) = setup(1);
    // The truth-copying double's candidates are every part (its baseline lights them all):
    // the colour of the needle's part picks the right one every time.
    let truth = evaluate(&Oracle, &scenes, &p, &classes, &EvalOptions::default()).unwrap();
    for group in ["held_out", "known"] {
        let c = control(&truth.report, "histogram_matcher", group).unwrap();
        assert_eq!(c.accuracy, Some(1.0), "{group}");
    }
    // The needle-ignoring double offers one candidate (the part it lights): the matcher
    // can only take it, so it scores what that double scores.
    let blind = evaluate(&Blind, &scenes, &p, &classes, &EvalOptions::default()).unwrap();
    let r = &blind.report;
    assert_eq!(
        control(r, "histogram_matcher", "held_out")
            .unwrap()
            .accuracy,
        Some(0.0)
    );
    assert_eq!(
        control(r, "histogram_matcher", "known").unwrap().accuracy,
        Some(0.75)
    );
    // Neither double scores candidates or takes a cut-out needle: those controls are absent.
    assert!(control(r, "oracle_candidates", "known").is_none());
    assert!(control(r, "same_instance", "known").is_none());
    // The intervals are reported beside the accuracies.
    let g = r.known.as_ref().unwrap();
    let [lo, hi] = g.accuracy_ci95.unwrap();
    assert!(lo < 0.75 && hi > 0.75);
    assert!(r.switch_ci95.is_some());
    // Without controls (learning curves), none are run.
    let quick = evaluate(
        &Blind,
        &scenes,
        &p,
        &classes,
        &EvalOptions {
            controls: false,
            ..Default::default()
        },
    )
    .unwrap();
    assert!(quick.report.controls.is_empty());
}
