//! The terminal app in a real pseudo-terminal: `needle tui` on a fresh home with the
//! bundled model shows the live screen, captures a prototype from the keyboard, quits with
//! exit code 0 and leaves the terminal as it found it (main screen, cursor shown, cooked
//! mode); the prototype is in the workspace's SQLite file.

mod common;

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::pty::*;
use common::*;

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
