//! The store against real databases: a SQLite file in a temporary folder and a fresh
//! PostgreSQL database (`store::test_server`; skipped, with a note, where no server can be
//! started). Every query, the conflicts and concurrent writers run on both backends; the
//! pragmas and reopening a file are SQLite's; the queue, leases, files and announcements
//! are the shared store's.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use serde_json::json;

use super::*;

async fn fresh() -> (tempfile::TempDir, Store) {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(&dir.path().join("needle.db")).await.unwrap();
    (dir, store)
}

/// A store on a fresh PostgreSQL database; `None` when no server can be had.
async fn fresh_pg(tag: &'static str) -> Option<Store> {
    fresh_pg_with(tag, SharedOptions::default()).await
}

async fn fresh_pg_with(tag: &'static str, opts: SharedOptions) -> Option<Store> {
    let url = fresh_pg_url(tag).await?;
    Some(Store::connect(&url, &opts).await.unwrap())
}

/// A fresh PostgreSQL database's URL (for tests that connect several sessions).
async fn fresh_pg_url(tag: &'static str) -> Option<String> {
    tokio::task::spawn_blocking(move || test_server::database(tag))
        .await
        .unwrap()
}

/// The same test on both backends: `NAME::sqlite` and `NAME::postgres`.
macro_rules! on_both {
    ($name:ident, $body:ident) => {
        mod $name {
            #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
            async fn sqlite() {
                let (_dir, store) = super::fresh().await;
                super::$body(store).await;
            }

            #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
            async fn postgres() {
                if let Some(store) = super::fresh_pg(stringify!($name)).await {
                    super::$body(store).await;
                }
            }
        }
    };
}

fn sha(n: u32) -> String {
    format!("{n:064x}")
}

fn new_image(n: u32) -> NewImage {
    let sha = sha(n);
    NewImage {
        file: format!("images/{}/{}.png", &sha[..2], sha),
        sha256: sha,
        width: 640,
        height: 480,
        has_depth: true,
        depth_file: None,
        source: ImageSource::Synth,
    }
}

fn circle(class_id: i64, x: f64, y: f64) -> NewCircle {
    NewCircle {
        class_id,
        x,
        y,
        radius: 37.5,
    }
}

fn new_model(n: u32, run: Option<i64>) -> NewModel {
    NewModel {
        file: format!("models/{n}.safetensors"),
        sha256: sha(1000 + n),
        preset_json: r#"{"name":"tiny","width":0.125}"#.into(),
        classes_json: r#"["Axis","M20"]"#.into(),
        metrics_json: r#"{"accuracy":0.5}"#.into(),
        training_run_id: run,
        run_epoch: None,
    }
}

async fn all_events(store: &Store) -> Vec<EventRow> {
    let mut ev = store.events(10_000, None).await.unwrap();
    ev.reverse();
    ev
}

fn kinds_since(events: &[EventRow], after: i64) -> Vec<(String, Origin, String)> {
    events
        .iter()
        .filter(|e| e.id > after)
        .map(|e| (e.kind.clone(), e.origin, e.subject.clone()))
        .collect()
}

async fn last_event_id(store: &Store) -> i64 {
    store
        .events(1, None)
        .await
        .unwrap()
        .first()
        .map_or(0, |e| e.id)
}

#[tokio::test]
async fn pragmas_are_set_on_every_pooled_connection() {
    let (_dir, store) = fresh().await;
    // Hold the whole pool so that each check runs on a different connection.
    let mut conns = Vec::new();
    for _ in 0..sqlite::POOL_SIZE {
        conns.push(store.sqlite_pool().acquire().await.unwrap());
    }
    for conn in &mut conns {
        let mode: String = sqlx::query_scalar("PRAGMA journal_mode")
            .fetch_one(&mut **conn)
            .await
            .unwrap();
        assert_eq!(mode, "wal");
        let sync: i64 = sqlx::query_scalar("PRAGMA synchronous")
            .fetch_one(&mut **conn)
            .await
            .unwrap();
        assert_eq!(sync, 2, "synchronous must be FULL");
        let fk: i64 = sqlx::query_scalar("PRAGMA foreign_keys")
            .fetch_one(&mut **conn)
            .await
            .unwrap();
        assert_eq!(fk, 1);
        let busy: i64 = sqlx::query_scalar("PRAGMA busy_timeout")
            .fetch_one(&mut **conn)
            .await
            .unwrap();
        assert_eq!(busy, sqlite::BUSY_TIMEOUT.as_millis() as i64);
    }
    drop(conns);
    assert!(store.integrity_check().await.unwrap());
    store.close().await;
}

on_both!(the_story_of_a_workspace, story);

