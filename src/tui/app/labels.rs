//! The labels screen: the queue of kept frames (drafts first), and the editor of one
//! frame's circles, with undo, saving against the version read, and word of edits made
//! elsewhere meanwhile.

use std::sync::Arc;

use super::{Action, App, Effect, Level, Msg, Screen};
use crate::data::Frame;
use crate::engine::EngineEvent;
use crate::store::{FrameLabels, LabelState, NewCircle};
use crate::tui::{layout, picture};

pub(super) const KEYS: &[(&str, &str)] = &[
    ("Enter", "confirm"),
    ("←↑→↓", "move"),
    ("Tab", "circle"),
    ("n/p", "frame"),
    ("a/d", "add/del"),
    ("c", "class"),
    ("u", "undo"),
    ("+-", "radius"),
    ("Shift", "bigger steps"),
    ("r", "reload"),
];

/// One frame of the label queue.
#[derive(Debug, Clone)]
pub struct QueueItem {
    pub image_id: i64,
    pub state: LabelState,
    pub confidence: Option<f64>,
}

/// The frame being fixed: the editor's working copy of its circles.
#[derive(Debug, Clone)]
pub struct Editing {
    pub image_id: i64,
    pub frame: Arc<Frame>,
    /// The labels_version the edits are based on (what a save names).
    pub base_version: i64,
    pub state: LabelState,
    pub circles: Vec<NewCircle>,
    pub selected: Option<usize>,
    pub undo: Vec<(Vec<NewCircle>, Option<usize>)>,
    pub dirty: bool,
    pub saving: bool,
    /// A save ran into a newer version: the frame as it is now.
    pub conflict: Option<FrameLabels>,
    /// Someone else saved this frame meanwhile (its new labels_version).
    pub changed_elsewhere: Option<i64>,
    pub confidence: Option<f64>,
    pub draft_model_id: Option<i64>,
}

#[derive(Debug, Default)]
pub struct Labels {
    pub queue: Vec<QueueItem>,
    pub pos: usize,
    pub loaded: bool,
    pub current: Option<Editing>,
    /// The image id wanted next (loading).
    pub loading: Option<i64>,
    /// A second "next frame" discards unsaved edits.
    discard_armed: bool,
}

impl Labels {
    /// Whether leaving would lose something.
    pub fn has_unsaved(&self) -> bool {
        self.current.as_ref().is_some_and(|e| e.dirty)
    }
}

impl Editing {
    /// Saves the working copy for undo, before a change.
    fn checkpoint(&mut self) {
        self.undo.push((self.circles.clone(), self.selected));
        if self.undo.len() > 200 {
            self.undo.remove(0);
        }
        self.dirty = true;
    }
}

impl App {
    pub(super) fn labels_action(&mut self, action: Action, fx: &mut Vec<Effect>) {
        match action {
            Action::NextFrame => self.step_frame(1, fx),
            Action::PrevFrame => self.step_frame(-1, fx),
            Action::CycleCircle(d) => {
                if let Some(e) = &mut self.labels.current {
                    let n = e.circles.len();
                    if n > 0 {
                        let cur = e.selected.map_or(if d > 0 { n - 1 } else { 0 }, |s| s);
                        e.selected = Some((cur as i64 + d as i64).rem_euclid(n as i64) as usize);
                    }
                }
            }
            Action::MoveCircle { dx, dy, big } => self.move_circle(dx, dy, big),
            Action::SizeCircle(d) => self.size_circle(d),
            Action::AddCircle => self.add_circle(),
            Action::DeleteCircle => self.delete_circle(),
            Action::CycleClass => self.cycle_class(),
            Action::ConfirmLabels => self.save_labels(fx),
            Action::Undo => {
                if let Some(e) = &mut self.labels.current {
                    if let Some((circles, sel)) = e.undo.pop() {
                        e.circles = circles;
                        e.selected = sel;
                        e.dirty = true;
                        self.status = Some((Level::Info, "undone".into()));
                    } else {
                        self.status = Some((Level::Info, "nothing to undo".into()));
                    }
                }
            }
            Action::Reload => {
                if let Some(e) = &self.labels.current {
                    self.labels.loading = Some(e.image_id);
                    fx.push(Effect::LoadFrame(e.image_id));
                }
                fx.push(Effect::LoadQueue);
            }
            Action::Click(col, row) => self.click(col, row),
            _ => {}
        }
    }

