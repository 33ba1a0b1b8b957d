//! Helpers for the integration tests: they drive the real `needle` binary in a temp dir.
#![allow(dead_code)]

pub mod pty;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_needle"))
}

pub fn needle(home: &Path, args: &[&str]) -> Output {
    Command::new(bin())
        .arg("--home")
        .arg(home)
        .args(args)
        .env_remove("NEEDLE_HOME")
        .env("RUST_LOG", "warn")
        .output()
        .expect("run needle")
}

/// [`needle`] with more environment, run from `dir` (`NEEDLE_BUNDLED=off`: no bundled
/// model; another folder: nothing relative to the source tree).
pub fn needle_in(dir: &Path, home: &Path, args: &[&str], envs: &[(&str, &str)]) -> Output {
    Command::new(bin())
        .current_dir(dir)
        .arg("--home")
        .arg(home)
        .args(args)
        .env_remove("NEEDLE_HOME")
        .env("RUST_LOG", "warn")
        .envs(envs.iter().copied())
        .output()
        .expect("run needle")
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Asserts a failure with `code` whose stderr is one clear line without a panic trace.
pub fn assert_clean_failure(o: &Output, code: i32, needle_text: &str) {
    let err = stderr(o);
    assert_eq!(o.status.code(), Some(code), "stderr: {err}");
    assert!(
        err.contains(needle_text),
        "expected {needle_text:?} in {err:?}"
    );
    assert!(
        !err.contains("panicked") && !err.contains("RUST_BACKTRACE"),
        "{err}"
    );
    assert!(err.trim().lines().count() <= 2, "not one clear line: {err}");
}

/// The committed fixture: about 20 small synthetic scenes.
pub fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("datasets/fixture")
}

pub fn sha256_file(p: &Path) -> String {
    needle::data::sha256_hex(&std::fs::read(p).unwrap())
}

/// One HTTP/1.1 request; returns the status code and the body.
pub fn http(addr: &str, head: &str) -> (u16, String) {
    let mut s = TcpStream::connect(addr).unwrap();
    write!(s, "{head}Host: {addr}\r\nConnection: close\r\n\r\n").unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    let code = out[9..12].parse().unwrap();
    let body = out
        .split_once("\r\n\r\n")
        .map(|x| x.1)
        .unwrap_or("")
        .to_string();
    (code, body)
}

/// One HTTP/1.1 request with a JSON body; returns the status code and the JSON answer
/// (`Null` when the body is not JSON).
pub fn request(
    addr: &str,
    method: &str,
    path: &str,
    body: Option<&str>,
) -> (u16, serde_json::Value) {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(std::time::Duration::from_secs(120)))
        .unwrap();
    let body = body.unwrap_or("");
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\
         Content-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    )
    .unwrap();
    let mut out = Vec::new();
    s.read_to_end(&mut out).unwrap();
    let out = String::from_utf8_lossy(&out).into_owned();
    let code = out[9..12].parse().unwrap();
    let text = out.split_once("\r\n\r\n").map(|x| x.1).unwrap_or("");
    (
        code,
        serde_json::from_str(text).unwrap_or(serde_json::Value::Null),
    )
}

/// Polls `f` every 50 ms until it gives a value; fails the test after `limit`.
pub fn wait_for<T>(what: &str, limit: std::time::Duration, mut f: impl FnMut() -> Option<T>) -> T {
    let t0 = std::time::Instant::now();
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(t0.elapsed() < limit, "timed out waiting for {what}");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
}
