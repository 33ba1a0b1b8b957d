//! The README's own flow, as a newcomer runs it: in a fresh folder, with the default
//! relative home `./needle-home`, the whole app (`needle` alone: the terminal app in a real
//! pseudo-terminal and the web page on one engine). Capture a prototype from the keyboard,
//! keep a frame, fix and confirm its labels on the web API, start a short re-train, see the
//! gate judge it and decide, and see the new model serve. Then the home is moved and used
//! again from another folder: a re-train from it starts from its own files.
//!
//! The gate's minimum evidence is set above what the flow can label (`NEEDLE_GATE_MIN_QUERIES
//! =1000`): a 3-iteration run is no evidence either way, so the gate keeps it a candidate and
//! says why, and the operator promotes it by hand from the Models screen, as the README's
//! flow does. (The gate's own decisions on enough queries are tested in `tests/train.rs` and
//! the engine's tests.) 80 labelled synthetic scenes are imported first, through the same
//! relative home, so that the gate really judges both models on a validation fifth.

mod common;

use std::path::Path;
use std::time::Duration;

use common::pty::*;
use common::*;

fn run_in(dir: &Path, args: &[&str]) -> std::process::Output {
    let o = std::process::Command::new(bin())
        .current_dir(dir)
        .args(args)
        .env_remove("NEEDLE_HOME")
        .env_remove("NEEDLE_GATE_MIN_QUERIES")
        .env("RUST_LOG", "warn")
        .output()
        .expect("run needle");
    assert!(
        o.status.success(),
        "needle {args:?} failed: {}{}",
        stdout(&o),
        stderr(&o)
    );
    o
}

fn json(o: &std::process::Output) -> serde_json::Value {
    serde_json::from_str(&stdout(o)).unwrap_or_else(|e| panic!("{e}: {}", stdout(o)))
}

