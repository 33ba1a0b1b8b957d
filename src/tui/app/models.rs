//! The models screen: the versions, which one is active, and promoting or rolling back
//! (each after a yes).

use super::{Action, App, Confirm, Effect, Msg};
use crate::engine::EngineEvent;
use crate::store::{ModelRow, ModelState};

pub(super) const KEYS: &[(&str, &str)] = &[
    ("↑↓", "select"),
    ("p", "promote"),
    ("b", "roll back"),
    ("r", "refresh"),
];

#[derive(Debug, Default)]
pub struct Models {
    pub rows: Vec<ModelRow>,
    pub selected: usize,
    pub active: Option<i64>,
    pub bundled: bool,
    pub loaded: bool,
}

impl App {
    pub(super) fn models_action(&mut self, action: Action, fx: &mut Vec<Effect>) {
        match action {
            Action::SelectModel(d) => {
                let n = self.models.rows.len();
                if n > 0 {
                    let s = self.models.selected as i64 + d as i64;
                    self.models.selected = s.clamp(0, n as i64 - 1) as usize;
                }
            }
            Action::Promote => self.ask_model(true),
            Action::Rollback => self.ask_model(false),
            Action::Reload => fx.push(Effect::LoadModels),
            _ => {}
        }
    }

    pub(super) fn models_message(&mut self, m: Msg) {
        let Msg::Models {
            rows,
            active,
            bundled,
        } = m
        else {
            return;
        };
        let keep = self.models.rows.get(self.models.selected).map(|m| m.id);
        self.models.rows = rows;
        self.models.active = active;
        self.models.bundled = bundled;
        self.models.loaded = true;
        self.models.selected = keep
            .and_then(|id| self.models.rows.iter().position(|m| m.id == id))
            .unwrap_or(0);
    }

    /// Which model is active, and why another is not.
    pub(super) fn models_event(&mut self, e: EngineEvent, fx: &mut Vec<Effect>) {
        match e {
            EngineEvent::Ready {
                model_id, bundled, ..
            } => {
                self.models.active = model_id;
                self.models.bundled = bundled;
            }
            EngineEvent::NoModel { message } => self.warn(message),
            EngineEvent::ModelLoadFailed { error, .. } => {
                self.warn(format!("a model did not load: {error}"))
            }
            EngineEvent::FellBack { reason, .. } => self.warn(reason),
            EngineEvent::Promoted {
                model_id, reason, ..
            } => {
                self.models.active = Some(model_id);
                self.models.bundled = false;
                self.info(format!("model {model_id} is active: {reason}"));
                fx.push(Effect::LoadModels);
            }
            EngineEvent::RolledBack { model_id, .. } => {
                self.models.active = Some(model_id);
                self.models.bundled = false;
                self.info(format!("rolled back: model {model_id} is active"));
                fx.push(Effect::LoadModels);
            }
            EngineEvent::Followed { model_id, .. } => {
                self.models.active = Some(model_id);
                self.models.bundled = false;
                self.info(format!(
                    "model {model_id} is active (made so by another process or station)"
                ));
                fx.push(Effect::LoadModels);
            }
            _ => {}
        }
    }

    fn ask_model(&mut self, promote: bool) {
        let Some(m) = self.models.rows.get(self.models.selected) else {
            self.info("no model selected");
            return;
        };
        if Some(m.id) == self.models.active {
            self.info(format!("model {} is already active", m.id));
            return;
        }
        if promote {
            match m.state {
                ModelState::Candidate | ModelState::Retired => {
                    self.confirm = Some(Confirm::Promote(m.id))
                }
                s => self.warn(format!(
                    "model {} is {s}: only a candidate or retired model can be promoted",
                    m.id
                )),
            }
        } else if m.state == ModelState::Retired {
            self.confirm = Some(Confirm::Rollback(m.id));
        } else {
            self.warn(format!(
                "model {} is {}: only a retired (previously active) model can be rolled back to",
                m.id, m.state
            ));
        }
    }
}
