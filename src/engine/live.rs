//! Live segmentation: a source thread polls a [`FrameSource`] into a single-slot mailbox
//! (a newer frame replaces one not yet taken, so slow inference never queues stale
//! frames), and an inference thread segments the newest frame and publishes the result on
//! a `watch` channel (subscribers always see the latest answer, never a backlog). The
//! shared camera ([`Engine::start_camera`]) is one such loop that the engine keeps.
//!
//! A camera that goes away does not stop anything else: the source thread says so at once
//! ([`CameraStatus::lost`]: "camera lost: …, retrying"), reopens the source with a backoff
//! of 0.25 s doubling to 4 s, and resumes by itself. It keeps its own watchdog for the
//! sources that should never be silent ([`FrameSource::watched`]): no frame for
//! `EngineOptions::max_frame_age` (at least 1 s) counts as a loss, whatever the source's
//! own timeouts say (rtspsrc's take seconds). The robot's live request
//! ([`Engine::live_frame`]) gets the newest frame only while it is younger than that age.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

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

/// The camera's health as the front ends show it (`/api/status`'s `camera`, the status
/// lines).
#[derive(Debug, Clone, Serialize)]
pub struct CameraStatus {
    /// What the source is ("synthetic scenes, seed 2019, …", "rtsp://cam/stream").
    pub source: String,
    /// `live`, `waiting` (no frame yet, or a folder with nothing new) or `lost`.
    pub state: &'static str,
    /// Frames a second over the last few seconds.
    pub fps: f64,
    /// Seconds since the newest frame arrived; `None` before the first.
    pub last_frame_age_s: Option<f64>,
    /// "camera lost: REASON, retrying" while the camera is lost.
    pub lost: Option<String>,
    /// How often the source was reopened after a loss.
    pub reconnects: u64,
    #[serde(flatten)]
    pub stats: LiveStats,
}

impl CameraStatus {
    /// One line for a status bar: the loss, or the rate and the age.
    pub fn line(&self) -> String {
        if let Some(l) = &self.lost {
            return l.clone();
        }
        let age = match self.last_frame_age_s {
            Some(a) if a < 1.0 => format!("{:.0} ms old", a * 1e3),
            Some(a) => format!("{a:.1} s old"),
            None => "no frame yet".into(),
        };
        format!(
            "{:.1} fps · {} dropped · {age}",
            self.fps, self.stats.frames_dropped
        )
    }
}

/// The answer to the robot's live request ([`Engine::segment_live`]).
#[derive(Debug, Clone, Serialize)]
pub struct LiveSegmentation {
    pub frame_id: String,
    /// How old the frame was when the request took it up.
    pub frame_age_ms: f64,
    #[serde(flatten)]
    pub segmentation: super::Segmentation,
}

/// The first wait after a loss, and the longest.
const BACKOFF_START: Duration = Duration::from_millis(250);
const BACKOFF_MAX: Duration = Duration::from_secs(4);
/// How long a watched source may take to deliver its first frame after (re)opening
/// (an RTSP session's setup and the decoder's first key frame).
const OPEN_GRACE: Duration = Duration::from_secs(5);

/// What the source thread knows about the camera's health.
#[derive(Default)]
struct Health {
    lost: Option<String>,
    last_frame: Option<Instant>,
    /// When the source was (re)opened: silence counts from here until a frame arrives.
    opened: Option<Instant>,
    arrivals: std::collections::VecDeque<Instant>,
    reconnects: u64,
    newest: Option<(Instant, SourceFrame)>,
}

impl Health {
    fn frame(&mut self, f: &SourceFrame) {
        let now = Instant::now();
        if let Some(l) = self.lost.take() {
            tracing::info!("the camera is back ({l})");
        }
        self.last_frame = Some(now);
        self.arrivals.push_back(now);
        while self.arrivals.len() > 2
            && now.duration_since(self.arrivals[0]) > Duration::from_secs(3)
        {
            self.arrivals.pop_front();
        }
        self.newest = Some((now, f.clone()));
    }

