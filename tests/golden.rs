//! Goldens that prove a refactor changed nothing a user sees: the bundled compare model's
//! answer (`needle segment --json`: pickup points, scores, areas, peaks) on every fixture
//! pair, compared with `tests/golden/segment_compare.json`.
//!
//! A pair is a haystack of the fixture (two or more parts) and, for each class it holds,
//! the fixture's first single-part image of that class as the needle. The model is named
//! with `--model` (the compare model's file), so the golden keeps meaning the same network
//! when the default bundled model changes.
//!
//! `NEEDLE_BLESS=1 cargo test --release --test golden` rewrites the file; a change to it
//! goes in its own commit that says why.

mod common;

use std::path::{Path, PathBuf};

use common::{fixture, needle_in, stderr, stdout};

fn golden_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/segment_compare.json")
}

/// The compare model the golden was made with.
pub fn compare_model() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("datasets/models/compare/model.safetensors")
}

/// (needle id, haystack id, needle file, haystack file) for every fixture pair.
fn pairs() -> Vec<(String, String, PathBuf, PathBuf)> {
    let d: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture().join("dataset.json")).unwrap())
            .unwrap();
    let scenes = d["scenes"].as_array().unwrap();
    let classes = |s: &serde_json::Value| -> Vec<String> {
        s["objects"]
            .as_array()
            .unwrap()
            .iter()
            .map(|o| o["class"].as_str().unwrap().to_string())
            .collect()
    };
    let mut out = Vec::new();
    for h in scenes.iter().filter(|s| classes(s).len() >= 2) {
        let mut kinds = classes(h);
        kinds.sort();
        kinds.dedup();
        for k in kinds {
            let Some(n) = scenes.iter().find(|s| classes(s) == [k.clone()]) else {
                continue;
            };
            out.push((
                n["id"].as_str().unwrap().to_string(),
                h["id"].as_str().unwrap().to_string(),
                fixture().join(n["rgb"].as_str().unwrap()),
                fixture().join(h["rgb"].as_str().unwrap()),
            ));
        }
    }
    out
}

fn segment(dir: &Path, needle: &Path, haystack: &Path) -> serde_json::Value {
    let model = compare_model();
    let o = needle_in(
        dir,
        &dir.join("no-home"),
        &[
            "segment",
            "--json",
            "--model",
            model.to_str().unwrap(),
            "--needle",
            needle.to_str().unwrap(),
            "--haystack",
            haystack.to_str().unwrap(),
        ],
        &[],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let mut v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    // Where the model file lies is not part of the answer.
    v.as_object_mut().unwrap().remove("model");
    v
}

/// Equal up to the last printed digit: the CLI rounds points to 0.01 px and scores to
/// 0.001, so a sum taken in another order may move a value by one step.
fn close(a: &serde_json::Value, b: &serde_json::Value, path: &str) -> Result<(), String> {
    use serde_json::Value::*;
    match (a, b) {
        (Number(x), Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            let tol = 0.011 + 1e-3 * y.abs();
            if (x - y).abs() <= tol {
                Ok(())
            } else {
                Err(format!("{path}: {x} != {y}"))
            }
        }
        (Array(x), Array(y)) if x.len() == y.len() => x
            .iter()
            .zip(y)
            .enumerate()
            .try_for_each(|(i, (x, y))| close(x, y, &format!("{path}[{i}]"))),
        (Object(x), Object(y)) if x.len() == y.len() => x.iter().try_for_each(|(k, v)| {
            close(
                v,
                y.get(k).ok_or(format!("{path}.{k} missing"))?,
                &format!("{path}.{k}"),
            )
        }),
        _ if a == b => Ok(()),
        _ => Err(format!("{path}: {a} != {b}")),
    }
}

#[test]
fn the_compare_models_answers_on_the_fixture_pairs_hold() {
    let tmp = tempfile::tempdir().unwrap();
    let pairs = pairs();
    assert!(pairs.len() >= 30, "{} pairs", pairs.len());
    // Two at a time: the machine's two cores.
    let results: Vec<serde_json::Value> = std::thread::scope(|s| {
        let half = pairs.len().div_ceil(2);
        let jobs: Vec<_> = pairs
            .chunks(half)
            .map(|chunk| {
                let dir = tmp.path();
                s.spawn(move || {
                    chunk
                        .iter()
                        .map(|(nid, hid, n, h)| {
                            serde_json::json!({
                                "needle": nid,
                                "haystack": hid,
                                "answer": segment(dir, n, h),
                            })
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        jobs.into_iter().flat_map(|j| j.join().unwrap()).collect()
    });
    let got = serde_json::Value::Array(results);
    if std::env::var_os("NEEDLE_BLESS").is_some() {
        std::fs::create_dir_all(golden_path().parent().unwrap()).unwrap();
        std::fs::write(
            golden_path(),
            serde_json::to_string_pretty(&got).unwrap() + "\n",
        )
        .unwrap();
        return;
    }
    let want: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(golden_path()).unwrap()).unwrap();
    let found = got
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["answer"]["instances"].as_array().unwrap().len())
        .sum::<usize>();
    assert!(found > 0, "the model finds nothing at all: {got}");
    if let Err(e) = close(&got, &want, "pairs") {
        panic!("the answers changed ({e}); if that is meant, bless the golden in its own commit");
    }
}
