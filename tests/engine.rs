//! The live engine on a real home (SQLite file in a temp dir), with `tiny` models: swaps
//! under concurrent inference, background training with progress, cancel and resume, a
//! SIGKILLed `needle train` resumed through the engine, a crash in the middle of a
//! promotion, the camera folder with slow writers, and the live loop.

mod common;

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use candle_core::Device;
use needle::data::synth::{render_scene, SynthConfig};
use needle::data::Frame;
use needle::engine::{
    CrashPoint, Engine, EngineEvent, EngineOptions, FolderSource, FrameSource, JobEnd,
    PrototypeImage, SequenceSource, SynthSource,
};
use needle::infer::BundledModel;
use needle::model::preset::{Channels, ModelConfig, Preset};
use needle::model::Weighting;
use needle::modelfile::{self, ModelCard};
use needle::store::{ModelState, Origin, RunStatus};
use needle::train::{register_file, TrainSettings};

use common::*;

fn opts() -> EngineOptions {
    EngineOptions {
        bundled_model: BundledModel::Off,
        default_preset: "tiny".into(),
        // The gate's minimum evidence (20 validation queries) is off here: these tests gate
        // on a handful of frames to test the swap, not the evidence (its own test sets it).
        min_validation_queries: 0,
        ..Default::default()
    }
}

fn write_model(dir: &Path, seed: u64) -> PathBuf {
    let cfg = ModelConfig {
        preset: Preset::tiny(),
        channels: Channels::Rgb,
    };
    let bytes = needle::infer::method::random_weights(&cfg, seed, &Device::Cpu).unwrap();
    let card = ModelCard {
        format: modelfile::CARD_FORMAT.into(),
        version: 1,
        config: cfg,
        classes: vec!["Axis".into()],
        iterations: 0,
        training: serde_json::Value::Null,
        metrics: serde_json::Value::Null,
        sha256: String::new(),
        created_ms: modelfile::now_ms(),
    };
    modelfile::write(dir, &bytes, card).unwrap()
}

async fn add_model(e: &Engine, seed: u64) -> i64 {
    let path = write_model(&e.workspace().models_dir(), seed);
    register_file(
        e.workspace(),
        e.store(),
        &path,
        &serde_json::json!({}),
        None,
    )
    .await
    .unwrap()
    .id
}

fn scene(index: u64) -> Frame {
    let cfg = SynthConfig {
        width: 160,
        height: 120,
        needle_share: 0.0,
        depth: false,
    };
    let s = render_scene(&cfg, 11, index);
    Frame {
        rgb: s.rgb,
        depth: None,
    }
}

