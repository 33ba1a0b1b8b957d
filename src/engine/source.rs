//! Frame sources behind one trait: a folder that a camera program writes into, a looping
//! image sequence, the synthetic scene stream (the demo default) and, with the `camera-gst`
//! feature, any GStreamer pipeline (`super::gst`: RTSP and V4L2 cameras). A source answers
//! "the newest frame you have not given me yet"; the live loop ([`super::live`]) polls it
//! on its own thread, keeps only the latest frame, and owns retrying and the watchdog: a
//! source only reports what went wrong and reopens itself when asked.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, SystemTime};

use super::{EngineError, Result};
use crate::data::image_io::{self, DecodeLimits};
use crate::data::synth::{self, SynthConfig};
use crate::data::Frame;
use crate::domain::camera::Calibration;

/// One frame from a source, with a name that says where it came from.
#[derive(Debug, Clone)]
pub struct SourceFrame {
    pub id: String,
    pub frame: Arc<Frame>,
    /// The camera that took this frame, when the source knows it better than the cell's
    /// calibration file (the synthetic camera: every scene has its own).
    pub calibration: Option<Arc<Calibration>>,
}

/// A camera, or something that stands in for one.
pub trait FrameSource: Send {
    /// The newest frame not returned before; `None` when there is nothing new. Decoding
    /// happens here, on the caller's (source) thread. An error means the camera is lost;
    /// the caller calls [`FrameSource::reset`] and tries again later.
    fn latest(&mut self) -> Result<Option<SourceFrame>>;
    /// How long the caller waits between calls (the frame rate or the poll interval).
    fn interval(&self) -> Duration;
    /// A few words for the status line ("folder /srv/cam", "synthetic scenes, seed 7").
    fn describe(&self) -> String;
    /// The operator asked for the next scene (a step key). Only a source that can be asked
    /// acts on it (the synthetic camera); a real camera shows what it sees.
    fn advance(&mut self) {}
    /// Whether the source should deliver frames all the time, so that silence means it is
    /// lost (a network or USB camera), rather than wait for frames that come when they
    /// come (a folder a camera program writes into).
    fn watched(&self) -> bool {
        false
    }
    /// Closes whatever the source holds open, so that the next `latest` opens it again.
    fn reset(&mut self) {}
}

fn is_image_name(p: &Path) -> bool {
    let name = p
        .file_name()
        .map(|n| n.to_string_lossy())
        .unwrap_or_default();
    if name.starts_with('.') {
        return false;
    }
    matches!(
        p.extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase())
            .as_deref(),
        Some("png" | "jpg" | "jpeg")
    )
}

fn decode_file(path: &Path, limits: &DecodeLimits) -> Result<Frame> {
    Ok(Frame {
        rgb: image_io::read_rgb(path, limits)?,
        depth: None,
    })
}

/// A folder a camera program writes into. A file is read once, when it is complete: its
/// size and modification time were the same on two polls in a row and it decodes fully
/// (a file that fails to decode is retried when it changes). Hidden files (`.name`) and
/// other extensions (`.part`, `.tmp`) are ignored, so a writer that renames a finished
/// file into place is picked up exactly once. When several files complete at once only
/// the newest is returned: the others are stale.
pub struct FolderSource {
    dir: PathBuf,
    poll: Duration,
    limits: DecodeLimits,
    /// Size and mtime at the last poll, for files not yet read.
    pending: HashMap<PathBuf, (u64, Option<SystemTime>)>,
    /// Files read (or skipped as stale).
    done: HashSet<PathBuf>,
    /// Files that were stable but did not decode, at that (size, mtime).
    bad: HashMap<PathBuf, (u64, Option<SystemTime>)>,
}

impl FolderSource {
    /// Watches `dir` for new files; files already there are ignored.
    pub fn new(dir: &Path, poll: Duration) -> Result<Self> {
        let mut s = Self::including_existing(dir, poll)?;
        for p in s.list()? {
            s.done.insert(p.0);
        }
        Ok(s)
    }

    /// Like [`FolderSource::new`], but files already in the folder count as new.
    pub fn including_existing(dir: &Path, poll: Duration) -> Result<Self> {
        if !dir.is_dir() {
            return Err(EngineError::Io(format!(
                "the camera folder {} does not exist",
                dir.display()
            )));
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            poll,
            limits: DecodeLimits::default(),
            pending: HashMap::new(),
            done: HashSet::new(),
            bad: HashMap::new(),
        })
    }

    #[allow(clippy::type_complexity)]
    fn list(&self) -> Result<Vec<(PathBuf, u64, Option<SystemTime>)>> {
        let rd = std::fs::read_dir(&self.dir).map_err(|e| {
            EngineError::Io(format!(
                "cannot read the camera folder {}: {e}",
                self.dir.display()
            ))
        })?;
        let mut out = Vec::new();
        for entry in rd.flatten() {
            let path = entry.path();
            if !is_image_name(&path) {
                continue;
            }
            let Ok(meta) = entry.metadata() else { continue };
            if !meta.is_file() {
                continue;
            }
            out.push((path, meta.len(), meta.modified().ok()));
        }
        Ok(out)
    }
}

