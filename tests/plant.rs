//! A plant on one real PostgreSQL server (`needle::store::test_server`: the one
//! `NEEDLE_TEST_POSTGRES` names, else one started for this test process; skipped with a
//! note when PostgreSQL is not installed), driven through the real binaries: two
//! `needle serve` stations and a `needle worker`, each with its own home.
//!
//! - Two stations and one worker: a dataset imported at one station is seen (rows and
//!   files) at the other; a run queued by `POST /api/training` is trained by the worker,
//!   which promotes the model; both stations serve it within 2 s of the promotion, and a
//!   robot asking a station all the while gets an answer to every request.
//! - Concurrent label edits from two stations: one save wins, the other is a 409 with the
//!   winner's version; nothing is overwritten.
//! - kill -9 of the worker in the middle of a run: another worker (another home: the
//!   checkpoints come from the store) claims it once its lease runs out and resumes from
//!   the last checkpoint, not from 0.

mod common;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use common::*;
use needle::store::{Origin, RunStatus, SharedOptions, Store};

struct Reaper(Child);

impl Drop for Reaper {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

/// A fresh database for one test, or `None` (the test is skipped: the note says why).
fn plant_db(tag: &str) -> Option<String> {
    needle::store::test_server::database(tag)
}

/// The common environment of a plant process: its store, short leases, quiet logs.
fn plant_cmd(home: &Path, url: &str) -> Command {
    let mut c = Command::new(bin());
    c.current_dir(env!("CARGO_MANIFEST_DIR"))
        .arg("--home")
        .arg(home)
        .env_remove("NEEDLE_HOME")
        .env_remove("NEEDLE_TOKEN")
        .env_remove("NEEDLE_TRAINER")
        .env("NEEDLE_STORE", url)
        .env("NEEDLE_LEASE_SECONDS", "3")
        .env("RUST_LOG", "warn");
    c
}

/// `needle serve` as a station of the plant whose runs go to the worker.
fn station(home: &Path, url: &str, bundled: bool) -> (Reaper, String) {
    let mut cmd = plant_cmd(home, url);
    cmd.args(["--trainer", "worker", "serve", "--addr", "127.0.0.1:0"])
        .args(["--camera", "none"])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit());
    if !bundled {
        cmd.env("NEEDLE_BUNDLED", "off");
    }
    let mut child = cmd.spawn().unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let first = lines.next().unwrap().unwrap();
    let addr = first
        .strip_prefix("needle serves http://")
        .unwrap_or_else(|| panic!("{first}"))
        .trim_end_matches('/')
        .to_string();
    std::thread::spawn(move || for _ in lines.by_ref() {});
    (Reaper(child), addr)
}

/// `needle worker` on the plant (no bundled model: its gate then promotes the first model
/// of the plant; its own judgement is the engine's, tested elsewhere).
fn worker(home: &Path, url: &str) -> (Reaper, String) {
    let mut child = plant_cmd(home, url)
        .args(["worker", "--poll-seconds", "0.3"])
        .env("NEEDLE_BUNDLED", "off")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let first = lines.next().unwrap().unwrap();
    assert!(first.starts_with("needle worker on"), "{first}");
    assert!(!first.contains("secret"), "{first}");
    let session = first
        .split("(session ")
        .nth(1)
        .and_then(|s| s.split(',').next())
        .unwrap_or_else(|| panic!("{first}"))
        .to_string();
    std::thread::spawn(move || for _ in lines.by_ref() {});
    (Reaper(child), session)
}

fn import_fixture(home: &Path, url: &str) {
    let o = plant_cmd(home, url)
        .args(["import"])
        .arg(fixture())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
}

/// A PNG of the first fixture scene with one part (a prototype to upload).
fn needle_png() -> PathBuf {
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(fixture().join("dataset.json")).unwrap()).unwrap();
    let scene = meta["scenes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["objects"].as_array().is_some_and(|o| o.len() == 1))
        .expect("a single-part scene in the fixture");
    fixture().join(scene["rgb"].as_str().unwrap())
}

fn upload_prototype(addr: &str, class: &str, png: &Path) -> u16 {
    let bytes = std::fs::read(png).unwrap();
    let boundary = "needle-plant-boundary";
    let mut body = Vec::new();
    write!(
        body,
        "--{boundary}\r\nContent-Disposition: form-data; name=\"class_name\"\r\n\r\n{class}\r\n\
         --{boundary}\r\nContent-Disposition: form-data; name=\"image\"; filename=\"n.png\"\r\n\
         Content-Type: image/png\r\n\r\n"
    )
    .unwrap();
    body.extend_from_slice(&bytes);
    write!(body, "\r\n--{boundary}--\r\n").unwrap();
    let mut s = TcpStream::connect(addr).unwrap();
    write!(
        s,
        "POST /api/prototypes HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\
         Content-Type: multipart/form-data; boundary={boundary}\r\nContent-Length: {}\r\n\r\n",
        body.len()
    )
    .unwrap();
    s.write_all(&body).unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    out[9..12].parse().unwrap()
}

