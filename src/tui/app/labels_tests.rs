//! Flows through `App::update` on the labels screen: editing, undo and saving against the version
//! read, conflicts, changes from elsewhere, leaving a frame, and clicks.

use super::*;
use crate::store::Origin;
use crate::tui::tests::{editing_app, frame, image_row, labels, status};
use crate::tui::{layout, picture};

#[test]
fn labels_edit_undo_and_confirm_with_the_version_read() {
    let mut a = editing_app();
    let e = a.labels.current.as_ref().unwrap();
    assert_eq!((e.image_id, e.base_version, e.selected), (10, 4, Some(0)));

    a.update(Action::MoveCircle {
        dx: 1,
        dy: 0,
        big: false,
    });
    a.update(Action::MoveCircle {
        dx: 0,
        dy: -1,
        big: true,
    });
    let c = a.labels.current.as_ref().unwrap().circles[0];
    assert_eq!((c.x, c.y), (42.0, 20.0));
    a.update(Action::Undo);
    let c = a.labels.current.as_ref().unwrap().circles[0];
    assert_eq!((c.x, c.y), (42.0, 30.0));

    a.update(Action::CycleCircle(1));
    assert_eq!(a.labels.current.as_ref().unwrap().selected, Some(1));
    a.update(Action::CycleClass);
    assert_eq!(a.labels.current.as_ref().unwrap().circles[1].class_id, 1);
    a.update(Action::SizeCircle(1));
    assert_eq!(a.labels.current.as_ref().unwrap().circles[1].radius, 10.25);
    a.update(Action::AddCircle);
    let e = a.labels.current.as_ref().unwrap();
    assert_eq!(e.circles.len(), 3);
    assert_eq!(e.selected, Some(2));
    assert_eq!(e.circles[2].class_id, 1);
    a.update(Action::DeleteCircle);
    a.update(Action::CycleCircle(-1));
    a.update(Action::DeleteCircle);
    let e = a.labels.current.as_ref().unwrap();
    assert_eq!(e.circles.len(), 1);
    assert!(e.dirty);

    let fx = a.update(Action::ConfirmLabels);
    match &fx[..] {
        [Effect::SaveLabels {
            image_id,
            expected_version,
            circles,
            state,
        }] => {
            assert_eq!((*image_id, *expected_version), (10, 4));
            assert_eq!(circles.len(), 1);
            assert_eq!(*state, LabelState::Confirmed);
        }
        other => panic!("{other:?}"),
    }
    // No edits while it saves; no second save.
    assert!(a.update(Action::ConfirmLabels).is_empty());
    a.update(Action::AddCircle);
    assert_eq!(a.labels.current.as_ref().unwrap().circles.len(), 1);

    let mut saved = labels(10, 5, &[(1, 42.0, 30.0)]);
    saved.label_state = LabelState::Confirmed;
    let fx = a.update(Action::Msg(Msg::Saved(saved)));
    assert!(status(&a).contains("confirmed (version 5)"));
    assert_eq!(a.labels.queue[0].state, LabelState::Confirmed);
    // On to the next frame.
    assert!(matches!(fx[..], [Effect::LoadFrame(11)]), "{fx:?}");
    assert_eq!(a.labels.pos, 1);
}

#[test]
fn a_stale_save_is_shown_not_overwritten_and_the_edits_stay_one_undo_away() {
    let mut a = editing_app();
    a.update(Action::MoveCircle {
        dx: 1,
        dy: 0,
        big: true,
    });
    a.update(Action::ConfirmLabels);
    let theirs = labels(10, 6, &[(2, 10.0, 10.0)]);
    a.update(Action::Msg(Msg::Conflict(theirs.clone())));
    let e = a.labels.current.as_ref().unwrap();
    assert_eq!(e.changed_elsewhere, Some(6));
    assert!(e.conflict.is_some());
    assert!(!e.saving);
    assert!(status(&a).contains("changed elsewhere"), "{}", status(&a));
    // Confirming again is refused until the current labels are loaded.
    assert!(a.update(Action::ConfirmLabels).is_empty());
    let fx = a.update(Action::Reload);
    assert!(matches!(fx[0], Effect::LoadFrame(10)));
    a.update(Action::Msg(Msg::FrameLoaded {
        row: image_row(10, LabelState::Draft, Some(0.2)),
        frame: frame(160, 120),
        labels: theirs,
    }));
    let e = a.labels.current.as_ref().unwrap();
    assert_eq!(e.base_version, 6);
    assert_eq!(e.circles[0].x, 10.0);
    assert!(e.conflict.is_none());
    // u brings the operator's edit back, now based on version 6.
    a.update(Action::Undo);
    let e = a.labels.current.as_ref().unwrap();
    assert_eq!(e.circles[0].x, 50.0);
    assert_eq!(e.circles.len(), 2);
    match &a.update(Action::ConfirmLabels)[..] {
        [Effect::SaveLabels {
            expected_version, ..
        }] => assert_eq!(*expected_version, 6),
        other => panic!("{other:?}"),
    }
}

