//! The live screen: the camera's newest result, its rate, and the frame with one
//! prototype's belief tinted on it; keeping a frame for labelling.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Instant;

use image::RgbImage;

use super::{Action, App, Effect, Msg};
use crate::engine::live::{CameraStatus, LiveStats};
use crate::engine::{EngineEvent, LiveResult, Segmentation};

pub(super) const KEYS: &[(&str, &str)] = &[
    ("k", "keep frame"),
    ("c", "capture prototype"),
    ("f", "freeze/go live"),
    ("n", "next frame"),
    ("[ ]", "threshold"),
    ("↑↓", "prototype"),
];

/// The live view: the newest result and its picture.
#[derive(Debug, Default)]
pub struct Live {
    pub result: Option<Arc<LiveResult>>,
    /// The frame with the selected prototype's belief tinted on it (frame pixels).
    pub picture: Option<Arc<RgbImage>>,
    pub stats: LiveStats,
    arrivals: VecDeque<Instant>,
    pub fps: f64,
    pub camera: Option<String>,
    /// The view holds its frame: newer results are counted, not shown (`f`).
    pub frozen: bool,
    /// Show the next result of another frame, then hold again (`n`).
    pub step: bool,
    /// Results that arrived while the view was held.
    pub held_back: u64,
    /// The camera's own health, polled by the loop.
    pub status: Option<CameraStatus>,
}

impl Live {
    pub fn segmentation(&self) -> Option<&Segmentation> {
        self.result.as_ref().and_then(|r| r.result.as_ref().ok())
    }

    pub fn error(&self) -> Option<&str> {
        self.result
            .as_ref()
            .and_then(|r| r.result.as_ref().err())
            .map(String::as_str)
    }

    /// Counts a result that arrived at `at` into the rate (over the last 3 seconds).
    fn arrived(&mut self, at: Instant) {
        let a = &mut self.arrivals;
        a.push_back(at);
        while a.len() > 2 && at.duration_since(a[0]).as_secs_f64() > 3.0 {
            a.pop_front();
        }
        self.fps = if a.len() >= 2 {
            let span = at.duration_since(a[0]).as_secs_f64();
            if span > 0.0 {
                (a.len() - 1) as f64 / span
            } else {
                0.0
            }
        } else {
            0.0
        };
    }
}

impl App {
    pub(super) fn live_action(&mut self, action: Action, fx: &mut Vec<Effect>) {
        match action {
            Action::KeepFrame => self.keep(fx),
            Action::CyclePrototype(d) => self.cycle_prototype(d),
            Action::StartCapture => self.start_capture(fx),
            Action::ToggleFreeze => {
                self.live.frozen = !self.live.frozen;
                self.live.step = false;
                self.live.held_back = 0;
                if self.live.frozen {
                    self.info("frozen: k keeps this frame, n shows the next, f goes live");
                } else {
                    self.info("live");
                }
            }
            Action::NudgeThreshold(d) => {
                let Some(id) = self
                    .shown_detection()
                    .map(|d| d.class_id)
                    .or(self.selected_class)
                else {
                    self.warn("no class is shown: capture a prototype first (c)");
                    return;
                };
                let t = ((self.threshold_of(id) + 0.05 * d as f32) * 20.0).round() / 20.0;
                fx.push(Effect::SetThreshold {
                    class_id: id,
                    threshold: t.clamp(0.0, 0.95),
                });
            }
            Action::StepFrame => {
                self.live.frozen = true;
                self.live.step = true;
                fx.push(Effect::AdvanceCamera);
            }
            _ => {}
        }
    }