async fn story(store: Store) {
    assert_eq!(store.count_images().await.unwrap(), 0);
    assert!(store.active_model().await.unwrap().is_none());
    assert!(store.last_run().await.unwrap().is_none());

    // Images: content-addressed, idempotent on sha256.
    let (img1, created) = store.put_image(new_image(1), Origin::Import).await.unwrap();
    assert!(created);
    assert_eq!(img1.label_state, LabelState::None);
    assert_eq!(img1.labels_version, 0);
    assert_eq!((img1.width, img1.height, img1.has_depth), (640, 480, true));
    let mut again = new_image(1);
    again.file = "images/elsewhere.png".into();
    again.sha256 = again.sha256.to_uppercase();
    let (same, created) = store.put_image(again, Origin::Import).await.unwrap();
    assert!(!created);
    assert_eq!(same.id, img1.id);
    assert_eq!(same.file, img1.file);
    let (img2, _) = store.put_image(new_image(2), Origin::Synth).await.unwrap();
    let (img3, _) = store.put_image(new_image(3), Origin::Synth).await.unwrap();
    assert_eq!(store.count_images().await.unwrap(), 3);
    assert_eq!(store.image(img2.id).await.unwrap().sha256, sha(2));
    assert!(matches!(
        store.image(999).await,
        Err(StoreError::NotFound {
            what: "image",
            id: 999
        })
    ));
    assert_eq!(
        store.image_by_sha(&sha(3)).await.unwrap().unwrap().id,
        img3.id
    );
    assert!(store.image_by_sha(&sha(4)).await.unwrap().is_none());

    // Classes: case-insensitive, created once.
    let motor = store.ensure_class("Motor", Origin::Import).await.unwrap();
    let motor2 = store.ensure_class("  motor ", Origin::Web).await.unwrap();
    assert_eq!(motor.id, motor2.id);
    assert_eq!(motor2.name, "Motor");
    let axis = store.ensure_class("Axis", Origin::Import).await.unwrap();
    assert_eq!(store.class(axis.id).await.unwrap().name, "Axis");
    assert_eq!(
        store.class_by_name("AXIS").await.unwrap().unwrap().id,
        axis.id
    );
    assert!(store.class_by_name("Bearing").await.unwrap().is_none());
    assert!(matches!(
        store.require_class("Bearing").await,
        Err(StoreError::Invalid(_))
    ));
    assert_eq!(store.require_class("motor").await.unwrap().id, motor.id);
    let names: Vec<String> = store
        .classes()
        .await
        .unwrap()
        .into_iter()
        .map(|c| c.name)
        .collect();
    assert_eq!(names, ["Motor", "Axis"]);
    let proto = store
        .set_prototype(motor.id, img2.id, Origin::Tui)
        .await
        .unwrap();
    assert_eq!(proto.prototype_image_id, Some(img2.id));
    assert!(matches!(
        store.set_prototype(motor.id, 999, Origin::Tui).await,
        Err(StoreError::NotFound { what: "image", .. })
    ));
    assert!(matches!(
        store.set_prototype(999, img2.id, Origin::Tui).await,
        Err(StoreError::NotFound { what: "class", .. })
    ));
    // The operator's threshold per class: kept, cleared, checked, audit-logged.
    assert_eq!(proto.threshold, None);
    let t = store
        .set_class_threshold(motor.id, Some(0.65), Origin::Web)
        .await
        .unwrap();
    assert_eq!(t.threshold, Some(0.65));
    assert_eq!(store.class(motor.id).await.unwrap().threshold, Some(0.65));
    let ev = all_events(&store).await.pop().unwrap();
    assert_eq!(ev.kind, "class.threshold");
    assert_eq!(ev.subject, format!("class:{}", motor.id));
    assert_eq!(ev.detail["threshold"], 0.65);
    for bad in [1.0, -0.1, f64::NAN] {
        assert!(matches!(
            store
                .set_class_threshold(motor.id, Some(bad), Origin::Web)
                .await,
            Err(StoreError::Invalid(_))
        ));
    }
    assert!(matches!(
        store.set_class_threshold(999, Some(0.5), Origin::Web).await,
        Err(StoreError::NotFound { what: "class", .. })
    ));
    let cleared = store
        .set_class_threshold(motor.id, None, Origin::Tui)
        .await
        .unwrap();
    assert_eq!(cleared.threshold, None);

    // Labels, with versions.
    let l1 = store
        .add_label(
            NewLabel {
                image_id: img1.id,
                class_id: motor.id,
                x: 100.0,
                y: 120.0,
                radius: 37.5,
            },
            Origin::Web,
        )
        .await
        .unwrap();
    assert_eq!(l1.version, 1);
    assert_eq!(l1.origin, Origin::Web);
    let img1_now = store.image(img1.id).await.unwrap();
    assert_eq!(img1_now.label_state, LabelState::Draft);
    assert_eq!(img1_now.labels_version, 1);
    let edit = LabelEdit {
        class_id: axis.id,
        x: 110.0,
        y: 121.5,
        radius: 30.0,
    };
    let l1v2 = store
        .update_label(l1.id, 1, edit, Origin::Tui)
        .await
        .unwrap();
    assert_eq!(l1v2.version, 2);
    assert_eq!(
        (l1v2.class_id, l1v2.x, l1v2.origin),
        (axis.id, 110.0, Origin::Tui)
    );
    assert_eq!(store.label(l1.id).await.unwrap().version, 2);

    // A stale update is refused with the label as it is now.
    let stale = LabelEdit { x: 5.0, ..edit };
    match store.update_label(l1.id, 1, stale, Origin::Web).await {
        Err(e @ StoreError::Conflict { .. }) => {
            assert!(e.to_string().contains("version 1"), "{e}");
            let StoreError::Conflict {
                what,
                id,
                expected,
                current,
            } = e
            else {
                unreachable!()
            };
            assert_eq!((what, id, expected), ("label", l1.id, 1));
            let Current::Label(cur) = *current else {
                panic!("expected the current label")
            };
            assert_eq!((cur.version, cur.x), (2, 110.0));
        }
        other => panic!("expected a conflict, got {other:?}"),
    }
    assert!(matches!(
        store.update_label(999, 1, edit, Origin::Web).await,
        Err(StoreError::NotFound {
            what: "label",
            id: 999
        })
    ));
    // A stale delete is refused too; the label stays.
    assert!(matches!(
        store.delete_label(l1.id, 1, Origin::Web).await,
        Err(StoreError::Conflict { .. })
    ));
    assert!(matches!(
        store.delete_label(999, 1, Origin::Web).await,
        Err(StoreError::NotFound { .. })
    ));
    let l2 = store
        .add_label(
            NewLabel {
                image_id: img1.id,
                class_id: motor.id,
                x: 300.0,
                y: 200.0,
                radius: 37.5,
            },
            Origin::Web,
        )
        .await
        .unwrap();
    store.delete_label(l2.id, 1, Origin::Web).await.unwrap();
    let labels = store.labels_for_image(img1.id).await.unwrap();
    assert_eq!(labels.len(), 1);
    assert_eq!(labels[0].version, 2);
    assert!(matches!(
        store.labels_for_image(999).await,
        Err(StoreError::NotFound { .. })
    ));

    // Whole-frame saves: two editors load the same frame; the second save is refused.
    let frame = store.frame_labels(img1.id).await.unwrap();
    assert_eq!(frame.labels_version, 4); // add, update, add, delete
    let web = store
        .save_frame_labels(
            img1.id,
            frame.labels_version,
            &[circle(motor.id, 10.0, 10.0), circle(axis.id, 20.0, 30.0)],
            LabelState::Confirmed,
            Origin::Web,
        )
        .await
        .unwrap();
    assert_eq!(web.labels_version, 5);
    assert_eq!(web.label_state, LabelState::Confirmed);
    assert_eq!(web.labels.len(), 2);
    match store
        .save_frame_labels(
            img1.id,
            frame.labels_version,
            &[circle(axis.id, 1.0, 1.0)],
            LabelState::Draft,
            Origin::Tui,
        )
        .await
    {
        Err(StoreError::Conflict {
            what: "image",
            expected: 4,
            current,
            ..
        }) => {
            let Current::Frame(cur) = *current else {
                panic!("expected the current frame")
            };
            assert_eq!(cur.labels_version, 5);
            assert_eq!(cur.labels.len(), 2);
            assert_eq!(cur.label_state, LabelState::Confirmed);
        }
        other => panic!("expected a conflict, got {other:?}"),
    }
    assert_eq!(store.labels_for_image(img1.id).await.unwrap().len(), 2);

    // Drafts: written on unlabeled frames, never over confirmed ones or a person's work.
    let m0 = store.register_model(new_model(0, None)).await.unwrap();
    let draft = store
        .set_draft(
            img2.id,
            &[circle(motor.id, 50.0, 60.0)],
            0.25,
            Some(m0.id),
            Origin::Model,
        )
        .await
        .unwrap()
        .unwrap();
    assert_eq!(draft.label_state, LabelState::Draft);
    assert_eq!(draft.labels[0].origin, Origin::Model);
    let img2_now = store.image(img2.id).await.unwrap();
    assert_eq!(img2_now.confidence, Some(0.25));
    assert_eq!(img2_now.draft_model_id, Some(m0.id));
    // A later model refreshes its own draft.
    let redraft = store
        .set_draft(
            img2.id,
            &[circle(motor.id, 51.0, 61.0)],
            0.75,
            Some(m0.id),
            Origin::Model,
        )
        .await
        .unwrap()
        .unwrap();
    assert_eq!(redraft.labels_version, draft.labels_version + 1);
    assert!(store
        .set_draft(
            img1.id,
            &[circle(motor.id, 1.0, 1.0)],
            0.9,
            None,
            Origin::Model
        )
        .await
        .unwrap()
        .is_none());
    assert_eq!(
        store.labels_for_image(img1.id).await.unwrap()[0].origin,
        Origin::Web
    );
    // Someone fixed one label of the draft: the model leaves the frame alone.
    let fixed = store
        .update_label(
            redraft.labels[0].id,
            1,
            LabelEdit {
                class_id: motor.id,
                x: 52.0,
                y: 62.0,
                radius: 37.5,
            },
            Origin::Web,
        )
        .await
        .unwrap();
    assert!(store
        .set_draft(img2.id, &[], 0.1, None, Origin::Model)
        .await
        .unwrap()
        .is_none());
    assert_eq!(store.label(fixed.id).await.unwrap().x, 52.0);
    assert!(matches!(
        store
            .set_draft(img3.id, &[], 0.1, Some(999), Origin::Model)
            .await,
        Err(StoreError::NotFound { what: "model", .. })
    ));
    store
        .set_draft(img3.id, &[], 0.5, None, Origin::Model)
        .await
        .unwrap()
        .unwrap();

    // Listing: by state, by class, by confidence with unscored frames last.
    let confirmed = store
        .list_images(&ImageFilter {
            label_state: Some(LabelState::Confirmed),
            ..Default::default()
        })
        .await
        .unwrap();
    assert_eq!(
        confirmed.iter().map(|i| i.id).collect::<Vec<_>>(),
        [img1.id]
    );
    let with_axis = store
        .list_images(&ImageFilter {
            class_id: Some(axis.id),
            ..Default::default()
        })
        .await
        .unwrap();
    assert_eq!(
        with_axis.iter().map(|i| i.id).collect::<Vec<_>>(),
        [img1.id]
    );
    let with_motor = store
        .list_images(&ImageFilter {
            class_id: Some(motor.id),
            ..Default::default()
        })
        .await
        .unwrap();
    assert_eq!(
        with_motor.iter().map(|i| i.id).collect::<Vec<_>>(),
        [img1.id, img2.id]
    );
    let by_conf = store
        .list_images(&ImageFilter {
            order: ImageOrder::ConfidenceAsc,
            ..Default::default()
        })
        .await
        .unwrap();
    // img3 0.5, img2 0.75, img1 unscored.
    assert_eq!(
        by_conf.iter().map(|i| i.id).collect::<Vec<_>>(),
        [img3.id, img2.id, img1.id]
    );
    let newest = store
        .list_images(&ImageFilter {
            order: ImageOrder::IdDesc,
            limit: Some(2),
            offset: 0,
            ..Default::default()
        })
        .await
        .unwrap();
    assert_eq!(
        newest.iter().map(|i| i.id).collect::<Vec<_>>(),
        [img3.id, img2.id]
    );
    let page2 = store
        .list_images(&ImageFilter {
            limit: Some(2),
            offset: 2,
            ..Default::default()
        })
        .await
        .unwrap();
    assert_eq!(page2.iter().map(|i| i.id).collect::<Vec<_>>(), [img3.id]);
    let drafts = store
        .list_images(&ImageFilter {
            label_state: Some(LabelState::Draft),
            class_id: Some(motor.id),
            ..Default::default()
        })
        .await
        .unwrap();
    assert_eq!(drafts.iter().map(|i| i.id).collect::<Vec<_>>(), [img2.id]);

    let all = store.all_labels().await.unwrap();
    assert_eq!(all.len(), 3);
    assert!(all
        .windows(2)
        .all(|w| (w[0].image_id, w[0].id) < (w[1].image_id, w[1].id)));
    let confirmed_labels = store.labels_in_state(LabelState::Confirmed).await.unwrap();
    assert_eq!(confirmed_labels.len(), 2);
    assert!(confirmed_labels.iter().all(|l| l.image_id == img1.id));

    // Models: register, promote, promote another (one active), roll back, reject.
    let m1 = store.register_model(new_model(1, None)).await.unwrap();
    assert_eq!(m1.state, ModelState::Candidate);
    assert_eq!(m1.preset["name"], "tiny");
    assert_eq!(m1.classes, json!(["Axis", "M20"]));
    let a1 = store
        .promote(m1.id, Origin::Cli, Some("first model"))
        .await
        .unwrap();
    assert_eq!(a1.state, ModelState::Active);
    assert_eq!(a1.reason.as_deref(), Some("first model"));
    let m2 = store.register_model(new_model(2, None)).await.unwrap();
    store.promote(m2.id, Origin::Engine, None).await.unwrap();
    let active: Vec<_> = store
        .models()
        .await
        .unwrap()
        .into_iter()
        .filter(|m| m.state == ModelState::Active)
        .collect();
    assert_eq!(active.len(), 1);
    assert_eq!(active[0].id, m2.id);
    assert_eq!(store.model(m1.id).await.unwrap().state, ModelState::Retired);
    assert!(matches!(
        store.promote(m2.id, Origin::Cli, None).await,
        Err(StoreError::Invalid(_))
    ));
    let back = store.rollback(m1.id, Origin::Tui).await.unwrap();
    assert_eq!(back.state, ModelState::Active);
    assert_eq!(store.active_model().await.unwrap().unwrap().id, m1.id);
    assert_eq!(store.model(m2.id).await.unwrap().state, ModelState::Retired);
    assert!(matches!(
        store.rollback(m0.id, Origin::Tui).await,
        Err(StoreError::Invalid(_))
    ));
    let m3 = store.register_model(new_model(3, None)).await.unwrap();
    let rej = store
        .reject(m3.id, "holdout accuracy 0.41 < 0.52", Origin::Engine)
        .await
        .unwrap();
    assert_eq!(rej.state, ModelState::Rejected);
    assert!(matches!(
        store.promote(m3.id, Origin::Cli, None).await,
        Err(StoreError::Invalid(_))
    ));
    assert!(matches!(
        store.reject(m1.id, "active", Origin::Cli).await,
        Err(StoreError::Invalid(_))
    ));
    let m2m = store
        .set_model_metrics(m2.id, r#"{"accuracy":0.8}"#)
        .await
        .unwrap();
    assert_eq!(m2m.metrics["accuracy"], 0.8);
    assert!(matches!(
        store.set_model_metrics(999, "{}").await,
        Err(StoreError::NotFound { .. })
    ));
    assert!(matches!(
        store.delete_model_row(m1.id).await,
        Err(StoreError::Invalid(_))
    ));
    store.delete_model_row(m0.id).await.unwrap();
    assert!(matches!(
        store.model(m0.id).await,
        Err(StoreError::NotFound { what: "model", .. })
    ));
    // The draft that pointed at the pruned model keeps its labels, reference cleared.
    assert_eq!(store.image(img2.id).await.unwrap().draft_model_id, None);
    assert_eq!(store.models().await.unwrap().len(), 3);

    // Training runs.
    let run = store
        .start_run(4000, r#"{"preset":"tiny"}"#, "runs/1", Origin::Cli)
        .await
        .unwrap();
    assert_eq!(run.status, RunStatus::Running);
    assert!(matches!(
        store.start_run(10, "{}", "runs/2", Origin::Web).await,
        Err(StoreError::Invalid(_))
    ));
    store
        .update_run_progress(run.fence(), 500, 12.5)
        .await
        .unwrap();
    let r = store.run(run.id).await.unwrap();
    assert_eq!((r.iterations_done, r.seconds), (500, 12.5));
    assert!(matches!(
        store.update_run_progress(run.fence(), 4001, 13.0).await,
        Err(StoreError::Invalid(_))
    ));
    assert!(matches!(
        store
            .update_run_progress(crate::store::Fence { run: 999, epoch: 1 }, 1, 1.0)
            .await,
        Err(StoreError::NotFound { .. })
    ));
    let m4 = store
        .register_model(new_model(4, Some(run.id)))
        .await
        .unwrap();
    assert_eq!(m4.training_run_id, Some(run.id));
    let done = store
        .finish_run(run.fence(), Some(m4.id), 99.0, Origin::Engine)
        .await
        .unwrap();
    assert_eq!(done.status, RunStatus::Finished);
    assert_eq!(done.iterations_done, 4000);
    assert_eq!(done.model_id, Some(m4.id));
    assert!(done.finished_at.is_some());
    assert!(matches!(
        store.update_run_progress(run.fence(), 1, 1.0).await,
        Err(StoreError::Invalid(_))
    ));
    assert!(matches!(
        store
            .finish_run(run.fence(), None, 1.0, Origin::Engine)
            .await,
        Err(StoreError::Invalid(_))
    ));
    let run2 = store
        .start_run(100, "{}", "runs/2", Origin::Web)
        .await
        .unwrap();
    let failed = store
        .fail_run(run2.fence(), "out of memory", Origin::Engine)
        .await
        .unwrap();
    assert_eq!(failed.status, RunStatus::Failed);
    assert_eq!(failed.error.as_deref(), Some("out of memory"));
    assert!(matches!(
        store.resume_run(run2.id, Origin::Cli).await,
        Err(StoreError::Invalid(_))
    ));
    let run3 = store
        .start_run(100, "{}", "runs/3", Origin::Tui)
        .await
        .unwrap();
    let cancelled = store.cancel_run(run3.fence(), Origin::Tui).await.unwrap();
    assert_eq!(cancelled.status, RunStatus::Cancelled);
    assert!(matches!(
        store.cancel_run(run3.fence(), Origin::Tui).await,
        Err(StoreError::Invalid(_))
    ));
    let resumed = store.resume_run(run3.id, Origin::Cli).await.unwrap();
    assert_eq!(resumed.status, RunStatus::Running);
    assert!(resumed.finished_at.is_none());
    // The process "dies"; the next start finds the run still running.
    let interrupted = store
        .mark_run_interrupted(run3.id, Origin::Engine)
        .await
        .unwrap()
        .expect("the running run is marked");
    assert_eq!(interrupted.id, run3.id);
    assert_eq!(interrupted.status, RunStatus::Interrupted);
    assert!(store
        .mark_run_interrupted(run3.id, Origin::Engine)
        .await
        .unwrap()
        .is_none());
    let runs = store.runs().await.unwrap();
    assert_eq!(
        runs.iter().map(|r| r.id).collect::<Vec<_>>(),
        [run3.id, run2.id, run.id]
    );
    assert_eq!(store.last_run().await.unwrap().unwrap().id, run3.id);
    let again = store.resume_run(run3.id, Origin::Cli).await.unwrap();
    // Every resume is a new lease epoch: the earlier holder's writes are refused.
    assert!(again.lease_epoch > run3.lease_epoch);
    assert!(matches!(
        store.update_run_progress(run3.fence(), 100, 5.0).await,
        Err(StoreError::Fenced { .. })
    ));
    store
        .update_run_progress(again.fence(), 100, 5.0)
        .await
        .unwrap();

    // A caller's own event.
    let ev = store
        .append_event(
            "import",
            Origin::Cli,
            "dataset:robocup",
            json!({"images": 3}),
        )
        .await
        .unwrap();
    assert_eq!(ev.kind, "import");
    assert_eq!(ev.detail["images"], 3);
    assert!(matches!(
        store
            .append_event("Bad Kind", Origin::Cli, "x", json!({}))
            .await,
        Err(StoreError::Invalid(_))
    ));

    // Every change above left its event, with the right kind, origin and subject.
    let events = all_events(&store).await;
    let got = kinds_since(&events, 0);
    let o = |k: &str, origin: Origin, s: String| (k.to_string(), origin, s);
    let expected = vec![
        o("image.add", Origin::Import, format!("image:{}", img1.id)),
        o("image.add", Origin::Synth, format!("image:{}", img2.id)),
        o("image.add", Origin::Synth, format!("image:{}", img3.id)),
        o(
            "class.create",
            Origin::Import,
            format!("class:{}", motor.id),
        ),
        o("class.create", Origin::Import, format!("class:{}", axis.id)),
        o("prototype.set", Origin::Tui, format!("class:{}", motor.id)),
        o(
            "class.threshold",
            Origin::Web,
            format!("class:{}", motor.id),
        ),
        o(
            "class.threshold",
            Origin::Tui,
            format!("class:{}", motor.id),
        ),
        o("label.add", Origin::Web, format!("label:{}", l1.id)),
        o("label.update", Origin::Tui, format!("label:{}", l1.id)),
        o("label.add", Origin::Web, format!("label:{}", l2.id)),
        o("label.delete", Origin::Web, format!("label:{}", l2.id)),
        o("frame.save", Origin::Web, format!("image:{}", img1.id)),
        o("model.register", Origin::Engine, format!("model:{}", m0.id)),
        o("frame.draft", Origin::Model, format!("image:{}", img2.id)),
        o("frame.draft", Origin::Model, format!("image:{}", img2.id)),
        o("label.update", Origin::Web, format!("label:{}", fixed.id)),
        o("frame.draft", Origin::Model, format!("image:{}", img3.id)),
        o("model.register", Origin::Engine, format!("model:{}", m1.id)),
        o("model.promote", Origin::Cli, format!("model:{}", m1.id)),
        o("model.register", Origin::Engine, format!("model:{}", m2.id)),
        o("model.promote", Origin::Engine, format!("model:{}", m2.id)),
        o("model.rollback", Origin::Tui, format!("model:{}", m1.id)),
        o("model.register", Origin::Engine, format!("model:{}", m3.id)),
        o("model.reject", Origin::Engine, format!("model:{}", m3.id)),
        o("model.metrics", Origin::Engine, format!("model:{}", m2.id)),
        o("model.delete", Origin::Engine, format!("model:{}", m0.id)),
        o("train.start", Origin::Cli, format!("run:{}", run.id)),
        o("model.register", Origin::Engine, format!("model:{}", m4.id)),
        o("train.finish", Origin::Engine, format!("run:{}", run.id)),
        o("train.start", Origin::Web, format!("run:{}", run2.id)),
        o("train.fail", Origin::Engine, format!("run:{}", run2.id)),
        o("train.start", Origin::Tui, format!("run:{}", run3.id)),
        o("train.cancel", Origin::Tui, format!("run:{}", run3.id)),
        o("train.resume", Origin::Cli, format!("run:{}", run3.id)),
        o(
            "train.interrupted",
            Origin::Engine,
            format!("run:{}", run3.id),
        ),
        o("train.resume", Origin::Cli, format!("run:{}", run3.id)),
        o("import", Origin::Cli, "dataset:robocup".to_string()),
    ];
    assert_eq!(got, expected);
    let promote = events.iter().find(|e| e.kind == "model.rollback").unwrap();
    assert_eq!(promote.detail["previous"], m2.id);
    let update = events.iter().find(|e| e.kind == "label.update").unwrap();
    assert_eq!(update.detail["from"]["x"], 100.0);
    assert_eq!(update.detail["to"]["x"], 110.0);
    assert!(events.windows(2).all(|w| w[0].at <= w[1].at));

    // events(): newest first, limited, and "only newer than".
    let newest = store.events(3, None).await.unwrap();
    assert_eq!(newest.len(), 3);
    assert_eq!(newest[0].kind, "import");
    assert!(newest[0].id > newest[1].id);
    let cut = events[events.len() - 3].id;
    let after = store.events(100, Some(cut)).await.unwrap();
    assert_eq!(after.len(), 2);
    assert!(after.iter().all(|e| e.id > cut));

    assert!(store.integrity_check().await.unwrap());
    store.close().await;
}

on_both!(bad_input_is_invalid_not_a_database_error, bad_input);

async fn bad_input(store: Store) {
    let (img, _) = store.put_image(new_image(1), Origin::Import).await.unwrap();
    let class = store.ensure_class("M20", Origin::Import).await.unwrap();
    let before = last_event_id(&store).await;

    let mut bad = new_image(2);
    bad.sha256 = "not-a-sha".into();
    assert!(matches!(
        store.put_image(bad, Origin::Import).await,
        Err(StoreError::Invalid(_))
    ));
    for path in [
        "../etc/passwd",
        "/etc/passwd",
        "images/../../x.png",
        "images\\x.png",
        "C:/x.png",
        "images//x.png",
        "",
    ] {
        let mut bad = new_image(3);
        bad.file = path.into();
        assert!(
            matches!(
                store.put_image(bad, Origin::Import).await,
                Err(StoreError::Invalid(_))
            ),
            "{path:?} accepted"
        );
    }
    let mut bad = new_image(4);
    bad.depth_file = Some("../d.png".into());
    assert!(store.put_image(bad, Origin::Import).await.is_err());
    let mut bad = new_image(5);
    bad.width = 0;
    assert!(store.put_image(bad, Origin::Import).await.is_err());

    for name in ["", "   ", "a\nb", &"x".repeat(65)] {
        assert!(
            matches!(
                store.ensure_class(name, Origin::Web).await,
                Err(StoreError::Invalid(_))
            ),
            "{name:?} accepted"
        );
    }

    let label = |class_id, x, y, radius| NewLabel {
        image_id: img.id,
        class_id,
        x,
        y,
        radius,
    };
    for (l, why) in [
        (label(class.id, 10.0, 10.0, 0.0), "zero radius"),
        (label(class.id, f64::NAN, 10.0, 5.0), "NaN"),
        (label(class.id, 641.0, 10.0, 5.0), "outside"),
        (label(class.id, 10.0, -1.0, 5.0), "negative"),
        (label(999, 10.0, 10.0, 5.0), "unknown class"),
    ] {
        assert!(
            matches!(
                store.add_label(l, Origin::Web).await,
                Err(StoreError::Invalid(_))
            ),
            "{why} accepted"
        );
    }
    assert!(matches!(
        store
            .add_label(label(class.id, 10.0, 10.0, 5.0), Origin::Engine)
            .await,
        Err(StoreError::Invalid(_))
    ));
    assert!(matches!(
        store
            .add_label(
                NewLabel {
                    image_id: 999,
                    ..label(class.id, 1.0, 1.0, 5.0)
                },
                Origin::Web
            )
            .await,
        Err(StoreError::NotFound { what: "image", .. })
    ));
    // A frame with labels cannot be 'none'; an empty one can.
    assert!(matches!(
        store
            .save_frame_labels(
                img.id,
                0,
                &[circle(class.id, 1.0, 1.0)],
                LabelState::None,
                Origin::Web
            )
            .await,
        Err(StoreError::Invalid(_))
    ));
    // One bad circle refuses the whole save.
    assert!(matches!(
        store
            .save_frame_labels(
                img.id,
                0,
                &[circle(class.id, 1.0, 1.0), circle(class.id, 1e6, 1.0)],
                LabelState::Confirmed,
                Origin::Web
            )
            .await,
        Err(StoreError::Invalid(_))
    ));
    assert!(store.labels_for_image(img.id).await.unwrap().is_empty());
    assert!(matches!(
        store
            .set_draft(img.id, &[], f64::INFINITY, None, Origin::Model)
            .await,
        Err(StoreError::Invalid(_))
    ));

    let mut bad = new_model(1, None);
    bad.preset_json = "{not json".into();
    assert!(matches!(
        store.register_model(bad).await,
        Err(StoreError::Invalid(_))
    ));
    assert!(matches!(
        store.register_model(new_model(2, Some(999))).await,
        Err(StoreError::NotFound { .. })
    ));
    assert!(matches!(
        store.start_run(0, "{}", "runs/1", Origin::Cli).await,
        Err(StoreError::Invalid(_))
    ));
    assert!(matches!(
        store.start_run(10, "nope", "runs/1", Origin::Cli).await,
        Err(StoreError::Invalid(_))
    ));
    assert!(matches!(
        store.resume_run(999, Origin::Cli).await,
        Err(StoreError::NotFound { .. })
    ));

    // Nothing above changed anything, so nothing was logged.
    assert_eq!(last_event_id(&store).await, before);
    assert_eq!(store.count_images().await.unwrap(), 1);
    store.close().await;
}

#[tokio::test]
async fn an_unknown_state_in_the_database_is_an_error_not_a_panic() {
    let (_dir, store) = fresh().await;
    let m = store.register_model(new_model(1, None)).await.unwrap();
    let mut conn = store.sqlite_pool().acquire().await.unwrap();
    // Only a foreign writer could do this: the schema's CHECKs refuse it otherwise.
    sqlx::query("PRAGMA ignore_check_constraints = ON")
        .execute(&mut *conn)
        .await
        .unwrap();
    sqlx::query("UPDATE models SET state = 'exploded' WHERE id = $1")
        .bind(m.id)
        .execute(&mut *conn)
        .await
        .unwrap();
    sqlx::query("PRAGMA ignore_check_constraints = OFF")
        .execute(&mut *conn)
        .await
        .unwrap();
    drop(conn);
    unknown_state_is_an_error(&store, m.id).await;
}

#[tokio::test]
async fn an_unknown_state_in_a_shared_store_is_an_error_not_a_panic() {
    let Some(store) = fresh_pg("unknown_state").await else {
        return;
    };
    let m = store.register_model(new_model(1, None)).await.unwrap();
    let pool = store.pg_pool();
    // A foreign writer that dropped the CHECK first.
    sqlx::query("ALTER TABLE models DROP CONSTRAINT models_state_check")
        .execute(pool)
        .await
        .unwrap();
    sqlx::query("UPDATE models SET state = 'exploded' WHERE id = $1")
        .bind(m.id)
        .execute(pool)
        .await
        .unwrap();
    unknown_state_is_an_error(&store, m.id).await;
}

async fn unknown_state_is_an_error(store: &Store, id: i64) {
    match store.model(id).await {
        Err(StoreError::Db(msg)) => assert!(msg.contains("exploded"), "{msg}"),
        other => panic!("expected a Db error, got {other:?}"),
    }
    assert!(matches!(store.models().await, Err(StoreError::Db(_))));
    store.close().await;
}

/// Runs one statement behind the store's back.
async fn raw(store: &Store, sql: &'static str, id: Option<i64>) -> Result<(), sqlx::Error> {
    match &store.backend {
        Backend::Sqlite(db) => {
            let q = sqlx::query(sql);
            let q = match id {
                Some(id) => q.bind(id),
                None => q,
            };
            q.execute(&db.pool).await.map(|_| ())
        }
        Backend::Postgres(db) => {
            let q = sqlx::query(sql);
            let q = match id {
                Some(id) => q.bind(id),
                None => q,
            };
            q.execute(&db.pool).await.map(|_| ())
        }
    }
}

on_both!(
    the_schema_refuses_what_the_code_must_never_do,
    schema_refuses
);

async fn schema_refuses(store: Store) {
    let a = store.register_model(new_model(1, None)).await.unwrap();
    let b = store.register_model(new_model(2, None)).await.unwrap();
    store.promote(a.id, Origin::Cli, None).await.unwrap();
    // A second active model, written behind the store's back.
    let two_active = raw(
        &store,
        "UPDATE models SET state = 'active' WHERE id = $1",
        Some(b.id),
    )
    .await;
    assert!(two_active.is_err());
    let e = store
        .append_event("import", Origin::Cli, "x", json!({}))
        .await
        .unwrap();
    // The audit log is append-only.
    assert!(raw(
        &store,
        "UPDATE events SET kind = 'x' WHERE id = $1",
        Some(e.id)
    )
    .await
    .is_err());
    assert!(raw(&store, "DELETE FROM events", None).await.is_err());
    if store.is_shared() {
        assert!(raw(&store, "TRUNCATE events", None).await.is_err());
    }
    assert_eq!(store.events(10, None).await.unwrap().len(), 4);
    // Two running runs in one home (a shared store has a worker's run besides).
    store
        .start_run(10, "{}", "runs/1", Origin::Cli)
        .await
        .unwrap();
    if !store.is_shared() {
        let Backend::Sqlite(db) = &store.backend else {
            unreachable!()
        };
        let now = now_ms();
        assert!(sqlx::query(
            "INSERT INTO training_runs (status, iterations_total, config, checkpoint_dir,
                                        started_at, updated_at)
             VALUES ('running', 1, '{}', 'r', $1, $2)"
        )
        .bind(now)
        .bind(now)
        .execute(&db.pool)
        .await
        .is_err());
    }
    store.close().await;
}

on_both!(
    an_abandoned_write_rolls_back_and_frees_the_lock,
    abandoned_write
);

async fn abandoned_write(store: Store) {
    match &store.backend {
        Backend::Sqlite(db) => {
            let mut tx = db.write().await.unwrap();
            sqlite::events::append_event(&mut tx, "import", Origin::Cli, "gone", &json!({}))
                .await
                .unwrap();
            // Dropped without commit, as an early `?` return does.
        }
        Backend::Postgres(db) => {
            let mut tx = db.write().await.unwrap();
            postgres::events::append_event(&mut tx, "import", Origin::Cli, "gone", &json!({}))
                .await
                .unwrap();
        }
    }
    // The next writer gets the lock at once and the abandoned event is gone.
    let kept = tokio::time::timeout(
        Duration::from_secs(5),
        store.append_event("import", Origin::Cli, "kept", json!({})),
    )
    .await
    .expect("the write lock was not released")
    .unwrap();
    let events = store.events(10, None).await.unwrap();
    assert_eq!(events.len(), 1);
    assert_eq!(events[0].id, kept.id);
    assert_eq!(events[0].subject, "kept");
    store.close().await;
}

on_both!(concurrent_versioned_updates_lose_nothing, versioned_updates);

async fn versioned_updates(store: Store) {
    const TASKS: usize = 24;
    const UPDATES_EACH: usize = 4;
    let (img, _) = store.put_image(new_image(1), Origin::Import).await.unwrap();
    let class = store.ensure_class("Bearing", Origin::Import).await.unwrap();
    let label = store
        .add_label(
            NewLabel {
                image_id: img.id,
                class_id: class.id,
                x: 0.0,
                y: 0.0,
                radius: 10.0,
            },
            Origin::Web,
        )
        .await
        .unwrap();
    let conflicts = Arc::new(AtomicUsize::new(0));
    let mut handles = Vec::new();
    for t in 0..TASKS {
        let store = store.clone();
        let conflicts = conflicts.clone();
        handles.push(tokio::spawn(async move {
            let mut version = store.label(label.id).await.unwrap().version;
            let mut wins = Vec::new();
            while wins.len() < UPDATES_EACH {
                let edit = LabelEdit {
                    class_id: class.id,
                    x: t as f64,
                    y: wins.len() as f64,
                    radius: 10.0,
                };
                let origin = if t % 2 == 0 { Origin::Web } else { Origin::Tui };
                match store.update_label(label.id, version, edit, origin).await {
                    Ok(row) => {
                        wins.push(row.version);
                        version = row.version;
                    }
                    Err(StoreError::Conflict { current, .. }) => {
                        conflicts.fetch_add(1, Ordering::Relaxed);
                        version = current.version();
                    }
                    Err(e) => panic!("a writer got {e}"),
                }
            }
            wins
        }));
    }
    let mut versions = Vec::new();
    for h in handles {
        versions.extend(h.await.unwrap());
    }
    let successes = TASKS * UPDATES_EACH;
    // Each success produced a distinct version: no two writers both "won" the same one.
    versions.sort_unstable();
    versions.dedup();
    assert_eq!(versions.len(), successes);
    let last = store.label(label.id).await.unwrap();
    assert_eq!(last.version as usize, 1 + successes);
    assert_eq!(*versions.last().unwrap(), last.version);
    let updates = store
        .events(10_000, None)
        .await
        .unwrap()
        .into_iter()
        .filter(|e| e.kind == "label.update")
        .count();
    assert_eq!(updates, successes);
    // add + every update bumped the frame.
    let frame = store.frame_labels(img.id).await.unwrap();
    assert_eq!(frame.labels_version as usize, 1 + successes);
    assert!(
        conflicts.load(Ordering::Relaxed) > 0,
        "the test did not exercise a conflict"
    );
    assert!(store.integrity_check().await.unwrap());
    store.close().await;
}

#[tokio::test]
async fn reopening_keeps_the_data_and_migrates_once() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("needle.db");
    let (image_id, label_id) = {
        let store = Store::open(&path).await.unwrap();
        let (img, _) = store.put_image(new_image(7), Origin::Import).await.unwrap();
        let class = store.ensure_class("R20", Origin::Import).await.unwrap();
        let frame = store
            .save_frame_labels(
                img.id,
                0,
                &[circle(class.id, 5.0, 6.0)],
                LabelState::Confirmed,
                Origin::Import,
            )
            .await
            .unwrap();
        let m = store.register_model(new_model(1, None)).await.unwrap();
        store.promote(m.id, Origin::Cli, None).await.unwrap();
        store
            .start_run(10, "{}", "runs/1", Origin::Cli)
            .await
            .unwrap();
        store.close().await;
        (img.id, frame.labels[0].id)
    };
    for _ in 0..2 {
        let store = Store::open(&path).await.unwrap();
        assert_eq!(store.path(), Some(path.as_path()));
        let frame = store.frame_labels(image_id).await.unwrap();
        assert_eq!(frame.label_state, LabelState::Confirmed);
        assert_eq!(frame.labels_version, 1);
        assert_eq!(frame.labels[0].id, label_id);
        assert_eq!(frame.labels[0].x, 5.0);
        assert!(store.active_model().await.unwrap().is_some());
        assert_eq!(store.classes().await.unwrap().len(), 1);
        let migrations: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM _sqlx_migrations")
            .fetch_one(store.sqlite_pool())
            .await
            .unwrap();
        assert_eq!(migrations, sqlite::MIGRATOR.iter().count() as i64);
        // The run the "dead" process left is found and marked.
        let last = store.last_run().await.unwrap().unwrap();
        let _ = store
            .mark_run_interrupted(last.id, Origin::Engine)
            .await
            .unwrap();
        assert_eq!(
            store.last_run().await.unwrap().unwrap().status,
            RunStatus::Interrupted
        );
        assert!(store.integrity_check().await.unwrap());
        store.close().await;
    }
}

