//! Following a shared store: what other stations and the plant's worker change reaches
//! this engine as it commits (the store's [`ChangeFeed`], PostgreSQL `LISTEN`). A newly
//! active model is loaded and swapped in (`registry`: readers never wait, so the live view
//! drops no frame), a new prototype reloads the prototypes, a frame's new labels and a
//! run's progress become the same events the engine's own changes are, so the front ends
//! need nothing new. A lost connection, and every `POLL` besides, re-reads the active model:
//! a missed notification costs at most that long.
//!
//! It holds the engine weakly: the loop ends when the engine is dropped or its store closes.
//! It must not change the store (the change it follows is already there).

use std::sync::{Arc, Weak};
use std::time::Duration;

use super::{Engine, EngineEvent, Inner};
use crate::store::{Change, ChangeFeed, Origin};

/// How often the active model is re-read even without a notification.
const POLL: Duration = Duration::from_secs(2);

impl Engine {
    pub(super) fn follow(&self, mut feed: ChangeFeed) {
        let weak: Weak<Inner> = Arc::downgrade(&self.inner);
        self.inner.rt.spawn(async move {
            loop {
                let change = tokio::select! {
                    c = feed.next() => match c {
                        Some(c) => c,
                        None => return,
                    },
                    _ = tokio::time::sleep(POLL) => Change::Lost,
                };
                let Some(inner) = weak.upgrade() else {
                    return;
                };
                let engine = Engine { inner };
                engine.follow_one(change).await;
            }
        });
    }

    async fn follow_one(&self, change: Change) {
        match change {
            Change::Model { .. } | Change::Lost => {
                // The same path as a home's own watch: loads, swaps, says a broken model
                // once.
                if let Err(e) = self.follow_store().await {
                    tracing::warn!("cannot follow the plant's active model: {e}");
                }
            }
            Change::Prototype { class_id } => {
                if let Err(e) = self.load_prototypes().await {
                    tracing::warn!("cannot reload the prototypes: {e}");
                    return;
                }
                let proto = self
                    .prototypes()
                    .into_iter()
                    .find(|p| p.class_id == class_id);
                if let Some(p) = proto {
                    self.emit(EngineEvent::PrototypeCaptured {
                        class_id,
                        class_name: p.class_name,
                        image_id: p.image_id,
                        origin: Origin::Engine,
                    });
                }
            }
            Change::Frame {
                image_id,
                labels_version,
                origin,
            } => self.emit(EngineEvent::LabelChanged {
                image_id,
                labels_version,
                origin,
            }),
            Change::Run { id, status } => self.emit(EngineEvent::RunChanged { run_id: id, status }),
        }
    }
}
