//! The label editor in a real browser: headless Chromium driven over WebDriver
//! (chromedriver, started here on a free port) against the real `needle serve` on a temp
//! home. It adds a circle by clicking, drags it, undoes and redoes, saves with S, reloads
//! and finds it in SQLite; then edits the same frame from a second window and sees the
//! conflict, and resolves it without losing either version.
//!
//! Chromium and chromedriver must be installed (`apt-get install chromium
//! chromium-driver`; CI does it): without them this test fails and says so.

mod common;

use std::io::{BufRead, BufReader};
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use fantoccini::actions::{InputSource, MouseActions, PointerAction, MOUSE_BUTTON_LEFT};
use fantoccini::key::Key;
use fantoccini::{Client, ClientBuilder, Locator};
use futures_util::FutureExt;
use needle::store::{LabelState, Origin, Store};
use serde_json::{json, Value};

use common::*;

/// Kills a child process (by its handle) when the test ends, however it ends.
struct Reaper(Child);

impl Drop for Reaper {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn tool(env: &str, default: &str) -> PathBuf {
    let p = std::env::var_os(env)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(default));
    assert!(
        p.exists(),
        "the browser test needs {} (set {env} to another path): install it with \
         `apt-get install -y chromium chromium-driver`",
        p.display()
    );
    p
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// `needle serve` on a free port; returns the child and its URL (read from its stdout).
fn start_server(home: &Path) -> (Reaper, String) {
    start_server_with(home, "none")
}

/// [`start_server`] with a camera.
fn start_server_with(home: &Path, camera: &str) -> (Reaper, String) {
    let mut child = Command::new(bin())
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["--home"])
        .arg(home)
        .args(["serve", "--addr", "127.0.0.1:0", "--camera", camera])
        .env_remove("NEEDLE_HOME")
        .env_remove("NEEDLE_TOKEN")
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start needle serve");
    let out = child.stdout.take().unwrap();
    let mut lines = BufReader::new(out).lines();
    let first = lines.next().expect("needle serve printed nothing").unwrap();
    let url = first
        .strip_prefix("needle serves ")
        .unwrap_or_else(|| panic!("unexpected first line: {first}"))
        .trim_end_matches('/')
        .to_string();
    // Keep draining its stdout so it never blocks on a full pipe.
    std::thread::spawn(move || for _ in lines.by_ref() {});
    (Reaper(child), url)
}

