//! `needle segment` and `needle eval` through the real binary: the JSON schema, the mapping
//! of pickup points to the haystack's own pixels on sizes other than the network's, the
//! report folder, and bad inputs (one clear line, exit code 2).

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use common::{assert_clean_failure, fixture, needle, needle_in, stdout};

/// One home with a tiny model trained for 5 iterations on the fixture, shared by the tests.
fn home() -> &'static Path {
    static HOME: OnceLock<tempfile::TempDir> = OnceLock::new();
    HOME.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let fx = fixture();
        let o = needle(
            dir.path(),
            &[
                "train",
                "--preset",
                "tiny",
                "--iterations",
                "5",
                "--data",
                fx.to_str().unwrap(),
                // Active whatever the gate would say: these tests need "model 1".
                "--promote",
                "always",
            ],
        );
        assert!(o.status.success(), "{}", common::stderr(&o));
        dir
    })
    .path()
}

fn scenes() -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(fixture().join("dataset.json")).unwrap()).unwrap()
}

/// The first needle and the first haystack with 4 or more parts, as paths.
fn pair() -> (PathBuf, PathBuf) {
    let d = scenes();
    let s = d["scenes"].as_array().unwrap();
    let n = s
        .iter()
        .find(|s| s["objects"].as_array().unwrap().len() == 1)
        .unwrap();
    let h = s
        .iter()
        .find(|s| s["objects"].as_array().unwrap().len() >= 4)
        .unwrap();
    (
        fixture().join(n["rgb"].as_str().unwrap()),
        fixture().join(h["rgb"].as_str().unwrap()),
    )
}

fn resized(src: &Path, w: u32, h: u32, out: &Path) {
    let img = image::open(src).unwrap();
    img.resize_exact(w, h, image::imageops::FilterType::Triangle)
        .save(out)
        .unwrap();
}

fn segment_json(args: &[&str]) -> serde_json::Value {
    let mut all = vec!["segment", "--json"];
    all.extend_from_slice(args);
    let o = needle(home(), &all);
    assert!(o.status.success(), "{}", common::stderr(&o));
    serde_json::from_str(stdout(&o).trim()).unwrap()
}

