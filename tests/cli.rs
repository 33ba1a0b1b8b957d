//! The binary's contract: subcommands, exit codes and one-line errors, import of every
//! format (bad files included), export, synth determinism.

mod common;

use common::*;

#[test]
fn bad_arguments_give_usage_errors_not_traces() {
    let home = tempfile::tempdir().unwrap();
    let o = needle(home.path(), &["frobnicate"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("unrecognized subcommand"));

    let o = needle(home.path(), &["import", "/definitely/not/here"]);
    assert_clean_failure(&o, 2, "is not a folder");

    let o = needle(
        home.path(),
        &["import", home.path().to_str().unwrap(), "--format", "xml"],
    );
    assert_clean_failure(&o, 2, "unknown format");

    let o = needle(home.path(), &["train", "--preset", "huge"]);
    assert_clean_failure(&o, 2, "unknown preset");

    let o = needle(home.path(), &["train", "--preset", "tiny", "--tasks", "7"]);
    assert_clean_failure(&o, 2, "--tasks");

    let o = needle(home.path(), &["export", "x.json", "--format", "voc"]);
    assert_clean_failure(&o, 2, "unknown export format");

    let o = needle(home.path(), &["synth", "--out", "x", "--scenes", "0"]);
    assert_clean_failure(&o, 2, "--scenes");

    let o = needle(home.path(), &["--help"]);
    assert!(o.status.success());
    for cmd in ["synth", "import", "export", "train", "status"] {
        assert!(stdout(&o).contains(cmd), "help lists {cmd}");
    }
}

#[test]
fn home_is_created_on_first_use_with_the_database() {
    let tmp = tempfile::tempdir().unwrap();
    let home = tmp.path().join("fresh/home");
    let o = needle(&home, &["status"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(home.join("needle.db").exists());
    assert!(stdout(&o).contains("images:  0"));
}

#[test]
fn synth_is_byte_identical_for_a_seed() {
    let tmp = tempfile::tempdir().unwrap();
    let run = |name: &str, seed: &str| {
        let out = tmp.path().join(name);
        let o = needle(
            tmp.path(),
            &[
                "synth",
                "--out",
                out.to_str().unwrap(),
                "--scenes",
                "6",
                "--seed",
                seed,
                "--width",
                "160",
                "--height",
                "120",
            ],
        );
        assert!(o.status.success(), "{}", stderr(&o));
        out
    };
    let a = run("a", "5");
    let b = run("b", "5");
    let c = run("c", "6");
    let files = |d: &std::path::Path| {
        let mut v = Vec::new();
        for sub in ["", "rgb", "depth", "mask"] {
            let p = d.join(sub);
            for e in std::fs::read_dir(&p).unwrap().flatten() {
                if e.file_type().unwrap().is_file() {
                    v.push((
                        format!("{sub}/{}", e.file_name().to_string_lossy()),
                        sha256_file(&e.path()),
                    ));
                }
            }
        }
        v.sort();
        v
    };
    assert_eq!(files(&a), files(&b));
    assert_ne!(files(&a), files(&c));
    // The output opens as a dataset, and a second run into the same folder is refused.
    let o = needle(
        tmp.path(),
        &["synth", "--out", a.to_str().unwrap(), "--scenes", "2"],
    );
    assert_clean_failure(&o, 2, "already holds a dataset");
}

#[test]
fn import_of_each_format_reports_bad_files_and_keeps_going() {
    let tmp = tempfile::tempdir().unwrap();
    let home = tmp.path().join("home");

    // needle format: the committed fixture.
    let o = needle(&home, &["import", fixture().to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    let n = s["imported"].as_u64().unwrap();
    assert!(n >= 15, "{s}");
    assert!(s["labels"].as_u64().unwrap() > n);
    // Again: all duplicates, nothing new.
    let o = needle(&home, &["import", fixture().to_str().unwrap(), "--json"]);
    let s2: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert_eq!(s2["imported"], 0);
    assert_eq!(s2["duplicates"].as_u64().unwrap(), n);

    // A plain folder with a corrupt, a truncated, a huge-header and a foreign file.
    let folder = tmp.path().join("folder");
    std::fs::create_dir_all(&folder).unwrap();
    image::RgbImage::from_pixel(40, 30, image::Rgb([200, 10, 10]))
        .save(folder.join("good.png"))
        .unwrap();
    let good = std::fs::read(folder.join("good.png")).unwrap();
    std::fs::write(folder.join("truncated.png"), &good[..good.len() / 2]).unwrap();
    let mut bomb = good.clone();
    bomb[16..20].copy_from_slice(&60_000u32.to_be_bytes());
    bomb[20..24].copy_from_slice(&60_000u32.to_be_bytes());
    std::fs::write(folder.join("bomb.png"), &bomb).unwrap();
    std::fs::write(folder.join("text.jpg"), b"hello").unwrap();
    let o = needle(
        &home,
        &["import", folder.to_str().unwrap(), "--format", "folder"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let err = stderr(&o);
    for f in ["truncated.png", "bomb.png", "text.jpg"] {
        assert_eq!(
            err.lines().filter(|l| l.contains(f)).count(),
            1,
            "{f}: {err}"
        );
    }
    assert!(!err.contains("panicked"));
    assert!(stdout(&o).contains("imported 1 images"), "{}", stdout(&o));

    // Only bad files: nothing imported is a failure (exit 2).
    let bad = tmp.path().join("bad");
    std::fs::create_dir_all(&bad).unwrap();
    std::fs::write(bad.join("x.png"), b"\x89PNG\r\n\x1a\n").unwrap();
    let o = needle(
        &home,
        &["import", bad.to_str().unwrap(), "--format", "folder"],
    );
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));

    // The authors' RoboCup@Work layout.
    let rc = tmp.path().join("robocup");
    std::fs::create_dir_all(rc.join("merged_out")).unwrap();
    std::fs::create_dir_all(rc.join("coords")).unwrap();
    image::RgbaImage::from_pixel(256, 192, image::Rgba([90, 90, 90, 120]))
        .save(rc.join("merged_out/scene1.png"))
        .unwrap();
    std::fs::write(
        rc.join("coords/scene1.npy"),
        needle::data::npy::write_f64(2, 4, &[0.0, 40.0, 50.0, 45.0, 12.0, 100.0, 120.0, 44.0]),
    )
    .unwrap();
    std::fs::write(rc.join("coords/orphan.npy"), b"garbage").unwrap();
    let o = needle(
        &home,
        &[
            "import",
            rc.to_str().unwrap(),
            "--format",
            "robocup",
            "--json",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let s: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert_eq!(
        (s["imported"].as_u64(), s["labels"].as_u64()),
        (Some(1), Some(2))
    );

    // The store holds it all, with classes from both sources.
    let o = needle(&home, &["status", "--json"]);
    let st: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert_eq!(st["images"].as_u64().unwrap(), n + 2);
    let names: Vec<&str> = st["classes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["name"].as_str().unwrap())
        .collect();
    assert!(
        names.contains(&"S40_40_G") && names.contains(&"Axis"),
        "{names:?}"
    );
}

#[test]
fn export_writes_every_circle_as_polygon_and_keypoint() {
    let tmp = tempfile::tempdir().unwrap();
    let home = tmp.path().join("home");
    let o = needle(&home, &["import", fixture().to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = tmp.path().join("coco.json");
    let o = needle(
        &home,
        &["export", out.to_str().unwrap(), "--format", "coco"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    let (classes, images) = needle::data::export::read_coco(&doc).unwrap();
    // Every fixture object is there with its exact centre.
    let ds = needle::data::Dataset::open(&fixture()).unwrap();
    let total: usize = ds.meta.scenes.iter().map(|s| s.objects.len()).sum();
    assert_eq!(images.iter().map(|i| i.circles.len()).sum::<usize>(), total);
    let first = &ds.meta.scenes[0].objects[0];
    let c = images[0].circles[0];
    assert_eq!((c.x, c.y, c.radius), (first.x, first.y, first.radius));
    assert_eq!(classes[c.class], first.class);
    let ann = &doc["annotations"][0];
    assert_eq!(ann["segmentation"][0].as_array().unwrap().len(), 64);
    assert_eq!(ann["num_keypoints"], 1);
}
