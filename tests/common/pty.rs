//! A real pseudo-terminal for the tests that drive the terminal app (`tests/tui.rs`, the
//! README's own flow in `tests/readme_flow.rs`), and the small HTTP waits they share.

use std::fs::File;
use std::io::{Read, Write};
use std::os::fd::{AsRawFd, FromRawFd};
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::{bin, http};

/// A child process on the slave side of a pseudo-terminal; what it writes is kept raw and
/// parsed into a screen.
pub struct Pty {
    pub master: File,
    pub slave: File,
    pub child: Child,
    pub raw: Arc<Mutex<Vec<u8>>>,
    pub screen: Arc<Mutex<vt100::Parser>>,
}

/// `needle --home HOME ARGS` in a pseudo-terminal, run from the source tree.
pub fn spawn_in_pty(
    home: &Path,
    args: &[&str],
    envs: &[(&str, &str)],
    cols: u16,
    rows: u16,
) -> Pty {
    let mut all = vec!["--home", home.to_str().expect("a UTF-8 home")];
    all.extend_from_slice(args);
    spawn_in_pty_at(
        Path::new(env!("CARGO_MANIFEST_DIR")),
        &all,
        envs,
        cols,
        rows,
    )
}

/// `needle ARGS` in a pseudo-terminal, run from `dir`, with no `NEEDLE_HOME`: the home is
/// what the arguments say, else the default `./needle-home` under `dir`.
pub fn spawn_in_pty_at(
    dir: &Path,
    args: &[&str],
    envs: &[(&str, &str)],
    cols: u16,
    rows: u16,
) -> Pty {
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
    cmd.args(args)
        .current_dir(dir)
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
    pub fn contents(&self) -> String {
        self.screen.lock().unwrap().screen().contents()
    }

    pub fn wait_for(&mut self, text: &str, timeout: Duration) {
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

    pub fn send(&mut self, bytes: &[u8]) {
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

pub fn find_last(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).rposition(|w| w == needle)
}

/// The alternate screen was left and the cursor shown after it was entered, and the line
/// discipline is back in cooked mode with echo.
pub fn assert_restored(pty: &Pty) {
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

pub fn wait_exit(pty: &mut Pty) -> std::process::ExitStatus {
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

/// GET until the answer is a 200 (the camera's first frame takes a moment).
pub fn http_get_ok(addr: &str, path: &str) -> String {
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
pub fn web_addr(text: &str) -> Option<String> {
    let at = text.find("http://127.0.0.1:")? + "http://".len();
    let rest = &text[at..];
    let end = rest
        .find(|c: char| !(c.is_ascii_digit() || c == '.' || c == ':'))
        .unwrap_or(rest.len());
    Some(rest[..end].to_string())
}
