//! Pickup points in millimetres in the robot's frame, against the synthetic renderers'
//! truth: `needle synth` writes each scene's own calibration (distance, focal length, tilt)
//! and every part's true point into `dataset.json`; the points needle computes from the
//! pixel, the depth image and that calibration must match them (median error at most 3 mm
//! for cameras 40 to 65 cm above the table, with depth and on the table plane without).
//! Then the same through `needle segment --calibration --json`, and bad calibration files.
//!
//! The instances here are the truth's (its pickup pixel and its mask): what is tested is
//! the geometry and the depth under a part, not the model's detection, which `needle eval`
//! measures in pixels.

mod common;

use std::path::Path;

use common::*;
use needle::data::calibration::{self, CalibrationFile};
use needle::data::image_io::{read_depth, DecodeLimits};
use needle::data::Dataset;
use needle::domain::camera::Calibration;
use needle::engine::locate::pickup_point;

fn median(mut v: Vec<f64>) -> f64 {
    assert!(!v.is_empty());
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Errors (mm) of every part in scenes whose camera is 40 to 65 cm above the table: 3-D
/// with depth against `robot_mm`, x-y on the table plane against `table_mm`.
fn errors(ds: &Dataset) -> (Vec<f64>, Vec<f64>, usize) {
    let limits = DecodeLimits::default();
    let (mut with, mut without, mut scenes) = (Vec::new(), Vec::new(), 0);
    for s in &ds.meta.scenes {
        let file: &CalibrationFile = s.calibration.as_ref().expect("each scene's calibration");
        let cal: Calibration = file.to_calibration().unwrap();
        let height = cal.to_robot(&nalgebra::Point3::origin()).z;
        if !(400.0..=650.0).contains(&height) {
            continue;
        }
        scenes += 1;
        let (w, h, depth) = read_depth(&ds.root.join(s.depth.as_ref().unwrap()), &limits).unwrap();
        assert_eq!((w, h), (s.width, s.height));
        let mask = image::open(ds.root.join(s.mask.as_ref().unwrap()))
            .unwrap()
            .into_luma8();
        for (k, o) in s.objects.iter().enumerate() {
            let own: Vec<usize> = mask
                .as_raw()
                .iter()
                .enumerate()
                .filter(|(_, m)| **m as usize == k + 1)
                .map(|(p, _)| p)
                .collect();
            let px = (o.x as f64, o.y as f64);
            let truth = o.robot_mm.unwrap();
            if let Some(p) = pickup_point(&cal, px, Some(&depth), &own) {
                let t = nalgebra::Point3::new(truth[0] as f64, truth[1] as f64, truth[2] as f64);
                with.push((p - t).norm());
            }
            let table = o.table_mm.unwrap();
            let p = pickup_point(&cal, px, None, &[]).unwrap();
            without.push((p.x - table[0] as f64).hypot(p.y - table[1] as f64));
            // The table plane is the robot frame's z = 0.
            assert!(p.z.abs() < 1e-6);
        }
    }
    (with, without, scenes)
}

fn synth(dir: &Path, args: &[&str]) -> Dataset {
    let mut a = vec!["synth", "--out", dir.to_str().unwrap()];
    a.extend_from_slice(args);
    let o = needle(dir.parent().unwrap(), &a);
    assert!(o.status.success(), "{}", stderr(&o));
    Dataset::open(dir).unwrap()
}

#[test]
fn metric_points_match_the_renderers_truth_with_and_without_depth() {
    let tmp = tempfile::tempdir().unwrap();
    // The episodes' camera: 38 to 65 cm, its focal length and tilt drawn per scene.
    let eps = synth(
        &tmp.path().join("episodes"),
        &["--episodes", "24", "--no-switch-needles", "--seed", "5"],
    );
    // The RoboCup@Work scenes' camera: 40 to 60 cm, the table tilted in depth.
    let scenes = synth(
        &tmp.path().join("scenes"),
        &["--scenes", "24", "--seed", "5"],
    );
    for (name, ds) in [("episodes", &eps), ("scenes", &scenes)] {
        let (with, without, n) = errors(ds);
        assert!(
            n >= 10 && with.len() >= 40,
            "{name}: {n} scenes, {} parts",
            with.len()
        );
        let (mw, mo) = (median(with.clone()), median(without.clone()));
        eprintln!(
            "{name}: {n} scenes, {} parts: median error {mw:.2} mm with depth, {mo:.2} mm on the table plane",
            with.len()
        );
        assert!(mw <= 3.0, "{name}: median {mw:.2} mm with depth");
        assert!(mo <= 3.0, "{name}: median {mo:.2} mm without depth");
    }
    // The scenes differ in their cameras, as the truth says they do.
    let heights: Vec<f64> = eps
        .meta
        .scenes
        .iter()
        .map(|s| {
            let c = s.calibration.as_ref().unwrap().to_calibration().unwrap();
            c.to_robot(&nalgebra::Point3::origin()).z
        })
        .collect();
    let (lo, hi) = heights
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), h| (a.min(*h), b.max(*h)));
    assert!(hi - lo > 100.0, "{lo} to {hi}");
}

/// A scene and its calibration as files: what a cell's camera gives `needle segment`.
fn scene_files(tmp: &Path) -> (Dataset, usize) {
    let ds = synth(
        &tmp.join("ds"),
        &[
            "--scenes", "12", "--seed", "3", "--width", "320", "--height", "240",
        ],
    );
    let hay = ds
        .meta
        .scenes
        .iter()
        .position(|s| s.objects.len() >= 3)
        .expect("a haystack");
    let cal = ds.meta.scenes[hay].calibration.as_ref().unwrap();
    std::fs::write(
        tmp.join("cell.yaml"),
        calibration::to_yaml(&cal.to_calibration().unwrap(), Some("synthetic")),
    )
    .unwrap();
    (ds, hay)
}

