//! GStreamer cameras (the `camera-gst` feature): any pipeline that ends in raw video
//! (`--camera gst:'PIPELINE'`), an IP camera (`rtsp://…`) and a USB/UVC camera
//! (`v4l2:/dev/videoN`), read from an appsink that keeps one buffer and drops the rest
//! (`max-buffers=1 drop=true`, no clock sync), so that a slow consumer always gets the
//! newest frame. A second appsink named `depth` (16-bit millimetres, `GRAY16_LE`, the same
//! size as the colour) gives the frames depth.
//!
//! What it must not do: retry, sleep or keep a watchdog of its own. A bus error or the end
//! of the stream is returned as an error at once; the live loop (`super::live`) says the
//! camera is lost, calls [`FrameSource::reset`] (the pipeline is torn down) and calls again
//! after its backoff (the pipeline is built anew).

use std::sync::Arc;
use std::time::Duration;

use gstreamer as gst;
use gstreamer::prelude::*;
use gstreamer_app::AppSink;
use gstreamer_video::{self as gst_video, prelude::*};

use super::source::{FrameSource, GstSpec, SourceFrame};
use super::{EngineError, Result};
use crate::data::Frame;

/// The colour appsink's name in a pipeline that brings its own.
const COLOR_SINK: &str = "color";
/// The depth appsink's name.
const DEPTH_SINK: &str = "depth";
/// How long one `latest` waits for a colour frame (the live loop's stop stays prompt).
const PULL_WAIT: Duration = Duration::from_millis(50);
/// Frames larger than this on a side are refused (a broken caps negotiation, not a camera).
const MAX_SIDE: u32 = 8192;

/// A GStreamer camera.
pub struct GstSource {
    /// The pipeline description as parsed (the user's, plus needle's appsink).
    launch: String,
    describe: String,
    running: Option<Running>,
    /// The newest depth image, until a colour frame of its size takes it.
    depth: Option<(u32, u32, Vec<u16>)>,
    seq: u64,
}

struct Running {
    pipeline: gst::Element,
    bus: gst::Bus,
    color: AppSink,
    depth: Option<AppSink>,
}

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.pipeline.set_state(gst::State::Null);
    }
}

fn io(msg: impl Into<String>) -> EngineError {
    EngineError::Io(msg.into())
}

/// `user:password@` in a URL becomes `user:***@`: the status line and the logs are read
/// by more people than the camera's password.
fn redact(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_string();
    };
    let host_end = rest.find('/').unwrap_or(rest.len());
    match rest[..host_end].rfind('@') {
        Some(at) => {
            let user = rest[..at].split(':').next().unwrap_or("");
            format!("{scheme}://{user}:***@{}", &rest[at + 1..])
        }
        None => url.to_string(),
    }
}

/// A value for a `prop="…"` in a pipeline description.
fn quoted(v: &str) -> Result<String> {
    if v.contains('"') || v.contains('\\') || v.contains('\n') {
        return Err(EngineError::Invalid(format!(
            "the camera address {v:?} must not contain quotes, backslashes or line breaks"
        )));
    }
    Ok(format!("\"{v}\""))
}

/// What needle appends to a pipeline that does not name its own `color` appsink.
const TAIL: &str =
    "videoconvert ! video/x-raw,format=RGB ! appsink name=color max-buffers=1 drop=true sync=false";

