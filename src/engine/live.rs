//! Live segmentation: a source thread polls a [`FrameSource`] into a single-slot mailbox
//! (a newer frame replaces one not yet taken, so slow inference never queues stale
//! frames), and an inference thread segments the newest frame and publishes the result on
//! a `watch` channel (subscribers always see the latest answer, never a backlog). The
//! shared camera ([`Engine::start_camera`]) is one such loop that the engine keeps.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use arc_swap::ArcSwap;
use serde::Serialize;
use tokio::sync::watch;

use super::source::{FrameSource, SourceFrame};
use super::{Engine, EngineError, Result, Segmentation};

/// A single-slot mailbox: `put` replaces what is there, `take` waits for something.
pub struct Mailbox<T> {
    slot: Mutex<Option<T>>,
    ready: Condvar,
}

impl<T> Default for Mailbox<T> {
    fn default() -> Self {
        Self {
            slot: Mutex::new(None),
            ready: Condvar::new(),
        }
    }
}

impl<T> Mailbox<T> {
    /// Puts `v`, returning true when it replaced an item nobody took (a dropped frame).
    pub fn put(&self, v: T) -> bool {
        let mut s = self.slot.lock().unwrap_or_else(|p| p.into_inner());
        let replaced = s.replace(v).is_some();
        self.ready.notify_one();
        replaced
    }

    /// Takes the item, waiting up to `timeout` for one.
    pub fn take(&self, timeout: Duration) -> Option<T> {
        let s = self.slot.lock().unwrap_or_else(|p| p.into_inner());
        let (mut s, _) = self
            .ready
            .wait_timeout_while(s, timeout, |s| s.is_none())
            .unwrap_or_else(|p| p.into_inner());
        s.take()
    }
}

/// The newest live answer.
#[derive(Debug, Clone)]
pub struct LiveResult {
    /// Counts results: 1, 2, ...
    pub seq: u64,
    pub frame_id: String,
    pub frame: Arc<crate::data::Frame>,
    /// The segmentation, or why there is none ("no model yet", no prototype, ...).
    pub result: std::result::Result<Segmentation, String>,
}

/// Counters of a live loop.
#[derive(Debug, Default, Serialize, Clone, Copy)]
pub struct LiveStats {
    pub frames_in: u64,
    /// Frames replaced in the mailbox before inference took them.
    pub frames_dropped: u64,
    pub frames_done: u64,
    pub source_errors: u64,
}

#[derive(Default)]
struct Counters {
    frames_in: AtomicU64,
    frames_dropped: AtomicU64,
    frames_done: AtomicU64,
    source_errors: AtomicU64,
}

/// A running live loop. Dropping it stops both threads.
pub struct LiveHandle {
    results: watch::Receiver<Option<Arc<LiveResult>>>,
    selection: Arc<ArcSwap<Vec<i64>>>,
    stop: Arc<AtomicBool>,
    /// Set by [`LiveHandle::advance`], taken by the camera thread.
    advance: Arc<AtomicBool>,
    counters: Arc<Counters>,
    threads: Vec<JoinHandle<()>>,
    describe: String,
}

impl LiveHandle {
    /// A receiver of the newest result (`changed().await`, or `borrow()` to peek).
    pub fn results(&self) -> watch::Receiver<Option<Arc<LiveResult>>> {
        self.results.clone()
    }

    /// The latest result now.
    pub fn latest(&self) -> Option<Arc<LiveResult>> {
        self.results.borrow().clone()
    }

    /// Which classes (their prototypes) to look for; empty = all with a prototype.
    pub fn select(&self, class_ids: Vec<i64>) {
        self.selection.store(Arc::new(class_ids));
    }

    /// The classes looked for now (empty = all with a prototype).
    pub fn selection(&self) -> Vec<i64> {
        self.selection.load_full().as_ref().clone()
    }

    pub fn stats(&self) -> LiveStats {
        let c = &self.counters;
        LiveStats {
            frames_in: c.frames_in.load(Ordering::Relaxed),
            frames_dropped: c.frames_dropped.load(Ordering::Relaxed),
            frames_done: c.frames_done.load(Ordering::Relaxed),
            source_errors: c.source_errors.load(Ordering::Relaxed),
        }
    }

    pub fn describe(&self) -> &str {
        &self.describe
    }

    /// Asks the source for its next scene (the live view's step key): the synthetic camera
    /// changes scene; a real camera is not asked anything.
    pub fn advance(&self) {
        self.advance.store(true, Ordering::SeqCst);
    }

    /// Stops both threads, waits for them, and returns the final counters.
    pub fn stop(mut self) -> LiveStats {
        self.halt();
        self.stats()
    }

