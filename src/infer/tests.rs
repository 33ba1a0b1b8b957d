//! The seam on the `tiny` network: each step gives what the network's own passes give (so
//! the callers that moved here answer as before), the batched forms agree with the single
//! ones, and bad inputs are refused with their own error.

use candle_core::Device;
use image::{Rgb, RgbImage};

use super::*;
use crate::domain::Rng;
use crate::model::preset::{ModelConfig, Preset};

fn model(channels: Channels, training: serde_json::Value) -> Model {
    let cfg = ModelConfig {
        preset: Preset::tiny(),
        channels,
    };
    let (varmap, _) = method::build(&cfg, &Device::Cpu).unwrap();
    method::init(&cfg, &varmap, 11).unwrap();
    let weights = crate::model::weights::to_safetensors(&varmap).unwrap();
    let card = ModelCard {
        format: modelfile::CARD_FORMAT.into(),
        version: 1,
        config: cfg,
        classes: vec!["Axis".into()],
        iterations: 0,
        training,
        metrics: serde_json::Value::Null,
        sha256: String::new(),
        created_ms: 0,
    };
    Model::from_loaded(LoadedModel { card, weights }, Source::Unsaved, &Device::Cpu).unwrap()
}

fn frame(seed: u64, w: u32, h: u32, depth: bool) -> Frame {
    let mut r = Rng::new(seed);
    Frame {
        rgb: RgbImage::from_fn(w, h, |_, _| {
            Rgb([r.below(256) as u8, r.below(256) as u8, r.below(256) as u8])
        }),
        depth: depth.then(|| (0..w * h).map(|i| 500 + (i % 97) as u16).collect()),
    }
}