    /// The live results, the camera, the prototypes it tints, and a kept frame's answer.
    pub(super) fn live_message(&mut self, m: Msg, fx: &mut Vec<Effect>) {
        match m {
            Msg::Live { result, stats, at } => {
                self.live.arrived(at);
                self.live.stats = stats;
                if self.live.frozen {
                    let another = self
                        .live
                        .result
                        .as_ref()
                        .is_none_or(|r| r.frame_id != result.frame_id);
                    if !(self.live.step && another) {
                        self.live.held_back += 1;
                        return;
                    }
                    self.live.step = false;
                    self.live.held_back = 0;
                }
                self.live.result = Some(result);
                self.refresh_picture();
            }
            Msg::Camera(c) => self.live.camera = c,
            Msg::CameraStatus(st) => self.live.status = Some(*st),
            Msg::Prototypes(p) => {
                self.prototypes = p;
                if self
                    .selected_class
                    .is_some_and(|id| !self.prototypes.iter().any(|p| p.class_id == id))
                {
                    self.selected_class = None;
                }
                self.refresh_picture();
            }
            Msg::Kept {
                image_id,
                instances,
            } => {
                self.info(format!(
                    "kept frame as image {image_id} with {instances} draft label(s)"
                ));
                fx.push(Effect::LoadQueue);
            }
            _ => {}
        }
    }

    /// A prototype captured or reloaded anywhere: the list and the classes, again.
    pub(super) fn live_event(&mut self, e: EngineEvent, fx: &mut Vec<Effect>) {
        match e {
            EngineEvent::PrototypeCaptured { .. } | EngineEvent::PrototypesReloaded { .. } => {
                fx.push(Effect::LoadPrototypes);
                fx.push(Effect::LoadClasses);
            }
            EngineEvent::ThresholdChanged {
                class_id,
                threshold,
                effective,
                ..
            } => {
                if let Some(c) = self.classes.iter_mut().find(|c| c.id == class_id) {
                    c.threshold = threshold.map(f64::from);
                }
                let name = self.class_name(class_id);
                self.info(format!(
                    "threshold of {name}: {effective:.2} (from the next frame on)"
                ));
                fx.push(Effect::LoadClasses);
            }
            _ => {}
        }
    }

    /// The detection the live view shows: the selected prototype's, else the first.
    pub fn shown_detection(&self) -> Option<&crate::engine::Detection> {
        let seg = self.live.segmentation()?;
        self.selected_class
            .and_then(|id| seg.detections.iter().find(|d| d.class_id == id))
            .or_else(|| seg.detections.first())
    }

    fn keep(&mut self, fx: &mut Vec<Effect>) {
        let Some(r) = self.live.result.clone() else {
            self.warn("no frame yet to keep");
            return;
        };
        match &r.result {
            Ok(seg) => {
                self.info(format!("keeping frame {}…", r.frame_id));
                fx.push(Effect::KeepFrame {
                    frame: r.frame.clone(),
                    segmentation: Box::new(seg.clone()),
                });
            }
            Err(e) => self.warn(format!("this frame has no segmentation to keep: {e}")),
        }
    }

    fn cycle_prototype(&mut self, d: i32) {
        let ids: Vec<i64> = self.prototypes.iter().map(|p| p.class_id).collect();
        if ids.is_empty() {
            self.warn("no prototype yet: capture one (c)");
            return;
        }
        let cur = self
            .selected_class
            .and_then(|id| ids.iter().position(|&i| i == id))
            .unwrap_or(0);
        let next = (cur as i64 + d as i64).rem_euclid(ids.len() as i64) as usize;
        self.selected_class = Some(ids[next]);
        self.refresh_picture();
        let name = self.class_name(ids[next]);
        self.info(format!("showing {name}"));
    }

    /// Recomputes the live picture from the result and the selected prototype.
    pub(super) fn refresh_picture(&mut self) {
        let Some(r) = &self.live.result else {
            self.live.picture = None;
            return;
        };
        // A class that was not found tints nothing: the method's map still shows its best
        // guess, which would contradict the list beside it.
        let pic = match self.shown_detection().filter(|d| !d.instances.is_empty()) {
            Some(d) => crate::data::draw::tint(
                &r.frame.rgb,
                &d.belief,
                d.belief_size,
                crate::data::draw::store_class_color(d.class_id),
            ),
            None => r.frame.rgb.clone(),
        };
        self.live.picture = Some(Arc::new(pic));
    }
}
