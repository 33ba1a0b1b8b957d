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
/// How often the store is pinged and the home's disk looked at.
const MONITOR: Duration = Duration::from_secs(1);
/// Free bytes on the home's disk above which a full disk is over.
const ROOM: u64 = 16 << 20;

/// Bytes an unprivileged writer may still use on the file system holding `path`.
pub fn free_bytes(path: &std::path::Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(path.as_os_str().as_bytes()).ok()?;
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: a NUL-terminated path and a statvfs the call fills.
    if unsafe { libc::statvfs(c.as_ptr(), &mut st) } != 0 {
        return None;
    }
    Some(st.f_bavail as u64 * st.f_frsize as u64)
}

impl Engine {
    pub(super) fn follow(&self, mut feed: ChangeFeed) {
        let weak: Weak<Inner> = Arc::downgrade(&self.inner);
        self.inner.rt.spawn(async move {
            loop {
                let change = tokio::select! {
                    c = feed.next() => match c {
                        Some(c) => Some(c),
                        None => return,
                    },
                    _ = tokio::time::sleep(POLL) => None,
                };
                let Some(inner) = weak.upgrade() else {
                    return;
                };
                let engine = Engine { inner };
                match change {
                    Some(c) => engine.follow_one(c).await,
                    // The poll: the active model only (prototypes cost more to reload).
                    None => {
                        if let Err(e) = engine.follow_store().await {
                            tracing::debug!("cannot follow the plant's active model: {e}");
                        }
                    }
                }
            }
        });
    }

    /// Every second: a shared store is pinged (so that an outage shows, and its end, even
    /// when nothing else asks the store), and the home's disk is looked at (a full disk
    /// stops being reported once there is room again). Holds the engine weakly.
    pub(super) fn monitor_store(&self) {
        let weak: Weak<Inner> = Arc::downgrade(&self.inner);
        self.inner.rt.spawn(async move {
            let mut tick = tokio::time::interval(MONITOR);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            loop {
                tick.tick().await;
                let Some(inner) = weak.upgrade() else {
                    return;
                };
                let engine = Engine { inner };
                let store = engine.inner.store.clone();
                if store.is_shared() {
                    let was = store.health();
                    let now_ok = store.ping().await.is_ok();
                    if !was.ok() && was.state == "unreachable" && now_ok {
                        tracing::warn!("the workspace database answers again");
                    } else if was.ok() && !now_ok {
                        tracing::warn!("{}", store.health().line().unwrap_or_default());
                    }
                }
                let root = engine.inner.ws.root.clone();
                let room = tokio::task::spawn_blocking(move || free_bytes(&root))
                    .await
                    .ok()
                    .flatten();
                if room.is_some_and(|b| b >= ROOM) {
                    store.note_room();
                }
            }
        });
    }

    async fn follow_one(&self, change: Change) {
        match change {
            Change::Model { .. } => {
                // The same path as a home's own watch: loads, swaps, says a broken model
                // once.
                if let Err(e) = self.follow_store().await {
                    tracing::warn!("cannot follow the plant's active model: {e}");
                }
            }
            Change::Lost => {
                // The feed's connection came back (or was new): whatever changed meanwhile
                // is read again, the model and the prototypes.
                if let Err(e) = self.follow_store().await {
                    tracing::warn!("cannot follow the plant's active model: {e}");
                }
                if let Err(e) = self.load_prototypes().await {
                    tracing::warn!("cannot reload the prototypes: {e}");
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
