//! The capture screen: a frozen live frame, a box moved and sized around the new part,
//! then its class name; Enter captures the prototype.

use std::sync::Arc;

use super::{Action, App, Effect, Msg, Screen};
use crate::data::Frame;
use crate::engine::CropBox;

pub(super) const KEYS: &[(&str, &str)] = &[
    ("←↑→↓", "move/size"),
    ("Tab", "move⇄size"),
    ("Enter", "name / confirm"),
    ("Shift", "bigger steps"),
    ("+-", "size"),
    ("c", "new frame"),
    ("Esc", "back"),
];

/// Whether the arrow keys move the capture box or size it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BoxMode {
    Move,
    Size,
}

/// A prototype capture in progress: the frozen frame and the box around the part.
#[derive(Debug, Clone)]
pub struct Capture {
    pub frame: Arc<Frame>,
    pub crop: CropBox,
    pub mode: BoxMode,
    /// The class name being typed (Some once the box is accepted).
    pub naming: Option<String>,
    pub busy: bool,
}

pub const MAX_CLASS_NAME: usize = 64;

impl App {
    pub(super) fn capture_action(&mut self, action: Action, fx: &mut Vec<Effect>) {
        match action {
            Action::MoveBox { dx, dy, big } => self.move_box(dx, dy, big),
            Action::SizeBox { dw, dh, big } => self.size_box(dw, dh, big),
            Action::ToggleBoxMode => {
                if let Some(c) = &mut self.capture {
                    c.mode = match c.mode {
                        BoxMode::Move => BoxMode::Size,
                        BoxMode::Size => BoxMode::Move,
                    };
                }
            }
            Action::Submit => self.submit_capture(fx),
            Action::TypeChar(ch) => {
                if let Some(name) = self.capture.as_mut().and_then(|c| c.naming.as_mut()) {
                    if !ch.is_control() && name.chars().count() < MAX_CLASS_NAME {
                        name.push(ch);
                    }
                }
            }
            Action::Backspace => {
                if let Some(name) = self.capture.as_mut().and_then(|c| c.naming.as_mut()) {
                    name.pop();
                }
            }
            _ => {}
        }
    }

    /// The engine captured the prototype: the live view looks for it now.
    pub(super) fn capture_message(&mut self, m: Msg, fx: &mut Vec<Effect>) {
        let Msg::Captured(p) = m else { return };
        self.selected_class = Some(p.class_id);
        if !self.prototypes.iter().any(|x| x.class_id == p.class_id) {
            self.prototypes.push(p.clone());
            self.prototypes.sort_by_key(|x| x.class_id);
        } else if let Some(x) = self
            .prototypes
            .iter_mut()
            .find(|x| x.class_id == p.class_id)
        {
            *x = p.clone();
        }
        self.capture = None;
        self.screen = Screen::Live;
        self.refresh_picture();
        self.info(format!(
            "captured the prototype of {} (class {}): the live view looks for it now",
            p.class_name, p.class_id
        ));
        fx.push(Effect::LoadClasses);
    }

    pub(super) fn start_capture(&mut self) {
        let Some(r) = &self.live.result else {
            self.warn("no camera frame yet to capture from");
            return;
        };
        let frame = r.frame.clone();
        let (w, h) = (frame.width().max(1), frame.height().max(1));
        let (bw, bh) = ((w / 3).max(1), (h / 3).max(1));
        self.capture = Some(Capture {
            crop: CropBox {
                x: (w - bw) / 2,
                y: (h - bh) / 2,
                width: bw,
                height: bh,
            },
            frame,
            mode: BoxMode::Move,
            naming: None,
            busy: false,
        });
        self.screen = Screen::Capture;
        self.info("frame frozen: put the box around the new part, then Enter");
    }

    pub(super) fn cancel_capture(&mut self) {
        let Some(c) = &mut self.capture else {
            self.screen = Screen::Live;
            return;
        };
        if c.busy {
            return;
        }
        if c.naming.is_some() {
            c.naming = None;
        } else {
            self.capture = None;
            self.screen = Screen::Live;
            self.info("capture cancelled");
        }
    }

    fn box_step(frame: &Frame, big: bool) -> (i64, i64) {
        let sx = (frame.width() as i64 / 80).max(1);
        let sy = (frame.height() as i64 / 60).max(1);
        if big {
            (sx * 5, sy * 5)
        } else {
            (sx, sy)
        }
    }

    fn move_box(&mut self, dx: i32, dy: i32, big: bool) {
        let Some(c) = &mut self.capture else { return };
        if c.naming.is_some() || c.busy {
            return;
        }
        let (sx, sy) = Self::box_step(&c.frame, big);
        let (w, h) = (c.frame.width() as i64, c.frame.height() as i64);
        let b = &mut c.crop;
        b.x = (b.x as i64 + dx as i64 * sx).clamp(0, w - b.width as i64) as u32;
        b.y = (b.y as i64 + dy as i64 * sy).clamp(0, h - b.height as i64) as u32;
    }

    fn size_box(&mut self, dw: i32, dh: i32, big: bool) {
        let Some(c) = &mut self.capture else { return };
        if c.naming.is_some() || c.busy {
            return;
        }
        let (sx, sy) = Self::box_step(&c.frame, big);
        let (w, h) = (c.frame.width() as i64, c.frame.height() as i64);
        let b = &mut c.crop;
        // At least 4 pixels (or what is left of a tiny frame), never past the frame's edge.
        let (max_w, max_h) = (w - b.x as i64, h - b.y as i64);
        let nw = (b.width as i64 + dw as i64 * sx).clamp(4.min(max_w), max_w);
        let nh = (b.height as i64 + dh as i64 * sy).clamp(4.min(max_h), max_h);
        b.width = nw.max(1) as u32;
        b.height = nh.max(1) as u32;
    }

    fn submit_capture(&mut self, fx: &mut Vec<Effect>) {
        if self.screen != Screen::Capture {
            return;
        }
        let Some(c) = &mut self.capture else { return };
        if c.busy {
            return;
        }
        match &c.naming {
            None => {
                c.naming = Some(String::new());
                self.info("type the part's class name, then Enter");
            }
            Some(name) => {
                let name = name.trim().to_string();
                if name.is_empty() {
                    self.warn("the class name must not be empty");
                    return;
                }
                c.busy = true;
                fx.push(Effect::Capture {
                    name: name.clone(),
                    frame: c.frame.clone(),
                    crop: c.crop,
                });
                self.info(format!("capturing the prototype of {name}…"));
            }
        }
    }
}
