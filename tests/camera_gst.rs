//! The GStreamer cameras (the `camera-gst` feature; `.ci/run` installs Debian's GStreamer
//! packages and runs these): a `videotestsrc` pipeline, with a depth appsink, feeds the
//! engine and its frames are segmented; then an RTSP camera on loopback (GStreamer's own
//! RTSP server, MJPEG over RTP, streaming needle's synthetic scenes) is segmented by
//! `needle serve --camera rtsp://…`, goes away (the status says so within 2 s and the live
//! form of `/api/segment` answers 503) and comes back (frames resume, needle untouched).
//!
//! The RTSP server runs in a child process (this test binary again, see
//! [`rtsp_server_child`]), so that stopping it closes its port and its connections as a
//! camera that loses power does.

mod common;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use needle::data::synth::{render_scene, SynthConfig};
use needle::data::Frame;
use needle::engine::{camera_from_spec, Engine, EngineOptions, PrototypeImage};
use needle::store::Origin;

/// The environment variable that turns [`rtsp_server_child`] into the server.
const SERVER_ENV: &str = "NEEDLE_TEST_RTSP_SERVICE";
/// What the RTSP server child prints before its port.
const PORT_MARK: &str = "rtsp-port ";

struct Reaper(Child);

impl Drop for Reaper {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn synth_cfg(depth: bool) -> SynthConfig {
    SynthConfig {
        width: 320,
        height: 240,
        needle_share: 0.0,
        depth,
    }
}

/// A single-part scene: the prototype's image.
fn needle_png(dir: &Path) -> std::path::PathBuf {
    let cfg = SynthConfig {
        needle_share: 1.0,
        ..synth_cfg(false)
    };
    let s = render_scene(&cfg, 7, 0);
    let p = dir.join("needle.png");
    s.rgb.save(&p).unwrap();
    p
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_videotestsrc_pipeline_with_depth_feeds_the_engine_and_is_segmented() {
    let tmp = tempfile::tempdir().unwrap();
    let e = Engine::open(tmp.path(), EngineOptions::default())
        .await
        .unwrap();
    let cfg = SynthConfig {
        needle_share: 1.0,
        ..synth_cfg(false)
    };
    let s = render_scene(&cfg, 7, 0);
    e.capture_prototype(
        "Axis",
        PrototypeImage::Frame {
            frame: Frame {
                rgb: s.rgb,
                depth: None,
            },
            crop: None,
        },
        Origin::Tui,
    )
    .await
    .unwrap();
    // Colour through needle's own tail would do; here the pipeline names both appsinks,
    // the depth one 16-bit millimetres as a RealSense's GStreamer source gives them.
    let spec = "gst:videotestsrc is-live=true pattern=ball ! video/x-raw,width=160,height=120,framerate=15/1 \
                ! videoconvert ! appsink name=color \
                videotestsrc is-live=true pattern=solid-color foreground-color=0xffffffff \
                ! video/x-raw,format=GRAY16_LE,width=160,height=120,framerate=15/1 ! appsink name=depth";
    let source = camera_from_spec(spec).unwrap();
    assert!(source.describe().contains("videotestsrc"));
    let live = e.start_live(source, Vec::new()).unwrap();
    let mut rx = live.results();
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut segmented = 0;
    let mut with_depth = 0;
    while segmented < 3 {
        assert!(Instant::now() < deadline, "{:?}", live.status());
        let _ = tokio::time::timeout(Duration::from_secs(5), rx.changed()).await;
        let Some(r) = rx.borrow().clone() else {
            continue;
        };
        let seg = r.result.as_ref().expect("a segmentation");
        assert_eq!((seg.width, seg.height), (160, 120));
        assert_eq!(seg.detections.len(), 1);
        segmented += 1;
        if let Some(d) = &r.frame.depth {
            assert_eq!(d.len(), 160 * 120);
            // A solid colour is one reading everywhere (which one is videotestsrc's
            // choice for white in GRAY16: not always 65535).
            assert!(d[0] > 0 && d.iter().all(|v| *v == d[0]), "{:?}", &d[..8]);
            with_depth += 1;
        }
    }
    assert!(with_depth > 0, "no frame carried depth");
    let st = live.status();
    assert_eq!(st.state, "live", "{st:?}");
    assert!(st.fps > 1.0, "{st:?}");
    assert!(st.lost.is_none(), "{st:?}");
    live.stop();

    // A pipeline that fails to run is a lost camera, said at once, not a panic.
    let bad = camera_from_spec("gst:filesrc location=/nonexistent/needle.mjpeg ! jpegdec").unwrap();
    let live = e.start_live(bad, Vec::new()).unwrap();
    let t0 = Instant::now();
    while live.status().lost.is_none() {
        assert!(t0.elapsed() < Duration::from_secs(5), "{:?}", live.status());
        std::thread::sleep(Duration::from_millis(50));
    }
    let lost = live.status().lost.unwrap();
    assert!(
        lost.starts_with("camera lost: ") && lost.ends_with(", retrying"),
        "{lost}"
    );
    live.stop();
}

/// Not a test of its own: with [`SERVER_ENV`] set (the service, "0" for any port), this
/// test binary is a camera's RTSP server at rtsp://127.0.0.1:PORT/live that streams
/// needle's synthetic scenes as MJPEG over RTP, prints `PORT` and runs until killed.
#[test]
fn rtsp_server_child() {
    let Ok(service) = std::env::var(SERVER_ENV) else {
        return;
    };
    use gstreamer as gst;
    use gstreamer::prelude::*;
    use gstreamer_rtsp_server::prelude::*;
    gst::init().unwrap();
    // A few scenes, rendered once, shown in turn at 10 frames a second.
    let frames: Vec<Vec<u8>> = (0..4)
        .map(|k| render_scene(&synth_cfg(false), 11, k).rgb.into_raw())
        .collect();
    let main = gst::glib::MainLoop::new(None, false);
    let server = gstreamer_rtsp_server::RTSPServer::new();
    server.set_address("127.0.0.1");
    server.set_service(&service);
    let factory = gstreamer_rtsp_server::RTSPMediaFactory::new();
    // I420 before the encoder: RTP's JPEG (RFC 2435) carries 4:2:0 or 4:2:2 only, and
    // from RGB videoconvert would otherwise give jpegenc 4:4:4.
    factory.set_launch(
        "( appsrc name=src is-live=true format=time do-timestamp=true \
           caps=video/x-raw,format=RGB,width=320,height=240,framerate=10/1 \
           ! videoconvert ! video/x-raw,format=I420 ! jpegenc quality=90 \
           ! rtpjpegpay name=pay0 pt=26 )",
    );
    factory.set_shared(true);
    factory.connect_media_configure(move |_, media| {
        let bin = media.element().downcast::<gst::Bin>().unwrap();
        let src = bin
            .by_name("src")
            .unwrap()
            .downcast::<gstreamer_app::AppSrc>()
            .unwrap();
        let frames = frames.clone();
        std::thread::spawn(move || {
            for k in 0.. {
                let buf = gst::Buffer::from_slice(frames[k % frames.len()].clone());
                if src.push_buffer(buf).is_err() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(100));
            }
        });
    });
    server.mount_points().unwrap().add_factory("/live", factory);
    let _source = server.attach(None).unwrap();
    // On a line of its own, marked: the harness writes "test rtsp_server_child ... "
    // before it without a line break.
    println!("\n{PORT_MARK}{}", server.bound_port());
    std::io::stdout().flush().unwrap();
    main.run();
}

/// Starts the RTSP camera on `service`; returns it and its port.
fn rtsp_camera(service: &str) -> (Reaper, u16) {
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "rtsp_server_child",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(SERVER_ENV, service)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    // The harness prints its own lines first ("running 1 test").
    let port = loop {
        let line = lines.next().expect("the RTSP server's port").unwrap();
        if let Some(p) = line.trim().strip_prefix(PORT_MARK) {
            break p.parse::<u16>().expect("the RTSP server's port");
        }
    };
    std::thread::spawn(move || for _ in lines.by_ref() {});
    (Reaper(child), port)
}

fn serve(home: &Path, camera: &str) -> (Reaper, String) {
    let mut child = Command::new(bin())
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .arg("--home")
        .arg(home)
        .args(["serve", "--addr", "127.0.0.1:0", "--camera", camera])
        .env_remove("NEEDLE_HOME")
        .env_remove("NEEDLE_TOKEN")
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let first = lines.next().unwrap().unwrap();
    let addr = first
        .strip_prefix("needle serves http://")
        .unwrap_or_else(|| panic!("{first}"))
        .trim_end_matches('/')
        .to_string();
    std::thread::spawn(move || for _ in lines.by_ref() {});
    (Reaper(child), addr)
}

fn request(addr: &str, method: &str, path: &str, body: Option<&str>) -> (u16, serde_json::Value) {
    let head = match body {
        Some(b) => format!(
            "{method} {path} HTTP/1.1\r\nContent-Type: application/json\r\nContent-Length: {}\r\n",
            b.len()
        ),
        None => format!("{method} {path} HTTP/1.1\r\n"),
    };
    let mut s = TcpStream::connect(addr).unwrap();
    write!(
        s,
        "{head}Host: {addr}\r\nConnection: close\r\n\r\n{}",
        body.unwrap_or("")
    )
    .unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    let code = out[9..12].parse().unwrap();
    let text = out.split_once("\r\n\r\n").map(|x| x.1).unwrap_or("");
    (
        code,
        serde_json::from_str(text).unwrap_or(serde_json::Value::Null),
    )
}

fn upload_prototype(addr: &str, class: &str, png: &Path) -> (u16, String) {
    let bytes = std::fs::read(png).unwrap();
    let boundary = "needle-camera-boundary";
    let mut body = Vec::new();
    write!(
        body,
        "--{boundary}\r\nContent-Disposition: form-data; name=\"class_name\"\r\n\r\n{class}\r\n\
         --{boundary}\r\nContent-Disposition: form-data; name=\"image\"; filename=\"n.png\"\r\n\
         Content-Type: image/png\r\n\r\n"
    )
    .unwrap();
    body.extend_from_slice(&bytes);
    write!(body, "\r\n--{boundary}--\r\n").unwrap();
    let mut s = TcpStream::connect(addr).unwrap();
    write!(
        s,
        "POST /api/prototypes HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\
         Content-Type: multipart/form-data; boundary={boundary}\r\nContent-Length: {}\r\n\r\n",
        body.len()
    )
    .unwrap();
    s.write_all(&body).unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    (out[9..12].parse().unwrap(), out)
}

/// Polls the camera's status until `done` says yes; returns how long it took.
fn wait_status(addr: &str, limit: Duration, done: impl Fn(&serde_json::Value) -> bool) -> Duration {
    let t0 = Instant::now();
    loop {
        let (code, v) = request(addr, "GET", "/api/status", None);
        assert_eq!(code, 200, "{v}");
        let st = &v["camera_status"];
        if done(st) {
            return t0.elapsed();
        }
        assert!(t0.elapsed() < limit, "after {limit:?}: {st}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn an_rtsp_camera_is_segmented_goes_away_and_comes_back() {
    let tmp = tempfile::tempdir().unwrap();
    let (camera, port) = rtsp_camera("0");
    let url = format!("rtsp://127.0.0.1:{port}/live");
    let home = tmp.path().join("home");
    let (_needle, addr) = serve(&home, &url);
    let (code, out) = upload_prototype(&addr, "Axis", &needle_png(tmp.path()));
    assert_eq!(code, 201, "{out}");
    let class_id = 1;
    let live_body = format!("{{\"class_id\":{class_id},\"live\":true}}");

    // Frames arrive and are segmented.
    wait_status(&addr, Duration::from_secs(30), |st| st["state"] == "live");
    let t0 = Instant::now();
    loop {
        let (code, v) = request(&addr, "GET", "/api/live", None);
        if code == 200
            && v["segmentation"]["detections"]
                .as_array()
                .is_some_and(|d| !d.is_empty())
        {
            assert_eq!(
                (v["width"].as_u64(), v["height"].as_u64()),
                (Some(320), Some(240))
            );
            assert!(v["camera"]
                .as_str()
                .unwrap()
                .starts_with("RTSP camera rtsp://127.0.0.1"));
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "{code} {v}");
        std::thread::sleep(Duration::from_millis(100));
    }
    let (code, v) = request(&addr, "POST", "/api/segment", Some(&live_body));
    assert_eq!(code, 200, "{v}");
    assert!(v["frame_age_ms"].as_f64().unwrap() <= 1000.0, "{v}");
    assert_eq!(v["detections"][0]["class_id"], class_id, "{v}");

    // The camera goes away: the status says so within 2 s, the robot gets a 503.
    drop(camera);
    let took = wait_status(&addr, Duration::from_secs(2), |st| !st["lost"].is_null());
    eprintln!("the loss was shown after {took:?}");
    let (_, v) = request(&addr, "GET", "/api/status", None);
    let lost = v["camera_status"]["lost"].as_str().unwrap().to_string();
    assert!(
        lost.starts_with("camera lost: ") && lost.ends_with(", retrying"),
        "{lost}"
    );
    let (code, v) = request(&addr, "POST", "/api/segment", Some(&live_body));
    assert_eq!(code, 503, "{v}");
    assert!(v["error"].as_str().unwrap().contains("camera"), "{v}");
    // Everything else goes on.
    assert_eq!(request(&addr, "GET", "/api/classes", None).0, 200);

    // It comes back on the same port: frames resume, nothing restarted.
    let (_camera, again) = rtsp_camera(&port.to_string());
    assert_eq!(again, port);
    let took = wait_status(&addr, Duration::from_secs(20), |st| {
        st["state"] == "live" && st["lost"].is_null()
    });
    eprintln!("frames resumed after {took:?}");
    let (code, v) = request(&addr, "POST", "/api/segment", Some(&live_body));
    assert_eq!(code, 200, "{v}");
    let (_, v) = request(&addr, "GET", "/api/status", None);
    assert!(
        v["camera_status"]["reconnects"].as_u64().unwrap() >= 1,
        "{v}"
    );
}