/// [`segment_json`] on the bundled model (a home that has none): a trained model that
/// finds the fixture's parts, where the tests' 5-iteration model finds nothing.
fn segment_json_bundled(args: &[&str]) -> serde_json::Value {
    let tmp = tempfile::tempdir().unwrap();
    let mut all = vec!["segment", "--json"];
    all.extend_from_slice(args);
    let o = needle_in(tmp.path(), &tmp.path().join("no-home"), &all, &[]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert!(v["model"].as_str().unwrap().starts_with("bundled"), "{v}");
    v
}

#[test]
fn segment_json_schema_and_points_in_the_haystacks_own_pixels() {
    let tmp = tempfile::tempdir().unwrap();
    let (n, h) = pair();
    // A size that is neither the network's nor 4:3, as a JPEG.
    let odd = tmp.path().join("odd.jpg");
    resized(&h, 300, 170, &odd);
    let mask = tmp.path().join("mask.png");
    let overlay = tmp.path().join("overlay.png");
    let v = segment_json(&[
        "--needle",
        n.to_str().unwrap(),
        "--haystack",
        odd.to_str().unwrap(),
        "--threshold",
        "0.3",
        "--mask-out",
        mask.to_str().unwrap(),
        "--overlay-out",
        overlay.to_str().unwrap(),
    ]);
    assert_eq!(
        (v["width"].as_u64(), v["height"].as_u64()),
        (Some(300), Some(170))
    );
    assert!(v["model"].as_str().unwrap().contains("model 1"));
    // The instances' schema and range, on a model that finds some.
    let v = segment_json_bundled(&[
        "--needle",
        n.to_str().unwrap(),
        "--haystack",
        odd.to_str().unwrap(),
        "--threshold",
        "0.3",
    ]);
    assert_eq!(
        (v["width"].as_u64(), v["height"].as_u64()),
        (Some(300), Some(170))
    );
    let inst = v["instances"].as_array().unwrap();
    assert!(!inst.is_empty(), "the bundled model finds the part: {v}");
    for i in inst {
        let (x, y) = (i["x"].as_f64().unwrap(), i["y"].as_f64().unwrap());
        assert!(
            (0.0..300.0).contains(&x) && (0.0..170.0).contains(&y),
            "{i}"
        );
        assert!(i["area"].as_f64().unwrap() >= 1.0);
        let s = i["score"].as_f64().unwrap();
        assert!(s > 0.3 && s <= 1.0, "{i}");
    }
    let m = image::open(&mask).unwrap();
    assert_eq!((m.width(), m.height()), (300, 170));
    assert!(matches!(m, image::DynamicImage::ImageLuma8(_)));
    let o = image::open(&overlay).unwrap();
    assert_eq!((o.width(), o.height()), (300, 170));
}

#[test]
fn points_scale_with_the_haystack() {
    let tmp = tempfile::tempdir().unwrap();
    let (n, h) = pair();
    let img = image::open(&h).unwrap();
    let (w0, h0) = (img.width(), img.height());
    let big = tmp.path().join("big.png");
    resized(&h, w0 * 2, h0 * 2, &big);
    let grey = tmp.path().join("grey.png");
    image::open(&big).unwrap().to_luma8().save(&grey).unwrap();
    let a = segment_json_bundled(&[
        "--needle",
        n.to_str().unwrap(),
        "--haystack",
        h.to_str().unwrap(),
        "--threshold",
        "0.3",
    ]);
    let b = segment_json_bundled(&[
        "--needle",
        n.to_str().unwrap(),
        "--haystack",
        big.to_str().unwrap(),
        "--threshold",
        "0.3",
    ]);
    assert_eq!(b["width"].as_u64(), Some(2 * w0 as u64));
    let (ia, ib) = (&a["instances"][0], &b["instances"][0]);
    assert!(!ia.is_null(), "the bundled model finds the part: {a}");
    assert!(!ib.is_null(), "and in the doubled haystack: {b}");
    // The network sees nearly the same input; the answer is in each image's own pixels.
    let dx = ib["x"].as_f64().unwrap() - 2.0 * ia["x"].as_f64().unwrap();
    let dy = ib["y"].as_f64().unwrap() - 2.0 * ia["y"].as_f64().unwrap();
    assert!(dx.abs() < 8.0 && dy.abs() < 8.0, "{ia} vs {ib}");
    let ra = ia["area"].as_f64().unwrap();
    let rb = ib["area"].as_f64().unwrap();
    assert!((rb / ra - 4.0).abs() < 1.0, "area {ra} → {rb}");
    // A grey image is accepted too.
    let g = segment_json(&[
        "--needle",
        n.to_str().unwrap(),
        "--haystack",
        grey.to_str().unwrap(),
    ]);
    assert!(g["instances"].is_array());
}

#[test]
fn segment_bad_inputs_are_one_line_and_exit_2() {
    let tmp = tempfile::tempdir().unwrap();
    let (n, h) = pair();
    let bad = tmp.path().join("bad.png");
    std::fs::write(&bad, b"\x89PNG\r\n\x1a\nthis is not a png").unwrap();
    let o = needle(
        home(),
        &[
            "segment",
            "--needle",
            n.to_str().unwrap(),
            "--haystack",
            bad.to_str().unwrap(),
        ],
    );
    assert_clean_failure(&o, 2, "bad.png");
    let gif = tmp.path().join("x.gif");
    std::fs::write(&gif, b"GIF89a......").unwrap();
    let o = needle(
        home(),
        &[
            "segment",
            "--needle",
            gif.to_str().unwrap(),
            "--haystack",
            h.to_str().unwrap(),
        ],
    );
    assert_clean_failure(&o, 2, "not a PNG or JPEG");
    let o = needle(
        home(),
        &[
            "segment",
            "--needle",
            "/nonexistent.png",
            "--haystack",
            h.to_str().unwrap(),
        ],
    );
    assert_clean_failure(&o, 2, "nonexistent.png");
    // No model anywhere: a fresh home, the bundled model switched off.
    let fresh = tmp.path().join("fresh");
    let o = needle_in(
        tmp.path(),
        &fresh,
        &[
            "segment",
            "--needle",
            n.to_str().unwrap(),
            "--haystack",
            h.to_str().unwrap(),
        ],
        &[("NEEDLE_BUNDLED", "off")],
    );
    assert_clean_failure(&o, 2, "no model");
    assert!(!fresh.exists(), "segment must not create a workspace");
    let o = needle(
        home(),
        &[
            "segment",
            "--model",
            "/no/such/model.safetensors",
            "--needle",
            n.to_str().unwrap(),
            "--haystack",
            h.to_str().unwrap(),
        ],
    );
    assert_clean_failure(&o, 2, "does not exist");
    let o = needle(
        home(),
        &[
            "segment",
            "--model",
            "99",
            "--needle",
            n.to_str().unwrap(),
            "--haystack",
            h.to_str().unwrap(),
        ],
    );
    assert_clean_failure(&o, 2, "99");
    // A depth file of the wrong size.
    let d = tmp.path().join("d.png");
    needle::data::image_io::write_depth(&d, 3, 3, &[500; 9]).unwrap();
    let o = needle(
        home(),
        &[
            "segment",
            "--needle",
            n.to_str().unwrap(),
            "--haystack",
            h.to_str().unwrap(),
            "--haystack-depth",
            d.to_str().unwrap(),
        ],
    );
    assert_clean_failure(&o, 2, "same size");
}

#[test]
fn eval_json_report_and_bad_holdouts() {
    let tmp = tempfile::tempdir().unwrap();
    let fx = fixture();
    let report = tmp.path().join("report");
    let o = needle(
        home(),
        &[
            "eval",
            "--data",
            fx.to_str().unwrap(),
            "--holdout",
            "Axis,Bearing",
            "--json",
            "--report",
            report.to_str().unwrap(),
        ],
    );
    assert!(o.status.success(), "{}", common::stderr(&o));
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    for k in [
        "settings",
        "counts",
        "one_shot",
        "known",
        "switch",
        "retrieval",
        "definitions",
        "queries",
    ] {
        assert!(!v[k].is_null(), "{k} missing");
    }
    assert_eq!(
        v["settings"]["holdout"],
        serde_json::json!(["Axis", "Bearing"])
    );
    assert!(v["one_shot"]["baseline_accuracy"].is_number());
    // The switch share is hits / queries of the gated tally: null only without queries,
    // and otherwise exactly that ratio.
    let sw = &v["switch"];
    assert!(sw.get("share").is_some(), "share missing: {sw}");
    let (hits, queries) = (
        sw["gated"]["hits"].as_u64().expect("gated hits"),
        sw["gated"]["queries"].as_u64().expect("gated queries"),
    );
    if queries == 0 {
        assert!(sw["share"].is_null(), "{sw}");
    } else {
        let share = sw["share"].as_f64().expect("a share with queries");
        assert!((share - hits as f64 / queries as f64).abs() < 1e-12, "{sw}");
    }
    for f in ["report.md", "metrics.json", "confusion.png", "examples.png"] {
        assert!(report.join(f).exists(), "{f}");
    }
    // the same again gives the same numbers
    let o2 = needle(
        home(),
        &[
            "eval",
            "--data",
            fx.to_str().unwrap(),
            "--holdout",
            "Axis,Bearing",
            "--json",
        ],
    );
    let v2: serde_json::Value = serde_json::from_str(stdout(&o2).trim()).unwrap();
    assert_eq!(v["one_shot"], v2["one_shot"]);
    // the readable table
    let o = needle(
        home(),
        &[
            "eval",
            "--data",
            fx.to_str().unwrap(),
            "--holdout",
            "Axis,Bearing",
        ],
    );
    assert!(stdout(&o).contains("switch test"));

    let o = needle(
        home(),
        &[
            "eval",
            "--data",
            fx.to_str().unwrap(),
            "--holdout",
            "Axis,Gear",
        ],
    );
    assert_clean_failure(&o, 2, "unknown class \"Gear\"");
    let o = needle(
        home(),
        &["eval", "--data", fx.to_str().unwrap(), "--holdout", "Axis"],
    );
    assert_clean_failure(&o, 2, "two different classes");
    let o = needle(
        home(),
        &["eval", "--data", fx.to_str().unwrap(), "--holdout", "all"],
    );
    assert_clean_failure(&o, 2, "no registered model");
    assert!(stdout(&o).contains("missing (78)"), "{}", stdout(&o));
    let o = needle_in(
        tmp.path(),
        &tmp.path().join("fresh"),
        &[
            "eval",
            "--data",
            fx.to_str().unwrap(),
            "--holdout",
            "Axis,Bearing",
        ],
        &[("NEEDLE_BUNDLED", "off")],
    );
    assert_clean_failure(&o, 2, "no model");
}

#[test]
fn a_fresh_machine_segments_with_the_bundled_model() {
    // An empty home and no --model: the bundled model (built into the binary) answers from
    // any folder, and no workspace is made.
    let tmp = tempfile::tempdir().unwrap();
    let empty = tmp.path().join("nothing-here");
    let (n, h) = pair();
    let o = needle_in(
        tmp.path(),
        &empty,
        &[
            "segment",
            "--needle",
            n.to_str().unwrap(),
            "--haystack",
            h.to_str().unwrap(),
            "--json",
        ],
        &[],
    );
    assert!(o.status.success(), "{}", common::stderr(&o));
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert!(v["model"].as_str().unwrap().starts_with("bundled"), "{v}");
    assert!(v["instances"].is_array());
    assert!(!empty.exists());
}