    /// The queue, a frame loaded, and a save's answer.
    pub(super) fn labels_message(&mut self, m: Msg, fx: &mut Vec<Effect>) {
        match m {
            Msg::Queue(rows) => {
                let cur = self.current_item().map(|i| i.image_id);
                // Drafts first (least confident first, as the store ordered them), then the rest.
                self.labels.queue = rows
                    .into_iter()
                    .map(|r| QueueItem {
                        image_id: r.id,
                        state: r.label_state,
                        confidence: r.confidence,
                    })
                    .collect();
                self.labels.loaded = true;
                self.labels.pos = cur
                    .and_then(|id| self.labels.queue.iter().position(|i| i.image_id == id))
                    .unwrap_or(0)
                    .min(self.labels.queue.len().saturating_sub(1));
                if self.labels.current.is_none() && self.labels.loading.is_none() {
                    self.load_current(fx);
                }
            }
            Msg::FrameLoaded { row, frame, labels } => {
                if self.labels.loading.is_some_and(|id| id != row.id) {
                    return; // an older request
                }
                self.labels.loading = None;
                // Reloading the same frame keeps the operator's circles one undo away.
                let mut undo = Vec::new();
                if let Some(old) = self.labels.current.take() {
                    if old.image_id == row.id {
                        undo = old.undo;
                        if old.dirty {
                            undo.push((old.circles, old.selected));
                        }
                    }
                }
                let circles: Vec<NewCircle> = labels
                    .labels
                    .iter()
                    .map(|l| NewCircle {
                        class_id: l.class_id,
                        x: l.x,
                        y: l.y,
                        radius: l.radius,
                    })
                    .collect();
                self.labels.current = Some(Editing {
                    image_id: row.id,
                    frame,
                    base_version: labels.labels_version,
                    state: labels.label_state,
                    selected: if circles.is_empty() { None } else { Some(0) },
                    circles,
                    undo,
                    dirty: false,
                    saving: false,
                    conflict: None,
                    changed_elsewhere: None,
                    confidence: row.confidence,
                    draft_model_id: row.draft_model_id,
                });
                self.labels.discard_armed = false;
                if let Some(pos) = self.labels.queue.iter().position(|i| i.image_id == row.id) {
                    self.labels.pos = pos;
                }
            }
            Msg::Saved(f) => {
                if let Some(e) = self.labels.current.as_mut() {
                    if e.image_id == f.image_id {
                        e.saving = false;
                        e.dirty = false;
                        e.base_version = f.labels_version;
                        e.state = f.label_state;
                        e.conflict = None;
                        e.changed_elsewhere = None;
                    }
                }
                if let Some(item) = self
                    .labels
                    .queue
                    .iter_mut()
                    .find(|i| i.image_id == f.image_id)
                {
                    item.state = f.label_state;
                }
                self.info(format!(
                    "frame {} confirmed (version {})",
                    f.image_id, f.labels_version
                ));
                // On to the next frame of the queue.
                if self.labels.pos + 1 < self.labels.queue.len() {
                    self.labels.pos += 1;
                    self.load_current(fx);
                }
            }
            Msg::Conflict(f) => {
                if let Some(e) = self.labels.current.as_mut() {
                    if e.image_id == f.image_id {
                        e.saving = false;
                        e.changed_elsewhere = Some(f.labels_version);
                        let v = f.labels_version;
                        e.conflict = Some(f);
                        let base = e.base_version;
                        self.error(format!(
                            "not saved: this frame was changed elsewhere (version {base} → {v}); r loads the current labels, then u brings yours back"
                        ));
                    }
                }
            }
            _ => {}
        }
    }