    fn halt(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for LiveHandle {
    fn drop(&mut self) {
        self.halt();
    }
}

/// The shared camera's state: the one live loop every front end reads, when started.
#[derive(Default)]
pub(super) struct Camera {
    slot: Mutex<Option<Arc<LiveHandle>>>,
}

/// How long a thread waits before it looks at the stop flag again.
const TICK: Duration = Duration::from_millis(50);

impl Engine {
    /// Starts the shared camera: the one live loop whose frames and results the terminal
    /// app, the web page and the robot API all read. A camera already running is stopped
    /// first (its threads end when the last reader drops its handle).
    pub fn start_camera(
        &self,
        source: Box<dyn FrameSource>,
        class_ids: Vec<i64>,
    ) -> Result<Arc<LiveHandle>> {
        let live = Arc::new(self.start_live(source, class_ids)?);
        let old = self
            .inner
            .camera
            .slot
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .replace(live.clone());
        drop(old);
        Ok(live)
    }

    /// The shared camera, when one was started.
    pub fn camera(&self) -> Option<Arc<LiveHandle>> {
        self.inner
            .camera
            .slot
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// Stops the shared camera (at shutdown).
    pub fn stop_camera(&self) {
        let old = self
            .inner
            .camera
            .slot
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take();
        drop(old);
    }

    /// Starts live segmentation of `source` for the given classes (empty = all with a
    /// prototype), on two threads of its own.
    pub fn start_live(
        &self,
        mut source: Box<dyn FrameSource>,
        class_ids: Vec<i64>,
    ) -> Result<LiveHandle> {
        let describe = source.describe();
        let mailbox: Arc<Mailbox<SourceFrame>> = Arc::new(Mailbox::default());
        let stop = Arc::new(AtomicBool::new(false));
        let advance = Arc::new(AtomicBool::new(false));
        let counters = Arc::new(Counters::default());
        let selection = Arc::new(ArcSwap::from_pointee(class_ids));
        let (tx, rx) = watch::channel(None);
        let spawn_err =
            |e: std::io::Error| EngineError::Io(format!("cannot start a live thread: {e}"));

        let (mb, st, c, next) = (
            mailbox.clone(),
            stop.clone(),
            counters.clone(),
            advance.clone(),
        );
        let producer = std::thread::Builder::new()
            .name("needle-camera".into())
            .spawn(move || {
                while !st.load(Ordering::Relaxed) {
                    if next.swap(false, Ordering::SeqCst) {
                        source.advance();
                    }
                    match source.latest() {
                        Ok(Some(f)) => {
                            c.frames_in.fetch_add(1, Ordering::Relaxed);
                            if mb.put(f) {
                                c.frames_dropped.fetch_add(1, Ordering::Relaxed);
                            }
                        }
                        Ok(None) => {}
                        Err(e) => {
                            c.source_errors.fetch_add(1, Ordering::Relaxed);
                            tracing::warn!("frame source: {e}");
                        }
                    }
                    // Sleep in ticks so that stop is prompt.
                    let mut left = source.interval();
                    while !left.is_zero()
                        && !st.load(Ordering::Relaxed)
                        && !next.load(Ordering::Relaxed)
                    {
                        let d = left.min(TICK);
                        std::thread::sleep(d);
                        left -= d;
                    }
                }
            })
            .map_err(spawn_err)?;

        let (mb, st, c, sel, engine) = (
            mailbox,
            stop.clone(),
            counters.clone(),
            selection.clone(),
            self.clone(),
        );
        let consumer = std::thread::Builder::new()
            .name("needle-live".into())
            .spawn(move || {
                let mut seq = 0u64;
                while !st.load(Ordering::Relaxed) {
                    let Some(f) = mb.take(TICK) else { continue };
                    let classes = sel.load_full();
                    let result = engine
                        .segment(&f.frame, &classes)
                        .map_err(|e| e.to_string());
                    seq += 1;
                    c.frames_done.fetch_add(1, Ordering::Relaxed);
                    let _ = tx.send(Some(Arc::new(LiveResult {
                        seq,
                        frame_id: f.id,
                        frame: f.frame,
                        result,
                    })));
                }
            });
        let consumer = match consumer {
            Ok(t) => t,
            Err(e) => {
                stop.store(true, Ordering::SeqCst);
                let _ = producer.join();
                return Err(spawn_err(e));
            }
        };
        Ok(LiveHandle {
            results: rx,
            selection,
            stop,
            advance,
            counters,
            threads: vec![producer, consumer],
            describe,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mailbox_keeps_only_the_latest() {
        let m = Mailbox::default();
        assert!(!m.put(1));
        assert!(m.put(2));
        assert!(m.put(3));
        assert_eq!(m.take(Duration::from_millis(1)), Some(3));
        assert_eq!(m.take(Duration::from_millis(1)), None);
    }
}
