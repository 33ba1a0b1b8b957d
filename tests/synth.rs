//! `needle synth` through the real binary: episode datasets of procedural kinds that open,
//! refer to their own scenes, keep held-out kinds out and repeat byte for byte; clear
//! errors for bad kind lists; and the RoboCup@Work scenes unchanged (the committed fixture
//! is rendered again bit for bit).

mod common;

use common::*;
use needle::data::synth::{KindRef, KindSpec};
use needle::data::Dataset;

fn files(d: &std::path::Path) -> Vec<(String, String)> {
    let mut v = Vec::new();
    for sub in ["", "rgb", "depth", "mask"] {
        let Ok(rd) = std::fs::read_dir(d.join(sub)) else {
            continue;
        };
        for e in rd.flatten() {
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
}

#[test]
fn synth_episodes_write_a_dataset_of_unseen_kinds_that_opens_and_repeats() {
    let tmp = tempfile::tempdir().unwrap();
    let run = |name: &str, extra: &[&str]| {
        let out = tmp.path().join(name);
        let mut args = vec![
            "synth",
            "--out",
            out.to_str().unwrap(),
            "--episodes",
            "4",
            "--kinds",
            "procedural",
            "--procedural-kinds",
            "40",
            "--width",
            "64",
            "--height",
            "48",
            "--seed",
            "9",
        ];
        args.extend_from_slice(extra);
        let o = needle(tmp.path(), &args);
        assert!(o.status.success(), "{}", stderr(&o));
        assert!(stdout(&o).contains("wrote 4 episodes"), "{}", stdout(&o));
        out
    };
    let held: KindSpec = "p00030-p00039".parse().unwrap();
    for (name, flag, inside) in [
        ("train", "--holdout-kinds", false),
        ("eval", "--only-kinds", true),
    ] {
        let out = run(name, &[flag, "p00030-p00039"]);
        let ds = Dataset::open(&out).unwrap();
        assert_eq!(ds.meta.episodes.len(), 4);
        let ids: std::collections::HashSet<&str> =
            ds.meta.scenes.iter().map(|s| s.id.as_str()).collect();
        for e in &ds.meta.episodes {
            assert!(ids.contains(e.haystack.as_str()) && ids.contains(e.needle.as_str()));
            assert!(e.switch_needles.values().all(|s| ids.contains(s.as_str())));
            let needle_scene = ds.meta.scenes.iter().find(|s| s.id == e.needle).unwrap();
            assert_eq!(needle_scene.objects.len(), 1);
            assert_eq!(needle_scene.objects[0].class, e.target);
        }
        for c in &ds.meta.classes {
            let (k, _) = KindRef::parse_class(c).unwrap();
            assert_eq!(held.contains(k), inside, "{name}: {c}");
        }
        assert!(ds.meta.source.contains(flag), "{}", ds.meta.source);
    }
    let again = run("train-again", &["--holdout-kinds", "p00030-p00039"]);
    assert_eq!(files(&tmp.path().join("train")), files(&again));
}

#[test]
fn synth_episode_flags_fail_with_one_clear_line() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("x");
    let out = out.to_str().unwrap();
    for (args, says) in [
        (vec!["--kinds", "procedural"], "add --episodes"),
        (
            vec!["--episodes", "2", "--kinds", "lego"],
            "unknown kind set",
        ),
        (
            vec![
                "--episodes",
                "2",
                "--kinds",
                "mixed",
                "--holdout-kinds",
                "Gear",
            ],
            "--holdout-kinds: unknown kind \"Gear\"",
        ),
        (
            vec![
                "--episodes",
                "2",
                "--kinds",
                "procedural",
                "--only-kinds",
                "p00009-p00002",
            ],
            "runs backwards",
        ),
        (
            vec![
                "--episodes",
                "2",
                "--kinds",
                "procedural",
                "--only-kinds",
                "p00001",
            ],
            "at least 2",
        ),
        (
            vec!["--episodes", "2", "--parts", "9-3"],
            "parts per haystack",
        ),
        (vec!["--episodes", "0"], "--episodes"),
    ] {
        let mut a = vec!["synth", "--out", out];
        a.extend(args.iter());
        let o = needle(tmp.path(), &a);
        assert_clean_failure(&o, 2, says);
    }
}

#[test]
fn synth_scenes_still_render_the_committed_fixture_bit_for_bit() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("fixture");
    let o = needle(
        tmp.path(),
        &[
            "synth",
            "--out",
            out.to_str().unwrap(),
            "--scenes",
            "30",
            "--seed",
            "7",
            "--width",
            "160",
            "--height",
            "120",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(files(&out), files(&fixture()));
}