fn paper(m: &Model) -> &OneShotNet {
    m.paper_net().expect("the paper's network")
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn an_answer_is_the_networks_gated_pass_and_its_regions() {
    let m = model(Channels::Rgb, serde_json::Value::Null);
    let (needle, hay) = (frame(1, 160, 120, false), frame(2, 160, 120, false));
    let p = m.prototype(&needle, None).unwrap();
    let x = m.input(&hay).unwrap();
    let a = m.answer(&x, &[&p, &p], 0.3).unwrap();
    assert_eq!(a.len(), 2);
    // What the engine and `needle segment` computed before there was this module.
    let net = paper(&m);
    let v = net
        .needle_vector(m.input(&needle).unwrap().tensor(), None)
        .unwrap();
    let want = net
        .segment(x.tensor(), Some(&v), None)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert_eq!(a[0].belief.data, want);
    assert_eq!(a[0].belief.data, a[1].belief.data);
    let spec = m.input_spec();
    assert_eq!(
        (a[0].belief.width, a[0].belief.height),
        (spec.width, spec.height)
    );
    assert_eq!(
        a[0].instances,
        instances::in_frame(&a[0].belief, 0.3, x.scale(), x.frame_size())
    );
    // The scale takes network pixels back to the frame's.
    assert_eq!(
        x.scale(),
        (spec.width as f32 / 160.0, spec.height as f32 / 120.0)
    );
    // The prototype is the needle vector.
    assert_eq!(
        p.vector().unwrap(),
        v.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    );
    // The baseline is the ungated pass.
    let b = m.baseline(&x).unwrap();
    let want = net
        .segment(x.tensor(), None, None)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert_eq!(b.data, want);
}

#[test]
fn batched_forms_agree_with_single_ones() {
    let m = model(Channels::Rgb, serde_json::Value::Null);
    let needles: Vec<Input> = (0..3)
        .map(|k| m.input(&frame(10 + k, 96, 72, false)).unwrap())
        .collect();
    let hays: Vec<Input> = (0..3)
        .map(|k| m.input(&frame(20 + k, 200, 150, false)).unwrap())
        .collect();
    let refs: Vec<&Input> = needles.iter().collect();
    let ps = m.prototypes(&refs).unwrap();
    assert_eq!(ps.len(), 3);
    for (k, p) in ps.iter().enumerate() {
        let one = m.prototypes(&[&needles[k]]).unwrap();
        let d = max_diff(&p.vector().unwrap(), &one[0].vector().unwrap());
        assert!(d < 1e-5, "{d}");
    }
    let hrefs: Vec<&Input> = hays.iter().collect();
    let prefs: Vec<&Prototype> = ps.iter().collect();
    let maps = m.maps(&hrefs, &prefs).unwrap();
    let base = m.baselines(&hrefs).unwrap();
    for k in 0..3 {
        let one = m.answer(&hays[k], &[&ps[k]], 0.5).unwrap();
        assert!(max_diff(&maps[k].data, &one[0].belief.data) < 1e-5);
        assert!(max_diff(&base[k].data, &m.baseline(&hays[k]).unwrap().data) < 1e-5);
    }
    // Inputs and prototypes go in pairs.
    let e = m.maps(&hrefs, &prefs[..2]).unwrap_err();
    assert!(matches!(e, InferError::Mismatch(_)), "{e}");
    assert!(m.maps(&[], &[]).unwrap().is_empty());
    assert!(m.prototypes(&[]).unwrap().is_empty());
}

#[test]
fn a_depth_model_refuses_a_frame_without_depth() {
    let m = model(Channels::Rgbd, serde_json::Value::Null);
    assert!(m.needs_depth());
    let e = m.input(&frame(3, 64, 48, false)).unwrap_err();
    assert!(matches!(e, InferError::NoDepth) && e.is_bad_input(), "{e}");
    let x = m.input(&frame(3, 64, 48, true)).unwrap();
    assert_eq!(x.tensor().dims()[1], 4);
}

#[test]
fn a_needle_box_is_checked_and_cropped_as_the_model_was_trained() {
    let f = frame(4, 640, 480, false);
    let part = CropBox {
        x: 300,
        y: 200,
        width: 40,
        height: 30,
    };
    // No model, or one trained on whole images: the box itself.
    assert_eq!(
        crop_needle(&f, &part, None).unwrap().rgb.dimensions(),
        (40, 30)
    );
    let whole = model(Channels::Rgb, serde_json::Value::Null);
    let c = crop_needle(&f, &part, Some(&whole)).unwrap();
    assert_eq!(c.rgb.dimensions(), (40, 30));
    // Trained with --needle-crop 2: two label-circle diameters high, the network's aspect.
    let cropped = model(Channels::Rgb, serde_json::json!({ "needle_crop": 2.0 }));
    let c = crop_needle(&f, &part, Some(&cropped)).unwrap();
    let r = crate::domain::Circle::default_radius(640);
    assert_eq!(c.rgb.height(), (4.0 * r).round() as u32);
    let p = &cropped.config().preset;
    let aspect = p.input_width as f32 / p.input_height as f32;
    assert!((c.rgb.width() as f32 / c.rgb.height() as f32 - aspect).abs() < 0.05);
    // The same crop when the prototype is made from the box.
    let a = cropped
        .prototype(&f, Some(&part))
        .unwrap()
        .vector()
        .unwrap();
    let b = cropped.prototype(&c, None).unwrap().vector().unwrap();
    assert_eq!(a, b);
    // A box outside the frame is the caller's mistake, said in one sentence.
    let out = CropBox { x: 630, ..part };
    let e = crop_needle(&f, &out, None).unwrap_err();
    assert!(
        matches!(e, InferError::Crop { .. }) && e.is_bad_input(),
        "{e}"
    );
    assert!(
        e.to_string()
            .contains("does not lie inside the 640x480 frame"),
        "{e}"
    );
    let empty = CropBox { width: 0, ..part };
    assert!(empty.check(&f).is_err());
}

#[test]
fn a_model_says_where_it_came_from() {
    let mut m = model(Channels::Rgb, serde_json::Value::Null);
    m.source = Source::Stored {
        id: 3,
        file: "models/model-ab.safetensors".into(),
        run_id: Some(2),
    };
    assert_eq!(m.label(), "model 3 (models/model-ab.safetensors)");
    m.source = Source::File(PathBuf::from("/x/m.safetensors"));
    assert_eq!(m.label(), "/x/m.safetensors");
    m.source = Source::Bundled(None);
    assert!(m.label().starts_with("bundled"));
}

fn match_model() -> Model {
    let cfg = ModelConfig {
        preset: Preset::match_tiny(),
        channels: Channels::Rgb,
    };
    let weights = method::random_weights(&cfg, 5, &Device::Cpu).unwrap();
    Model::from_weights(&cfg, &weights, &Device::Cpu).unwrap()
}

#[test]
fn the_match_method_describes_a_needle_as_a_candidate_and_answers_in_frame_pixels() {
    let m = match_model();
    assert_eq!(m.method().name, "match");
    // At 640x480 the tiny input (64x48) is a tenth: a 75 px box is the label disc's
    // diameter at the network's resolution (2 x 3.75 px).
    let needle = frame(3, 640, 480, false);
    let part = CropBox {
        x: 300,
        y: 200,
        width: 75,
        height: 75,
    };
    let p = m.prototype(&needle, Some(&part)).unwrap();
    assert_eq!(p.method, "match");
    // The needle's own part, cut the same way from the same frame as a candidate there,
    // is described identically: the three stage cosines are 1.
    let x = m.input(&needle).unwrap();
    let (sx, sy) = x.scale();
    let at = (337.5 * sx, 237.5 * sy);
    let s = m
        .score_points(&x, &[at], &p)
        .unwrap()
        .expect("match scores points");
    assert!((s[0] - 1.0).abs() < 1e-4, "{s:?}");
    // Elsewhere in random pixels it is less alike.
    let far = m
        .score_points(&x, &[(5.0 * sx, 5.0 * sy)], &p)
        .unwrap()
        .unwrap();
    assert!(far[0] < s[0] - 1e-3, "{far:?} vs {s:?}");
    // An answer keeps the contract: instances inside the frame, best first.
    let hay = frame(4, 160, 120, false);
    let a = m.answer(&m.input(&hay).unwrap(), &[&p], 0.0).unwrap();
    assert_eq!(a.len(), 1);
    for w in a[0].instances.windows(2) {
        assert!(w[0].score >= w[1].score);
    }
    for i in &a[0].instances {
        assert!(
            i.x >= 0.0 && i.x <= 159.0 && i.y >= 0.0 && i.y <= 119.0,
            "{i:?}"
        );
    }
    // A prototype of another method is refused, not misread.
    let compare = Model::from_weights(
        &ModelConfig {
            preset: Preset::compare_tiny(),
            channels: Channels::Rgb,
        },
        &method::random_weights(
            &ModelConfig {
                preset: Preset::compare_tiny(),
                channels: Channels::Rgb,
            },
            5,
            &Device::Cpu,
        )
        .unwrap(),
        &Device::Cpu,
    )
    .unwrap();
    let cp = compare.prototype(&needle, Some(&part)).unwrap();
    assert!(m.answer(&m.input(&hay).unwrap(), &[&cp], 0.5).is_err());
}