#[test]
fn two_stations_and_a_worker_share_one_store() {
    let Some(url) = plant_db("stations") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let (home_a, home_b, home_w) = (
        tmp.path().join("station-a"),
        tmp.path().join("station-b"),
        tmp.path().join("worker"),
    );
    import_fixture(&home_a, &url);
    let (_a, a) = station(&home_a, &url, true);
    let (_b, b) = station(&home_b, &url, true);

    // Station B sees what was imported at A: the rows, and the files (from the store:
    // B's home had none).
    let (code, frames) = request(&b, "GET", "/api/frames?limit=1000", None);
    assert_eq!(code, 200, "{frames}");
    let frames = frames.as_array().unwrap().clone();
    assert!(frames.len() >= 10, "{}", frames.len());
    let first = frames[0]["id"].as_i64().unwrap();
    assert!(!home_b.join(frames[0]["file"].as_str().unwrap()).exists());
    let mut s = TcpStream::connect(&b).unwrap();
    write!(
        s,
        "GET /api/frames/{first}/image HTTP/1.1\r\nHost: {b}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut out = Vec::new();
    s.read_to_end(&mut out).unwrap();
    assert!(
        out.starts_with(b"HTTP/1.1 200"),
        "{}",
        String::from_utf8_lossy(&out[..60])
    );
    assert!(home_b.join(frames[0]["file"].as_str().unwrap()).exists());

    // A prototype captured at A reaches B (its prototypes follow the store).
    let class = frames_first_class(&a, first);
    assert_eq!(upload_prototype(&a, &class.1, &needle_png()), 201);
    wait_for(
        "station B to have the prototype",
        Duration::from_secs(10),
        || {
            let (_, p) = request(&b, "GET", "/api/prototypes", None);
            p.as_array()
                .is_some_and(|p| p.iter().any(|x| x["class_id"] == class.0))
                .then_some(())
        },
    );

    // Training at A is queued for the worker, which is not running yet.
    let (code, run) = request(
        &a,
        "POST",
        "/api/training",
        Some(r#"{"iterations":30,"preset":"tiny"}"#),
    );
    assert_eq!(code, 202, "{run}");
    assert_eq!(run["status"], "queued", "{run}");
    let run_id = run["id"].as_i64().unwrap();
    let (_, st) = request(&a, "GET", "/api/status", None);
    assert!(
        st["training_run"].is_null(),
        "A trains nothing itself: {st}"
    );

    // A robot asks station B for pickup points all the while: every request is answered,
    // by the bundled model first, then by the plant's model.
    let robot = {
        let b = b.clone();
        let body = format!(r#"{{"class_id":{},"image_id":{first}}}"#, class.0);
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let stop2 = stop.clone();
        let h = std::thread::spawn(move || {
            let mut answers = Vec::new();
            while !stop2.load(std::sync::atomic::Ordering::SeqCst) {
                let (code, v) = request(&b, "POST", "/api/segment", Some(&body));
                answers.push((code, v["model_id"].as_i64()));
            }
            answers
        });
        (stop, h)
    };

    let rt = rt();
    let db = rt
        .block_on(Store::connect(&url, &SharedOptions::default()))
        .unwrap();
    let (_w, _session) = worker(&home_w, &url);
    // The worker promotes its model; both stations serve it within 2 s of that.
    let model_id = wait_for("the worker's model", Duration::from_secs(300), || {
        let r = rt.block_on(db.run(run_id)).unwrap();
        assert_ne!(r.status, RunStatus::Failed, "{r:?}");
        rt.block_on(db.active_model()).unwrap().map(|m| m.id)
    });
    for station in [&a, &b] {
        wait_for(
            "a station to serve the promoted model",
            Duration::from_secs(10),
            || {
                let (_, st) = request(station, "GET", "/api/status", None);
                (st["model_id"].as_i64() == Some(model_id)).then_some(())
            },
        );
    }
    // The 2 s target is a figure (BENCHMARKS.md), not a timed assert on a shared machine:
    // the bound that fails here is wait_for's.
    let followed_ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis() as i64;
    let run = rt.block_on(db.run(run_id)).unwrap();
    assert_eq!(run.status, RunStatus::Finished);
    assert_eq!(run.model_id, Some(model_id));
    // A few answers from the new model, then the robot stops.
    std::thread::sleep(Duration::from_millis(1500));
    robot.0.store(true, std::sync::atomic::Ordering::SeqCst);
    let answers = robot.1.join().unwrap();
    assert!(
        answers.iter().all(|(code, _)| *code == 200),
        "a request failed across the swap: {answers:?}"
    );
    assert_eq!(
        answers.first().unwrap().1,
        None,
        "the bundled model served first"
    );
    assert_eq!(answers.last().unwrap().1, Some(model_id));
    // The audit log says who did what, once.
    let events = rt.block_on(db.events(10_000, None)).unwrap();
    let kinds: Vec<&str> = events.iter().map(|e| e.kind.as_str()).collect();
    let promoted_ms = events
        .iter()
        .find(|e| e.kind == "model.promote")
        .map(|e| e.at)
        .unwrap();
    eprintln!(
        "figure: both stations served the promoted model at most {} ms after the promote committed",
        followed_ms - promoted_ms
    );
    for k in [
        "train.queue",
        "train.claim",
        "train.finish",
        "model.promote",
    ] {
        assert_eq!(
            kinds.iter().filter(|x| **x == k).count(),
            1,
            "{k}: {kinds:?}"
        );
    }
    rt.block_on(db.close());
}

/// A class the frame has a label of: (class id, name).
fn frames_first_class(addr: &str, frame: i64) -> (i64, String) {
    let (_, labels) = request(addr, "GET", &format!("/api/frames/{frame}/labels"), None);
    let class_id = labels["labels"][0]["class_id"].as_i64().unwrap();
    let (_, classes) = request(addr, "GET", "/api/classes", None);
    let name = classes
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["id"] == class_id)
        .unwrap()["name"]
        .as_str()
        .unwrap()
        .to_string();
    (class_id, name)
}

#[test]
fn concurrent_label_edits_from_two_stations_conflict() {
    let Some(url) = plant_db("labels") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    import_fixture(&tmp.path().join("a"), &url);
    let (_a, a) = station(&tmp.path().join("a"), &url, false);
    let (_b, b) = station(&tmp.path().join("b"), &url, false);
    let (_, frames) = request(&b, "GET", "/api/frames?limit=5", None);
    let frame = frames[0]["id"].as_i64().unwrap();
    // Both stations load the frame at the same version.
    let (_, at_a) = request(&a, "GET", &format!("/api/frames/{frame}/labels"), None);
    let (_, at_b) = request(&b, "GET", &format!("/api/frames/{frame}/labels"), None);
    assert_eq!(at_a["labels_version"], at_b["labels_version"]);
    let version = at_a["labels_version"].as_i64().unwrap();
    let class_id = at_a["labels"][0]["class_id"].as_i64().unwrap();
    let save = |x: f64| {
        format!(
            r#"{{"version":{version},"state":"confirmed","labels":[{{"class_id":{class_id},"x":{x},"y":20,"radius":5}}]}}"#
        )
    };
    // Both save at once, each its own edit: exactly one wins.
    let path = format!("/api/frames/{frame}/labels");
    let (pa, pb, ba, bb) = (path.clone(), path.clone(), save(11.0), save(22.0));
    let (a2, b2) = (a.clone(), b.clone());
    let ta = std::thread::spawn(move || request(&a2, "PUT", &pa, Some(&ba)));
    let tb = std::thread::spawn(move || request(&b2, "PUT", &pb, Some(&bb)));
    let (ra, rb) = (ta.join().unwrap(), tb.join().unwrap());
    let mut codes = [ra.0, rb.0];
    codes.sort_unstable();
    assert_eq!(codes, [200, 409], "{ra:?} {rb:?}");
    let (winner, loser) = if ra.0 == 200 { (ra, rb) } else { (rb, ra) };
    assert_eq!(winner.1["labels_version"], version + 1);
    // The loser is told the winner's version and labels, and nothing of its own was kept.
    assert_eq!(
        loser.1["current"]["labels_version"],
        version + 1,
        "{}",
        loser.1
    );
    assert!(
        loser.1["error"]
            .as_str()
            .unwrap()
            .contains("changed by someone else"),
        "{}",
        loser.1
    );
    let won_x = winner.1["labels"][0]["x"].as_f64().unwrap();
    for station in [&a, &b] {
        let (_, now) = request(station, "GET", &path, None);
        assert_eq!(now["labels_version"], version + 1);
        assert_eq!(now["labels"].as_array().unwrap().len(), 1);
        assert_eq!(now["labels"][0]["x"].as_f64(), Some(won_x));
    }
    // Saving again on the version it was shown keeps the loser's edit, on purpose.
    let again = save(33.0).replace(
        &format!(r#""version":{version}"#),
        &format!(r#""version":{}"#, version + 1),
    );
    let (code, _) = request(&b, "PUT", &path, Some(&again));
    assert_eq!(code, 200);
    let rt = rt();
    let db = rt
        .block_on(Store::connect(&url, &SharedOptions::default()))
        .unwrap();
    let saves = rt
        .block_on(db.events(10_000, None))
        .unwrap()
        .into_iter()
        .filter(|e| e.kind == "frame.save" && e.subject == format!("image:{frame}"))
        .count();
    // The import's save, the winner's and the deliberate overwrite: never the stale one.
    assert_eq!(saves, 3);
    rt.block_on(db.close());
}

#[test]
fn a_worker_killed_mid_run_is_resumed_by_another_from_its_checkpoint() {
    let Some(url) = plant_db("kill") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    import_fixture(&tmp.path().join("station"), &url);
    let rt = rt();
    let db = rt
        .block_on(Store::connect(&url, &SharedOptions::default()))
        .unwrap();
    // A station queues a run (as `POST /api/training` does), checkpointing often.
    let settings = needle::train::TrainSettings {
        preset: Some("tiny".into()),
        iterations: 400,
        checkpoint_every: 25,
        ..Default::default()
    };
    let cfg = settings.config("tiny").unwrap();
    let run = rt
        .block_on(db.queue_run(
            cfg.iterations as i64,
            &serde_json::to_string(&cfg).unwrap(),
            Origin::Web,
        ))
        .unwrap();

    let (first, first_session) = worker(&tmp.path().join("worker-1"), &url);
    // Killed after its second checkpoint reached the store.
    let done = wait_for(
        "two checkpoints in the store",
        Duration::from_secs(300),
        || {
            let r = rt.block_on(db.run(run.id)).unwrap();
            assert_ne!(r.status, RunStatus::Failed, "{r:?}");
            let stored = rt
                .block_on(db.files_under(&format!("{}/ckpt-", run.checkpoint_dir)))
                .unwrap();
            (r.iterations_done >= 50 && stored.iter().any(|f| f.path.ends_with(".json")))
                .then_some(r.iterations_done)
        },
    );
    let mut first = first;
    let pid = first.0.id() as libc::pid_t;
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
    let _ = first.0.wait();
    let at_kill = rt.block_on(db.run(run.id)).unwrap();
    assert_eq!(
        at_kill.status,
        RunStatus::Running,
        "the dead worker's run is still its"
    );
    assert!(at_kill.iterations_done >= done);

    // Another worker on another machine (another home): it waits for the lease to run
    // out, claims the run and resumes it from the store's checkpoint.
    let home2 = tmp.path().join("worker-2");
    let (_second, second_session) = worker(&home2, &url);
    assert_ne!(first_session, second_session);
    let finished = wait_for(
        "the resumed run to finish",
        Duration::from_secs(600),
        || {
            let r = rt.block_on(db.run(run.id)).unwrap();
            assert_ne!(r.status, RunStatus::Failed, "{r:?}");
            (r.status == RunStatus::Finished).then_some(r)
        },
    );
    assert_eq!(
        finished.lease_owner.as_deref(),
        Some(second_session.as_str())
    );
    assert!(finished.model_id.is_some());
    let events = rt.block_on(db.events(10_000, None)).unwrap();
    let claims: Vec<&serde_json::Value> = events
        .iter()
        .filter(|e| e.kind == "train.claim" && e.subject == format!("run:{}", run.id))
        .map(|e| &e.detail)
        .collect();
    assert_eq!(claims.len(), 2, "{claims:?}");
    // Newest first: the second claim took the dead worker's running run over.
    assert_eq!(claims[0]["previous_worker"], first_session.as_str());
    assert_eq!(claims[0]["from_status"], "running");
    // The second worker's own log of the run starts at the checkpoint, not at 0.
    let log =
        std::fs::read_to_string(home2.join(&run.checkpoint_dir).join("events.jsonl")).unwrap();
    let started: serde_json::Value = log
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .find(|e| e["event"] == "started")
        .expect("a started event");
    let from = started["start_iteration"].as_i64().unwrap();
    eprintln!(
        "figure: killed at {} iterations done; the second worker resumed from {from}",
        at_kill.iterations_done
    );
    assert!(from >= 50 && from % 25 == 0, "resumed from {from}");
    // The store records progress only once the checkpoint is in it: at most one
    // checkpoint ahead of the progress seen at the kill, never behind it.
    let seen = at_kill.iterations_done;
    assert!(
        from >= seen && from <= seen + 25,
        "resumed from {from}, progress was {seen}"
    );
    // A finished run's checkpoints leave the store.
    let left = rt
        .block_on(db.files_under(&format!("{}/", run.checkpoint_dir)))
        .unwrap();
    assert!(left.is_empty(), "{left:?}");
    rt.block_on(db.close());
}