#[test]
fn changes_from_the_web_reload_a_clean_frame_and_warn_on_a_dirty_one() {
    let mut a = editing_app();
    let ev = |v| {
        Action::Msg(Msg::Engine(EngineEvent::LabelChanged {
            image_id: 10,
            labels_version: v,
            origin: Origin::Web,
        }))
    };
    // Our own version (or older) is nothing new.
    assert!(a.update(ev(4)).is_empty());
    let fx = a.update(ev(5));
    assert!(matches!(fx[..], [Effect::LoadFrame(10)]));
    assert!(status(&a).contains("changed by web"));

    let mut a = editing_app();
    a.update(Action::DeleteCircle);
    assert!(a.update(ev(5)).is_empty());
    assert_eq!(
        a.labels.current.as_ref().unwrap().changed_elsewhere,
        Some(5)
    );
    assert!(status(&a).contains("will be refused"));
}

#[test]
fn leaving_a_frame_with_edits_asks_twice() {
    let mut a = editing_app();
    a.update(Action::DeleteCircle);
    assert!(a.update(Action::NextFrame).is_empty());
    assert!(status(&a).contains("unsaved edits"));
    assert!(matches!(
        a.update(Action::NextFrame)[..],
        [Effect::LoadFrame(11)]
    ));
    // The queue's ends.
    a.update(Action::Msg(Msg::FrameLoaded {
        row: image_row(11, LabelState::Draft, Some(0.7)),
        frame: frame(160, 120),
        labels: labels(11, 2, &[]),
    }));
    assert_eq!(a.labels.current.as_ref().unwrap().selected, None);
    assert!(matches!(
        a.update(Action::NextFrame)[..],
        [Effect::LoadQueue]
    ));
    assert!(status(&a).contains("last frame"));
    assert!(matches!(
        a.update(Action::PrevFrame)[..],
        [Effect::LoadFrame(10)]
    ));
    // A late answer for another frame (11, at a newer version, with a circle) is ignored:
    // the frame on screen is untouched and frame 10 is still awaited.
    a.update(Action::Msg(Msg::FrameLoaded {
        row: image_row(11, LabelState::Draft, Some(0.7)),
        frame: frame(160, 120),
        labels: labels(11, 5, &[(1, 30.0, 30.0)]),
    }));
    assert_eq!(a.labels.loading, Some(10));
    let cur = a.labels.current.as_ref().unwrap();
    assert_eq!((cur.image_id, cur.base_version), (11, 2));
    assert!(cur.circles.is_empty());
    // The awaited answer is taken.
    a.update(Action::Msg(Msg::FrameLoaded {
        row: image_row(10, LabelState::Draft, Some(0.7)),
        frame: frame(160, 120),
        labels: labels(10, 3, &[]),
    }));
    assert_eq!(a.labels.loading, None);
    let cur = a.labels.current.as_ref().unwrap();
    assert_eq!((cur.image_id, cur.base_version), (10, 3));
}

#[test]
fn a_click_selects_the_nearest_circle() {
    let mut a = editing_app();
    let area = layout::labels_image_area(ratatui::layout::Rect::new(0, 0, 80, 24));
    let (pw, ph) = picture::fit(area.width, area.height, 160, 120);
    let at = picture::placement(area, pw, ph);
    // The second circle, at (100, 80) in the frame.
    let col = at.x + (100.0 * pw as f64 / 160.0) as u16;
    let row = at.y + (80.0 * ph as f64 / 120.0 / 2.0) as u16;
    a.update(Action::Click(col, row));
    assert_eq!(a.labels.current.as_ref().unwrap().selected, Some(1));
    // Outside the picture: nothing changes.
    a.update(Action::Click(0, 0));
    assert_eq!(a.labels.current.as_ref().unwrap().selected, Some(1));
}