impl GstSource {
    /// Checks the pipeline (it must parse, and name its appsinks right) without starting
    /// it: a typo is one clear error at start, not a camera that is lost for ever.
    pub fn new(spec: GstSpec) -> Result<Self> {
        gst::init().map_err(|e| io(format!("GStreamer did not start: {e}")))?;
        let (user, describe) = match &spec {
            GstSpec::Pipeline(p) => (p.trim().to_string(), format!("GStreamer: {}", p.trim())),
            GstSpec::Rtsp(url) => (
                // TCP: works through firewalls and NAT, and a lost server is seen as a
                // closed connection at once.
                format!(
                    "rtspsrc location={} latency=100 protocols=tcp ! decodebin",
                    quoted(url)?
                ),
                format!("RTSP camera {}", redact(url)),
            ),
            GstSpec::V4l2(dev) => (
                format!("v4l2src device={} ! decodebin", quoted(dev)?),
                format!("USB camera {dev}"),
            ),
        };
        // The user's own `color` appsink, or needle's after the pipeline's end.
        let own = matches!(&spec, GstSpec::Pipeline(_))
            && gst::parse::launch(&user)
                .ok()
                .and_then(|e| sink_named(&e, COLOR_SINK))
                .is_some();
        let launch = if own {
            user
        } else {
            format!("{user} ! {TAIL}")
        };
        let probe = gst::parse::launch(&launch).map_err(|e| {
            EngineError::Invalid(format!("the GStreamer pipeline does not parse: {e}"))
        })?;
        if sink_named(&probe, COLOR_SINK).is_none() {
            return Err(EngineError::Invalid(format!(
                "the GStreamer pipeline has no appsink named {COLOR_SINK}"
            )));
        }
        if let Some(bin) = probe.downcast_ref::<gst::Bin>() {
            if bin.by_name(DEPTH_SINK).is_some() && sink_named(&probe, DEPTH_SINK).is_none() {
                return Err(EngineError::Invalid(format!(
                    "the pipeline's element named {DEPTH_SINK} must be an appsink (16-bit depth in mm)"
                )));
            }
        }
        drop(probe);
        Ok(Self {
            launch,
            describe,
            running: None,
            depth: None,
            seq: 0,
        })
    }

    fn open(&mut self) -> Result<&Running> {
        if self.running.is_none() {
            let pipeline = gst::parse::launch(&self.launch)
                .map_err(|e| io(format!("the GStreamer pipeline does not parse: {e}")))?;
            let color = sink_named(&pipeline, COLOR_SINK)
                .ok_or_else(|| io("the GStreamer pipeline has no appsink named color"))?;
            configure(&color, "video/x-raw,format=RGB");
            let depth = sink_named(&pipeline, DEPTH_SINK);
            if let Some(d) = &depth {
                configure(d, "video/x-raw,format=GRAY16_LE");
            }
            let bus = pipeline
                .bus()
                .ok_or_else(|| io("the GStreamer pipeline has no bus"))?;
            let running = Running {
                pipeline,
                bus,
                color,
                depth,
            };
            running
                .pipeline
                .set_state(gst::State::Playing)
                .map_err(|_| {
                    // The reason is on the bus.
                    io(bus_error(&running.bus)
                        .unwrap_or_else(|| "the pipeline did not start".into()))
                })?;
            self.depth = None;
            self.running = Some(running);
        }
        self.running
            .as_ref()
            .ok_or_else(|| io("the GStreamer pipeline is not running"))
    }
}

/// An appsink as the live loop needs it: one buffer, the newest, no waiting for the clock.
fn configure(sink: &AppSink, caps: &str) {
    sink.set_max_buffers(1);
    sink.set_drop(true);
    sink.set_sync(false);
    if let Ok(c) = caps.parse::<gst::Caps>() {
        sink.set_caps(Some(&c));
    }
}

fn sink_named(e: &gst::Element, name: &str) -> Option<AppSink> {
    let found = match e.downcast_ref::<gst::Bin>() {
        Some(bin) => bin.by_name(name)?,
        None if e.name() == name => e.clone(),
        None => return None,
    };
    found.downcast::<AppSink>().ok()
}

/// The first error or end-of-stream on the bus, as a sentence.
fn bus_error(bus: &gst::Bus) -> Option<String> {
    let msg = bus.pop_filtered(&[gst::MessageType::Error, gst::MessageType::Eos])?;
    match msg.view() {
        gst::MessageView::Error(err) => {
            let from = msg
                .src()
                .map(|s| s.name().to_string())
                .unwrap_or_else(|| "the pipeline".into());
            Some(format!("{from}: {}", err.error()))
        }
        _ => Some("the stream ended".into()),
    }
}

