//! The terminal app in a real pseudo-terminal: `needle tui` on a fresh home with the
//! bundled model shows the live screen, captures a prototype from the keyboard, quits with
//! exit code 0 and leaves the terminal as it found it (main screen, cursor shown, cooked
//! mode); the prototype is in the workspace's SQLite file.

mod common;

use std::fs::File;
use std::io::{Read, Write};
use std::os::fd::{AsRawFd, FromRawFd};
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::*;

/// A child process on the slave side of a pseudo-terminal; what it writes is kept raw and
/// parsed into a screen.
struct Pty {
    master: File,
    slave: File,
    child: Child,
    raw: Arc<Mutex<Vec<u8>>>,
    screen: Arc<Mutex<vt100::Parser>>,
}

fn spawn_in_pty(home: &Path, args: &[&str], envs: &[(&str, &str)], cols: u16, rows: u16) -> Pty {
    let (mut m, mut s) = (-1, -1);
    let ws = libc::winsize {
        ws_row: rows,
        ws_col: cols,
        ws_xpixel: 0,
        ws_ypixel: 0,
    };
    // SAFETY: openpty writes two descriptors into the given ints; the rest are null/valid.
    let rc = unsafe { libc::openpty(&mut m, &mut s, std::ptr::null_mut(), std::ptr::null(), &ws) };
    assert_eq!(rc, 0, "openpty failed");
    // SAFETY: both descriptors are fresh and owned from here on.
    let (master, slave) = unsafe { (File::from_raw_fd(m), File::from_raw_fd(s)) };
    let mut cmd = Command::new(bin());
    cmd.arg("--home")
        .arg(home)
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .env_remove("NEEDLE_HOME")
        .env("RUST_LOG", "warn")
        .env("TERM", "xterm-256color")
        .envs(envs.iter().copied())
        .stdin(Stdio::from(slave.try_clone().unwrap()))
        .stdout(Stdio::from(slave.try_clone().unwrap()))
        .stderr(Stdio::from(slave.try_clone().unwrap()));
    // SAFETY: only async-signal-safe calls between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            if libc::setsid() < 0 {
                return Err(std::io::Error::last_os_error());
            }
            if libc::ioctl(0, libc::TIOCSCTTY as _, 0) < 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let child = cmd.spawn().expect("start needle tui");
    let raw = Arc::new(Mutex::new(Vec::new()));
    let screen = Arc::new(Mutex::new(vt100::Parser::new(
        rows.try_into().unwrap(),
        cols.try_into().unwrap(),
        0,
    )));
    let mut reader = master.try_clone().unwrap();
    let (r2, s2) = (raw.clone(), screen.clone());
    std::thread::spawn(move || {
        let mut buf = [0u8; 8192];
        while let Ok(n) = reader.read(&mut buf) {
            if n == 0 {
                break;
            }
            r2.lock().unwrap().extend_from_slice(&buf[..n]);
            s2.lock().unwrap().process(&buf[..n]);
        }
    });
    Pty {
        master,
        slave,
        child,
        raw,
        screen,
    }
}

impl Pty {
    fn contents(&self) -> String {
        self.screen.lock().unwrap().screen().contents()
    }