impl FrameSource for FolderSource {
    fn latest(&mut self) -> Result<Option<SourceFrame>> {
        let files = self.list()?;
        let present: HashSet<&PathBuf> = files.iter().map(|f| &f.0).collect();
        self.done.retain(|p| present.contains(p));
        self.bad.retain(|p, _| present.contains(p));
        self.pending.retain(|p, _| present.contains(p));
        let mut stable = Vec::new();
        for (path, size, mtime) in &files {
            if self.done.contains(path) {
                continue;
            }
            let now = (*size, *mtime);
            let prev = self.pending.insert(path.clone(), now);
            if prev == Some(now) && *size > 0 && self.bad.get(path) != Some(&now) {
                stable.push((mtime.unwrap_or(SystemTime::UNIX_EPOCH), path.clone(), now));
            }
        }
        // Newest first; the rest are stale once a newer one reads.
        stable.sort_by(|a, b| b.0.cmp(&a.0).then(b.1.cmp(&a.1)));
        for (i, (_, path, state)) in stable.iter().enumerate() {
            match decode_file(path, &self.limits) {
                Ok(frame) => {
                    for (_, older, _) in &stable[i..] {
                        self.done.insert(older.clone());
                        self.pending.remove(older);
                    }
                    let id = path
                        .file_name()
                        .map(|n| n.to_string_lossy().into_owned())
                        .unwrap_or_default();
                    return Ok(Some(SourceFrame {
                        id,
                        frame: Arc::new(frame),
                        calibration: None,
                    }));
                }
                Err(e) => {
                    tracing::debug!("{} is not readable yet: {e}", path.display());
                    self.bad.insert(path.clone(), *state);
                }
            }
        }
        Ok(None)
    }

    fn interval(&self) -> Duration {
        self.poll
    }

    fn describe(&self) -> String {
        format!("camera folder {}", self.dir.display())
    }
}

/// A fixed list of image files played in a loop.
pub struct SequenceSource {
    files: Vec<PathBuf>,
    next: usize,
    interval: Duration,
    limits: DecodeLimits,
}

impl SequenceSource {
    pub fn new(files: Vec<PathBuf>, fps: f64) -> Result<Self> {
        if files.is_empty() {
            return Err(EngineError::Invalid(
                "an image sequence needs at least one file".into(),
            ));
        }
        Ok(Self {
            files,
            next: 0,
            interval: fps_interval(fps),
            limits: DecodeLimits::default(),
        })
    }

    /// The PNG and JPEG files of a folder, by name.
    pub fn from_dir(dir: &Path, fps: f64) -> Result<Self> {
        let rd = std::fs::read_dir(dir)
            .map_err(|e| EngineError::Io(format!("cannot read {}: {e}", dir.display())))?;
        let mut files: Vec<PathBuf> = rd
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.is_file() && is_image_name(p))
            .collect();
        files.sort();
        if files.is_empty() {
            return Err(EngineError::Invalid(format!(
                "{} holds no PNG or JPEG images",
                dir.display()
            )));
        }
        Self::new(files, fps)
    }
}

fn fps_interval(fps: f64) -> Duration {
    let fps = if fps.is_finite() {
        fps.clamp(0.1, 240.0)
    } else {
        10.0
    };
    Duration::from_secs_f64(1.0 / fps)
}

impl FrameSource for SequenceSource {
    fn latest(&mut self) -> Result<Option<SourceFrame>> {
        let path = &self.files[self.next % self.files.len()];
        self.next = (self.next + 1) % self.files.len();
        let frame = decode_file(path, &self.limits)?;
        Ok(Some(SourceFrame {
            id: path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            frame: Arc::new(frame),
            calibration: None,
        }))
    }

    fn interval(&self) -> Duration {
        self.interval
    }

    fn describe(&self) -> String {
        format!("image sequence of {} files", self.files.len())
    }
}

/// The synthetic camera: scenes of `synth::render_scene`, with depth and each scene's own
/// calibration, delivered at a camera's frame rate. A scene stays in view for a while (as a
/// bin does under a fixed camera) and changes at its own rate, or only when asked
/// ([`FrameSource::advance`]), so an operator can keep the frame they chose.
pub struct SynthSource {
    cfg: SynthConfig,
    seed: u64,
    index: u64,
    interval: Duration,
    /// How long one scene stays (None: until asked).
    scene_every: Option<Duration>,
    shown_since: Option<std::time::Instant>,
    /// The scene in view, rendered once: its frame and its own camera.
    current: Option<(Arc<Frame>, Option<Arc<Calibration>>)>,
}