#[test]
fn needle_segment_gives_millimetres_in_the_robots_frame() {
    let tmp = tempfile::tempdir().unwrap();
    let (ds, hay) = scene_files(tmp.path());
    let s = &ds.meta.scenes[hay];
    let needle_scene = ds
        .meta
        .scenes
        .iter()
        .find(|n| n.is_needle() && s.objects.iter().any(|o| o.class == n.objects[0].class))
        .or_else(|| ds.meta.scenes.iter().find(|n| n.is_needle()))
        .expect("a needle");
    let root = &ds.root;
    let p = |rel: &String| root.join(rel).to_str().unwrap().to_string();
    let cal = tmp.path().join("cell.yaml");
    let home = tmp.path().join("home");
    let base = [
        "segment".to_string(),
        "--needle".into(),
        p(&needle_scene.rgb),
        "--haystack".into(),
        p(&s.rgb),
        "--calibration".into(),
        cal.to_str().unwrap().into(),
        "--json".into(),
        "--threshold".into(),
        "0.05".into(),
    ];
    for depth in [true, false] {
        let mut args: Vec<String> = base.to_vec();
        if depth {
            args.extend([
                "--needle-depth".into(),
                p(needle_scene.depth.as_ref().unwrap()),
                "--haystack-depth".into(),
                p(s.depth.as_ref().unwrap()),
            ]);
        }
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = needle(&home, &a);
        assert!(o.status.success(), "{}", stderr(&o));
        let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
        let z_from = if depth { "depth" } else { "table_plane" };
        assert_eq!(v["robot_frame"]["z_from"], z_from, "{v}");
        let inst = v["instances"].as_array().unwrap();
        assert!(!inst.is_empty(), "{v}");
        for i in inst {
            let (x, y, z) = (
                i["x_mm"].as_f64().expect("x_mm"),
                i["y_mm"].as_f64().expect("y_mm"),
                i["z_mm"].as_f64().expect("z_mm"),
            );
            // Within the camera's view of the table, at most a part's height above it.
            assert!(x.abs() < 400.0 && y.abs() < 300.0, "{i}");
            if depth {
                assert!((-20.0..120.0).contains(&z), "{i}");
            } else {
                assert_eq!(z, 0.0, "{i}");
            }
        }
    }
    // Without a calibration: pixels only, as before.
    // (base[5..7] is `--calibration FILE`.)
    let a: Vec<&str> = base[..5]
        .iter()
        .chain(&base[7..])
        .map(String::as_str)
        .collect();
    let o = needle(&home, &a);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert!(v.get("robot_frame").is_none(), "{v}");
    assert!(v["instances"][0].get("x_mm").is_none(), "{v}");
}

#[test]
fn bad_calibration_files_get_one_clear_line_each() {
    let tmp = tempfile::tempdir().unwrap();
    let (ds, hay) = scene_files(tmp.path());
    let good = std::fs::read_to_string(tmp.path().join("cell.yaml")).unwrap();
    let s = &ds.meta.scenes[hay];
    let hay_png = ds.root.join(&s.rgb);
    let home = tmp.path().join("home");
    // The camera_to_robot of a camera straight above: row 3 of its rotation zeroed.
    let singular = {
        let mut f: CalibrationFile = serde_norway::from_str(&good).unwrap();
        for v in &mut f.camera_to_robot.data[8..11] {
            *v = 0.0;
        }
        serde_norway::to_string(&f).unwrap()
    };
    let bigger = {
        let mut f: CalibrationFile = serde_norway::from_str(&good).unwrap();
        f.image_width = 640;
        f.image_height = 480;
        serde_norway::to_string(&f).unwrap()
    };
    let cases = [
        (
            good.replace("camera_matrix", "camera_matrx"),
            "missing key `camera_matrix`",
        ),
        (singular, "camera_to_robot is not invertible"),
        (
            bigger,
            "the calibration is for 640x480 images but the camera gives 320x240",
        ),
        ("image_width: [640".to_string(), "is not usable"),
    ];
    for (k, (text, says)) in cases.iter().enumerate() {
        let f = tmp.path().join(format!("bad{k}.yaml"));
        std::fs::write(&f, text).unwrap();
        for cmd in ["segment", "serve"] {
            let args: Vec<String> = match cmd {
                "segment" => vec![
                    "segment".into(),
                    "--needle".into(),
                    hay_png.to_str().unwrap().into(),
                    "--haystack".into(),
                    hay_png.to_str().unwrap().into(),
                    "--calibration".into(),
                    f.to_str().unwrap().into(),
                ],
                // A size that is not the camera's shows only with the camera's frames.
                _ if k == 2 => continue,
                _ => vec![
                    "serve".into(),
                    "--addr".into(),
                    "127.0.0.1:0".into(),
                    "--camera".into(),
                    "none".into(),
                    "--calibration".into(),
                    f.to_str().unwrap().into(),
                ],
            };
            let a: Vec<&str> = args.iter().map(String::as_str).collect();
            let o = needle(&home, &a);
            assert_clean_failure(&o, 2, says);
        }
    }
    // A missing file is one line too.
    let o = needle(
        &home,
        &[
            "serve",
            "--camera",
            "none",
            "--calibration",
            tmp.path().join("nope.yaml").to_str().unwrap(),
        ],
    );
    assert_clean_failure(&o, 2, "cannot read the calibration file");
}
