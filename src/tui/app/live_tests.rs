//! Flows through `App::update` on the live screen: results, their rate and picture, keeping a
//! frame, and cycling the tinted prototype.

use std::time::{Duration, Instant};

use super::*;
use crate::tui::tests::{app, live_msg, proto, status};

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