#[tokio::test]
async fn open_reports_a_missing_folder_as_one_sentence() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("no-such-folder").join("needle.db");
    match Store::open(&path).await {
        Err(StoreError::Db(msg)) => {
            assert!(msg.contains("no-such-folder"), "{msg}");
            assert!(!msg.contains('\n'), "{msg}");
        }
        other => panic!("expected a Db error, got {other:?}"),
    }
}

on_both!(concurrent_creates_make_one_row, creates);

async fn creates(store: Store) {
    let mut handles = Vec::new();
    for t in 0..16 {
        let store = store.clone();
        handles.push(tokio::spawn(async move {
            let (img, created) = store.put_image(new_image(9), Origin::Web).await.unwrap();
            let name = if t % 2 == 0 {
                "Distance_Tube"
            } else {
                "distance_tube"
            };
            let class = store.ensure_class(name, Origin::Web).await.unwrap();
            (img.id, created, class.id)
        }));
    }
    let mut created = 0;
    let mut ids = Vec::new();
    for h in handles {
        let (img, c, class) = h.await.unwrap();
        created += usize::from(c);
        ids.push((img, class));
    }
    assert_eq!(created, 1);
    ids.dedup();
    assert_eq!(ids.len(), 1);
    assert_eq!(store.count_images().await.unwrap(), 1);
    assert_eq!(store.classes().await.unwrap().len(), 1);
    let events = all_events(&store).await;
    assert_eq!(events.iter().filter(|e| e.kind == "image.add").count(), 1);
    assert_eq!(
        events.iter().filter(|e| e.kind == "class.create").count(),
        1
    );
    store.close().await;
}

