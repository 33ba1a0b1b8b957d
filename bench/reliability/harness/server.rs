//! `needle serve` as a child process: started on a free loopback port, its address read
//! from its first line, its stderr kept in a file (panics are looked for there), its
//! memory read from /proc, killed with SIGKILL or stopped when dropped.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

pub struct Server {
    pub child: Child,
    pub addr: String,
    pub home: PathBuf,
    log: PathBuf,
}

impl Server {
    /// Starts `needle serve --addr 127.0.0.1:0 --camera none EXTRA` on `home`.
    pub fn start(bin: &Path, home: &Path, extra: &[&str], bundled: bool) -> Server {
        Self::start_env(bin, home, extra, bundled, &[])
    }

    /// [`Server::start`] with more environment (a plant's `NEEDLE_STORE`, its lease).
    pub fn start_env(
        bin: &Path,
        home: &Path,
        extra: &[&str],
        bundled: bool,
        envs: &[(&str, &str)],
    ) -> Server {
        let log = home
            .parent()
            .unwrap_or(home)
            .join(format!("serve-{}.log", std::process::id()));
        let err = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log)
            .expect("the server's log file");
        let mut c = Command::new(bin);
        c.arg("--home")
            .arg(home)
            .args(["serve", "--addr", "127.0.0.1:0", "--camera", "none"])
            .args(extra)
            .env_remove("NEEDLE_HOME")
            .env_remove("NEEDLE_TOKEN")
            .env("RUST_LOG", "warn")
            .envs(envs.iter().copied())
            .stdout(Stdio::piped())
            .stderr(Stdio::from(err));
        if !bundled {
            c.env("NEEDLE_BUNDLED", "off");
        }
        let mut child = c.spawn().expect("start needle serve");
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        let first = lines
            .next()
            .and_then(|l| l.ok())
            .unwrap_or_else(|| panic!("needle serve printed nothing: {}", tail(&log)));
        let addr = first
            .strip_prefix("needle serves http://")
            .unwrap_or_else(|| panic!("unexpected first line: {first}"))
            .trim_end_matches('/')
            .to_string();
        std::thread::spawn(move || for _ in lines.by_ref() {});
        Server {
            child,
            addr,
            home: home.to_path_buf(),
            log,
        }
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// SIGKILL, and the process reaped.
    pub fn kill9(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    pub fn alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    /// A field of /proc/PID/status in kB (VmRSS now, VmHWM the peak).
    pub fn proc_kb(&self, field: &str) -> Option<u64> {
        let s = std::fs::read_to_string(format!("/proc/{}/status", self.pid())).ok()?;
        s.lines()
            .find(|l| l.starts_with(field))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse().ok())
    }

    /// What the server wrote to stderr so far.
    pub fn stderr(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Whether its stderr shows a panic or an internal error.
    pub fn panicked(&self) -> bool {
        let e = self.stderr();
        e.contains("panicked") || e.contains("internal error:")
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.kill9();
        let _ = std::fs::remove_file(&self.log);
    }
}

fn tail(p: &Path) -> String {
    let s = std::fs::read_to_string(p).unwrap_or_default();
    s.lines().rev().take(5).collect::<Vec<_>>().join(" | ")
}