fn start_chromedriver(driver: &Path) -> (Reaper, String) {
    let port = free_port();
    let child = Command::new(driver)
        .arg(format!("--port={port}"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("start chromedriver");
    let t0 = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "chromedriver did not listen"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    (Reaper(child), format!("http://127.0.0.1:{port}"))
}

async fn browser(driver_url: &str, chromium: &Path, profile: &Path) -> Client {
    let mut caps = serde_json::Map::new();
    caps.insert(
        "goog:chromeOptions".into(),
        json!({
            "binary": chromium,
            "args": [
                "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--disable-background-networking", "--disable-component-update",
                "--disable-sync", "--no-first-run", "--window-size=1280,860",
                format!("--user-data-dir={}", profile.display()),
            ],
        }),
    );
    ClientBuilder::new(hyper_util::client::legacy::connect::HttpConnector::new())
        .capabilities(caps)
        .connect(driver_url)
        .await
        .expect("a WebDriver session with headless Chromium")
}

/// The editor's circles as it draws them (the canvas publishes them for tests).
async fn circles(c: &Client) -> Vec<Value> {
    let canvas = c.find(Locator::Css("#canvas")).await.unwrap();
    let s = canvas
        .attr("data-circles")
        .await
        .unwrap()
        .unwrap_or_default();
    serde_json::from_str::<Value>(&s)
        .ok()
        .and_then(|v| v.as_array().cloned())
        .unwrap_or_default()
}

async fn wait_until<F, Fut>(what: &str, mut f: F)
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    let t0 = Instant::now();
    while !f().await {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "timed out waiting for {what}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn open_editor(c: &Client, url: &str, id: i64) {
    c.goto(&format!("{url}/frames/{id}")).await.unwrap();
    c.wait()
        .at_most(Duration::from_secs(20))
        .for_element(Locator::Css(
            "canvas[data-ready='1'][data-version]:not([data-version='null'])",
        ))
        .await
        .expect("the editor loaded the frame");
}

async fn scale(c: &Client) -> f64 {
    let canvas = c.find(Locator::Css("#canvas")).await.unwrap();
    canvas
        .attr("data-scale")
        .await
        .unwrap()
        .unwrap()
        .parse()
        .unwrap()
}

/// Pointer actions at image coordinates of the editor's canvas.
async fn pointer(c: &Client, steps: &[(&str, f64, f64)]) {
    let canvas = c.find(Locator::Css("#canvas")).await.unwrap();
    let s = scale(c).await;
    let w: f64 = canvas
        .attr("width")
        .await
        .unwrap()
        .unwrap()
        .parse()
        .unwrap();
    let h: f64 = canvas
        .attr("height")
        .await
        .unwrap()
        .unwrap()
        .parse()
        .unwrap();
    let mut m = MouseActions::new("mouse".into());
    for (what, x, y) in steps {
        m = m.then(PointerAction::MoveToElement {
            element: canvas.clone(),
            duration: Some(Duration::from_millis(50)),
            x: (x * s - w / 2.0).round(),
            y: (y * s - h / 2.0).round(),
        });
        match *what {
            "down" => {
                m = m.then(PointerAction::Down {
                    button: MOUSE_BUTTON_LEFT,
                })
            }
            "up" => {
                m = m.then(PointerAction::Up {
                    button: MOUSE_BUTTON_LEFT,
                })
            }
            _ => {}
        }
    }
    c.perform_actions(m).await.unwrap();
    c.release_actions().await.unwrap();
}

async fn keys(c: &Client, text: &str) {
    let canvas = c.find(Locator::Css("#canvas")).await.unwrap();
    canvas.send_keys(text).await.unwrap();
}

fn near(c: &Value, x: f64, y: f64) -> bool {
    (c["x"].as_f64().unwrap() - x).abs() < 2.5 && (c["y"].as_f64().unwrap() - y).abs() < 2.5
}

/// A point of the image at least `gap` pixels from every circle's centre.
fn empty_spot(existing: &[Value], w: f64, h: f64, gap: f64) -> (f64, f64) {
    let mut y = 20.0;
    while y < h - 20.0 {
        let mut x = 20.0;
        while x < w - 50.0 {
            let clear = existing.iter().all(|c| {
                let (cx, cy) = (c["x"].as_f64().unwrap(), c["y"].as_f64().unwrap());
                let r = c["radius"].as_f64().unwrap();
                ((cx - x).powi(2) + (cy - y).powi(2)).sqrt() > r + gap
                    && ((cx - x - 30.0).powi(2) + (cy - y - 20.0).powi(2)).sqrt() > r + gap
            });
            if clear {
                return (x, y);
            }
            x += 7.0;
        }
        y += 7.0;
    }
    panic!("no empty spot in the frame");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn editor_in_a_real_browser() {
    let chromium = tool("NEEDLE_CHROMIUM", "/usr/bin/chromium");
    let driver = tool("NEEDLE_CHROMEDRIVER", "/usr/bin/chromedriver");
    let tmp = tempfile::tempdir().unwrap();
    let home = tmp.path().join("home");
    let o = needle(&home, &["import", fixture().to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));

    let (_server, url) = start_server(&home);
    let (_driver, driver_url) = start_chromedriver(&driver);
    let c = browser(&driver_url, &chromium, &tmp.path().join("profile")).await;
    let store = Store::open(&home.join("needle.db")).await.unwrap();
    let frame = store.list_images(&Default::default()).await.unwrap()[0].clone();
    let (w, h) = (frame.width as f64, frame.height as f64);
    let start = store.frame_labels(frame.id).await.unwrap();
    let n0 = start.labels.len();
    let saves = |events: Vec<needle::store::EventRow>| {
        events
            .into_iter()
            .filter(|e| e.kind == "frame.save" && e.subject == format!("image:{}", frame.id))
            .count()
    };
    let saves_before = saves(store.events(10_000, None).await.unwrap());

    let result = std::panic::AssertUnwindSafe(async {
        open_editor(&c, &url, frame.id).await;
        let html = c.find(Locator::Css("html")).await.unwrap();
        assert_eq!(html.attr("data-js-errors").await.unwrap(), None);
        let before = circles(&c).await;
        assert_eq!(before.len(), n0);
        let radius = before
            .iter()
            .map(|c| c["radius"].as_f64().unwrap())
            .fold(10.0, f64::max);
        let (x, y) = empty_spot(&before, w, h, radius + 4.0);

        // Click: a new circle of the current class where the click was.
        pointer(&c, &[("down", x, y), ("up", x, y)]).await;
        let now = circles(&c).await;
        assert_eq!(now.len(), n0 + 1, "{now:?}");
        assert!(near(&now[n0], x, y), "{:?} vs ({x}, {y})", now[n0]);

        // Drag it.
        pointer(
            &c,
            &[
                ("down", x, y),
                ("move", x + 15.0, y + 10.0),
                ("up", x + 30.0, y + 20.0),
            ],
        )
        .await;
        let now = circles(&c).await;
        assert_eq!(now.len(), n0 + 1);
        assert!(near(&now[n0], x + 30.0, y + 20.0), "{:?}", now[n0]);

        // Undo puts it back, redo moves it again; undo twice removes it.
        keys(&c, &(Key::Control + "z")).await;
        assert!(near(&circles(&c).await[n0], x, y));
        let redo = format!("{}{}z", char::from(Key::Control), char::from(Key::Shift));
        keys(&c, &redo).await;
        assert!(near(&circles(&c).await[n0], x + 30.0, y + 20.0));
        keys(&c, &(Key::Control + "z")).await;
        keys(&c, &(Key::Control + "z")).await;
        assert_eq!(circles(&c).await.len(), n0);
        keys(&c, &redo).await;
        keys(&c, &redo).await;
        assert!(near(&circles(&c).await[n0], x + 30.0, y + 20.0));

        // S saves; the page says so.
        keys(&c, "s").await;
        wait_until("the save", || async {
            let m = c.find(Locator::Css("#message")).await.unwrap();
            m.text().await.unwrap().starts_with("Saved")
        })
        .await;

        // Reload: the circle is there, and in SQLite.
        c.refresh().await.unwrap();
        open_editor(&c, &url, frame.id).await;
        let reloaded = circles(&c).await;
        assert_eq!(reloaded.len(), n0 + 1);
        assert!(reloaded.iter().any(|p| near(p, x + 30.0, y + 20.0)));
        let saved = store.frame_labels(frame.id).await.unwrap();
        assert_eq!(saved.labels.len(), n0 + 1);
        assert_eq!(saved.label_state, LabelState::Confirmed);
        assert!(saved.labels_version > start.labels_version);
        let mine = saved
            .labels
            .iter()
            .find(|l| (l.x - (x + 30.0)).abs() < 2.5 && (l.y - (y + 20.0)).abs() < 2.5)
            .expect("the dragged circle in the database");
        assert_eq!(mine.origin, Origin::Web);

        // The screenshot for the README.
        let out = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/test-output");
        std::fs::create_dir_all(&out).unwrap();
        std::fs::write(out.join("editor.png"), c.screenshot().await.unwrap()).unwrap();

        // A second window opens the same frame at the same version.
        let first = c.window().await.unwrap();
        let second = c.new_window(false).await.unwrap().handle;
        c.switch_to_window(second.clone()).await.unwrap();
        open_editor(&c, &url, frame.id).await;
        // The first window changes the frame and saves.
        c.switch_to_window(first.clone()).await.unwrap();
        pointer(
            &c,
            &[("down", x + 30.0, y + 20.0), ("up", x + 30.0, y + 20.0)],
        )
        .await;
        keys(&c, &Key::Delete.to_string()).await;
        assert_eq!(circles(&c).await.len(), n0);
        keys(&c, "s").await;
        wait_until("the first window's save", || async {
            let m = c.find(Locator::Css("#message")).await.unwrap();
            m.text().await.unwrap().starts_with("Saved")
        })
        .await;
        let theirs = store.frame_labels(frame.id).await.unwrap();
        assert_eq!(theirs.labels.len(), n0);
        // The second window, still on the old version, adds a circle and saves: conflict.
        c.switch_to_window(second.clone()).await.unwrap();
        pointer(&c, &[("down", x, y), ("up", x, y)]).await;
        assert_eq!(circles(&c).await.len(), n0 + 2);
        keys(&c, "s").await;
        wait_until("the conflict", || async {
            let box_ = c.find(Locator::Css("#conflict")).await.unwrap();
            box_.attr("hidden").await.unwrap().is_none()
        })
        .await;
        let text = c
            .find(Locator::Css("#conflict-text"))
            .await
            .unwrap()
            .text()
            .await
            .unwrap();
        assert!(
            text.contains(&format!("version {}", theirs.labels_version)),
            "{text}"
        );
        // Nothing was overwritten, and this window still has its own circles.
        assert_eq!(
            store.frame_labels(frame.id).await.unwrap().labels_version,
            theirs.labels_version
        );
        assert_eq!(circles(&c).await.len(), n0 + 2);
        std::fs::write(out.join("conflict.png"), c.screenshot().await.unwrap()).unwrap();
        // Keep mine: saved on top of their version, on purpose.
        c.find(Locator::Css("#keep-mine"))
            .await
            .unwrap()
            .click()
            .await
            .unwrap();
        wait_until("the second save", || async {
            let m = c.find(Locator::Css("#message")).await.unwrap();
            m.text().await.unwrap().starts_with("Saved")
        })
        .await;
        let last = store.frame_labels(frame.id).await.unwrap();
        assert_eq!(last.labels.len(), n0 + 2);
        assert!(last.labels_version > theirs.labels_version);
        // Both saves are in the audit log.
        assert_eq!(
            saves(store.events(10_000, None).await.unwrap()) - saves_before,
            3
        );

        // Every page loads its scripts without an error or a CSP violation.
        for page in [
            "/frames",
            "/frames?order=confidence",
            "/live",
            "/prototypes",
            "/training",
            "/models",
        ] {
            c.goto(&format!("{url}{page}")).await.unwrap();
            tokio::time::sleep(Duration::from_millis(700)).await;
            let html = c.find(Locator::Css("html")).await.unwrap();
            for what in ["data-js-errors", "data-csp-violations"] {
                assert_eq!(html.attr(what).await.unwrap(), None, "{page}: {what}");
            }
            if page.starts_with("/frames") {
                let cards = c.find_all(Locator::Css("#frames li.card")).await.unwrap();
                assert_eq!(cards.len(), 30, "{page}");
            }
        }
    })
    .catch_unwind()
    .await;
    // Close the browser before the reapers end chromedriver and the server.
    let _ = c.close().await;
    if let Err(panic) = result {
        std::panic::resume_unwind(panic);
    }
}

/// Boxes `[x, y, w, h]` that overlap.
fn overlapping(boxes: &[Value]) -> Vec<(usize, usize)> {
    let b: Vec<[f64; 4]> = boxes
        .iter()
        .map(|v| {
            let a = v.as_array().unwrap();
            [0, 1, 2, 3].map(|i| a[i].as_f64().unwrap())
        })
        .collect();
    let mut out = Vec::new();
    for i in 0..b.len() {
        for j in i + 1..b.len() {
            let (p, q) = (b[i], b[j]);
            if p[0] < q[0] + q[2] && q[0] < p[0] + p[2] && p[1] < q[1] + q[3] && q[1] < p[1] + p[3]
            {
                out.push((i, j));
            }
        }
    }
    out
}

/// The live page in a real browser: the frame fills its panel, the labels of many found
/// parts never overlap, and the threshold slider sets the class's threshold in the home.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn live_page_in_a_real_browser() {
    let chromium = tool("NEEDLE_CHROMIUM", "/usr/bin/chromium");
    let driver = tool("NEEDLE_CHROMEDRIVER", "/usr/bin/chromedriver");
    let tmp = tempfile::tempdir().unwrap();
    let home = tmp.path().join("home");
    // One scene held (the bundled model serves it), so the page draws a frame that stays.
    let (_server, url) = start_server_with(&home, "synth:11@0");
    let addr = url.trim_start_matches("http://").to_string();
    let seq = wait_for("a live frame", Duration::from_secs(60), || {
        let (code, v) = request(&addr, "GET", "/api/live", None);
        (code == 200).then(|| v["seq"].as_u64()).flatten()
    });
    // Three classes from the same frame, each reporting every candidate (threshold 0): the
    // same parts found three times over, so three labels want every spot.
    let mut classes = Vec::new();
    for (k, name) in ["quad_washer_with_a_long_name", "Bracket", "M20"]
        .iter()
        .enumerate()
    {
        let (code, v) = request(
            &addr,
            "POST",
            "/api/prototypes/from-camera",
            Some(
                &json!({"class_name": name, "seq": seq,
                        "crop": {"x": 60 + 60 * k, "y": 70, "width": 60, "height": 60}})
                .to_string(),
            ),
        );
        assert_eq!(code, 201, "{v}");
        let class = v["class_id"].as_i64().unwrap();
        let (code, v) = request(
            &addr,
            "PUT",
            &format!("/api/classes/{class}/threshold"),
            Some(r#"{"threshold": 0.0}"#),
        );
        assert_eq!(code, 200, "{v}");
        classes.push(class);
    }
    let class = classes[0];

    let (_driver, driver_url) = start_chromedriver(&driver);
    let c = browser(&driver_url, &chromium, &tmp.path().join("profile")).await;
    let result = std::panic::AssertUnwindSafe(async {
        c.goto(&format!("{url}/live")).await.unwrap();
        let t0 = Instant::now();
        let labels = loop {
            let canvas = c.find(Locator::Css("#live-canvas")).await.unwrap();
            let labels = canvas
                .attr("data-labels")
                .await
                .unwrap()
                .and_then(|s| serde_json::from_str::<Vec<Value>>(&s).ok())
                .unwrap_or_default();
            if labels.len() >= 3 {
                break labels;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "no live frame with three labels: {labels:?}"
            );
            tokio::time::sleep(Duration::from_millis(200)).await;
        };
        assert!(overlapping(&labels).is_empty(), "{labels:?}");
        // The frame fills the stage's width, or the height the window leaves it (the stage
        // is at most 100vh - 90px high), and never more.
        let fit = c
            .execute(
                "const c = document.getElementById('live-canvas'); const s = c.parentElement; \
                 const top = s.getBoundingClientRect().top; \
                 const room = Math.min(innerHeight - top - 16, innerHeight - 94); \
                 return [c.width / (s.clientWidth - 4), c.height / room];",
                vec![],
            )
            .await
            .unwrap();
        let (wide, tall) = (fit[0].as_f64().unwrap(), fit[1].as_f64().unwrap());
        assert!(
            wide > 0.97 || tall > 0.97,
            "the frame fills {wide:.2} of the width, {tall:.2} of the height"
        );
        assert!(wide <= 1.01 && tall <= 1.01, "{wide} {tall}");
        std::fs::write(
            std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("live-page.png"),
            c.screenshot().await.unwrap(),
        )
        .unwrap();
        // The slider: the class's threshold, kept in the home.
        c.execute(
            "const s = document.querySelector('#thresholds input[type=range]'); \
             s.value = '0.35'; s.dispatchEvent(new Event('change'));",
            vec![],
        )
        .await
        .unwrap();
        wait_until("the slider's save", || async {
            let (_, v) = request(&addr, "GET", "/api/classes", None);
            v.as_array()
                .and_then(|a| a.iter().find(|x| x["id"].as_i64() == Some(class)).cloned())
                .is_some_and(|x| (x["threshold"].as_f64().unwrap_or(-1.0) - 0.35).abs() < 1e-6)
        })
        .await;
        let html = c.find(Locator::Css("html")).await.unwrap();
        for what in ["data-js-errors", "data-csp-violations"] {
            assert_eq!(html.attr(what).await.unwrap(), None, "{what}");
        }
    })
    .catch_unwind()
    .await;
    let _ = c.close().await;
    if let Err(panic) = result {
        std::panic::resume_unwind(panic);
    }
}
