//! Flows through `App::update` on the capture screen: the frozen frame, the box, the name, and what
//! ends a capture.

use super::*;
use crate::tui::tests::{app, frame, live_msg, proto, status};

#[test]
fn capture_freezes_moves_sizes_names_and_switches_the_live_view() {
    let mut a = app();
    // Without a frame there is nothing to freeze.
    a.update(Action::StartCapture);
    assert!(a.capture.is_none());
    assert_eq!(a.screen, Screen::Live);

    a.update(live_msg(1, false, Instant::now()));
    a.update(Action::StartCapture);
    assert_eq!(a.screen, Screen::Capture);
    let c = a.capture.clone().unwrap();
    assert_eq!(
        c.crop,
        CropBox {
            x: 53,
            y: 40,
            width: 53,
            height: 40
        }
    );
    // A newer live frame does not change the frozen one.
    a.update(live_msg(2, false, Instant::now()));
    assert!(Arc::ptr_eq(&a.capture.as_ref().unwrap().frame, &c.frame));

    a.update(Action::MoveBox {
        dx: 1,
        dy: 0,
        big: false,
    });
    assert_eq!(a.capture.as_ref().unwrap().crop.x, 55);
    a.update(Action::MoveBox {
        dx: 1,
        dy: 1,
        big: true,
    });
    assert_eq!(a.capture.as_ref().unwrap().crop.x, 65);
    assert_eq!(a.capture.as_ref().unwrap().crop.y, 50);
    // The box stays inside the frame.
    for _ in 0..50 {
        a.update(Action::MoveBox {
            dx: 1,
            dy: 1,
            big: true,
        });
    }
    let b = a.capture.as_ref().unwrap().crop;
    assert_eq!((b.x + b.width, b.y + b.height), (160, 120));
    a.update(Action::ToggleBoxMode);
    assert_eq!(a.capture.as_ref().unwrap().mode, BoxMode::Size);
    for _ in 0..50 {
        a.update(Action::SizeBox {
            dw: -1,
            dh: -1,
            big: true,
        });
    }
    let b = a.capture.as_ref().unwrap().crop;
    assert_eq!((b.width, b.height), (4, 4));
    a.update(Action::SizeBox {
        dw: 1,
        dh: 1,
        big: false,
    });
    assert_eq!(a.capture.as_ref().unwrap().crop.width, 6);

    // Enter names the box; an empty name is refused.
    assert!(a.update(Action::Submit).is_empty());
    assert_eq!(a.capture.as_ref().unwrap().naming.as_deref(), Some(""));
    assert!(a.update(Action::Submit).is_empty());
    assert!(status(&a).contains("must not be empty"));
    for ch in "Gear x".chars() {
        a.update(Action::TypeChar(ch));
    }
    a.update(Action::Backspace);
    a.update(Action::Backspace);
    a.update(Action::TypeChar('\u{7}')); // control characters are not typed
                                         // Arrows do nothing while naming.
    a.update(Action::MoveBox {
        dx: -1,
        dy: 0,
        big: false,
    });
    assert_eq!(a.capture.as_ref().unwrap().crop, {
        let mut b = b;
        b.width = 6;
        b.height = 6;
        b
    });
    let fx = a.update(Action::Submit);
    let crop = match &fx[..] {
        [Effect::Capture { name, crop, .. }] => {
            assert_eq!(name, "Gear");
            *crop
        }
        other => panic!("{other:?}"),
    };
    assert_eq!((crop.width, crop.height), (6, 6));
    // While it saves, keys change nothing and Enter does not send it twice.
    assert!(a.update(Action::Submit).is_empty());
    a.update(Action::Cancel);
    assert!(a.capture.is_some());

    let fx = a.update(Action::Msg(Msg::Captured(proto(7, "Gear"))));
    assert!(matches!(fx[..], [Effect::LoadClasses]));
    assert_eq!(a.screen, Screen::Live);
    assert!(a.capture.is_none());
    assert_eq!(a.selected_class, Some(7));
    assert!(a.prototypes.iter().any(|p| p.class_name == "Gear"));
    assert!(status(&a).contains("captured the prototype of Gear"));
}

#[test]
fn a_tiny_frame_keeps_the_box_inside() {
    let mut a = app();
    a.update(Action::Msg(Msg::Live {
        result: Arc::new(LiveResult {
            seq: 1,
            frame_id: "tiny".into(),
            frame: frame(5, 5),
            result: Err("no model".into()),
        }),
        stats: LiveStats::default(),
        at: Instant::now(),
    }));
    a.update(Action::StartCapture);
    for (dw, dh) in [(-1, -1), (1, 1), (5, 5), (-9, -9)] {
        a.update(Action::SizeBox { dw, dh, big: true });
        a.update(Action::MoveBox {
            dx: dw,
            dy: dh,
            big: true,
        });
        let b = a.capture.as_ref().unwrap().crop;
        assert!(
            b.width >= 1 && b.height >= 1 && b.x + b.width <= 5 && b.y + b.height <= 5,
            "{b:?}"
        );
    }
}

#[test]
fn capture_failures_and_escape() {
    let mut a = app();
    a.update(live_msg(1, true, Instant::now()));
    a.update(Action::Show(Screen::Capture));
    assert_eq!(a.screen, Screen::Capture);
    a.update(Action::Submit);
    a.update(Action::TypeChar('A'));
    a.update(Action::Submit);
    a.update(Action::Msg(Msg::Failed {
        what: "capturing the prototype".into(),
        error: "the class name must not contain control characters".into(),
    }));
    assert!(!a.capture.as_ref().unwrap().busy);
    assert!(status(&a).contains("control characters"));
    // Esc leaves naming, then the capture.
    a.update(Action::Cancel);
    assert!(a.capture.as_ref().unwrap().naming.is_none());
    a.update(Action::Cancel);
    assert!(a.capture.is_none());
    assert_eq!(a.screen, Screen::Live);
}