fn import_fixture(home: &Path) {
    let o = needle(home, &["import", fixture().to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
}

async fn prototype(e: &Engine) -> i64 {
    e.capture_prototype(
        "Axis",
        PrototypeImage::Frame {
            frame: scene(100),
            crop: None,
        },
        Origin::Tui,
    )
    .await
    .unwrap()
    .class_id
}

async fn active_rows(e: &Engine) -> Vec<i64> {
    e.store()
        .models()
        .await
        .unwrap()
        .into_iter()
        .filter(|m| m.state == ModelState::Active)
        .map(|m| m.id)
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn swaps_under_concurrent_inference_never_fail_and_tag_the_model_active_at_the_start() {
    let tmp = tempfile::tempdir().unwrap();
    let e = Engine::open(tmp.path(), opts()).await.unwrap();
    let a = add_model(&e, 1).await;
    let b = add_model(&e, 2).await;
    e.promote(a, Origin::Tui, "start").await.unwrap();
    let class = prototype(&e).await;

    type Record = (Instant, Instant, Result<(Option<i64>, u64), String>);
    let results: Arc<Mutex<Vec<Record>>> = Arc::default();
    let stop = Arc::new(AtomicBool::new(false));
    let mut threads = Vec::new();
    for t in 0..4u64 {
        let (e, results, stop) = (e.clone(), results.clone(), stop.clone());
        threads.push(std::thread::spawn(move || {
            let frame = scene(t);
            while !stop.load(Ordering::Relaxed) {
                let t0 = Instant::now();
                let r = e
                    .segment(&frame, &[class])
                    .map(|s| {
                        assert!(s.detections.iter().all(|d| d.model_id == s.model_id));
                        (s.model_id, s.generation)
                    })
                    .map_err(|e| e.to_string());
                results.lock().unwrap().push((t0, Instant::now(), r));
            }
        }));
    }
    // A swap every few milliseconds: promote B, roll back to A, and again.
    let mut swaps = 0;
    let t = Instant::now();
    // Until enough frames have run across the swaps (a loaded machine is slower, so the
    // stop is a count, with a generous cap, not a duration).
    while (swaps < 60 || results.lock().unwrap().len() < 60)
        && t.elapsed() < Duration::from_secs(120)
    {
        if swaps % 2 == 0 {
            e.promote(b, Origin::Tui, "swap").await.unwrap();
        } else {
            e.rollback(a, Origin::Tui).await.unwrap();
        }
        swaps += 1;
        tokio::time::sleep(Duration::from_millis(3)).await;
    }
    tokio::time::sleep(Duration::from_millis(50)).await;
    stop.store(true, Ordering::Relaxed);
    for t in threads {
        t.join().unwrap();
    }

    let history = e.active_history();
    let results = std::mem::take(&mut *results.lock().unwrap());
    let failures: Vec<&String> = results.iter().filter_map(|r| r.2.as_ref().err()).collect();
    assert!(
        failures.is_empty(),
        "{} failures: {:?}",
        failures.len(),
        &failures[..1]
    );
    assert!(results.len() > 50, "only {} frames", results.len());
    let mut generations = std::collections::HashSet::new();
    for (t0, t1, r) in results.iter() {
        let (id, g) = r.as_ref().unwrap();
        generations.insert(*g);
        let k = history
            .iter()
            .position(|h| h.generation == *g)
            .expect("generation in the history");
        assert_eq!(history[k].model_id, *id, "tag and generation disagree");
        // Active at some moment of the request: made active before it ended, and not
        // replaced before it began.
        assert!(history[k].at <= *t1);
        if let Some(next) = history.get(k + 1) {
            assert!(next.settled >= *t0);
        }
    }
    assert!(
        generations.len() > 10,
        "frames saw only {} models",
        generations.len()
    );
    assert_eq!(active_rows(&e).await.len(), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_training_job_broadcasts_progress_can_be_cancelled_resumed_and_gated() {
    let tmp = tempfile::tempdir().unwrap();
    import_fixture(tmp.path());
    let e = Engine::open(tmp.path(), opts()).await.unwrap();
    let (mut rx1, mut rx2) = (e.subscribe(), e.subscribe());
    let train = TrainSettings {
        iterations: 8,
        checkpoint_every: 4,
        lr: Some(0.002),
        weighting: Weighting::Equal,
        ..Default::default()
    };
    let run = e.start_training(train.clone(), Origin::Tui).await.unwrap();
    // One job at a time.
    let busy = e
        .start_training(train.clone(), Origin::Web)
        .await
        .unwrap_err();
    assert!(busy.to_string().contains("already running"), "{busy}");
    let end = e.wait_training().await.unwrap();
    let JobEnd::Finished {
        model_id, decision, ..
    } = end
    else {
        panic!("{end:?}")
    };
    let d = decision.unwrap();
    assert!(d.promoted, "{d:?}");
    assert_eq!(e.active_model_id(), Some(model_id));
    assert_eq!(
        e.store().run(run.id).await.unwrap().status,
        RunStatus::Finished
    );
    let run_dir = e.workspace().path(&run.checkpoint_dir).unwrap();
    assert!(run_dir.join(needle::train::EVENTS_FILE).exists());
    for rx in [&mut rx1, &mut rx2] {
        let mut its = 0;
        let (mut started, mut finished, mut promoted) = (false, false, false);
        while let Ok(ev) = rx.try_recv() {
            match ev {
                EngineEvent::Training {
                    progress: needle::train::TrainEvent::Iteration { .. },
                    ..
                } => its += 1,
                EngineEvent::JobStarted { .. } => started = true,
                EngineEvent::JobFinished { .. } => finished = true,
                EngineEvent::Promoted { model_id: m, .. } => promoted = m == model_id,
                _ => {}
            }
        }
        assert_eq!(its, 8);
        assert!(started && finished && promoted);
    }

    // Cancel a second job at its first iteration: it checkpoints and stops, resumable.
    let mut rx = e.subscribe();
    let run2 = e
        .start_training(
            TrainSettings {
                iterations: 400,
                ..train.clone()
            },
            Origin::Tui,
        )
        .await
        .unwrap();
    loop {
        match rx.recv().await.unwrap() {
            EngineEvent::Training {
                progress: needle::train::TrainEvent::Iteration { .. },
                ..
            } => break,
            EngineEvent::JobFailed { error, .. } => panic!("{error}"),
            _ => {}
        }
    }
    e.cancel_training(Origin::Web).await.unwrap();
    let end = e.wait_training().await.unwrap();
    let JobEnd::Cancelled { iteration, .. } = end else {
        panic!("{end:?}")
    };
    assert!((1..400).contains(&iteration));
    let r = e.store().run(run2.id).await.unwrap();
    assert_eq!(r.status, RunStatus::Cancelled);
    assert_eq!(
        e.active_model_id(),
        Some(model_id),
        "active model untouched"
    );
    let audit = e.store().events(500, None).await.unwrap();
    assert!(audit
        .iter()
        .any(|x| x.kind == "train.cancel" && x.origin == Origin::Web));

    // Resume it, to a shorter total: it continues from its checkpoint and is gated.
    e.resume_training(Some(run2.id), Some(iteration + 2), Origin::Tui)
        .await
        .unwrap();
    let end = e.wait_training().await.unwrap();
    assert!(matches!(end, JobEnd::Finished { .. }), "{end:?}");
    assert_eq!(active_rows(&e).await.len(), 1);
    assert!(e.cancel_training(Origin::Tui).await.is_err(), "no job now");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sigkilled_needle_train_is_interrupted_and_resumes_through_the_engine() {
    let tmp = tempfile::tempdir().unwrap();
    let home = tmp.path().join("home");
    import_fixture(&home);
    let active = {
        let e = Engine::open(&home, opts()).await.unwrap();
        let a = add_model(&e, 1).await;
        e.promote(a, Origin::Cli, "before the kill").await.unwrap();
        e.store().close().await;
        a
    };
    let mut child = Command::new(bin())
        .arg("--home")
        .arg(&home)
        .args([
            "train",
            "--preset",
            "tiny",
            "--iterations",
            "400",
            "--checkpoint-every",
            "3",
            "--json",
        ])
        .env_remove("NEEDLE_HOME")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let reader = BufReader::new(child.stdout.take().unwrap());
    for line in reader.lines() {
        if line.unwrap().contains("\"checkpoint\"") {
            break;
        }
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();

    let e = Engine::open(&home, opts()).await.unwrap();
    let run = e.store().last_run().await.unwrap().unwrap();
    assert_eq!(run.status, RunStatus::Interrupted);
    assert_eq!(e.active_model_id(), Some(active), "active model untouched");
    assert!(e.active().is_some());
    let mut rx = e.subscribe();
    e.resume_training(None, Some(6), Origin::Tui).await.unwrap();
    let end = e.wait_training().await.unwrap();
    assert!(matches!(end, JobEnd::Finished { .. }), "{end:?}");
    let mut start = None;
    while let Ok(ev) = rx.try_recv() {
        if let EngineEvent::Training {
            progress:
                needle::train::TrainEvent::Started {
                    start_iteration, ..
                },
            ..
        } = ev
        {
            start = Some(start_iteration);
        }
    }
    assert!(start.unwrap() >= 3, "resumed from a checkpoint: {start:?}");
    assert_eq!(
        e.store().run(run.id).await.unwrap().status,
        RunStatus::Finished
    );
    let act = active_rows(&e).await;
    assert_eq!(act.len(), 1);
    assert_eq!(e.active_model_id(), Some(act[0]));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_crash_in_the_middle_of_a_promotion_leaves_one_active_model_that_loads() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b, c) = {
        let e = Engine::open(tmp.path(), opts()).await.unwrap();
        let a = add_model(&e, 1).await;
        e.promote(a, Origin::Tui, "first").await.unwrap();
        (a, add_model(&e, 2).await, add_model(&e, 3).await)
    };
    // Dies after the store's transaction, before the in-memory swap.
    {
        let e = Engine::open(
            tmp.path(),
            EngineOptions {
                crash_point: CrashPoint::AfterStorePromote,
                ..opts()
            },
        )
        .await
        .unwrap();
        let err = e.promote(b, Origin::Tui, "crash").await.unwrap_err();
        assert!(err.to_string().contains("simulated crash"));
        assert_eq!(e.active_model_id(), Some(a), "the swap never happened");
    }
    let e = Engine::open(tmp.path(), opts()).await.unwrap();
    assert_eq!(active_rows(&e).await, vec![b]);
    assert_eq!(e.active_model_id(), Some(b), "it loads");
    drop(e);

    // The same crash, and then the new model's file is damaged: the next start falls back
    // to the previous model, and records it.
    {
        let e = Engine::open(
            tmp.path(),
            EngineOptions {
                crash_point: CrashPoint::AfterStorePromote,
                ..opts()
            },
        )
        .await
        .unwrap();
        assert!(e.promote(c, Origin::Tui, "crash").await.is_err());
        let file = e
            .workspace()
            .path(&e.store().model(c).await.unwrap().file)
            .unwrap();
        std::fs::write(&file, b"garbage").unwrap();
    }
    let e = Engine::open(tmp.path(), opts()).await.unwrap();
    assert_eq!(active_rows(&e).await, vec![b]);
    assert_eq!(e.active_model_id(), Some(b));
    assert_eq!(
        e.store().model(c).await.unwrap().state,
        ModelState::Rejected
    );
    let audit = e.store().events(200, None).await.unwrap();
    assert!(audit.iter().any(|x| x.kind == "model.fallback"));
}

fn noisy_png(seed: u8) -> (Vec<u8>, image::RgbImage) {
    let img = image::RgbImage::from_fn(160, 120, |x, y| {
        let v = (x * 7919 + y * 104_729 + seed as u32 * 31) % 251;
        image::Rgb([v as u8, (v * 3 % 251) as u8, seed])
    });
    let mut bytes = std::io::Cursor::new(Vec::new());
    img.write_to(&mut bytes, image::ImageFormat::Png).unwrap();
    (bytes.into_inner(), img)
}

#[test]
fn the_camera_folder_never_yields_a_half_written_file() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().to_path_buf();
    // Files already there are not new.
    std::fs::write(dir.join("old.png"), noisy_png(9).0).unwrap();
    let mut src = FolderSource::new(&dir, Duration::from_millis(10)).unwrap();
    let (bytes, img) = noisy_png(1);
    assert!(bytes.len() > 20_000, "{}", bytes.len());
    // The writer and the reader in lock step, by channels: after each chunk is on disk
    // (the size then stable for as long as the reader looks), the reader polls several
    // times and must find nothing until the last chunk is written.
    let (wrote, wrote_rx) = std::sync::mpsc::channel::<bool>();
    let (polled, polled_rx) = std::sync::mpsc::channel::<()>();
    let writer = {
        let (dir, bytes) = (dir.clone(), bytes.clone());
        std::thread::spawn(move || {
            let mut f = std::fs::File::create(dir.join("slow.png")).unwrap();
            let chunks: Vec<&[u8]> = bytes.chunks(bytes.len() / 8 + 1).collect();
            for (i, chunk) in chunks.iter().enumerate() {
                f.write_all(chunk).unwrap();
                f.flush().unwrap();
                wrote.send(i + 1 == chunks.len()).unwrap();
                polled_rx.recv().unwrap();
            }
        })
    };
    let mut got = Vec::new();
    while let Ok(last) = wrote_rx.recv() {
        // More polls than the source needs to call a size stable.
        for _ in 0..4 {
            if let Some(f) = src.latest().unwrap() {
                got.push((last, f));
            }
        }
        polled.send(()).unwrap();
    }
    writer.join().unwrap();
    assert!(
        got.iter().all(|(last, _)| *last),
        "read before it was complete: {:?}",
        got.iter().map(|(_, f)| &f.id).collect::<Vec<_>>()
    );
    let got: Vec<_> = got.into_iter().map(|(_, f)| f).collect();
    assert_eq!(
        got.len(),
        1,
        "{:?}",
        got.iter().map(|f| &f.id).collect::<Vec<_>>()
    );
    assert_eq!(got[0].id, "slow.png");
    assert!(got[0].frame.rgb == img, "the frame is the whole file");

    // Written under a temporary name, then renamed into place: read once.
    let (bytes, img2) = noisy_png(2);
    std::fs::write(dir.join("next.png.part"), &bytes).unwrap();
    std::fs::write(dir.join(".hidden.png"), &bytes).unwrap();
    for _ in 0..3 {
        assert!(src.latest().unwrap().is_none());
    }
    std::fs::rename(dir.join("next.png.part"), dir.join("next.png")).unwrap();
    let mut got = Vec::new();
    for _ in 0..10 {
        if let Some(f) = src.latest().unwrap() {
            got.push(f);
        }
    }
    assert_eq!(got.len(), 1);
    assert_eq!(got[0].id, "next.png");
    assert!(got[0].frame.rgb == img2);
    // A broken file is skipped, not an error.
    std::fs::write(dir.join("broken.png"), b"\x89PNG\r\n\x1a\nnope").unwrap();
    for _ in 0..3 {
        assert!(src.latest().unwrap().is_none());
    }
}

#[test]
fn a_sequence_loops_and_the_synthetic_camera_moves_on() {
    let tmp = tempfile::tempdir().unwrap();
    for k in 0..2u8 {
        std::fs::write(tmp.path().join(format!("{k}.png")), noisy_png(k).0).unwrap();
    }
    let mut seq = SequenceSource::from_dir(tmp.path(), 30.0).unwrap();
    let ids: Vec<String> = (0..3).map(|_| seq.latest().unwrap().unwrap().id).collect();
    assert_eq!(ids, ["0.png", "1.png", "0.png"]);
    let mut synth = SynthSource::demo();
    let a = synth.latest().unwrap().unwrap();
    // The demo holds a scene for a while (so a chosen frame can be kept), and the step key
    // asks for the next one.
    assert_eq!(synth.latest().unwrap().unwrap().id, a.id);
    synth.advance();
    let b = synth.latest().unwrap().unwrap();
    assert_ne!(a.id, b.id);
    assert!(a.frame.depth.is_some());
    assert!(SequenceSource::from_dir(&tmp.path().join("none"), 1.0).is_err());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_live_loop_segments_the_latest_frame_and_drops_stale_ones() {
    let tmp = tempfile::tempdir().unwrap();
    let e = Engine::open(tmp.path(), opts()).await.unwrap();
    // Without a model the live loop still runs and says why there is no answer.
    let live = e
        .start_live(Box::new(SynthSource::demo()), Vec::new())
        .unwrap();
    let mut rx = live.results();
    rx.changed().await.unwrap();
    let r = rx.borrow().clone().unwrap();
    assert!(r.result.as_ref().unwrap_err().contains("no model yet"));
    live.stop();

    let a = add_model(&e, 1).await;
    e.promote(a, Origin::Tui, "live").await.unwrap();
    prototype(&e).await;
    // A camera far faster than inference: a new frame every 50 us, numbered.
    let burst = Burst {
        n: 0,
        frame: Arc::new(scene_frame(3)),
    };
    let live = e.start_live(Box::new(burst), Vec::new()).unwrap();
    let mut rx = live.results();
    let mut ids: Vec<u64> = Vec::new();
    while ids.len() < 5 {
        rx.changed().await.unwrap();
        let r = rx.borrow().clone().unwrap();
        let s = r.result.as_ref().unwrap();
        assert_eq!(s.model_id, Some(a));
        ids.push(r.frame_id.parse().unwrap());
    }
    let st = live.stop();
    // Every answer is for a newer frame than the one before, and frames in between were
    // dropped (replaced in the one-slot mailbox), never queued.
    assert!(ids.windows(2).all(|w| w[1] > w[0]), "{ids:?}");
    assert!(
        ids.windows(2).any(|w| w[1] > w[0] + 1),
        "no frame was skipped: {ids:?}"
    );
    assert!(st.frames_dropped > 0, "{st:?}");
    assert!(st.frames_done >= 5, "{st:?}");
    // Each frame that came in was done, dropped, or is the one or two still in flight.
    let accounted = st.frames_done + st.frames_dropped;
    assert!(
        accounted <= st.frames_in && st.frames_in <= accounted + 2,
        "{st:?}"
    );
}

/// A camera that always has a newer frame: frame ids count 1, 2, ...
struct Burst {
    n: u64,
    frame: Arc<Frame>,
}

impl FrameSource for Burst {
    fn latest(&mut self) -> needle::engine::Result<Option<needle::engine::SourceFrame>> {
        self.n += 1;
        Ok(Some(needle::engine::SourceFrame {
            id: self.n.to_string(),
            frame: self.frame.clone(),
            calibration: None,
        }))
    }
    fn interval(&self) -> Duration {
        Duration::from_micros(50)
    }
    fn describe(&self) -> String {
        "a burst".into()
    }
}

fn scene_frame(index: u64) -> Frame {
    let s = render_scene(
        &SynthConfig {
            width: 160,
            height: 120,
            needle_share: 0.0,
            depth: false,
        },
        3,
        index,
    );
    Frame {
        rgb: s.rgb,
        depth: None,
    }
}