/// A sample's video frame and its caps' info.
fn video_frame(
    sample: &gst::Sample,
) -> Result<gst_video::VideoFrame<gst_video::video_frame::Readable>> {
    let caps = sample
        .caps()
        .ok_or_else(|| io("a camera frame came without caps"))?;
    let info = gst_video::VideoInfo::from_caps(caps)
        .map_err(|e| io(format!("a camera frame's caps are not video: {e}")))?;
    if info.width() == 0
        || info.height() == 0
        || info.width() > MAX_SIDE
        || info.height() > MAX_SIDE
    {
        return Err(io(format!(
            "the camera's frames are {}x{}, outside 1..{MAX_SIDE}",
            info.width(),
            info.height()
        )));
    }
    let buffer = sample
        .buffer_owned()
        .ok_or_else(|| io("a camera frame came without a buffer"))?;
    gst_video::VideoFrame::from_buffer_readable(buffer, &info)
        .map_err(|_| io("a camera frame's buffer cannot be read"))
}

/// Rows of `bpp`-byte pixels out of a plane with its stride.
fn rows(
    frame: &gst_video::VideoFrame<gst_video::video_frame::Readable>,
    bpp: usize,
) -> Result<Vec<u8>> {
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    let stride = frame.plane_stride()[0] as usize;
    let data = frame
        .plane_data(0)
        .map_err(|e| io(format!("a camera frame cannot be read: {e}")))?;
    let row = w * bpp;
    if stride < row || data.len() < stride * (h - 1) + row {
        return Err(io("a camera frame is shorter than its caps say"));
    }
    let mut out = Vec::with_capacity(row * h);
    for y in 0..h {
        out.extend_from_slice(&data[y * stride..y * stride + row]);
    }
    Ok(out)
}

impl FrameSource for GstSource {
    fn latest(&mut self) -> Result<Option<SourceFrame>> {
        let running = self.open()?;
        if let Some(e) = bus_error(&running.bus) {
            return Err(io(e));
        }
        let mut depth = None;
        if let Some(d) = &running.depth {
            while let Some(s) = d.try_pull_sample(gst::ClockTime::ZERO) {
                let f = video_frame(&s)?;
                let raw = rows(&f, 2)?;
                let mm: Vec<u16> = raw
                    .chunks_exact(2)
                    .map(|b| u16::from_le_bytes([b[0], b[1]]))
                    .collect();
                depth = Some((f.width(), f.height(), mm));
            }
        }
        let sample = running
            .color
            .try_pull_sample(gst::ClockTime::from_nseconds(PULL_WAIT.as_nanos() as u64));
        if depth.is_some() {
            self.depth = depth;
        }
        let Some(sample) = sample else {
            return Ok(None);
        };
        let f = video_frame(&sample)?;
        let (w, h) = (f.width(), f.height());
        let rgb = image::RgbImage::from_raw(w, h, rows(&f, 3)?)
            .ok_or_else(|| io("a camera frame has the wrong length"))?;
        let depth = match &self.depth {
            Some((dw, dh, _)) if (*dw, *dh) == (w, h) => self.depth.take().map(|d| d.2),
            _ => None,
        };
        self.seq += 1;
        Ok(Some(SourceFrame {
            id: format!("camera-{}", self.seq),
            frame: Arc::new(Frame { rgb, depth }),
            calibration: None,
        }))
    }

    fn interval(&self) -> Duration {
        // `latest` itself waits for the next frame.
        Duration::ZERO
    }

    fn describe(&self) -> String {
        self.describe.clone()
    }

    fn watched(&self) -> bool {
        true
    }

    fn reset(&mut self) {
        self.running = None;
        self.depth = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passwords_stay_out_of_the_status_line() {
        assert_eq!(
            redact("rtsp://admin:hunter2@10.0.0.7:554/stream1"),
            "rtsp://admin:***@10.0.0.7:554/stream1"
        );
        assert_eq!(redact("rtsp://10.0.0.7/s@x"), "rtsp://10.0.0.7/s@x");
        assert!(quoted("rtsp://a\"b").is_err());
    }

    #[test]
    fn pipelines_are_checked_before_they_start() {
        let e = GstSource::new(GstSpec::Pipeline("videotestsrc ! nosuchelement".into()))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("does not parse"), "{e}");
        let ok = GstSource::new(GstSpec::Pipeline("videotestsrc".into())).unwrap();
        assert!(ok
            .launch
            .ends_with("appsink name=color max-buffers=1 drop=true sync=false"));
        let e = GstSource::new(GstSpec::Pipeline(
            "videotestsrc ! identity name=depth".into(),
        ))
        .err()
        .unwrap()
        .to_string();
        assert!(e.contains("must be an appsink"), "{e}");
    }
}