/// The demo camera's scene rate: one new scene every 2 s, slow enough to keep a chosen one.
pub const DEMO_SCENES_PER_S: f64 = 0.5;

impl SynthSource {
    /// Frames at `fps`, a new scene at `scenes_per_s` (0: only when asked; at most one per
    /// frame).
    pub fn new(cfg: SynthConfig, seed: u64, fps: f64, scenes_per_s: f64) -> Self {
        let scene_every = (scenes_per_s.is_finite() && scenes_per_s > 0.0)
            .then(|| Duration::from_secs_f64(1.0 / scenes_per_s.min(240.0)));
        Self {
            cfg,
            seed,
            index: 0,
            interval: fps_interval(fps),
            scene_every,
            shown_since: None,
            current: None,
        }
    }

    pub fn config(&self) -> &SynthConfig {
        &self.cfg
    }

    /// The demo default: 320x240 scenes (haystacks mostly) at 10 frames per second, a new
    /// scene every 2 s.
    pub fn demo() -> Self {
        Self::with_seed(2019, DEMO_SCENES_PER_S)
    }

    fn with_seed(seed: u64, scenes_per_s: f64) -> Self {
        Self::new(
            SynthConfig {
                width: 320,
                height: 240,
                needle_share: 0.2,
                depth: true,
            },
            seed,
            10.0,
            scenes_per_s,
        )
    }

    /// The scene shown now (its index in the seed's stream).
    pub fn scene(&self) -> u64 {
        self.index
    }
}

impl FrameSource for SynthSource {
    fn latest(&mut self) -> Result<Option<SourceFrame>> {
        let now = std::time::Instant::now();
        let due = match (self.shown_since, self.scene_every) {
            (Some(since), Some(every)) => now.duration_since(since) >= every,
            _ => false,
        };
        if due {
            self.index = self.index.wrapping_add(1);
            self.current = None;
        }
        let (frame, calibration) = match &self.current {
            Some(c) => c.clone(),
            None => {
                let scene = synth::render_scene(&self.cfg, self.seed, self.index);
                let c = (
                    Arc::new(Frame {
                        rgb: scene.rgb,
                        depth: scene.depth,
                    }),
                    scene.calibration.map(Arc::new),
                );
                self.current = Some(c.clone());
                self.shown_since = Some(now);
                c
            }
        };
        Ok(Some(SourceFrame {
            id: format!("synth-{}-{}", self.seed, self.index),
            frame,
            calibration,
        }))
    }

    fn interval(&self) -> Duration {
        self.interval
    }

    fn describe(&self) -> String {
        let rate = match self.scene_every {
            Some(d) => format!("a new scene every {:.1} s", d.as_secs_f64()),
            None => "each scene held until the next is asked for".into(),
        };
        format!("synthetic scenes, seed {}, {rate}", self.seed)
    }

    fn advance(&mut self) {
        self.index = self.index.wrapping_add(1);
        self.current = None;
    }
}

/// What `--camera` accepts, for the error message.
const SPECS: &str = "synth, synth:SEED, synth:SEED@SCENES_PER_S, folder:DIR, sequence:DIR, sequence:DIR@FPS, gst:PIPELINE, rtsp://HOST/PATH or v4l2:/dev/videoN";

/// How to get the GStreamer cameras into a build without them, in one line.
pub const GST_MISSING: &str = "this needle was built without GStreamer cameras: install Debian's libgstreamer1.0-dev, libgstreamer-plugins-base1.0-dev, gstreamer1.0-plugins-base and gstreamer1.0-plugins-good, then build with `cargo build --release --features camera-gst` (README: Connecting a real camera and a robot)";

