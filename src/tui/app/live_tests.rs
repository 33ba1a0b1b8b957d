//! Flows through `App::update` on the live screen: results, their rate and picture, keeping a
//! frame, and cycling the tinted prototype.

use std::time::{Duration, Instant};

use super::*;
use crate::tui::tests::{app, live, live_msg, proto, status};

#[test]
fn live_results_give_fps_a_tinted_picture_and_keep() {
    let mut a = app();
    let t0 = Instant::now();
    for k in 0..4 {
        a.update(live_msg(k + 1, true, t0 + Duration::from_millis(100 * k)));
    }
    assert!((a.live.fps - 10.0).abs() < 0.01, "{}", a.live.fps);
    // The belief is tinted in the class colour where it is high, not elsewhere.
    let pic = a.live.picture.clone().unwrap();
    let orig = &a.live.result.as_ref().unwrap().frame.rgb;
    assert_ne!(pic.get_pixel(65, 55), orig.get_pixel(65, 55));
    assert_eq!(pic.get_pixel(2, 2), orig.get_pixel(2, 2));
    assert_eq!(a.shown_detection().unwrap().instances.len(), 2);

    let fx = a.update(Action::KeepFrame);
    match &fx[..] {
        [Effect::KeepFrame { segmentation, .. }] => {
            assert_eq!(segmentation.detections[0].instances.len(), 2)
        }
        other => panic!("{other:?}"),
    }
    let fx = a.update(Action::Msg(Msg::Kept {
        image_id: 5,
        instances: 2,
    }));
    assert!(status(&a).contains("image 5"));
    assert!(matches!(fx[..], [Effect::LoadQueue]));

    // A frame without segmentation cannot be kept.
    a.update(live_msg(9, false, t0 + Duration::from_secs(1)));
    assert!(a.update(Action::KeepFrame).is_empty());
    assert!(status(&a).contains("no segmentation"), "{}", status(&a));
    assert_eq!(
        a.live.error(),
        Some("no class has a prototype yet: capture one first")
    );
}

#[test]
fn prototypes_cycle_and_missing_ones_clear_the_selection() {
    let mut a = app();
    a.update(live_msg(1, true, Instant::now()));
    a.update(Action::CyclePrototype(1));
    assert_eq!(a.selected_class, Some(2));
    a.update(Action::CyclePrototype(1));
    assert_eq!(a.selected_class, Some(1));
    a.update(Action::CyclePrototype(-1));
    assert_eq!(a.selected_class, Some(2));
    // The detection shown falls back to the first when the selected class is not in it.
    assert_eq!(a.shown_detection().unwrap().class_id, 1);
    a.update(Action::Msg(Msg::Prototypes(vec![proto(1, "Widget")])));
    assert_eq!(a.selected_class, None);
}

#[test]
fn a_frozen_view_holds_its_frame_until_stepped_or_released() {
    let mut a = app();
    let t0 = Instant::now();
    a.update(live_msg(1, true, t0));
    a.update(Action::ToggleFreeze);
    assert!(a.live.frozen);
    assert!(status(&a).contains("frozen"));
    // Newer results are counted, not shown: `k` keeps the frame the operator chose.
    a.update(live_msg(2, true, t0 + Duration::from_millis(100)));
    a.update(live_msg(3, true, t0 + Duration::from_millis(200)));
    assert_eq!(a.live.result.as_ref().unwrap().seq, 1);
    assert_eq!(a.live.held_back, 2);
    match &a.update(Action::KeepFrame)[..] {
        [Effect::KeepFrame { frame, .. }] => {
            assert!(Arc::ptr_eq(frame, &a.live.result.as_ref().unwrap().frame))
        }
        other => panic!("{other:?}"),
    }
    // `n` asks the camera for its next scene and shows the next result of another frame,
    // then holds again.
    assert!(matches!(
        a.update(Action::StepFrame)[..],
        [Effect::AdvanceCamera]
    ));
    let mut same = live(1, true);
    Arc::get_mut(&mut same).unwrap().seq = 4;
    a.update(Action::Msg(Msg::Live {
        result: same,
        stats: Default::default(),
        at: t0 + Duration::from_millis(300),
    }));
    assert_eq!(
        a.live.result.as_ref().unwrap().seq,
        1,
        "the same frame again"
    );
    a.update(live_msg(5, true, t0 + Duration::from_millis(400)));
    assert_eq!(a.live.result.as_ref().unwrap().seq, 5);
    a.update(live_msg(6, true, t0 + Duration::from_millis(500)));
    assert_eq!(
        a.live.result.as_ref().unwrap().seq,
        5,
        "held again after the step"
    );
    a.update(Action::ToggleFreeze);
    assert!(!a.live.frozen);
    a.update(live_msg(7, true, t0 + Duration::from_millis(600)));
    assert_eq!(a.live.result.as_ref().unwrap().seq, 7);
}

#[test]
fn a_class_not_found_tints_nothing() {
    let mut a = app();
    let mut r = live(1, true);
    if let Ok(seg) = &mut Arc::get_mut(&mut r).unwrap().result {
        seg.detections[0].instances.clear();
    }
    a.update(Action::Msg(Msg::Live {
        result: r,
        stats: Default::default(),
        at: Instant::now(),
    }));
    let pic = a.live.picture.clone().unwrap();
    assert_eq!(*pic, a.live.result.as_ref().unwrap().frame.rgb);
}

#[test]
fn a_failure_is_an_alert_until_dismissed() {
    let mut a = app();
    a.update(Action::Msg(Msg::Failed {
        what: "training".into(),
        error: "there are no confirmed labels".into(),
    }));
    assert!(a.alert.as_deref().unwrap().contains("no confirmed labels"));
    // Another screen: the alert is still there, until Enter or Esc.
    a.update(Action::Show(Screen::Models));
    assert!(a.alert.is_some());
    a.update(Action::Dismiss);
    assert!(a.alert.is_none() && a.status.is_none());
    a.update(Action::Msg(Msg::Failed {
        what: "training".into(),
        error: "again".into(),
    }));
    a.update(Action::Cancel);
    assert!(a.alert.is_none());
}

#[test]
fn brackets_step_the_shown_class_threshold_and_its_event_updates_the_panel() {
    let mut a = app();
    a.default_threshold = 0.5;
    a.update(Action::Msg(Msg::Classes(vec![crate::tui::tests::class(
        1, "Widget",
    )])));
    a.update(live_msg(1, true, Instant::now()));
    match &a.update(Action::NudgeThreshold(1))[..] {
        [Effect::SetThreshold {
            class_id: 1,
            threshold,
        }] => assert!((threshold - 0.55).abs() < 1e-6),
        other => panic!("{other:?}"),
    }
    a.update(Action::Msg(Msg::Engine(EngineEvent::ThresholdChanged {
        class_id: 1,
        threshold: Some(0.55),
        effective: 0.55,
        origin: crate::store::Origin::Web,
    })));
    assert!((a.threshold_of(1) - 0.55).abs() < 1e-6);
    assert!(status(&a).contains("threshold of Widget: 0.55"));
    // Lowered in steps, never below 0.
    for _ in 0..20 {
        if let [Effect::SetThreshold { threshold, .. }] = &a.update(Action::NudgeThreshold(-1))[..]
        {
            let t = *threshold;
            a.update(Action::Msg(Msg::Engine(EngineEvent::ThresholdChanged {
                class_id: 1,
                threshold: Some(t),
                effective: t,
                origin: crate::store::Origin::Tui,
            })));
        }
    }
    assert_eq!(a.threshold_of(1), 0.0);
}
