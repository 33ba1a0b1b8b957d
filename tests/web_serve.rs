//! `needle serve` from the command line: it prints where it serves, answers on loopback
//! without a token, requires the one given with --token, and refuses bad flags with one
//! clear line; a server killed in the middle of a promotion restarts with one active model.

mod common;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Child, Command, Stdio};

use common::*;

struct Reaper(Child);

impl Drop for Reaper {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn serve(home: &Path, extra: &[&str]) -> (Reaper, String, Vec<String>) {
    let mut child = Command::new(bin())
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .arg("--home")
        .arg(home)
        .args(["serve", "--addr", "127.0.0.1:0", "--camera", "none"])
        .args(extra)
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
    let mut more = Vec::new();
    if !extra.is_empty() {
        more.push(lines.next().unwrap().unwrap());
    }
    std::thread::spawn(move || for _ in lines.by_ref() {});
    (Reaper(child), addr, more)
}

#[test]
fn serve_on_loopback_with_and_without_a_token() {
    let tmp = tempfile::tempdir().unwrap();
    let (_s, addr, _) = serve(tmp.path(), &[]);
    let (code, body) = http(&addr, "GET /api/status HTTP/1.1\r\n");
    assert_eq!(code, 200, "{body}");
    assert!(body.contains("\"images\":0"), "{body}");
    let (code, _) = http(&addr, "GET /frames HTTP/1.1\r\n");
    assert_eq!(code, 200);
    let (code, body) = http(&addr, "GET /api/live HTTP/1.1\r\n");
    assert_eq!(code, 404);
    assert!(body.contains("no camera"), "{body}");
    // A foreign Host is refused even on loopback (DNS rebinding).
    let mut s = TcpStream::connect(&addr).unwrap();
    write!(
        s,
        "GET /api/status HTTP/1.1\r\nHost: evil.example\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    assert!(out.starts_with("HTTP/1.1 403"), "{out}");
    // SIGTERM stops it cleanly, even with an event stream open.
    let mut sse = TcpStream::connect(&addr).unwrap();
    write!(sse, "GET /api/events HTTP/1.1\r\nHost: {addr}\r\n\r\n").unwrap();
    let mut first = [0u8; 512];
    let n = sse.read(&mut first).unwrap();
    assert!(String::from_utf8_lossy(&first[..n]).contains("200 OK"));
    let mut child = _s;
    let pid = child.0.id() as libc::pid_t;
    assert_eq!(unsafe { libc::kill(pid, libc::SIGTERM) }, 0);
    let t0 = std::time::Instant::now();
    let status = loop {
        if let Some(st) = child.0.try_wait().unwrap() {
            break st;
        }
        assert!(
            t0.elapsed().as_secs() < 15,
            "needle serve did not stop on SIGTERM"
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    assert!(status.success(), "{status:?}");

    let token = "a-token-for-the-test-0123456789";
    let (_s, addr, more) = serve(tmp.path(), &["--token", token]);
    assert!(more[0].contains("access token"), "{more:?}");
    assert!(
        !more[0].contains(token),
        "the given token is echoed: {more:?}"
    );
    let (code, _) = http(&addr, "GET /api/status HTTP/1.1\r\n");
    assert_eq!(code, 401);
    let (code, _) = http(
        &addr,
        &format!("GET /api/status HTTP/1.1\r\nAuthorization: Bearer {token}\r\n"),
    );
    assert_eq!(code, 200);
}

#[test]
fn serve_refuses_bad_flags_in_one_line() {
    let tmp = tempfile::tempdir().unwrap();
    let o = needle(tmp.path(), &["serve", "--camera", "webcam"]);
    assert_clean_failure(&o, 2, "unknown camera");
    let o = needle(
        tmp.path(),
        &[
            "serve",
            "--addr",
            "127.0.0.1:0",
            "--camera",
            "none",
            "--token",
            "short",
        ],
    );
    assert_clean_failure(&o, 2, "token");
    let o = needle(tmp.path(), &["serve", "--addr", "not-an-address"]);
    assert_eq!(o.status.code(), Some(2));
}

/// The fault: the process dies (abort: no destructors, no flush, as SIGKILL) in the
/// middle of a promotion, after the store made the model active and before the in-memory
/// swap. On restart exactly one model is active and it loads.
#[test]
fn a_process_killed_during_a_promotion_restarts_with_one_active_model_that_loads() {
    let home = tempfile::tempdir().unwrap();
    let h = home.path();
    let fixture = concat!(env!("CARGO_MANIFEST_DIR"), "/datasets/fixture");
    assert!(needle(h, &["import", fixture]).status.success());
    for promote in ["always", "never"] {
        let o = needle(
            h,
            &[
                "train",
                "--preset",
                "tiny",
                "--iterations",
                "2",
                "--json",
                "--promote",
                promote,
            ],
        );
        assert!(o.status.success(), "{}", stderr(&o));
    }
    // Model 1 is active (the workspace's first); model 2 waits as a candidate.
    let mut child = Command::new(bin())
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .arg("--home")
        .arg(h)
        .args(["serve", "--addr", "127.0.0.1:0", "--camera", "none"])
        .env_remove("NEEDLE_HOME")
        .env_remove("NEEDLE_TOKEN")
        .env("RUST_LOG", "warn")
        .env("NEEDLE_TEST_CRASH", "after-store-promote")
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
    let mut reaper = Reaper(child);
    // The promotion kills the server: no answer comes back.
    let mut s = TcpStream::connect(&addr).unwrap();
    write!(
        s,
        "POST /api/models/2/promote HTTP/1.1\r\nHost: {addr}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut out = String::new();
    let _ = s.read_to_string(&mut out);
    assert!(!out.contains("200 OK"), "{out}");
    let t0 = std::time::Instant::now();
    loop {
        if let Some(st) = reaper.0.try_wait().unwrap() {
            assert!(!st.success(), "the server should have died: {st}");
            break;
        }
        assert!(t0.elapsed().as_secs() < 30, "the server did not die");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    // Restart: exactly one active model, the one the store promoted, and it loads.
    let o = needle(h, &["status", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let active: Vec<i64> = v["models"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|m| m["state"] == "active")
        .map(|m| m["id"].as_i64().unwrap())
        .collect();
    assert_eq!(active, vec![2], "{v}");
    let (_r, addr, _) = serve(h, &[]);
    let (code, body) = http(&addr, "GET /api/models HTTP/1.1\r\n");
    assert_eq!(code, 200, "{body}");
    let m: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(m["active_model_id"], 2, "{m}");
    assert_eq!(m["bundled_active"], false, "{m}");
}

/// `--require-token` on loopback: the home's token file is made the owner's only (the home
/// too), the token is asked for, and it never appears in what the server prints or logs,
/// even at the debug log level and after a login with it.
#[cfg(unix)]
#[test]
fn a_token_on_loopback_is_private_and_never_printed_or_logged() {
    use std::os::unix::fs::PermissionsExt;
    let tmp = tempfile::tempdir().unwrap();
    let home = tmp.path().join("home");
    let (out_log, err_log) = (tmp.path().join("stdout"), tmp.path().join("stderr"));
    let child = Command::new(bin())
        .arg("--home")
        .arg(&home)
        .args([
            "serve",
            "--addr",
            "127.0.0.1:0",
            "--camera",
            "none",
            "--require-token",
        ])
        .env_remove("NEEDLE_HOME")
        .env_remove("NEEDLE_TOKEN")
        .env("RUST_LOG", "debug")
        .stdout(Stdio::from(std::fs::File::create(&out_log).unwrap()))
        .stderr(Stdio::from(std::fs::File::create(&err_log).unwrap()))
        .spawn()
        .unwrap();
    let mut child = Reaper(child);
    // Its first line says where it serves (read from the file it writes to).
    let t0 = std::time::Instant::now();
    let addr = loop {
        let s = std::fs::read_to_string(&out_log).unwrap_or_default();
        let served = s
            .lines()
            .find_map(|l| l.strip_prefix("needle serves http://"));
        if let (Some(a), true) = (served, s.lines().count() >= 2) {
            break a.trim_end_matches('/').to_string();
        }
        assert!(child.0.try_wait().unwrap().is_none(), "serve exited: {s}");
        assert!(t0.elapsed().as_secs() < 60, "serve printed nothing: {s}");
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    let token_file = home.join("web-token");
    let token = std::fs::read_to_string(&token_file)
        .unwrap()
        .trim()
        .to_string();
    assert!(token.len() >= 16, "{token}");
    for (p, want) in [(&token_file, 0o600), (&home, 0o700)] {
        let mode = std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, want, "{}: {mode:o}", p.display());
    }
    let db = std::fs::metadata(home.join("needle.db"))
        .unwrap()
        .permissions()
        .mode();
    assert_eq!(db & 0o077, 0, "needle.db: {db:o}");
    // Loopback, and still the token is needed.
    assert_eq!(http(&addr, "GET /api/status HTTP/1.1\r\n").0, 401);
    let (code, _) = http(
        &addr,
        &format!("GET /api/status HTTP/1.1\r\nAuthorization: bearer {token}\r\n"),
    );
    assert_eq!(code, 200);
    // A browser's login with it, and a wrong one.
    for t in [token.as_str(), "not-the-token-at-all-0000"] {
        let body = format!("token={t}");
        let mut s = TcpStream::connect(&addr).unwrap();
        write!(
            s,
            "POST /login HTTP/1.1\r\nHost: {addr}\r\nOrigin: http://{addr}\r\nContent-Type: application/x-www-form-urlencoded\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
            body.len()
        )
        .unwrap();
        let mut resp = String::new();
        s.read_to_string(&mut resp).unwrap();
        assert!(
            !resp.contains(&token),
            "the answer carries the token: {resp}"
        );
        if t == token {
            assert!(resp.starts_with("HTTP/1.1 303"), "{resp}");
            assert!(resp.contains("needle_session="), "{resp}");
        } else {
            assert!(resp.starts_with("HTTP/1.1 401"), "{resp}");
        }
    }
    let _ = child.0.kill();
    let _ = child.0.wait();
    let (out, err) = (
        std::fs::read_to_string(&out_log).unwrap(),
        std::fs::read_to_string(&err_log).unwrap(),
    );
    assert!(out.contains("access token: in"), "{out}");
    assert!(!err.is_empty(), "nothing was logged at debug level");
    assert!(!out.contains(&token), "printed: {out}");
    assert!(!err.contains(&token), "logged: {err}");
}
