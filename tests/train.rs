//! `needle train` on the committed fixture with the `tiny` preset: the loss falls, the run
//! is registered, a SIGKILLed run resumes to the same weights as one that never stopped,
//! and bad input gives one clear line.

mod common;

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

use common::*;

fn events(out: &str) -> Vec<serde_json::Value> {
    out.lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .collect()
}

const TRAIN: &[&str] = &[
    "train",
    "--preset",
    "tiny",
    "--iterations",
    "30",
    "--checkpoint-every",
    "10",
    "--seed",
    "3",
    "--json",
];

fn with_data<'a>(args: &[&'a str], data: &'a str) -> Vec<&'a str> {
    let mut v = args.to_vec();
    v.extend(["--data", data]);
    v
}

/// `needle train` on the tiny preset for `iterations`, JSON events, the dataset `data`,
/// then `extra`.
fn tiny_train<'a>(iterations: &'a str, data: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut v = vec![
        "train",
        "--preset",
        "tiny",
        "--iterations",
        iterations,
        "--json",
        "--data",
        data,
    ];
    v.extend_from_slice(extra);
    v
}

/// The model file a training run's events announce, and its card.
fn trained_model(
    home: &std::path::Path,
    ev: &[serde_json::Value],
) -> (std::path::PathBuf, serde_json::Value) {
    let model = ev.iter().find(|e| e["event"] == "model").unwrap();
    let file = home.join(model["file"].as_str().unwrap());
    let card =
        serde_json::from_slice(&std::fs::read(file.with_extension("json")).unwrap()).unwrap();
    (file, card)
}

