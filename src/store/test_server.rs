//! A PostgreSQL server for needle's tests (the store's own and the plant's integration
//! tests), hidden from the documentation: test support, never used by needle itself.
//!
//! `NEEDLE_TEST_POSTGRES=postgres://user@host:port/db` names a server (a role that may
//! create databases): it must answer, or the tests fail. Without it, one is started for
//! this test process: `initdb` into a temporary folder (as the `postgres` user when the
//! tests run as root, since PostgreSQL refuses root) and `postgres` on a free loopback
//! port, which dies with the process. When neither works (PostgreSQL is not installed),
//! [`database`] returns `None` and says once, on the real stderr, why the tests that need
//! it are skipped. Each caller gets a fresh database on that server.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// The environment variable that names a server for the tests.
pub const ENV: &str = "NEEDLE_TEST_POSTGRES";

struct Server {
    /// A URL without a database name: `postgres://needle@127.0.0.1:PORT`.
    base: String,
    /// The database the admin connection uses.
    admin_db: String,
}

static SERVER: OnceLock<Result<Server, String>> = OnceLock::new();
static SAID: OnceLock<()> = OnceLock::new();
static COUNT: AtomicUsize = AtomicUsize::new(0);

/// A fresh, empty database on the test server, as a URL; `None` (after saying why, once)
/// when no server can be had. Blocking: call it from any thread, inside a runtime or not.
pub fn database(tag: &str) -> Option<String> {
    let server = match SERVER.get_or_init(start) {
        Ok(s) => s,
        Err(why) => {
            if std::env::var_os(ENV).is_some() {
                panic!("{ENV} is set but its server cannot be used: {why}");
            }
            SAID.get_or_init(|| {
                // Straight to stderr: the test harness captures `eprintln!`.
                let _ = writeln!(
                    std::io::stderr(),
                    "note: skipping the PostgreSQL tests: {why} (install PostgreSQL, or set {ENV}=postgres://... to use a server)"
                );
            });
            return None;
        }
    };
    let tag: String = tag
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else {
                '_'
            }
        })
        .take(30)
        .collect();
    let name = format!(
        "needle_{tag}_{}_{}",
        std::process::id(),
        COUNT.fetch_add(1, Ordering::Relaxed)
    );
    let admin = format!("{}/{}", server.base, server.admin_db);
    let create = name.clone();
    let r = std::thread::spawn(move || {
        block_on(async move {
            use sqlx::{Connection, Executor};
            let deadline = Instant::now() + Duration::from_secs(30);
            loop {
                let attempt = async {
                    let mut c = sqlx::PgConnection::connect(&admin).await?;
                    c.execute(sqlx::AssertSqlSafe(format!("CREATE DATABASE \"{create}\"")))
                        .await?;
                    c.close().await
                };
                match attempt.await {
                    Ok(()) => return Ok(()),
                    // A server still starting up refuses connections for a moment.
                    Err(e) if Instant::now() < deadline => {
                        let _ = e;
                        tokio::time::sleep(Duration::from_millis(200)).await;
                    }
                    Err(e) => return Err(e.to_string()),
                }
            }
        })
    })
    .join()
    .unwrap_or_else(|_| Err("the thread creating the database failed".into()));
    if let Err(e) = r {
        panic!("the test server does not create a database: {e}");
    }
    Some(format!("{}/{name}", server.base))
}

fn block_on<F: std::future::Future>(f: F) -> F::Output {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("a runtime for the test server")
        .block_on(f)
}

fn start() -> Result<Server, String> {
    if let Ok(url) = std::env::var(ENV) {
        return from_url(&url);
    }
    start_own()
}

/// `postgres://user:pw@host:port/db` → base `postgres://user:pw@host:port`, admin db `db`.
fn from_url(url: &str) -> Result<Server, String> {
    let rest = url
        .split_once("://")
        .map(|x| x.1)
        .ok_or_else(|| format!("{ENV}={url:?} is not a postgres:// URL"))?;
    let (host, db) = match rest.split_once('/') {
        Some((h, d)) if !d.is_empty() => (h, d.split('?').next().unwrap_or("postgres")),
        Some((h, _)) => (h, "postgres"),
        None => (rest, "postgres"),
    };
    let scheme = url.split_once("://").map(|x| x.0).unwrap_or("postgres");
    Ok(Server {
        base: format!("{scheme}://{host}"),
        admin_db: db.to_string(),
    })
}