    /// Frames kept and labels changed anywhere.
    #[allow(clippy::collapsible_match)]
    pub(super) fn labels_event(&mut self, e: EngineEvent, fx: &mut Vec<Effect>) {
        match e {
            EngineEvent::FrameKept { .. } => {
                if self.screen == Screen::Labels || self.labels.loaded {
                    fx.push(Effect::LoadQueue);
                }
            }
            EngineEvent::LabelChanged {
                image_id,
                labels_version,
                origin,
            } => {
                let Some(ed) = self.labels.current.as_mut() else {
                    return;
                };
                if ed.image_id != image_id || ed.saving || labels_version <= ed.base_version {
                    return;
                }
                if ed.dirty {
                    ed.changed_elsewhere = Some(labels_version);
                    self.warn(format!(
                        "frame {image_id} was changed by {origin} (version {labels_version}): saving your edits will be refused; r loads theirs"
                    ));
                } else {
                    self.labels.loading = Some(image_id);
                    fx.push(Effect::LoadFrame(image_id));
                    self.info(format!(
                        "frame {image_id} was changed by {origin}: reloaded"
                    ));
                }
            }
            _ => {}
        }
    }

    fn current_item(&self) -> Option<&QueueItem> {
        self.labels.queue.get(self.labels.pos)
    }

    fn step_frame(&mut self, d: i64, fx: &mut Vec<Effect>) {
        if self.labels.queue.is_empty() {
            self.info("no kept frames yet: keep some on the live screen (k)");
            fx.push(Effect::LoadQueue);
            return;
        }
        if self.labels.has_unsaved() && !self.labels.discard_armed {
            self.labels.discard_armed = true;
            self.warn("unsaved edits: Enter confirms them; press again to discard them");
            return;
        }
        self.labels.discard_armed = false;
        let n = self.labels.queue.len() as i64;
        let next = self.labels.pos as i64 + d;
        if !(0..n).contains(&next) {
            self.info(if d > 0 {
                "that was the last frame of the queue"
            } else {
                "this is the first frame of the queue"
            });
            if d > 0 {
                fx.push(Effect::LoadQueue);
            }
            return;
        }
        self.labels.pos = next as usize;
        self.load_current(fx);
    }

    fn load_current(&mut self, fx: &mut Vec<Effect>) {
        if let Some(id) = self.current_item().map(|i| i.image_id) {
            self.labels.loading = Some(id);
            fx.push(Effect::LoadFrame(id));
        }
    }

    fn editing(&mut self) -> Option<&mut Editing> {
        let e = self.labels.current.as_mut()?;
        if e.saving {
            return None;
        }
        Some(e)
    }
    fn move_circle(&mut self, dx: i32, dy: i32, big: bool) {
        let Some(e) = self.editing() else { return };
        let Some(i) = e.selected else { return };
        let (w, h) = (e.frame.width() as f64, e.frame.height() as f64);
        let step = (w / 100.0).max(1.0).round() * if big { 5.0 } else { 1.0 };
        e.checkpoint();
        let c = &mut e.circles[i];
        c.x = (c.x + dx as f64 * step).clamp(0.0, w);
        c.y = (c.y + dy as f64 * step).clamp(0.0, h);
    }

    fn size_circle(&mut self, d: i32) {
        let Some(e) = self.editing() else { return };
        let Some(i) = e.selected else { return };
        let max = e.frame.width().max(e.frame.height()) as f64;
        let step = (e.frame.width() as f64 / 128.0).max(1.0);
        e.checkpoint();
        let c = &mut e.circles[i];
        c.radius = (c.radius + d as f64 * step).clamp(1.0, max);
    }