/// `needle eval` of `model` on the fixture's hold-out protocol (the fixture is too small for
/// the re-training split's fifth) succeeds with some queries.
fn assert_evaluates(home: &std::path::Path, model: &std::path::Path, data: &str) {
    let o = needle(
        home,
        &[
            "eval",
            "--model",
            model.to_str().unwrap(),
            "--data",
            data,
            "--holdout",
            "Axis,Bearing",
            "--json",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let m: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert!(m["counts"]["queries"].as_u64().unwrap() > 0, "{m}");
}

/// Runs `needle` and SIGKILLs it as soon as a line of its stdout satisfies `when`.
fn kill_when(home: &std::path::Path, args: &[&str], when: impl Fn(&str) -> bool) {
    let mut child = Command::new(bin())
        .arg("--home")
        .arg(home)
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let reader = BufReader::new(child.stdout.take().unwrap());
    for line in reader.lines().map_while(Result::ok) {
        if when(&line) {
            break;
        }
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
}

#[test]
fn trains_on_the_workspace_labels_and_registers_the_model() {
    let tmp = tempfile::tempdir().unwrap();
    let home = tmp.path().join("home");
    let o = needle(&home, &["import", fixture().to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = needle(
        &home,
        &[
            "train",
            "--preset",
            "tiny",
            "--iterations",
            "60",
            "--checkpoint-every",
            "30",
            "--json",
            "--lr",
            "0.002",
            "--weighting",
            "equal",
            "--tasks",
            "1-4",
            "--promote",
            "always",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let ev = events(&stdout(&o));
    let its: Vec<&serde_json::Value> = ev.iter().filter(|e| e["event"] == "iteration").collect();
    assert_eq!(its.len(), 60);
    let mean = |xs: &[&serde_json::Value], k: usize| {
        xs.iter()
            .map(|e| e["losses"][k].as_f64().unwrap())
            .sum::<f64>()
            / xs.len() as f64
    };
    // Task 2 (find every part) is the easiest signal: it must fall within a few dozen steps.
    // Measured on this run (fixed seed, 2 threads, 2026-12-17): 0.9452 -> 0.9284, a fall
    // of 0.0168; half of it is asked, so a run that does not learn (a flat or rising loss,
    // or noise around one value) fails.
    let (first, last) = (mean(&its[..10], 1), mean(&its[50..], 1));
    assert!(
        first - last > 0.008,
        "task 2 loss did not fall by 0.008: {first} -> {last}"
    );
    for e in &its {
        let l: Vec<f64> = (0..4).map(|k| e["losses"][k].as_f64().unwrap()).collect();
        // Soft IoU (tasks 1-3) and the vector spread (task 4, a mean of acos/pi terms) all
        // lie in [0, 1]; a finite value outside is a bug.
        assert!(l.iter().all(|v| (0.0..=1.0).contains(v)), "{e}");
        // Equal weighting: the total is their plain sum.
        let total = e["total_loss"].as_f64().unwrap();
        assert!((total - l.iter().sum::<f64>()).abs() < 1e-4, "{e}");
    }
    assert_eq!(ev.iter().filter(|e| e["event"] == "checkpoint").count(), 2);
    let model = ev
        .iter()
        .find(|e| e["event"] == "model")
        .expect("model event");
    assert_eq!(model["state"], "active", "--promote always makes it active");
    let file = home.join(model["file"].as_str().unwrap());
    assert_eq!(sha256_file(&file), model["sha256"].as_str().unwrap());
    assert!(
        file.with_extension("json").exists(),
        "model card beside the weights"
    );
    let o = needle(&home, &["status", "--json"]);
    let st: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert_eq!(st["runs"][0]["status"], "finished");
    assert_eq!(st["models"][0]["state"], "active");
}

#[test]
fn a_run_killed_with_sigkill_resumes_to_the_same_weights() {
    let tmp = tempfile::tempdir().unwrap();
    let data = fixture();
    let data = data.to_str().unwrap();

    // The reference: one uninterrupted run.
    let o = needle(&tmp.path().join("a"), &with_data(TRAIN, data));
    assert!(o.status.success(), "{}", stderr(&o));
    let reference = events(&stdout(&o));
    let ref_sha = reference.iter().find(|e| e["event"] == "model").unwrap()["sha256"].clone();

    // The same run, killed after its second checkpoint.
    let home = tmp.path().join("b");
    kill_when(&home, &with_data(TRAIN, data), |l| {
        l.contains("\"checkpoint\"") && l.contains("\"iteration\":20")
    });

    let o = needle(&home, &["status", "--json"]);
    let st: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert_eq!(st["runs"][0]["status"], "interrupted", "{st}");
    assert!(st["models"].as_array().unwrap().is_empty());

    let o = needle(&home, &["train", "--resume", "--json", "--data", data]);
    assert!(o.status.success(), "{}", stderr(&o));
    let ev = events(&stdout(&o));
    let started = ev.iter().find(|e| e["event"] == "started").unwrap();
    assert_eq!(started["start_iteration"], 20);
    assert_eq!(ev.iter().filter(|e| e["event"] == "iteration").count(), 10);
    let sha = ev.iter().find(|e| e["event"] == "model").unwrap()["sha256"].clone();
    assert_eq!(
        sha, ref_sha,
        "resumed weights differ from the uninterrupted run's"
    );

    // The losses of the last ten iterations are the reference's, exactly.
    let tail = |evs: &[serde_json::Value]| -> Vec<String> {
        evs.iter()
            .filter(|e| e["event"] == "iteration" && e["iteration"].as_u64().unwrap() > 20)
            .map(|e| e["losses"].to_string())
            .collect()
    };
    assert_eq!(tail(&ev), tail(&reference));
}

#[test]
fn bad_training_input_is_one_clear_line() {
    let tmp = tempfile::tempdir().unwrap();
    let home = tmp.path().join("home");
    let data = fixture();
    let data = data.to_str().unwrap();

    let o = needle(&home, &["train", "--preset", "tiny", "--iterations", "5"]);
    assert_clean_failure(&o, 2, "no labelled images");

    let o = needle(
        &home,
        &["train", "--preset", "tiny", "--data", "/no/such/dir"],
    );
    assert_clean_failure(&o, 2, "cannot read");

    let o = needle(
        &home,
        &[
            "train",
            "--preset",
            "tiny",
            "--data",
            data,
            "--holdout",
            "Gearbox",
        ],
    );
    assert_clean_failure(&o, 2, "unknown class \"Gearbox\" in --holdout");

    let o = needle(&home, &["train", "--resume"]);
    assert_clean_failure(&o, 2, "no interrupted or stopped training run");

    // A run whose checkpoints are all corrupt cannot resume, and says so.
    kill_when(&home, &with_data(TRAIN, data), |l| {
        l.contains("\"checkpoint\"")
    });
    for e in std::fs::read_dir(home.join("runs")).unwrap().flatten() {
        for f in std::fs::read_dir(e.path()).unwrap().flatten() {
            if f.file_name().to_string_lossy().ends_with(".safetensors") {
                std::fs::write(f.path(), b"not a tensor file").unwrap();
            }
        }
    }
    let o = needle(&home, &["train", "--resume", "--data", data]);
    let err = stderr(&o);
    assert_ne!(o.status.code(), Some(0));
    assert!(err.contains("no usable checkpoint"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn ctrl_c_saves_a_checkpoint_stops_with_130_and_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let home = tmp.path().join("home");
    let data = fixture();
    let data = data.to_str().unwrap();
    let mut args = with_data(TRAIN, data);
    args[4] = "400"; // iterations: long enough to be interrupted
    let mut child = Command::new(bin())
        .arg("--home")
        .arg(&home)
        .args(&args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut reader = BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    while reader.read_line(&mut line).unwrap() > 0 {
        if line.contains("\"iteration\":3,") {
            break;
        }
        line.clear();
    }
    let st = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    let rest: Vec<String> = reader.lines().map_while(Result::ok).collect();
    let out = child.wait_with_output().unwrap();
    assert_eq!(
        out.status.code(),
        Some(130),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("needle train --resume"), "{err}");
    let stopped = rest
        .iter()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find(|e| e["event"] == "stopped")
        .expect("a stopped event");
    let at = stopped["iteration"].as_u64().unwrap();
    assert!((3..400).contains(&at));

    let o = needle(&home, &["status", "--json"]);
    let st: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert_eq!(st["runs"][0]["status"], "cancelled");

    let o = needle(
        &home,
        &[
            "train",
            "--resume",
            "--json",
            "--iterations",
            &(at + 2).to_string(),
            "--data",
            data,
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let ev = events(&stdout(&o));
    assert_eq!(
        ev.iter().find(|e| e["event"] == "started").unwrap()["start_iteration"],
        at
    );
    assert_eq!(ev.iter().filter(|e| e["event"] == "iteration").count(), 2);
}

#[test]
fn depth_channel_and_the_other_weightings_train() {
    let tmp = tempfile::tempdir().unwrap();
    let data = fixture();
    for (weighting, tasks) in [("kgc", "1-3"), ("equal", "1"), ("aux", "1-4")] {
        let home = tmp.path().join(weighting);
        let o = needle(
            &home,
            &[
                "train",
                "--preset",
                "tiny",
                "--channels",
                "rgbd",
                "--iterations",
                "3",
                "--json",
                "--weighting",
                weighting,
                "--tasks",
                tasks,
                "--data",
                data.to_str().unwrap(),
            ],
        );
        assert!(o.status.success(), "{weighting}: {}", stderr(&o));
        let ev = events(&stdout(&o));
        let its: Vec<_> = ev.iter().filter(|e| e["event"] == "iteration").collect();
        assert_eq!(its.len(), 3);
        // Only the asked-for tasks have losses.
        let on: Vec<bool> = (0..4).map(|k| !its[0]["losses"][k].is_null()).collect();
        let want: Vec<bool> = match tasks {
            "1" => vec![true, false, false, false],
            "1-3" => vec![true, true, true, false],
            _ => vec![true; 4],
        };
        assert_eq!(on, want, "{weighting}");
        let model = ev.iter().find(|e| e["event"] == "model").unwrap();
        let card: serde_json::Value = serde_json::from_slice(
            &std::fs::read(
                home.join(model["file"].as_str().unwrap())
                    .with_extension("json"),
            )
            .unwrap(),
        )
        .unwrap();
        assert_eq!(card["config"]["channels"], "rgbd");
    }
}

#[test]
fn the_similarity_gate_and_another_input_size_train_evaluate_and_check_their_options() {
    let tmp = tempfile::tempdir().unwrap();
    let home = tmp.path().join("home");
    let data = fixture();
    let data = data.to_str().unwrap();
    let with = |extra: &[&'static str]| tiny_train("3", data, extra);
    let o = needle(&home, &with(&["--similarity-gate"]));
    assert_clean_failure(&o, 2, "--similarity-gate needs --needle-crop");
    let o = needle(
        &home,
        &with(&[
            "--needle-crop",
            "4",
            "--similarity-gate",
            "--similarity-stack",
            "5",
        ]),
    );
    assert_clean_failure(&o, 2, "similarity stack 5 must be 1 to 4");
    let o = needle(&home, &with(&["--input", "12"]));
    assert_clean_failure(&o, 2, "--input \"12\": expected WxH");

    let o = needle(
        &home,
        &with(&[
            "--needle-crop",
            "4",
            "--switch-pairs",
            "--similarity-gate",
            "--similarity-stack",
            "3",
            "--input",
            "80x60",
        ]),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let ev = events(&stdout(&o));
    // The similarity loss is off unless asked for.
    assert!(ev
        .iter()
        .filter(|e| e["event"] == "iteration")
        .all(|e| e.get("similarity_loss").is_none()));
    let (file, card) = trained_model(&home, &ev);
    let preset = &card["config"]["preset"];
    assert!(preset["similarity_loss"].is_null());
    assert_eq!(preset["similarity"].as_f64(), Some(0.25));
    assert_eq!(preset["similarity_stack"], 3);
    assert_eq!(
        (
            preset["input_width"].as_u64(),
            preset["input_height"].as_u64()
        ),
        (Some(80), Some(60))
    );

    // The evaluation crops the needles as the model was trained and runs its gate.
    assert_evaluates(&home, &file, data);
}

#[test]
fn the_similarity_loss_trains_is_reported_and_checks_its_options() {
    let tmp = tempfile::tempdir().unwrap();
    let home = tmp.path().join("home");
    let data = fixture();
    let data = data.to_str().unwrap();
    let with = |extra: &[&'static str]| tiny_train("4", data, extra);
    let o = needle(
        &home,
        &with(&["--needle-crop", "3", "--similarity-loss", "1"]),
    );
    assert_clean_failure(&o, 2, "--similarity-loss needs --similarity-gate");
    let gate = [
        "--needle-crop",
        "3",
        "--similarity-gate",
        "--similarity-loss",
    ];
    for bad in ["0", "NaN", "inf"] {
        let o = needle(&home, &with(&[&gate[..], &[bad]].concat()));
        assert_clean_failure(&o, 2, "must be a positive number");
    }
    let o = needle(
        &home,
        &with(&[&gate[..], &["1", "--tasks", "2-4"]].concat()),
    );
    assert_clean_failure(&o, 2, "--similarity-loss needs task 1");

    // Equal weighting, so the total is a plain sum to check.
    let o = needle(
        &home,
        &with(&[&gate[..], &["0.5", "--weighting", "equal"]].concat()),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let ev = events(&stdout(&o));
    let its: Vec<_> = ev.iter().filter(|e| e["event"] == "iteration").collect();
    assert_eq!(its.len(), 4);
    for e in &its {
        let l = e["similarity_loss"].as_f64().unwrap_or(f64::NAN);
        // A balanced cross-entropy of a sigmoid: positive, and finite.
        assert!(l.is_finite() && l > 0.0, "{e}");
        // Added to the total with its weight, beside the four tasks' weights.
        let tasks: f64 = (0..4).map(|k| e["losses"][k].as_f64().unwrap()).sum();
        let total = e["total_loss"].as_f64().unwrap();
        assert!((total - (tasks + 0.5 * l)).abs() < 1e-4, "{e}");
        assert_eq!(e["weights"], serde_json::json!([1.0, 1.0, 1.0, 1.0]));
    }
    let (_, card) = trained_model(&home, &ev);
    assert_eq!(
        card["config"]["preset"]["similarity_loss"].as_f64(),
        Some(0.5)
    );
}

#[test]
fn the_similarity_output_trains_is_stored_evaluates_and_checks_its_option() {
    let tmp = tempfile::tempdir().unwrap();
    let home = tmp.path().join("home");
    let data = fixture();
    let data = data.to_str().unwrap();
    let with =
        |extra: &[&'static str]| tiny_train("3", data, &[&["--needle-crop", "3"], extra].concat());
    let o = needle(&home, &with(&["--similarity-output"]));
    assert_clean_failure(&o, 2, "--similarity-output needs --similarity-gate");

    let o = needle(
        &home,
        &with(&[
            "--similarity-gate",
            "--similarity-output",
            "--similarity-loss",
            "0.5",
        ]),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let ev = events(&stdout(&o));
    let its: Vec<_> = ev.iter().filter(|e| e["event"] == "iteration").collect();
    assert_eq!(its.len(), 3);
    assert!(its
        .iter()
        .all(|e| e["total_loss"].as_f64().is_some_and(f64::is_finite)));
    let (file, card) = trained_model(&home, &ev);
    let preset = &card["config"]["preset"];
    assert_eq!(preset["similarity_output"], true);
    assert_eq!(preset["similarity_loss"].as_f64(), Some(0.5));

    // The model file carries the option, so the evaluation's gated maps are masked too
    // (the net code applies it; nothing here asks for it).
    assert_evaluates(&home, &file, data);
}

/// The model event of `needle train --json`'s output.
fn model_event(o: &std::process::Output) -> serde_json::Value {
    events(&stdout(o))
        .into_iter()
        .find(|e| e["event"] == "model")
        .unwrap_or_else(|| panic!("no model event: {}", stderr(o)))
}

#[test]
fn needle_train_goes_through_the_apps_gate_and_says_what_it_decided() {
    let tmp = tempfile::tempdir().unwrap();
    let home = tmp.path().join("home");
    let off = [("NEEDLE_BUNDLED", "off")];
    let run = |extra: &[&str]| {
        let mut args = vec!["train", "--preset", "tiny", "--iterations", "3", "--json"];
        args.extend_from_slice(extra);
        needle_in(tmp.path(), &home, &args, &off)
    };
    assert!(needle(&home, &["import", fixture().to_str().unwrap()])
        .status
        .success());
    // No model at all: the gate makes the first one active and says why.
    let o = run(&[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let m = model_event(&o);
    assert_eq!(m["state"], "active", "{m}");
    assert_eq!(m["promote"], "gate");
    assert!(
        m["decision"]
            .as_str()
            .unwrap()
            .starts_with("gate: first model"),
        "{m}"
    );
    // --promote never leaves a candidate.
    let o = run(&["--promote", "never"]);
    let m = model_event(&o);
    assert_eq!(m["state"], "candidate", "{m}");
    // Over a serving model, the fixture's validation fifth is too little evidence for the
    // default minimum (20 queries): the candidate stays one, and the decision says why.
    let o = run(&[]);
    let m = model_event(&o);
    assert_eq!(m["state"], "candidate", "{m}");
    let d = m["decision"].as_str().unwrap();
    assert!(d.contains("validation queries, 20 needed"), "{m}");
    // With the minimum lowered (--gate-min-queries 0), the gate's decision agrees with the
    // state it leaves, and names the figures it compared with their intervals.
    let o = run(&["--gate-min-queries", "0"]);
    let m = model_event(&o);
    let d = m["decision"].as_str().unwrap();
    assert!(d.contains("queries") && d.contains('['), "{m}");
    match m["state"].as_str().unwrap() {
        "active" => assert!(d.contains("at least the active model"), "{m}"),
        "rejected" => assert!(d.contains("below the active model"), "{m}"),
        other => panic!("{other}: {m}"),
    }
    // The readable form prints the decision on its own line.
    let o = needle_in(
        tmp.path(),
        &home,
        &["train", "--preset", "tiny", "--iterations", "2"],
        &off,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).lines().any(|l| l.starts_with("gate: ")),
        "{}",
        stdout(&o)
    );

    // A home served by the bundled model, trained from a folder (no labelled frames in
    // the store to compare on): a few tiny iterations do not replace the bundled model. With
    // no validation query at all it stays a candidate, and the decision says why.
    let fresh = tmp.path().join("fresh");
    let data = fixture();
    let o = needle(&fresh, &tiny_train("3", data.to_str().unwrap(), &[]));
    assert!(o.status.success(), "{}", stderr(&o));
    let m = model_event(&o);
    assert_eq!(m["state"], "candidate", "{m}");
    assert!(
        m["decision"]
            .as_str()
            .unwrap()
            .contains("0 validation queries, 20 needed"),
        "{m}"
    );
    let o = needle(&fresh, &["status", "--json"]);
    let st: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert!(
        st["models"]
            .as_array()
            .unwrap()
            .iter()
            .all(|m| m["state"] != "active"),
        "{st}"
    );
}

#[test]
fn a_second_training_on_the_same_home_says_so_in_one_line() {
    let tmp = tempfile::tempdir().unwrap();
    let home = tmp.path().join("home");
    let data = fixture();
    let data = data.to_str().unwrap();
    let mut first = Command::new(bin())
        .arg("--home")
        .arg(&home)
        .args(tiny_train("1000000", data, &[]))
        .env_remove("NEEDLE_HOME")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Once it has started training, it holds the home's training lock.
    let mut lines = BufReader::new(first.stdout.take().unwrap()).lines();
    let started = lines
        .by_ref()
        .map_while(Result::ok)
        .any(|l| l.contains("\"started\""));
    assert!(started, "the first training did not start");
    let o = needle(&home, &tiny_train("3", data, &[]));
    assert_clean_failure(&o, 1, "already training");
    assert!(
        stderr(&o).contains(&first.id().to_string()),
        "{}",
        stderr(&o)
    );
    first.kill().unwrap();
    first.wait().unwrap();
    // Its lock died with it.
    let o = needle(&home, &tiny_train("2", data, &["--promote", "never"]));
    assert!(o.status.success(), "{}", stderr(&o));
}