    fn wait_for(&mut self, text: &str, timeout: Duration) {
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            if self.contents().contains(text) {
                return;
            }
            if let Ok(Some(st)) = self.child.try_wait() {
                panic!(
                    "needle tui exited ({st}) before showing {text:?}:\n{}",
                    self.contents()
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        panic!(
            "{text:?} did not appear within {timeout:?}; the screen:\n{}",
            self.contents()
        );
    }

    fn send(&mut self, bytes: &[u8]) {
        self.master.write_all(bytes).unwrap();
        self.master.flush().unwrap();
        std::thread::sleep(Duration::from_millis(120));
    }
}

impl Drop for Pty {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn find_last(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).rposition(|w| w == needle)
}

/// The alternate screen was left and the cursor shown after it was entered, and the line
/// discipline is back in cooked mode with echo.
fn assert_restored(pty: &Pty) {
    let raw = pty.raw.lock().unwrap().clone();
    let entered = find_last(&raw, b"\x1b[?1049h").expect("entered the alternate screen");
    let left = find_last(&raw, b"\x1b[?1049l").expect("left the alternate screen");
    let shown = find_last(&raw, b"\x1b[?25h").expect("showed the cursor");
    assert!(left > entered && shown > entered);
    // SAFETY: a zeroed termios is a valid out-parameter for tcgetattr.
    let mut t: libc::termios = unsafe { std::mem::zeroed() };
    assert_eq!(unsafe { libc::tcgetattr(pty.slave.as_raw_fd(), &mut t) }, 0);
    assert!(
        t.c_lflag & libc::ICANON != 0,
        "still in raw mode (no ICANON)"
    );
    assert!(t.c_lflag & libc::ECHO != 0, "still in raw mode (no ECHO)");
}

fn wait_exit(pty: &mut Pty) -> std::process::ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(st) = pty.child.try_wait().unwrap() {
            // Let the reader take the last bytes.
            std::thread::sleep(Duration::from_millis(200));
            return st;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "needle tui did not exit"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn a_panic_restores_the_terminal_before_its_one_line() {
    let home = tempfile::tempdir().unwrap();
    let mut pty = spawn_in_pty(
        home.path(),
        &["tui", "--graphics", "halfblocks"],
        &[("NEEDLE_TUI_TEST_PANIC", "1")],
        80,
        24,
    );
    let status = wait_exit(&mut pty);
    assert_eq!(status.code(), Some(101), "{status}");
    assert_restored(&pty);
    let raw = String::from_utf8_lossy(&pty.raw.lock().unwrap()).into_owned();
    // The hook restores first (the unwinding guard restores again later).
    let left = raw.find("\x1b[?1049l").unwrap();
    let msg = raw
        .rfind("needle: internal error: a deliberate panic")
        .expect(&raw);
    assert!(
        msg > left,
        "the message was printed on the alternate screen"
    );
    assert!(!raw.contains("RUST_BACKTRACE"), "{raw}");
}

#[test]
fn tui_captures_a_prototype_from_the_keyboard_and_restores_the_terminal() {
    let home = tempfile::tempdir().unwrap();
    let mut pty = spawn_in_pty(home.path(), &["tui", "--camera", "synth:7"], &[], 100, 30);
    let long = Duration::from_secs(90);
    pty.wait_for("1 Live", long);
    pty.wait_for("synthetic scenes, seed 7", long);
    // The first frame went through the bundled model: it has no prototype to look for yet.
    pty.wait_for("capture one first", long);
    pty.wait_for("bundled model", long);

    pty.send(b"c");
    pty.wait_for("Capture · frozen frame", long);
    pty.send(b"\x1b[C\x1b[C\x1b[B"); // right, right, down: move the box
    pty.send(b"\t"); // size mode
    pty.send(b"\x1b[A"); // taller
    pty.send(b"\r");
    pty.wait_for("class name:", long);
    pty.send(b"Widget");
    pty.wait_for("Widget", long);
    pty.send(b"\r");
    pty.wait_for("captured the prototype of Widget", long);
    // The live view looks for it at once.
    pty.wait_for("▶ ■ Widget", long);

    pty.send(b"q");
    let status = wait_exit(&mut pty);
    assert!(status.success(), "exit {status}:\n{}", pty.contents());
    std::thread::sleep(Duration::from_millis(200));

    assert_restored(&pty);

    // The prototype is in the workspace.
    let o = needle(home.path(), &["status", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let class = v["classes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == "Widget")
        .expect("class Widget stored");
    assert!(class["prototype_image_id"].as_i64().is_some(), "{class}");
    assert_eq!(v["images"], 1);
}

#[test]
fn tui_without_a_terminal_says_so() {
    let home = tempfile::tempdir().unwrap();
    let o = needle(home.path(), &["tui"]);
    assert_clean_failure(&o, 2, "needs a terminal");
    let o = needle(home.path(), &["tui", "--camera", "webcam"]);
    assert_clean_failure(&o, 2, "unknown camera");
    let o = needle(home.path(), &["tui", "--graphics", "ascii"]);
    assert_clean_failure(&o, 2, "unknown graphics mode");
}

/// GET until the answer is a 200 (the camera's first frame takes a moment).
fn http_get_ok(addr: &str, path: &str) -> String {
    let t0 = Instant::now();
    loop {
        let (code, body) = http(addr, &format!("GET {path} HTTP/1.1\r\n"));
        if code == 200 {
            return body;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "GET {path}: {code} {body}"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// `host:port` after "http://" in `text`.
fn web_addr(text: &str) -> Option<String> {
    let at = text.find("http://127.0.0.1:")? + "http://".len();
    let rest = &text[at..];
    let end = rest
        .find(|c: char| !(c.is_ascii_digit() || c == '.' || c == ':'))
        .unwrap_or(rest.len());
    Some(rest[..end].to_string())
}

#[test]
fn needle_alone_runs_the_terminal_app_and_the_web_page_on_one_engine() {
    let home = tempfile::tempdir().unwrap();
    // No subcommand: the embedded default.
    let mut pty = spawn_in_pty(home.path(), &[], &[], 140, 30);
    let long = Duration::from_secs(90);
    pty.wait_for("1 Live", long);
    pty.wait_for("synthetic scenes, seed 2019", long);
    pty.wait_for("web http://127.0.0.1:", long);
    let addr = web_addr(&pty.contents()).expect("the web address in the status bar");
    // The web page is served by the same process, and sees the same camera and model.
    let body = http_get_ok(&addr, "/api/live");
    let v: serde_json::Value = serde_json::from_str(&body).expect(&body);
    assert_eq!(v["camera"], "synthetic scenes, seed 2019", "{v}");
    let (code, body) = http(&addr, "GET /api/models HTTP/1.1\r\n");
    assert_eq!(code, 200, "{body}");
    assert!(body.contains("\"bundled_active\":true"), "{body}");
    let (code, _) = http(&addr, "GET / HTTP/1.1\r\n");
    assert!(code == 200 || code == 303, "{code}");

    pty.send(b"q");
    let st = wait_exit(&mut pty);
    assert!(st.success(), "exit {st}:\n{}", pty.contents());
    assert_restored(&pty);
    // The workspace is the SQLite file in the home.
    assert!(home.path().join("needle.db").is_file());
}

#[test]
fn needle_alone_without_a_terminal_serves_the_web_page_until_sigterm() {
    use std::io::BufRead;
    let home = tempfile::tempdir().unwrap();
    let child = Command::new(bin())
        .arg("--home")
        .arg(home.path())
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .env_remove("NEEDLE_HOME")
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // A failed assertion must not leave the server running.
    struct KillOnDrop(Child);
    impl Drop for KillOnDrop {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut guard = KillOnDrop(child);
    let child = &mut guard.0;
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr = web_addr(&line).expect(&line);
    assert!(line.contains("the web page only"), "{line}");
    http_get_ok(&addr, "/api/live");
    // SAFETY: signalling our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let t0 = Instant::now();
    let st = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "no exit after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(st.success(), "{st}");
}