    fn default_class(&self) -> Option<i64> {
        let e = self.labels.current.as_ref()?;
        e.selected
            .and_then(|i| e.circles.get(i))
            .map(|c| c.class_id)
            .or(self.selected_class)
            .or_else(|| self.prototypes.first().map(|p| p.class_id))
            .or_else(|| self.classes.first().map(|c| c.id))
    }

    fn add_circle(&mut self) {
        let Some(class_id) = self.default_class() else {
            self.warn("no class yet: capture a prototype first");
            return;
        };
        let Some(e) = self.editing() else { return };
        let (w, h) = (e.frame.width() as f64, e.frame.height() as f64);
        let (x, y) = match e.selected.and_then(|i| e.circles.get(i)) {
            Some(c) => ((c.x + c.radius * 2.0).min(w), c.y),
            None => (w / 2.0, h / 2.0),
        };
        e.checkpoint();
        e.circles.push(NewCircle {
            class_id,
            x,
            y,
            radius: crate::domain::Circle::default_radius(e.frame.width()).max(1.0) as f64,
        });
        e.selected = Some(e.circles.len() - 1);
    }

    fn delete_circle(&mut self) {
        let Some(e) = self.editing() else { return };
        let Some(i) = e.selected else { return };
        e.checkpoint();
        e.circles.remove(i);
        e.selected = if e.circles.is_empty() {
            None
        } else {
            Some(i.min(e.circles.len() - 1))
        };
    }

    fn cycle_class(&mut self) {
        let ids: Vec<i64> = self.classes.iter().map(|c| c.id).collect();
        if ids.is_empty() {
            self.warn("no classes yet");
            return;
        }
        let Some(e) = self.editing() else { return };
        let Some(i) = e.selected else { return };
        let cur = ids.iter().position(|&id| id == e.circles[i].class_id);
        let next = ids[cur.map_or(0, |p| (p + 1) % ids.len())];
        e.checkpoint();
        e.circles[i].class_id = next;
        let name = self.class_name(next);
        self.info(format!("class: {name}"));
    }

    fn save_labels(&mut self, fx: &mut Vec<Effect>) {
        let Some(e) = self.labels.current.as_mut() else {
            self.info("no frame to confirm");
            return;
        };
        if e.saving {
            return;
        }
        if e.conflict.is_some() {
            self.warn("this frame was changed elsewhere: r loads the current labels (u then brings yours back)");
            return;
        }
        e.saving = true;
        fx.push(Effect::SaveLabels {
            image_id: e.image_id,
            expected_version: e.base_version,
            circles: e.circles.clone(),
            state: LabelState::Confirmed,
        });
        let id = e.image_id;
        self.info(format!("saving frame {id}…"));
    }

    /// Maps a click to the nearest circle of the frame on the labels screen.
    fn click(&mut self, col: u16, row: u16) {
        if self.screen != Screen::Labels {
            return;
        }
        let area =
            layout::labels_image_area(ratatui::layout::Rect::new(0, 0, self.size.0, self.size.1));
        let Some(e) = self.editing() else { return };
        let (fw, fh) = (e.frame.width(), e.frame.height());
        let (pw, ph) = picture::fit(area.width, area.height, fw, fh);
        let at = picture::placement(area, pw, ph);
        if pw == 0 || !at.contains(ratatui::layout::Position::new(col, row)) {
            return;
        }
        // The cell's centre, in frame pixels (a cell is one pixel wide and two tall).
        let px = (col - at.x) as f64 + 0.5;
        let py = ((row - at.y) as f64 * 2.0) + 1.0;
        let (fx_, fy_) = (px * fw as f64 / pw as f64, py * fh as f64 / ph as f64);
        let best = e
            .circles
            .iter()
            .enumerate()
            .map(|(i, c)| (i, (c.x - fx_).hypot(c.y - fy_) - c.radius))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((i, _)) = best {
            e.selected = Some(i);
        }
    }
}