fn start_own() -> Result<Server, String> {
    let bin = find_bin().ok_or("no PostgreSQL server programs (initdb) were found")?;
    let root = std::env::temp_dir();
    remove_stale(&root);
    let dir = root.join(format!("needle-pg-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
    let user = run_as();
    if let Some((uid, gid)) = user {
        chown(&dir, uid, gid)?;
    }
    let data = dir.join("data");
    let out = as_user(Command::new(bin.join("initdb")), user)
        .args(["-U", "needle", "-A", "trust", "-E", "UTF8", "--no-sync"])
        .arg("--locale=C")
        .arg("-D")
        .arg(&data)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("cannot run initdb: {e}"))?;
    if !out.status.success() {
        return Err(format!(
            "initdb failed: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    let port = free_port()?;
    let log = std::fs::File::create(dir.join("server.log"))
        .map_err(|e| format!("cannot create the server log: {e}"))?;
    if let Some((uid, gid)) = user {
        chown(&dir.join("server.log"), uid, gid)?;
    }
    let mut cmd = as_user(Command::new(bin.join("postgres")), user);
    cmd.arg("-D")
        .arg(&data)
        .args(["-p", &port.to_string(), "-k"])
        .arg(&dir)
        .args(["-c", "listen_addresses=127.0.0.1"])
        .args(["-c", "max_connections=400"])
        .args(["-c", "shared_buffers=32MB"])
        // A throwaway server: durability costs time and proves nothing here.
        .args(["-c", "fsync=off", "-c", "synchronous_commit=off"])
        .args(["-c", "full_page_writes=off"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(log);
    // The server must die with this process, however it ends: the parent-death signal,
    // from a thread that lives as long as the process (the signal follows the thread that
    // spawned the child, and test threads come and go).
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::Builder::new()
        .name("needle-test-postgres".into())
        .spawn(move || {
            // SAFETY: only async-signal-safe calls between fork and exec.
            unsafe {
                use std::os::unix::process::CommandExt;
                cmd.pre_exec(|| {
                    libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGQUIT);
                    Ok(())
                });
            }
            match cmd.spawn() {
                Ok(mut child) => {
                    let _ = tx.send(Ok(()));
                    let _ = child.wait();
                }
                Err(e) => {
                    let _ = tx.send(Err(format!("cannot start postgres: {e}")));
                }
            }
        })
        .map_err(|e| format!("cannot start a thread: {e}"))?;
    rx.recv()
        .map_err(|_| "the server thread ended".to_string())??;
    // Wait until it accepts connections (creating the first database retries too).
    let t0 = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        if t0.elapsed() > Duration::from_secs(30) {
            let log = std::fs::read_to_string(dir.join("server.log")).unwrap_or_default();
            return Err(format!("postgres did not start: {}", log.trim()));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    Ok(Server {
        base: format!("postgres://needle@127.0.0.1:{port}"),
        admin_db: "postgres".into(),
    })
}

/// The folder of `initdb` and `postgres`: on PATH, else Debian's newest
/// `/usr/lib/postgresql/N/bin`.
fn find_bin() -> Option<PathBuf> {
    if let Some(path) = std::env::var_os("PATH") {
        for d in std::env::split_paths(&path) {
            if d.join("initdb").is_file() && d.join("postgres").is_file() {
                return Some(d);
            }
        }
    }
    let mut versions: Vec<(u32, PathBuf)> = std::fs::read_dir("/usr/lib/postgresql")
        .ok()?
        .flatten()
        .filter_map(|e| {
            let v = e.file_name().to_string_lossy().parse::<u32>().ok()?;
            let bin = e.path().join("bin");
            bin.join("initdb").is_file().then_some((v, bin))
        })
        .collect();
    versions.sort();
    versions.pop().map(|v| v.1)
}

/// PostgreSQL refuses to run as root: as root, the `postgres` user runs it.
fn run_as() -> Option<(u32, u32)> {
    // SAFETY: plain libc calls; getpwnam's result is read at once.
    unsafe {
        if libc::geteuid() != 0 {
            return None;
        }
        let pw = libc::getpwnam(c"postgres".as_ptr());
        if pw.is_null() {
            return None;
        }
        Some(((*pw).pw_uid, (*pw).pw_gid))
    }
}

fn as_user(mut cmd: Command, user: Option<(u32, u32)>) -> Command {
    if let Some((uid, gid)) = user {
        use std::os::unix::process::CommandExt;
        cmd.uid(uid).gid(gid);
        // Its own home would be root's: PostgreSQL needs none.
        cmd.env("HOME", "/tmp");
    }
    cmd
}

fn chown(p: &Path, uid: u32, gid: u32) -> Result<(), String> {
    std::os::unix::fs::chown(p, Some(uid), Some(gid))
        .map_err(|e| format!("cannot hand {} to the postgres user: {e}", p.display()))
}

fn free_port() -> Result<u16, String> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").map_err(|e| e.to_string())?;
    Ok(l.local_addr().map_err(|e| e.to_string())?.port())
}

/// Folders of earlier test processes that are gone (their server died with them).
fn remove_stale(root: &Path) {
    for e in std::fs::read_dir(root).into_iter().flatten().flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = name
            .strip_prefix("needle-pg-")
            .and_then(|p| p.split('-').next()?.parse::<i32>().ok())
        else {
            continue;
        };
        // SAFETY: signal 0 only asks whether the process exists.
        let alive = unsafe { libc::kill(pid, 0) == 0 };
        if !alive {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
}

/// A PostgreSQL server of one test's (or one harness section's) own, which it may kill -9
/// and start again on the same port and data: the plant's fault tests and the reliability
/// harness's outage and partition sections. Never the shared server of [`ENV`], which
/// other tests use at the same time. It listens on 127.0.0.1 and on `extra_listen` (a
/// veth address for a worker in its own network namespace), trusting every address: a
/// throw-away server on this machine only.
pub struct OwnServer {
    bin: PathBuf,
    dir: PathBuf,
    user: Option<(u32, u32)>,
    pub port: u16,
    listen: String,
    child: Option<std::process::Child>,
}

impl OwnServer {
    /// `initdb` and a started server; `Err` (why) when PostgreSQL is not installed.
    pub fn start(extra_listen: Option<&str>) -> Result<OwnServer, String> {
        let bin = find_bin().ok_or("no PostgreSQL server programs (initdb) were found")?;
        let root = std::env::temp_dir();
        remove_stale(&root);
        static SEQ: AtomicUsize = AtomicUsize::new(0);
        let dir = root.join(format!(
            "needle-pg-{}-own{}",
            std::process::id(),
            SEQ.fetch_add(1, Ordering::Relaxed)
        ));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir)
            .map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
        let user = run_as();
        if let Some((uid, gid)) = user {
            chown(&dir, uid, gid)?;
        }
        let out = as_user(Command::new(bin.join("initdb")), user)
            .args(["-U", "needle", "-A", "trust", "-E", "UTF8", "--no-sync"])
            .arg("--locale=C")
            .arg("-D")
            .arg(dir.join("data"))
            .stdin(Stdio::null())
            .output()
            .map_err(|e| format!("cannot run initdb: {e}"))?;
        if !out.status.success() {
            return Err(format!(
                "initdb failed: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            ));
        }
        // Trust for the namespace's addresses too (initdb trusts loopback only).
        let hba = dir.join("data/pg_hba.conf");
        let mut h = std::fs::OpenOptions::new()
            .append(true)
            .open(&hba)
            .map_err(|e| format!("cannot open {}: {e}", hba.display()))?;
        writeln!(h, "host all all 0.0.0.0/0 trust").map_err(|e| e.to_string())?;
        let listen = match extra_listen {
            Some(a) => format!("127.0.0.1,{a}"),
            None => "127.0.0.1".to_string(),
        };
        let mut s = OwnServer {
            bin,
            dir,
            user,
            port: free_port()?,
            listen,
            child: None,
        };
        s.restart()?;
        Ok(s)
    }

    /// `postgres://needle@HOST:PORT/DB`.
    pub fn url(&self, host: &str, db: &str) -> String {
        format!("postgres://needle@{host}:{}/{db}", self.port)
    }

    /// A new empty database; its loopback URL.
    pub fn create_database(&self, name: &str) -> Result<String, String> {
        let admin = self.url("127.0.0.1", "postgres");
        let create = name.to_string();
        std::thread::spawn(move || {
            block_on(async move {
                use sqlx::{Connection, Executor};
                let mut c = sqlx::PgConnection::connect(&admin).await?;
                c.execute(sqlx::AssertSqlSafe(format!("CREATE DATABASE \"{create}\"")))
                    .await?;
                c.close().await
            })
        })
        .join()
        .map_err(|_| "creating the database panicked".to_string())?
        .map_err(|e| format!("cannot create database {name}: {e}"))?;
        Ok(self.url("127.0.0.1", name))
    }

    /// SIGKILL to the postmaster (its backends notice and exit), and reaped.
    pub fn kill9(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    pub fn running(&self) -> bool {
        self.child.is_some()
    }

    /// Starts the server again on its data and port (after `kill9`: crash recovery first;
    /// retried while the killed server's backends still hold its shared memory), and waits
    /// until it accepts connections.
    pub fn restart(&mut self) -> Result<(), String> {
        self.kill9();
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let log = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(self.dir.join("server.log"))
                .map_err(|e| format!("cannot open the server log: {e}"))?;
            if let Some((uid, gid)) = self.user {
                chown(&self.dir.join("server.log"), uid, gid)?;
            }
            let mut cmd = as_user(Command::new(self.bin.join("postgres")), self.user);
            cmd.arg("-D")
                .arg(self.dir.join("data"))
                .args(["-p", &self.port.to_string(), "-k"])
                .arg(&self.dir)
                .args(["-c", &format!("listen_addresses={}", self.listen)])
                .args(["-c", "max_connections=200"])
                .args(["-c", "shared_buffers=16MB"])
                // Durable commits: the outage section counts acknowledged saves lost
                // across kill -9, which fsync=off would make meaningless.
                .args(["-c", "fsync=on", "-c", "synchronous_commit=on"])
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(log);
            // SAFETY: only async-signal-safe calls between fork and exec.
            unsafe {
                use std::os::unix::process::CommandExt;
                cmd.pre_exec(|| {
                    libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
                    Ok(())
                });
            }
            let mut child = cmd
                .spawn()
                .map_err(|e| format!("cannot start postgres: {e}"))?;
            // Accepting connections, or exited (its shared memory still held): again.
            loop {
                if let Ok(Some(_)) = child.try_wait() {
                    break;
                }
                if std::net::TcpStream::connect(("127.0.0.1", self.port)).is_ok() && self.answers()
                {
                    self.child = Some(child);
                    return Ok(());
                }
                if Instant::now() > deadline {
                    let _ = child.kill();
                    let _ = child.wait();
                    return Err(format!("postgres did not start again: {}", self.log_tail()));
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            if Instant::now() > deadline {
                return Err(format!("postgres did not start again: {}", self.log_tail()));
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Whether it answers a query (past "the database system is starting up").
    fn answers(&self) -> bool {
        let admin = self.url("127.0.0.1", "postgres");
        std::thread::spawn(move || {
            block_on(async move {
                use sqlx::Connection;
                match sqlx::PgConnection::connect(&admin).await {
                    Ok(c) => c.close().await.is_ok(),
                    Err(_) => false,
                }
            })
        })
        .join()
        .unwrap_or(false)
    }

    fn log_tail(&self) -> String {
        let s = std::fs::read_to_string(self.dir.join("server.log")).unwrap_or_default();
        let lines: Vec<&str> = s.lines().rev().take(4).collect();
        lines.into_iter().rev().collect::<Vec<_>>().join(" | ")
    }
}

impl Drop for OwnServer {
    fn drop(&mut self) {
        self.kill9();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}