/// Opens a source from the command line's `--camera` spelling:
/// `synth` (the demo default), `synth:SEED`, `synth:SEED@RATE` (a new scene RATE times a
/// second; 0 holds each scene until the step key asks for the next), `folder:DIR` (a camera program writes into
/// DIR; only files that appear after the start), `sequence:DIR` (DIR's images in a loop, at
/// 10 frames per second) or `sequence:DIR@FPS`; with the `camera-gst` feature,
/// `gst:PIPELINE` (a GStreamer pipeline ending in raw video), `rtsp://…` (an IP camera) and
/// `v4l2:/dev/videoN` (a USB camera).
pub fn from_spec(spec: &str) -> Result<Box<dyn FrameSource>> {
    let bad = || EngineError::Invalid(format!("unknown camera {spec:?}: use {SPECS}"));
    if spec.starts_with("rtsp://") || spec.starts_with("rtsps://") {
        return super::gst_source(GstSpec::Rtsp(spec.to_string()));
    }
    let (kind, arg) = match spec.split_once(':') {
        Some((k, a)) => (k, Some(a)),
        None => (spec, None),
    };
    match (kind, arg) {
        ("synth", None) => Ok(Box::new(SynthSource::demo())),
        ("synth", Some(rest)) => {
            let (seed, rate) = match rest.split_once('@') {
                Some((s, r)) => (s, r.parse::<f64>().map_err(|_| bad())?),
                None => (rest, DEMO_SCENES_PER_S),
            };
            let seed: u64 = seed.parse().map_err(|_| bad())?;
            if !(rate.is_finite() && rate >= 0.0) {
                return Err(bad());
            }
            Ok(Box::new(SynthSource::with_seed(seed, rate)))
        }
        ("folder", Some(dir)) if !dir.is_empty() => Ok(Box::new(FolderSource::new(
            Path::new(dir),
            Duration::from_millis(100),
        )?)),
        ("sequence", Some(rest)) if !rest.is_empty() => {
            let (dir, fps) = match rest.rsplit_once('@') {
                Some((d, f)) => (d, f.parse::<f64>().map_err(|_| bad())?),
                None => (rest, 10.0),
            };
            Ok(Box::new(SequenceSource::from_dir(Path::new(dir), fps)?))
        }
        ("gst", Some(p)) if !p.trim().is_empty() => {
            super::gst_source(GstSpec::Pipeline(p.to_string()))
        }
        ("v4l2", Some(dev)) if !dev.is_empty() => super::gst_source(GstSpec::V4l2(dev.to_string())),
        _ => Err(bad()),
    }
}

/// The GStreamer cameras' spellings (the parent opens them: `gst` needs this module's
/// `FrameSource`, so this module does not name `gst`).
#[cfg_attr(not(feature = "camera-gst"), allow(dead_code))]
pub enum GstSpec {
    Pipeline(String),
    Rtsp(String),
    V4l2(String),
}

#[cfg(test)]
mod spec_tests {
    use super::*;

    #[test]
    fn camera_specs() {
        assert!(from_spec("synth").unwrap().describe().contains("seed 2019"));
        assert!(from_spec("synth:7").unwrap().describe().contains("seed 7"));
        assert!(from_spec("synth:7@0")
            .unwrap()
            .describe()
            .contains("held until"));
        assert!(from_spec("synth:7@4").unwrap().describe().contains("0.2 s"));
        for bad in [
            "",
            "webcam",
            "synth:x",
            "synth:7@",
            "synth:7@-1",
            "synth:7@fast",
            "folder:",
            "sequence:",
            "sequence:d@x",
            "gst:",
            "v4l2:",
        ] {
            let e = from_spec(bad).err().expect(bad).to_string();
            assert!(e.contains("camera") || e.contains("cannot"), "{bad}: {e}");
        }
        let dir = tempfile::tempdir().unwrap();
        assert!(from_spec(&format!("folder:{}", dir.path().display())).is_ok());
        // An empty folder cannot be a sequence.
        assert!(from_spec(&format!("sequence:{}", dir.path().display())).is_err());
    }

    #[test]
    fn the_synthetic_camera_holds_a_scene_until_it_is_due_or_asked() {
        let mut held = SynthSource::with_seed(7, 0.0);
        let a = held.latest().unwrap().unwrap();
        let b = held.latest().unwrap().unwrap();
        // The same scene, the same pixels, without rendering it again.
        assert_eq!(a.id, b.id);
        assert!(Arc::ptr_eq(&a.frame, &b.frame));
        assert!(a.calibration.is_some());
        held.advance();
        let c = held.latest().unwrap().unwrap();
        assert_ne!(a.id, c.id);
        assert_ne!(a.frame.rgb, c.frame.rgb);
        // At a rate: the next scene once its time is up.
        let mut fast = SynthSource::with_seed(7, 200.0);
        let first = fast.latest().unwrap().unwrap().id;
        std::thread::sleep(Duration::from_millis(20));
        assert_ne!(fast.latest().unwrap().unwrap().id, first);
    }

    /// Without the feature, every GStreamer spelling says in one line how to get it.
    #[cfg(not(feature = "camera-gst"))]
    #[test]
    fn gstreamer_cameras_without_the_feature_say_how_to_get_them() {
        for spec in [
            "gst:videotestsrc",
            "rtsp://127.0.0.1:8554/live",
            "v4l2:/dev/video0",
        ] {
            let e = from_spec(spec).err().expect(spec).to_string();
            assert_eq!(e, GST_MISSING, "{spec}");
            assert!(
                !e.contains('\n') && e.contains("--features camera-gst"),
                "{e}"
            );
        }
    }
}