    fn lose(&mut self, reason: String) {
        let line = format!("camera lost: {reason}, retrying");
        if self.lost.as_deref() != Some(line.as_str()) {
            tracing::warn!("{line}");
        }
        self.lost = Some(line);
    }

    /// How long the source has been silent since its last frame or (re)opening.
    fn silent_for(&self, now: Instant) -> Option<Duration> {
        let since = match (self.last_frame, self.opened) {
            (Some(f), Some(o)) => f.max(o),
            (a, b) => a.or(b)?,
        };
        Some(now.duration_since(since))
    }

    fn fps(&self, now: Instant) -> f64 {
        let recent: Vec<&Instant> = self
            .arrivals
            .iter()
            .filter(|t| now.duration_since(**t) <= Duration::from_secs(3))
            .collect();
        match (recent.first(), recent.last()) {
            (Some(a), Some(b)) if recent.len() >= 2 => {
                let span = b.duration_since(**a).as_secs_f64();
                if span > 0.0 {
                    (recent.len() - 1) as f64 / span
                } else {
                    0.0
                }
            }
            _ => 0.0,
        }
    }
}

fn lock(h: &Mutex<Health>) -> std::sync::MutexGuard<'_, Health> {
    h.lock().unwrap_or_else(|p| p.into_inner())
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
    health: Arc<Mutex<Health>>,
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

    /// The camera's health now.
    pub fn status(&self) -> CameraStatus {
        let h = lock(&self.health);
        let now = Instant::now();
        let age = h.last_frame.map(|t| now.duration_since(t).as_secs_f64());
        let state = if h.lost.is_some() {
            "lost"
        } else if age.is_some_and(|a| a < 1.0) {
            "live"
        } else {
            "waiting"
        };
        CameraStatus {
            source: self.describe.clone(),
            state,
            fps: (h.fps(now) * 10.0).round() / 10.0,
            last_frame_age_s: age.map(|a| (a * 1000.0).round() / 1000.0),
            lost: h.lost.clone(),
            reconnects: h.reconnects,
            stats: self.stats(),
        }
    }

    /// The newest frame and its age, when it is at most `max_age` old and the camera is
    /// not lost; otherwise why not, in one sentence.
    pub fn fresh_frame(
        &self,
        max_age: Duration,
    ) -> std::result::Result<(SourceFrame, Duration), String> {
        let h = lock(&self.health);
        if let Some(l) = &h.lost {
            return Err(l.clone());
        }
        match &h.newest {
            None => Err("the camera has not delivered a frame yet".into()),
            Some((at, f)) => {
                let age = at.elapsed();
                if age <= max_age {
                    Ok((f.clone(), age))
                } else {
                    Err(format!(
                        "the camera's newest frame is {:.1} s old, more than the {:.1} s allowed",
                        age.as_secs_f64(),
                        max_age.as_secs_f64()
                    ))
                }
            }
        }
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

    /// The shared camera's newest frame and its age, for the robot's live request, when it
    /// is at most `EngineOptions::max_frame_age` old;
    /// [`EngineError::CameraUnavailable`] with the reason otherwise.
    pub fn live_frame(&self) -> Result<(SourceFrame, Duration)> {
        let cam = self.camera().ok_or_else(|| {
            EngineError::CameraUnavailable(
                "no camera is running (start needle with --camera)".into(),
            )
        })?;
        cam.fresh_frame(self.inner.opts.max_frame_age)
            .map_err(EngineError::CameraUnavailable)
    }

    /// The robot's live request: the shared camera's newest frame ([`Engine::live_frame`]:
    /// refused while it is too old), segmented with its calibration. The frame's id and
    /// its age when it was taken up come with the answer.
    /// `threshold`: the request's own for every class, else each class's.
    pub async fn segment_live(
        &self,
        class_ids: Vec<i64>,
        threshold: Option<f32>,
    ) -> Result<LiveSegmentation> {
        self.can_segment(&class_ids)?;
        let (f, age) = self.live_frame()?;
        let frame_id = f.id.clone();
        let segmentation = self
            .blocking(move |e| {
                e.segment_calibrated(&f.frame, &class_ids, f.calibration.as_deref(), threshold)
            })
            .await?;
        Ok(LiveSegmentation {
            frame_id,
            frame_age_ms: (age.as_secs_f64() * 1e4).round() / 10.0,
            segmentation,
        })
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
        let watchdog = source
            .watched()
            .then(|| self.inner.opts.max_frame_age.max(Duration::from_secs(1)));
        let health = Arc::new(Mutex::new(Health {
            opened: Some(Instant::now()),
            ..Health::default()
        }));
        let mailbox: Arc<Mailbox<SourceFrame>> = Arc::new(Mailbox::default());
        let stop = Arc::new(AtomicBool::new(false));
        let advance = Arc::new(AtomicBool::new(false));
        let counters = Arc::new(Counters::default());
        let selection = Arc::new(ArcSwap::from_pointee(class_ids));
        let (tx, rx) = watch::channel(None);
        let spawn_err =
            |e: std::io::Error| EngineError::Io(format!("cannot start a live thread: {e}"));

        let (mb, st, c, hl, next) = (
            mailbox.clone(),
            stop.clone(),
            counters.clone(),
            health.clone(),
            advance.clone(),
        );
        let producer = std::thread::Builder::new()
            .name("needle-camera".into())
            .spawn(move || {
                let mut backoff = BACKOFF_START;
                // Sleeps in ticks so that stop is prompt; true when stopped.
                let wait = |d: Duration| {
                    let mut left = d;
                    // (A step the operator asked for ends the wait too.)
                    while !left.is_zero()
                        && !st.load(Ordering::Relaxed)
                        && !next.load(Ordering::Relaxed)
                    {
                        let t = left.min(TICK);
                        std::thread::sleep(t);
                        left -= t;
                    }
                    st.load(Ordering::Relaxed)
                };
                let mut seen_frame = false;
                while !st.load(Ordering::Relaxed) {
                    if next.swap(false, Ordering::SeqCst) {
                        source.advance();
                    }
                    let lost = match source.latest() {
                        Ok(Some(f)) => {
                            lock(&hl).frame(&f);
                            seen_frame = true;
                            backoff = BACKOFF_START;
                            c.frames_in.fetch_add(1, Ordering::Relaxed);
                            if mb.put(f) {
                                c.frames_dropped.fetch_add(1, Ordering::Relaxed);
                            }
                            None
                        }
                        Ok(None) => watchdog.and_then(|limit| {
                            // Until the first frame after (re)opening, the source may take
                            // its time to connect.
                            let limit = if seen_frame {
                                limit
                            } else {
                                limit.max(OPEN_GRACE)
                            };
                            let silent = lock(&hl).silent_for(Instant::now())?;
                            (silent > limit)
                                .then(|| format!("no frame for {:.1} s", silent.as_secs_f64()))
                        }),
                        Err(e) => {
                            c.source_errors.fetch_add(1, Ordering::Relaxed);
                            Some(e.to_string())
                        }
                    };
                    if let Some(reason) = lost {
                        lock(&hl).lose(reason);
                        source.reset();
                        if wait(backoff) {
                            break;
                        }
                        backoff = (backoff * 2).min(BACKOFF_MAX);
                        let mut h = lock(&hl);
                        h.reconnects += 1;
                        h.opened = Some(Instant::now());
                        seen_frame = false;
                        continue;
                    }
                    if wait(source.interval()) {
                        break;
                    }
                }
                source.reset();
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
                        .segment_calibrated(&f.frame, &classes, f.calibration.as_deref(), None)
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
            health,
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

    /// A camera on a cable the test pulls: while `plugged` is false it delivers nothing
    /// (`silent`) or fails as a USB camera does when unplugged.
    struct Cable {
        plugged: Arc<AtomicBool>,
        fail_when_out: bool,
        n: u64,
        frame: Arc<crate::data::Frame>,
    }

    impl FrameSource for Cable {
        fn latest(&mut self) -> Result<Option<SourceFrame>> {
            if !self.plugged.load(Ordering::SeqCst) {
                return if self.fail_when_out {
                    Err(EngineError::Io("the device went away".into()))
                } else {
                    Ok(None)
                };
            }
            self.n += 1;
            Ok(Some(SourceFrame {
                id: self.n.to_string(),
                frame: self.frame.clone(),
                calibration: None,
            }))
        }
        fn interval(&self) -> Duration {
            Duration::from_millis(20)
        }
        fn describe(&self) -> String {
            "a cable".into()
        }
        fn watched(&self) -> bool {
            true
        }
    }

    fn wait_for(what: &str, limit: Duration, done: impl Fn() -> bool) -> Duration {
        let t0 = Instant::now();
        while !done() {
            assert!(t0.elapsed() < limit, "{what} after {limit:?}");
            std::thread::sleep(Duration::from_millis(10));
        }
        t0.elapsed()
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_lost_camera_is_said_at_once_refused_to_the_robot_and_comes_back() {
        let tmp = tempfile::tempdir().unwrap();
        // Frames older than 0.3 s are refused to the robot; the watchdog still allows 1 s.
        let opts = crate::engine::EngineOptions {
            max_frame_age: Duration::from_millis(300),
            ..super::super::tests::opts()
        };
        let e = Engine::open(tmp.path(), opts).await.unwrap();
        let frame = Arc::new(crate::data::Frame {
            rgb: image::RgbImage::new(32, 24),
            depth: None,
        });
        for fail_when_out in [true, false] {
            let plugged = Arc::new(AtomicBool::new(true));
            let cable = Cable {
                plugged: plugged.clone(),
                fail_when_out,
                n: 0,
                frame: frame.clone(),
            };
            e.start_camera(Box::new(cable), vec![]).unwrap();
            let cam = e.camera().unwrap();
            wait_for("live", Duration::from_secs(2), || {
                cam.status().state == "live"
            });
            let (f, age) = e.live_frame().unwrap();
            assert!(age <= Duration::from_secs(1) && !f.id.is_empty());
            // Unplugged: a failing source is lost at once; a silent one when the watchdog
            // sees no frame for the frame age (1 s), whatever the source says.
            plugged.store(false, Ordering::SeqCst);
            if !fail_when_out {
                // Silent, not yet lost: the newest frame is too old for the robot.
                std::thread::sleep(Duration::from_millis(500));
                assert!(cam.status().lost.is_none());
                match e.live_frame() {
                    Err(EngineError::CameraUnavailable(m)) => {
                        assert!(m.contains("more than the 0.3 s allowed"), "{m}")
                    }
                    other => panic!("{:?}", other.map(|(f, _)| f.id)),
                }
            }
            let took = wait_for("lost", Duration::from_secs(2), || {
                cam.status().lost.is_some()
            });
            let st = cam.status();
            let lost = st.lost.clone().unwrap();
            assert!(
                lost.starts_with("camera lost: ") && lost.ends_with(", retrying"),
                "{lost}"
            );
            assert_eq!(st.state, "lost");
            if fail_when_out {
                assert!(lost.contains("the device went away"), "{lost}");
                assert!(took < Duration::from_millis(500), "{took:?}");
            } else {
                assert!(lost.contains("no frame for"), "{lost}");
            }
            match e.live_frame() {
                Err(EngineError::CameraUnavailable(m)) => assert_eq!(m, lost),
                other => panic!("{:?}", other.map(|(f, _)| f.id)),
            }
            // Plugged in again: frames resume by themselves.
            plugged.store(true, Ordering::SeqCst);
            wait_for("back", Duration::from_secs(6), || {
                let st = cam.status();
                st.state == "live" && st.lost.is_none()
            });
            assert!(cam.status().reconnects >= 1);
            assert!(e.live_frame().is_ok());
            drop(cam);
            e.stop_camera();
        }
        assert!(matches!(
            e.live_frame(),
            Err(EngineError::CameraUnavailable(m)) if m.contains("no camera is running")
        ));
    }
}
