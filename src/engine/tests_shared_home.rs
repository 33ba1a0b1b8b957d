//! Tests of what several processes on one home, and people acting during a gate, must not
//! break: following the store's active model, an operator's promote during the gate, one
//! training per home, the gate's choice between a better and a worse model, and needles
//! kept at the model's size. Engines on one home in one process stand for the processes:
//! each has its own connections, watch and file locks.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use super::tests::{add_model, drain, import_fixture, opts, scene, Weights};
use super::*;
use crate::infer::Model;
use crate::store::ModelState;
use crate::train::TrainSettings;
use crate::workspace::{HomeTask, WorkspaceError};

/// Waits (bounded, by events, not by sleeping) for `pred` to hold of an event.
async fn wait_event(
    rx: &mut tokio::sync::broadcast::Receiver<EngineEvent>,
    what: &str,
    pred: impl Fn(&EngineEvent) -> bool,
) {
    let found = tokio::time::timeout(Duration::from_secs(20), async {
        loop {
            match rx.recv().await {
                Ok(e) if pred(&e) => return,
                Ok(_) | Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {}
                Err(e) => panic!("{what}: the event stream ended: {e}"),
            }
        }
    })
    .await;
    assert!(found.is_ok(), "{what}: no such event");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_engine_on_the_home_follows_promotes_rollbacks_and_prototypes() {
    let tmp = tempfile::tempdir().unwrap();
    let a = Engine::open(tmp.path(), opts()).await.unwrap();
    let b = Engine::open(tmp.path(), opts()).await.unwrap();
    let mut rx = b.subscribe();
    let m1 = add_model(&a, Weights::He(1)).await;
    a.promote(m1, Origin::Cli, "first").await.unwrap();
    wait_event(
        &mut rx,
        "follow the promote",
        |e| matches!(e, EngineEvent::Followed { model_id, .. } if *model_id == m1),
    )
    .await;
    assert_eq!(b.active_model_id(), Some(m1));
    let m2 = add_model(&a, Weights::He(2)).await;
    a.promote(m2, Origin::Cli, "second").await.unwrap();
    wait_event(&mut rx, "follow the second promote", |e| {
        matches!(e, EngineEvent::Followed { model_id, previous } if *model_id == m2 && *previous == Some(m1))
    })
    .await;
    // And the other way: a rollback in b reaches a.
    let mut rx_a = a.subscribe();
    b.rollback(m1, Origin::Web).await.unwrap();
    wait_event(
        &mut rx_a,
        "follow the rollback",
        |e| matches!(e, EngineEvent::Followed { model_id, .. } if *model_id == m1),
    )
    .await;
    assert_eq!(a.active_model_id(), Some(m1));
    assert_eq!(b.active_model_id(), Some(m1));
    // Every answer names the model it came from, in both.
    let p = a
        .capture_prototype(
            "Axis",
            PrototypeImage::Frame {
                frame: scene(1),
                crop: None,
            },
            Origin::Tui,
        )
        .await
        .unwrap();
    // b learns the prototype from the store and segments with it.
    wait_event(&mut rx, "reload the prototypes", |e| {
        matches!(e, EngineEvent::PrototypesReloaded { .. })
    })
    .await;
    assert!(b.prototypes().iter().any(|q| q.class_id == p.class_id));
    let seg = b
        .segment_async(Arc::new(scene(2)), vec![p.class_id])
        .await
        .unwrap();
    assert_eq!(seg.model_id, Some(m1));
    let sha = b.store().model(m1).await.unwrap().sha256;
    assert_eq!(seg.model_sha256, sha);
}

/// What an operator does while the gate evaluates.
type Hook = Box<dyn FnOnce() + Send>;

/// Scores by model sha256; when it judges the model of `trigger`, runs its hook first.
struct ByModel {
    scores: Mutex<HashMap<String, f64>>,
    trigger: Mutex<Option<(String, Hook)>>,
}

impl Judge for ByModel {
    fn judge(&self, model: &Model, _split: &ValidationSet) -> Result<Judgement> {
        let fire = {
            let mut t = self.trigger.lock().unwrap();
            match t.as_ref() {
                Some((sha, _)) if sha == model.sha256() => t.take().map(|(_, f)| f),
                _ => None,
            }
        };
        if let Some(f) = fire {
            f();
        }
        let score = *self
            .scores
            .lock()
            .unwrap()
            .get(model.sha256())
            .expect("a score for every judged model");
        Ok(Judgement {
            score,
            ci95: None,
            metrics: serde_json::json!({ "score": score }),
            outcome: None,
        })
    }
}

async fn sha(e: &Engine, id: i64) -> String {
    e.store().model(id).await.unwrap().sha256
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_gate_promotes_a_better_candidate_over_a_worse_active_model() {
    let tmp = tempfile::tempdir().unwrap();
    let judge = Arc::new(ByModel {
        scores: Mutex::new(HashMap::new()),
        trigger: Mutex::new(None),
    });
    let e = Engine::open_with_judge(tmp.path(), opts(), judge.clone())
        .await
        .unwrap();
    import_fixture(&e).await;
    let worse = add_model(&e, Weights::He(1)).await;
    let better = add_model(&e, Weights::He(2)).await;
    let worst = add_model(&e, Weights::He(3)).await;
    let shas = [
        (sha(&e, worse).await, 0.25),
        (sha(&e, better).await, 0.75),
        (sha(&e, worst).await, 0.10),
    ];
    judge.scores.lock().unwrap().extend(shas);
    e.promote(worse, Origin::Cli, "the starting point")
        .await
        .unwrap();
    let d = e.gate(better, Origin::Engine).await.unwrap();
    assert!(d.promoted, "{d:?}");
    assert_eq!(
        (d.candidate_score, d.active_score),
        (Some(0.75), Some(0.25))
    );
    assert!(
        d.reason.contains("at least the active model"),
        "{}",
        d.reason
    );
    assert_eq!(e.active_model_id(), Some(better));
    assert_eq!(
        e.store().model(better).await.unwrap().state,
        ModelState::Active
    );
    assert_eq!(
        e.store().model(worse).await.unwrap().state,
        ModelState::Retired
    );
    // And the worse one after it is refused.
    let d = e.gate(worst, Origin::Engine).await.unwrap();
    assert!(!d.promoted, "{d:?}");
    assert_eq!(e.active_model_id(), Some(better));
    assert_eq!(
        e.store().model(worst).await.unwrap().state,
        ModelState::Rejected
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_operators_promote_during_the_gate_is_never_undone() {
    let tmp = tempfile::tempdir().unwrap();
    let judge = Arc::new(ByModel {
        scores: Mutex::new(HashMap::new()),
        trigger: Mutex::new(None),
    });
    let e = Engine::open_with_judge(tmp.path(), opts(), judge.clone())
        .await
        .unwrap();
    import_fixture(&e).await;
    let first = add_model(&e, Weights::He(1)).await;
    let operators = add_model(&e, Weights::He(2)).await;
    let candidate = add_model(&e, Weights::He(3)).await;
    let shas = [
        (sha(&e, first).await, 0.2),
        (sha(&e, operators).await, 0.3),
        (sha(&e, candidate).await, 0.9),
    ];
    judge.scores.lock().unwrap().extend(shas);
    e.promote(first, Origin::Cli, "start").await.unwrap();
    // While the gate judges the candidate, the operator promotes their own choice (the
    // judge runs on the blocking pool, where waiting on the runtime is allowed).
    let op = e.clone();
    let rt = tokio::runtime::Handle::current();
    *judge.trigger.lock().unwrap() = Some((
        sha(&e, candidate).await,
        Box::new(move || {
            rt.block_on(op.promote(operators, Origin::Web, "the operator's choice"))
                .unwrap();
        }),
    ));
    let d = e.gate(candidate, Origin::Engine).await.unwrap();
    assert!(!d.promoted, "{d:?}");
    assert!(d.reason.contains("changed"), "{}", d.reason);
    assert_eq!(e.active_model_id(), Some(operators));
    assert_eq!(
        e.store().active_model().await.unwrap().unwrap().id,
        operators
    );
    // The candidate is left for the operator to decide on.
    assert_eq!(
        e.store().model(candidate).await.unwrap().state,
        ModelState::Candidate
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_training_per_home_and_the_second_start_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let e = Engine::open(tmp.path(), opts()).await.unwrap();
    import_fixture(&e).await;
    // Another process (a scripted `needle train`) holds the home's training lock.
    let other = crate::workspace::Workspace::open(tmp.path()).unwrap();
    let held = other.lock_home(HomeTask::Training).unwrap();
    let long = TrainSettings {
        iterations: 1_000_000,
        preset: Some("tiny".into()),
        ..TrainSettings::default()
    };
    match e.start_training(long.clone(), Origin::Web).await {
        Err(EngineError::Workspace(WorkspaceError::Busy(m))) => {
            assert!(m.contains("already training"), "{m}")
        }
        other => panic!("expected the home to be busy: {other:?}"),
    }
    assert_eq!(e.training_run(), None);
    drop(held);
    // Two starts at once: exactly one runs (a million iterations cannot finish first).
    let (r1, r2) = tokio::join!(
        e.start_training(long.clone(), Origin::Web),
        e.start_training(long.clone(), Origin::Tui)
    );
    let ok = [&r1, &r2].iter().filter(|r| r.is_ok()).count();
    assert_eq!(ok, 1, "{r1:?} {r2:?}");
    let err = if r1.is_err() { r1 } else { r2 };
    assert!(
        matches!(
            err,
            Err(EngineError::Busy(_)) | Err(EngineError::Workspace(WorkspaceError::Busy(_)))
        ),
        "{err:?}"
    );
    // And while it runs, the home says so to anyone else.
    assert!(matches!(
        other.lock_home(HomeTask::Training),
        Err(WorkspaceError::Busy(_))
    ));
    e.cancel_training(Origin::Web).await.unwrap();
    assert!(matches!(
        e.wait_training().await,
        Some(JobEnd::Cancelled { .. })
    ));
    assert!(other.lock_home(HomeTask::Training).is_ok());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn needles_are_kept_at_the_models_size_with_the_same_vector() {
    let tmp = tempfile::tempdir().unwrap();
    let e = Engine::open(tmp.path(), opts()).await.unwrap();
    let m = add_model(&e, Weights::He(1)).await;
    e.promote(m, Origin::Cli, "t").await.unwrap();
    let big = crate::data::Frame {
        rgb: image::imageops::resize(
            &scene(4).rgb,
            1600,
            1200,
            image::imageops::FilterType::Triangle,
        ),
        depth: None,
    };
    let mut rx = e.subscribe();
    let p = e
        .capture_prototype(
            "Axis",
            PrototypeImage::Frame {
                frame: big.clone(),
                crop: None,
            },
            Origin::Tui,
        )
        .await
        .unwrap();
    drain(&mut rx);
    let handle = e.active().unwrap();
    let spec = handle.model.input_spec();
    let table = e.inner.prototypes.snapshot();
    let kept = &table[&p.class_id];
    assert_eq!(
        (kept.frame.width() as usize, kept.frame.height() as usize),
        (spec.width, spec.height)
    );
    // The vector from what is kept is the vector from the full frame.
    let from_full = handle
        .model
        .prototype(&big, None)
        .unwrap()
        .vector()
        .unwrap();
    let from_kept = handle
        .prototype(kept, || panic!("no reload at the model's own size"))
        .unwrap()
        .vector()
        .unwrap();
    assert_eq!(from_full, from_kept);
    // The stored file is the full frame.
    let row = e.store().image(p.image_id).await.unwrap();
    assert_eq!((row.width, row.height), (1600, 1200));
}