on_both!(concurrent_frame_saves_apply_one_at_a_time, frame_saves);

async fn frame_saves(store: Store) {
    const EDITORS: usize = 16;
    let (img, _) = store.put_image(new_image(1), Origin::Import).await.unwrap();
    let class = store
        .ensure_class("S40_40_G", Origin::Import)
        .await
        .unwrap();
    let mut handles = Vec::new();
    for t in 0..EDITORS {
        let store = store.clone();
        handles.push(tokio::spawn(async move {
            let mut version = store.frame_labels(img.id).await.unwrap().labels_version;
            loop {
                // Each editor's frame has t+1 circles: a mixed result would show.
                let circles: Vec<NewCircle> = (0..=t)
                    .map(|k| circle(class.id, t as f64, k as f64))
                    .collect();
                let origin = if t % 2 == 0 { Origin::Web } else { Origin::Tui };
                match store
                    .save_frame_labels(img.id, version, &circles, LabelState::Confirmed, origin)
                    .await
                {
                    Ok(frame) => return frame.labels_version,
                    Err(StoreError::Conflict { current, .. }) => version = current.version(),
                    Err(e) => panic!("an editor got {e}"),
                }
            }
        }));
    }
    let mut versions = Vec::new();
    for h in handles {
        versions.push(h.await.unwrap());
    }
    versions.sort_unstable();
    assert_eq!(versions, (1..=EDITORS as i64).collect::<Vec<_>>());
    let frame = store.frame_labels(img.id).await.unwrap();
    assert_eq!(frame.labels_version, EDITORS as i64);
    // The frame is exactly one editor's save, not a mix.
    let t = frame.labels[0].x;
    assert_eq!(frame.labels.len(), t as usize + 1);
    assert!(frame.labels.iter().all(|l| l.x == t));
    store.close().await;
}