#[test]
fn the_readme_flow_works_from_the_default_relative_home_and_after_the_home_moves() {
    let fresh = tempfile::tempdir().unwrap();
    let dir = fresh.path();
    run_in(
        dir,
        &[
            "synth",
            "--out",
            "scenes",
            "--scenes",
            "80",
            "--width",
            "160",
            "--height",
            "120",
            "--no-depth",
            "--seed",
            "29",
        ],
    );
    run_in(dir, &["import", "scenes"]);
    assert!(dir.join("needle-home/needle.db").is_file());
    assert!(!dir.join("needle-home/needle-home").exists());

    // `needle` alone, as the README's first command runs it.
    let mut pty = spawn_in_pty_at(dir, &[], &[("NEEDLE_GATE_MIN_QUERIES", "1000")], 140, 32);
    let long = Duration::from_secs(120);
    pty.wait_for("1 Live", long);
    pty.wait_for("web http://127.0.0.1:", long);
    let addr = web_addr(&pty.contents()).expect("the web address in the status bar");
    // The first frame went through the bundled model.
    pty.wait_for("capture one first", long);

    // Capture a prototype of a new part from the keyboard.
    pty.send(b"c");
    pty.wait_for("Capture · frozen frame", long);
    pty.send(b"\r");
    pty.wait_for("class name:", long);
    pty.send(b"Bracket");
    pty.send(b"\r");
    pty.wait_for("captured the prototype of Bracket", long);
    // Keep a frame: it is stored with the model's answer as its draft labels.
    // (The first frames after the capture may still be the ones segmented before it: the
    // app says so, and space is pressed again, as an operator would.)
    wait_for("a kept frame", long, || {
        pty.send(b" ");
        std::thread::sleep(Duration::from_millis(400));
        pty.contents().contains("kept frame as image").then_some(())
    });

    // Fix and confirm the kept frame's labels on the web API.
    let (code, frames) = request(&addr, "GET", "/api/frames?state=draft", None);
    assert_eq!(code, 200, "{frames}");
    let kept = frames
        .as_array()
        .or_else(|| frames["frames"].as_array())
        .and_then(|f| f.first().cloned())
        .unwrap_or_else(|| panic!("no draft frame: {frames}"));
    let id = kept["id"].as_i64().expect("frame id");
    let (code, labels) = request(&addr, "GET", &format!("/api/frames/{id}/labels"), None);
    assert_eq!(code, 200, "{labels}");
    let (code, classes) = request(&addr, "GET", "/api/classes", None);
    assert_eq!(code, 200);
    let bracket = classes
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == "Bracket")
        .expect("the captured class")["id"]
        .as_i64()
        .unwrap();
    let body = serde_json::json!({
        "version": labels["labels_version"],
        "state": "confirmed",
        "labels": [{"class_id": bracket, "x": 80.0, "y": 60.0, "radius": 12.0}],
    });
    let (code, saved) = request(
        &addr,
        "PUT",
        &format!("/api/frames/{id}/labels"),
        Some(&body.to_string()),
    );
    assert_eq!(code, 200, "{saved}");
    assert_eq!(saved["label_state"], "confirmed");

    // A short re-train, started as the page starts it. It used to fail at once on a
    // relative home ("cannot read the model card ./needle-home/./needle-home/models/...").
    let (code, run) = request(&addr, "POST", "/api/training", Some(r#"{"iterations":3}"#));
    assert_eq!(code, 202, "{run}");
    let run_id = run["id"].as_i64().expect("run id");
    let runs = wait_for("the run to end", Duration::from_secs(600), || {
        let (_, t) = request(&addr, "GET", "/api/training", None);
        let r = t["runs"]
            .as_array()?
            .iter()
            .find(|r| r["id"] == run_id)?
            .clone();
        (r["status"] != "running" && r["status"] != "queued").then_some(r)
    });
    assert_eq!(runs["status"], "finished", "{runs}");
    // The gate judged it on the validation fifth and decided, with its figures.
    let model = wait_for("the gate's decision", Duration::from_secs(600), || {
        let (_, m) = request(&addr, "GET", "/api/models", None);
        let row = m["models"]
            .as_array()?
            .iter()
            .find(|r| r["training_run_id"] == run_id)?
            .clone();
        row["metrics"].get("validation").is_some().then_some(row)
    });
    let queries = model["metrics"]["validation_queries"].as_u64().unwrap();
    assert!(queries > 0, "{model}");
    let new_id = model["id"].as_i64().unwrap();
    assert_eq!(model["state"], "candidate", "{model}");
    let hold = model["metrics"]["gate_hold"].as_str().unwrap_or_default();
    assert!(
        hold.starts_with(&format!("{queries} validation queries, 1000 needed")),
        "{model}"
    );
    // Both scores, with their intervals, are in the decision.
    assert!(
        hold.contains("against the active model's") && hold.contains('['),
        "{hold}"
    );
    pty.wait_for(&format!("model {new_id} stays a candidate"), long);
    // The operator promotes it from the Models screen.
    pty.send(b"5");
    pty.wait_for("candidate", long);
    pty.send(b"p");
    pty.wait_for(&format!("Make model {new_id} the active model?"), long);
    pty.send(b"y");
    pty.wait_for(&format!("model {new_id} is active"), long);
    let (_, m) = request(&addr, "GET", "/api/models", None);
    assert_eq!(m["active_model_id"], new_id, "{m}");
    // The new model serves the robot's call.
    let seg = serde_json::json!({"class_id": bracket, "image_id": id}).to_string();
    let (code, s) = request(&addr, "POST", "/api/segment", Some(&seg));
    assert_eq!(code, 200, "{s}");
    assert_eq!(s["model_id"], new_id, "{s}");

    pty.send(b"q");
    let st = wait_exit(&mut pty);
    assert!(st.success(), "exit {st}:\n{}", pty.contents());
    assert_restored(&pty);

    // Move the home, and use it from another folder: everything it names is still found.
    let other = tempfile::tempdir().unwrap();
    let moved = other.path().join("moved-home");
    std::fs::rename(dir.join("needle-home"), &moved).unwrap();
    let moved_s = moved.to_str().unwrap();
    let status = json(&run_in(
        other.path(),
        &["--home", moved_s, "status", "--json"],
    ));
    assert_eq!(status["serving"]["model_id"], new_id, "{status}");
    assert_eq!(status["serving"]["method"], "match", "{status}");
    let o = run_in(
        other.path(),
        &[
            "--home",
            moved_s,
            "train",
            "--iterations",
            "2",
            "--promote",
            "never",
            "--json",
        ],
    );
    assert!(stdout(&o).contains("\"event\":\"model\""), "{}", stdout(&o));
}