#[test]
fn error_messages_are_one_sentence() {
    let frame = FrameLabels {
        image_id: 3,
        labels_version: 7,
        label_state: LabelState::Draft,
        labels: vec![],
    };
    let e = StoreError::Conflict {
        what: "image",
        id: 3,
        expected: 5,
        current: Box::new(Current::Frame(frame)),
    };
    assert_eq!(
        e.to_string(),
        "image 3 was changed by someone else: the edit was based on version 5 but it is now \
         at version 7; reload and try again"
    );
    let e = StoreError::NotFound {
        what: "training run",
        id: 4,
    };
    assert_eq!(e.to_string(), "training run 4 does not exist");
}

impl Store {
    fn sqlite_pool(&self) -> &sqlx::SqlitePool {
        match &self.backend {
            Backend::Sqlite(db) => &db.pool,
            Backend::Postgres(_) => panic!("not a SQLite store"),
        }
    }

    fn pg_pool(&self) -> &sqlx::PgPool {
        match &self.backend {
            Backend::Postgres(db) => &db.pool,
            Backend::Sqlite(_) => panic!("not a PostgreSQL store"),
        }
    }
}

// ---- what only a shared store does -----------------------------------------------

fn run_config() -> String {
    r#"{"preset":{"name":"tiny"},"iterations":10}"#.to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_home_file_refuses_what_needs_a_shared_store_in_one_sentence() {
    let (_dir, store) = fresh().await;
    assert!(!store.is_shared());
    assert!(store.changes().is_none());
    assert!(store.session().is_none());
    for e in [
        store.queue_run(10, "{}", Origin::Web).await.unwrap_err(),
        store.claim_run().await.map(|_| ()).unwrap_err(),
        store
            .put_files(&[("images/a.png", b"x")])
            .await
            .unwrap_err(),
        store
            .read_file("images/a.png")
            .await
            .map(|_| ())
            .unwrap_err(),
    ] {
        let msg = e.to_string();
        assert!(matches!(e, StoreError::Invalid(_)), "{msg}");
        assert!(msg.contains("shared PostgreSQL store"), "{msg}");
    }
    store.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn workers_claim_each_queued_run_once_and_a_dead_workers_run_is_claimed_again() {
    let opts = SharedOptions {
        lease: Duration::from_millis(1500),
        ..Default::default()
    };
    let Some(url) = fresh_pg_url("claims").await else {
        return;
    };
    let station = Store::connect(&url, &opts).await.unwrap();
    let mut queued = Vec::new();
    for _ in 0..6 {
        let r = station
            .queue_run(10, &run_config(), Origin::Web)
            .await
            .unwrap();
        assert_eq!(r.status, RunStatus::Queued);
        assert!(r.for_worker);
        assert_eq!(r.checkpoint_dir, format!("runs/run-{}", r.id));
        queued.push(r.id);
    }
    // Four workers (four sessions) race for six runs: each is claimed exactly once.
    let mut workers = Vec::new();
    for _ in 0..4 {
        workers.push(Store::connect(&url, &opts).await.unwrap());
    }
    let mut handles = Vec::new();
    for w in workers.clone() {
        handles.push(tokio::spawn(async move {
            let mut mine = Vec::new();
            while let Some(r) = w.claim_run().await.unwrap() {
                assert_eq!(r.status, RunStatus::Running);
                assert_eq!(r.lease_owner.as_deref(), w.session());
                mine.push(r.id);
            }
            mine
        }));
    }
    let mut claimed = Vec::new();
    for h in handles {
        claimed.extend(h.await.unwrap());
    }
    claimed.sort_unstable();
    assert_eq!(claimed, queued);
    let claims = all_events(&station)
        .await
        .into_iter()
        .filter(|e| e.kind == "train.claim")
        .count();
    assert_eq!(claims, 6);

    // Live sessions keep their leases: nothing is claimable while they renew.
    tokio::time::sleep(Duration::from_millis(2500)).await;
    assert!(station.claim_run().await.unwrap().is_none());
    // A worker dies (its session stops renewing): once its lease runs out, its runs are
    // claimed again, by another session, with their progress.
    let dead = workers.remove(0);
    let mut dead_runs: Vec<i64> = station
        .runs()
        .await
        .unwrap()
        .into_iter()
        .filter(|r| r.lease_owner.as_deref() == dead.session())
        .map(|r| r.id)
        .collect();
    dead_runs.sort_unstable();
    assert!(!dead_runs.is_empty());
    for id in &dead_runs {
        let r = station.run(*id).await.unwrap();
        station
            .update_run_progress(r.fence(), 5, 1.0)
            .await
            .unwrap();
    }
    dead.close().await;
    // A station's own recovery leaves a worker's run alone: it is the queue's.
    tokio::time::sleep(Duration::from_millis(2000)).await;
    assert!(station
        .interrupt_expired_runs(Origin::Engine)
        .await
        .unwrap()
        .is_empty());
    let heir = &workers[0];
    let mut taken = Vec::new();
    while let Some(r) = heir.claim_run().await.unwrap() {
        assert_eq!(r.iterations_done, 5, "{r:?}");
        assert_eq!(r.lease_owner.as_deref(), heir.session());
        taken.push(r.id);
    }
    taken.sort_unstable();
    assert_eq!(taken, dead_runs);

    // A worker stopping cleanly gives its run back; a cancel asked elsewhere is marked.
    let held = heir.run(taken[0]).await.unwrap().fence();
    let back = heir.release_run(held).await.unwrap().unwrap();
    assert_eq!(back.status, RunStatus::Queued);
    assert!(station.release_run(held).await.unwrap().is_none());
    let asked = station.request_cancel(taken[0], Origin::Web).await.unwrap();
    assert_eq!(asked.status, RunStatus::Cancelled);
    let r = heir.claim_run().await.unwrap();
    assert!(r.is_none(), "{r:?}");
    let running = claimed
        .iter()
        .copied()
        .find(|id| !dead_runs.contains(id))
        .unwrap();
    let marked = station.request_cancel(running, Origin::Tui).await.unwrap();
    assert_eq!(marked.status, RunStatus::Running);
    assert!(marked.cancel_requested);
    let again = station.requeue_run(taken[0], Origin::Web).await.unwrap();
    assert_eq!(again.status, RunStatus::Queued);
    for w in &workers {
        w.close().await;
    }
    station.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_stations_run_is_leased_and_found_interrupted_when_its_process_dies() {
    let opts = SharedOptions {
        lease: Duration::from_millis(1200),
        ..Default::default()
    };
    let Some(url) = fresh_pg_url("leases").await else {
        return;
    };
    let a = Store::connect(&url, &opts).await.unwrap();
    let b = Store::connect(&url, &opts).await.unwrap();
    let run = a.start_run(10, "{}", "runs/a", Origin::Tui).await.unwrap();
    assert_eq!(run.lease_owner.as_deref(), a.session());
    assert!(!run.for_worker);
    // While A lives, B cannot start a run of its own, nor finds A's dead.
    tokio::time::sleep(Duration::from_millis(2000)).await;
    assert!(b
        .interrupt_expired_runs(Origin::Engine)
        .await
        .unwrap()
        .is_empty());
    assert!(matches!(
        b.start_run(10, "{}", "runs/b", Origin::Web).await,
        Err(StoreError::Invalid(_))
    ));
    // A dies: B finds its run interrupted (a worker never claims it: not queued).
    a.close().await;
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let found = b.interrupt_expired_runs(Origin::Engine).await.unwrap();
    assert_eq!(found.len(), 1);
    assert_eq!(found[0].id, run.id);
    assert!(b.claim_run().await.unwrap().is_none());
    let resumed = b.resume_run(run.id, Origin::Web).await.unwrap();
    assert_eq!(resumed.lease_owner.as_deref(), b.session());
    b.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn files_round_trip_checked_by_sha256_and_in_chunks() {
    let Some(store) = fresh_pg("files").await else {
        return;
    };
    let small = b"a small file".to_vec();
    // Larger than one stored chunk.
    let big: Vec<u8> = (0..(9u32 << 20)).map(|i| (i * 7 % 251) as u8).collect();
    store
        .put_files(&[
            ("images/ab/small.png", &small),
            ("models/m.safetensors", &big),
        ])
        .await
        .unwrap();
    assert_eq!(
        store
            .read_file("images/ab/small.png")
            .await
            .unwrap()
            .unwrap(),
        small
    );
    assert_eq!(
        store
            .read_file("models/m.safetensors")
            .await
            .unwrap()
            .unwrap(),
        big
    );
    assert!(store.read_file("models/none").await.unwrap().is_none());
    let row = store.file("models/m.safetensors").await.unwrap().unwrap();
    assert_eq!(row.size, big.len() as i64);
    // The same bytes again change nothing; other bytes replace them.
    store
        .put_files(&[("images/ab/small.png", &small)])
        .await
        .unwrap();
    store
        .put_files(&[("images/ab/small.png", b"other")])
        .await
        .unwrap();
    assert_eq!(
        store
            .read_file("images/ab/small.png")
            .await
            .unwrap()
            .unwrap(),
        b"other"
    );
    assert_eq!(store.files_under("images/").await.unwrap().len(), 1);
    // A path outside a home is refused before the database sees it.
    assert!(matches!(
        store.put_files(&[("../etc/passwd", b"x")]).await,
        Err(StoreError::Invalid(_))
    ));
    // Bytes changed behind the store's back are caught on read.
    sqlx::query("UPDATE file_chunks SET data = $1 WHERE path = $2")
        .bind(b"tampered".as_slice())
        .bind("images/ab/small.png")
        .execute(store.pg_pool())
        .await
        .unwrap();
    match store.read_file("images/ab/small.png").await {
        Err(StoreError::Db(m)) => assert!(m.contains("corrupt"), "{m}"),
        other => panic!("{other:?}"),
    }
    assert_eq!(
        store
            .delete_files(&["images/ab/small.png", "models/m.safetensors", "nope"])
            .await
            .unwrap(),
        2
    );
    store.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn other_sessions_hear_a_change_when_it_commits_and_never_their_own() {
    let Some(url) = fresh_pg_url("changes").await else {
        return;
    };
    let a = Store::connect(&url, &SharedOptions::default())
        .await
        .unwrap();
    let b = Store::connect(&url, &SharedOptions::default())
        .await
        .unwrap();
    let mut heard_by_b = b.changes().unwrap();
    let mut heard_by_a = a.changes().unwrap();
    // The first thing a feed says is that it may have missed something.
    let first = tokio::time::timeout(Duration::from_secs(10), heard_by_b.next())
        .await
        .unwrap();
    assert_eq!(first, Some(Change::Lost));
    let m = a.register_model(new_model(1, None)).await.unwrap();
    let t0 = std::time::Instant::now();
    a.promote(m.id, Origin::Web, None).await.unwrap();
    let heard = tokio::time::timeout(Duration::from_secs(2), async {
        loop {
            match heard_by_b.next().await {
                Some(Change::Model { active }) => return active,
                Some(_) => continue,
                None => panic!("the feed ended"),
            }
        }
    })
    .await
    .expect("B did not hear the promotion within 2 s");
    assert_eq!(heard, m.id);
    assert!(t0.elapsed() < Duration::from_secs(2));
    // A does not hear itself; a rolled-back change is never announced.
    let (img, _) = b.put_image(new_image(1), Origin::Import).await.unwrap();
    let class = b.ensure_class("Axis", Origin::Import).await.unwrap();
    assert!(b
        .save_frame_labels(img.id, 7, &[], LabelState::Draft, Origin::Web)
        .await
        .is_err());
    b.save_frame_labels(
        img.id,
        0,
        &[circle(class.id, 1.0, 1.0)],
        LabelState::Confirmed,
        Origin::Web,
    )
    .await
    .unwrap();
    let got = tokio::time::timeout(Duration::from_secs(5), async {
        loop {
            match heard_by_a.next().await {
                Some(Change::Lost) => continue,
                other => return other,
            }
        }
    })
    .await
    .unwrap();
    assert_eq!(
        got,
        Some(Change::Frame {
            image_id: img.id,
            labels_version: 1,
            origin: Origin::Web
        })
    );
    a.close().await;
    b.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn reconnecting_keeps_the_data_and_migrates_once() {
    let Some(url) = fresh_pg_url("reconnect").await else {
        return;
    };
    let store = Store::connect(&url, &SharedOptions::default())
        .await
        .unwrap();
    let (img, _) = store.put_image(new_image(7), Origin::Import).await.unwrap();
    store.close().await;
    // Several stations starting at once: the migrations run once.
    let mut handles = Vec::new();
    for _ in 0..4 {
        let url = url.clone();
        handles.push(tokio::spawn(async move {
            Store::connect(&url, &SharedOptions::default())
                .await
                .unwrap()
        }));
    }
    for h in handles {
        let s = h.await.unwrap();
        assert_eq!(s.image(img.id).await.unwrap().sha256, sha(7));
        assert!(s.path().is_none());
        assert!(s.integrity_check().await.unwrap());
        let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM _sqlx_migrations")
            .fetch_one(s.pg_pool())
            .await
            .unwrap();
        assert_eq!(n, postgres::MIGRATOR.iter().count() as i64);
        s.close().await;
    }
    // An unreachable server is one sentence, with no password in it.
    let e = Store::connect(
        "postgres://needle:secret@127.0.0.1:1/none",
        &SharedOptions::default(),
    )
    .await
    .unwrap_err()
    .to_string();
    assert!(e.contains("could not reach the store"), "{e}");
    assert!(!e.contains("secret") && !e.contains('\n'), "{e}");
}

fn import_circle(class: &str, x: f64, y: f64) -> ImportCircle {
    ImportCircle {
        class: class.into(),
        x,
        y,
        radius: 20.0,
    }
}

on_both!(an_import_is_one_transaction, import_transaction);
async fn import_transaction(store: Store) {
    // A new image with its labels: image, classes and labels at once.
    let a = store
        .import_image(
            new_image(1),
            &[
                import_circle("Axis", 10.0, 10.0),
                import_circle("M20", 50.0, 40.0),
            ],
            Origin::Import,
        )
        .await
        .unwrap();
    assert!(a.created);
    assert_eq!(a.labels, 2);
    assert_eq!(a.row.label_state, LabelState::Confirmed);
    assert_eq!(store.labels_for_image(a.row.id).await.unwrap().len(), 2);
    // The same image without labels first (a plain folder), then with them (a dataset):
    // the dataset's labels are not dropped.
    let b = store
        .import_image(new_image(2), &[], Origin::Import)
        .await
        .unwrap();
    assert!(b.created && b.labels == 0);
    let b2 = store
        .import_image(
            new_image(2),
            &[import_circle("Axis", 5.0, 5.0)],
            Origin::Import,
        )
        .await
        .unwrap();
    assert!(!b2.created);
    assert_eq!(b2.labels, 1);
    assert_eq!(b2.row.id, b.row.id);
    assert_eq!(store.frame_labels(b.row.id).await.unwrap().labels.len(), 1);
    // A person's labels are never replaced by a re-import.
    let f = store.frame_labels(a.row.id).await.unwrap();
    store
        .save_frame_labels(
            a.row.id,
            f.labels_version,
            &[circle(f.labels[0].class_id, 1.0, 1.0)],
            LabelState::Confirmed,
            Origin::Web,
        )
        .await
        .unwrap();
    let again = store
        .import_image(
            new_image(1),
            &[import_circle("Axis", 9.0, 9.0)],
            Origin::Import,
        )
        .await
        .unwrap();
    assert_eq!(again.labels, 0);
    let now = store.frame_labels(a.row.id).await.unwrap();
    assert_eq!(now.labels.len(), 1);
    assert_eq!(now.labels[0].x, 1.0);
    // A bad label refuses the whole item: no image row, no class is left behind.
    let before = store.count_images().await.unwrap();
    let classes = store.classes().await.unwrap().len();
    let err = store
        .import_image(
            new_image(3),
            &[import_circle("Gone", 5000.0, 5.0)],
            Origin::Import,
        )
        .await
        .unwrap_err();
    assert!(matches!(err, StoreError::Invalid(_)), "{err}");
    assert_eq!(store.count_images().await.unwrap(), before);
    assert_eq!(store.classes().await.unwrap().len(), classes);
    assert!(store.class_by_name("Gone").await.unwrap().is_none());
}

on_both!(
    a_conditional_promote_never_undoes_another_choice,
    conditional_promote
);
async fn conditional_promote(store: Store) {
    let a = store.register_model(new_model(1, None)).await.unwrap().id;
    let b = store.register_model(new_model(2, None)).await.unwrap().id;
    let c = store.register_model(new_model(3, None)).await.unwrap().id;
    // Nothing active yet: "expected none" holds.
    let r = store
        .promote_if_active_is(a, None, Origin::Engine, Some("first"))
        .await
        .unwrap();
    assert_eq!(r.map(|r| r.id), Some(a));
    // Someone else makes b active; a promote of c expecting a changes nothing.
    store
        .promote(b, Origin::Web, Some("operator"))
        .await
        .unwrap();
    let r = store
        .promote_if_active_is(c, Some(a), Origin::Engine, Some("gate"))
        .await
        .unwrap();
    assert!(r.is_none());
    assert_eq!(store.active_model().await.unwrap().unwrap().id, b);
    assert_eq!(store.model(c).await.unwrap().state, ModelState::Candidate);
    let r = store
        .promote_if_active_is(c, Some(b), Origin::Engine, Some("gate"))
        .await
        .unwrap();
    assert_eq!(r.map(|r| r.id), Some(c));
}

#[tokio::test]
async fn a_watch_sees_what_other_connections_commit() {
    let (d, store) = fresh().await;
    let mut w = store.watch().await.unwrap();
    assert!(
        !w.changed().await.unwrap(),
        "the first look is the baseline"
    );
    assert!(!w.changed().await.unwrap());
    store.ensure_class("Axis", Origin::Cli).await.unwrap();
    assert!(w.changed().await.unwrap());
    assert!(!w.changed().await.unwrap());
    // Another process's store on the same file.
    let other = Store::open(&d.path().join("needle.db")).await.unwrap();
    other.ensure_class("M20", Origin::Cli).await.unwrap();
    assert!(w.changed().await.unwrap());
    // A read is no change.
    other.classes().await.unwrap();
    assert!(!w.changed().await.unwrap());
}

on_both!(bidi_controls_are_refused_in_names, bidi_refused);
async fn bidi_refused(store: Store) {
    for name in [
        "Axis\u{202E}",
        "\u{2066}M20\u{2069}",
        "a\u{200F}b",
        "x\u{061C}",
    ] {
        let e = store.ensure_class(name, Origin::Cli).await.unwrap_err();
        assert!(e.to_string().contains("bidirectional"), "{e}");
    }
    // Other non-ASCII letters are fine.
    store
        .ensure_class("Schraube Ø8 – lang", Origin::Cli)
        .await
        .unwrap();
}

#[cfg(unix)]
#[tokio::test]
async fn the_database_is_readable_by_its_owner_only() {
    use std::os::unix::fs::PermissionsExt;
    let (d, store) = fresh().await;
    store.ensure_class("Axis", Origin::Cli).await.unwrap();
    for f in ["needle.db", "needle.db-wal", "needle.db-shm"] {
        let p = d.path().join(f);
        let mode = std::fs::metadata(&p).unwrap().permissions().mode();
        assert_eq!(mode & 0o077, 0, "{f} is {mode:o}");
    }
    // An existing database that others could read is narrowed when it is opened.
    store.close().await;
    let p = d.path().join("needle.db");
    std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o644)).unwrap();
    let _s = Store::open(&p).await.unwrap();
    let mode = std::fs::metadata(&p).unwrap().permissions().mode();
    assert_eq!(mode & 0o077, 0, "{mode:o}");
}

/// Fencing: a worker whose lease ran out while it was cut off, and whose run another
/// worker claimed, can write nothing more for the run (progress, checkpoint files, a model,
/// its end), and the model it registered before is never promoted as the run's.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_worker_fenced_by_a_later_claim_can_write_nothing_for_the_run() {
    let Some(url) = fresh_pg_url("fence").await else {
        return;
    };
    let opts = SharedOptions::default();
    let station = Store::connect(&url, &opts).await.unwrap();
    let a = Store::connect(&url, &opts).await.unwrap();
    let b = Store::connect(&url, &opts).await.unwrap();
    let queued = station
        .queue_run(100, &run_config(), Origin::Web)
        .await
        .unwrap();
    let held_a = a.claim_run().await.unwrap().unwrap();
    assert_eq!(held_a.lease_epoch, queued.lease_epoch + 1);
    a.update_run_progress(held_a.fence(), 10, 1.0)
        .await
        .unwrap();
    let ckpt = |n: u32| format!("{}/ckpt-{n:06}.json", held_a.checkpoint_dir);
    a.put_run_files(held_a.fence(), &[(&ckpt(10), b"ten")], &[])
        .await
        .unwrap();
    let mut m_a = new_model(1, Some(held_a.id));
    m_a.run_epoch = Some(held_a.lease_epoch);
    let m_a = a.register_model(m_a).await.unwrap();
    // A is cut off: its renewals stop reaching the server, its lease runs out, B claims.
    {
        use sqlx::Connection;
        let mut c = sqlx::PgConnection::connect(&url).await.unwrap();
        sqlx::query("UPDATE training_runs SET lease_expires_at = 0 WHERE id = $1")
            .bind(held_a.id)
            .execute(&mut c)
            .await
            .unwrap();
        c.close().await.unwrap();
    }
    let held_b = b.claim_run().await.unwrap().unwrap();
    assert_eq!(held_b.id, held_a.id);
    assert_eq!(held_b.lease_epoch, held_a.lease_epoch + 1);
    assert_eq!(held_b.iterations_done, 10);
    // Every write A still makes for the run is refused.
    let fenced = |r: std::result::Result<(), StoreError>| {
        assert!(matches!(r, Err(StoreError::Fenced { .. })), "{r:?}");
    };
    fenced(a.update_run_progress(held_a.fence(), 20, 2.0).await);
    fenced(
        a.put_run_files(held_a.fence(), &[(&ckpt(20), b"twenty")], &[&ckpt(10)])
            .await,
    );
    let mut late = new_model(2, Some(held_a.id));
    late.run_epoch = Some(held_a.lease_epoch);
    fenced(a.register_model(late).await.map(|_| ()));
    fenced(
        a.finish_run(held_a.fence(), Some(m_a.id), 3.0, Origin::Engine)
            .await
            .map(|_| ()),
    );
    fenced(
        a.fail_run(held_a.fence(), "lost", Origin::Engine)
            .await
            .map(|_| ()),
    );
    fenced(
        a.cancel_run(held_a.fence(), Origin::Engine)
            .await
            .map(|_| ()),
    );
    assert!(a.release_run(held_a.fence()).await.unwrap().is_none());
    let e = a
        .update_run_progress(held_a.fence(), 20, 2.0)
        .await
        .unwrap_err()
        .to_string();
    assert!(e.contains("taken over") && !e.contains('\n'), "{e}");
    // Nothing of it landed: the progress, the files and the models are B's view.
    let now = station.run(held_a.id).await.unwrap();
    assert_eq!((now.iterations_done, now.status), (10, RunStatus::Running));
    assert!(station.file(&ckpt(20)).await.unwrap().is_none());
    assert!(station.file(&ckpt(10)).await.unwrap().is_some());
    // A's earlier model is not the run's: no promote while B trains, nor after B's.
    assert!(matches!(
        station.promote(m_a.id, Origin::Web, None).await,
        Err(StoreError::Invalid(_))
    ));
    b.update_run_progress(held_b.fence(), 20, 2.0)
        .await
        .unwrap();
    b.put_run_files(held_b.fence(), &[(&ckpt(20), b"twenty")], &[&ckpt(10)])
        .await
        .unwrap();
    assert!(station.file(&ckpt(10)).await.unwrap().is_none());
    let mut m_b = new_model(3, Some(held_b.id));
    m_b.run_epoch = Some(held_b.lease_epoch);
    let m_b = b.register_model(m_b).await.unwrap();
    b.finish_run(held_b.fence(), Some(m_b.id), 4.0, Origin::Engine)
        .await
        .unwrap();
    let e = station
        .promote(m_a.id, Origin::Web, None)
        .await
        .unwrap_err();
    assert!(e.to_string().contains("took the run over"), "{e}");
    station.promote(m_b.id, Origin::Web, None).await.unwrap();
    let claims: Vec<_> = station
        .events(100, None)
        .await
        .unwrap()
        .into_iter()
        .filter(|e| e.kind == "train.claim")
        .map(|e| e.detail["lease_epoch"].as_i64())
        .collect();
    assert_eq!(claims, [Some(held_b.lease_epoch), Some(held_a.lease_epoch)]);
    for s in [station, a, b] {
        s.close().await;
    }
}
