//! A home's disk fills up while it saves labels and trains: the home lives on a small
//! tmpfs mount of the section's own, a filler takes every free byte for a while, then
//! gives it back.
//! - every write during it fails with one clear line (HTTP 507 for a save), never a 500;
//! - nothing acknowledged before or during it is lost, and the SQLite file passes
//!   `integrity_check` afterwards;
//! - the station answers all along (its status, its segmentation of uploads), says
//!   "disk full" while it lasts, and saves again once there is room.
//!
//! Needs root (the mount): without it the section says so in one line, and under
//! `CI=true` that is a failing figure.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::json;

use super::http;
use super::server::Server;
use super::{canon, Canon};
use super::{skipped, Config, Ctx, Figure, Rng};

const T: Duration = Duration::from_secs(30);

/// A tmpfs mount, unmounted when dropped.
struct Mount(PathBuf);

impl Mount {
    fn new(at: &Path, mb: u64) -> Result<Mount, String> {
        std::fs::create_dir_all(at).map_err(|e| e.to_string())?;
        let o = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={mb}m"), "tmpfs"])
            .arg(at)
            .output()
            .map_err(|e| format!("cannot run mount: {e}"))?;
        if !o.status.success() {
            return Err(format!(
                "cannot mount a tmpfs: {}",
                String::from_utf8_lossy(&o.stderr).trim()
            ));
        }
        Ok(Mount(at.to_path_buf()))
    }
}

impl Drop for Mount {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

/// Writes zeros into `path` until the disk refuses; the bytes written.
fn fill(path: &Path) -> u64 {
    let mut f = match std::fs::File::create(path) {
        Ok(f) => f,
        Err(_) => return 0,
    };
    let block = vec![0u8; 1 << 16];
    let mut n = 0u64;
    while f.write_all(&block).is_ok() {
        n += block.len() as u64;
    }
    // The last bytes too, down to a few.
    for size in [4096usize, 512, 16] {
        while f.write_all(&block[..size]).is_ok() {
            n += size as u64;
        }
    }
    let _ = f.sync_all();
    n
}

#[derive(Default)]
struct Seen {
    acked: HashMap<i64, (i64, Canon)>,
    ok: usize,
    conflicts: usize,
    full: usize,
    /// 507s whose body is not one line with "disk is full" in it.
    unclear: usize,
    other: usize,
    /// Saves acknowledged while the filler held the disk.
    ok_while_full: usize,
    /// Image uploads (new prototypes, each a file never stored before): stored / 507 /
    /// other.
    images: (usize, usize, usize),
}

pub fn run(ctx: &Ctx, cfg: &Config) -> Vec<Figure> {
    // SAFETY: a plain libc call.
    if unsafe { libc::geteuid() } != 0 {
        return skipped("disk", "mounting a small disk needs root");
    }
    let dir = ctx.dir("disk");
    let mount = match Mount::new(&dir.join("mnt"), cfg.disk_mb) {
        Ok(m) => m,
        Err(why) => return skipped("disk", &why),
    };
    let home = mount.0.join("home");
    let o = ctx.needle(&home, &["import", ctx.fixture.to_str().unwrap()], false);
    assert!(
        o.status.success(),
        "import: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    ctx.train_tiny(&home, 4, "always");
    let server = Server::start(&ctx.bin, &home, &[], false);
    let addr = server.addr.clone();
    let (needle_png, class) = ctx.needle_image();
    let png = std::fs::read(&needle_png).unwrap();
    let r = http::upload(
        &addr,
        "/api/prototypes",
        &[("class_name", class.as_str())],
        Some(&png),
        T,
    )
    .unwrap();
    assert!(
        r.status == 201 || r.status == 200,
        "prototype: {}",
        r.text()
    );
    let class_id = r.json().unwrap()["class_id"].as_i64().unwrap();
    // A re-training beside it (`needle train`, a script on the same home) that
    // checkpoints often, so that it writes while the disk is full.
    let mut trainer = Command::new(&ctx.bin)
        .arg("--home")
        .arg(&home)
        .args([
            "train",
            "--preset",
            "tiny",
            "--iterations",
            "100000",
            "--checkpoint-every",
            "5",
        ])
        .args(["--promote", "never"])
        .env_remove("NEEDLE_HOME")
        .env("NEEDLE_BUNDLED", "off")
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("needle train");
    let trainer_err = trainer.stderr.take().unwrap();
    let trainer_log = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = std::io::Read::read_to_string(&mut { trainer_err }, &mut s);
        s
    });

    let full = Arc::new(AtomicBool::new(false));
    let stop = Arc::new(AtomicBool::new(false));
    let seen = Arc::new(Mutex::new(Seen::default()));
    // Answers of the station all along: its status and the robot's segmentation.
    let served = Arc::new(Mutex::new((0usize, 0usize, false)));
    let watcher = {
        let (addr, stop, served, png, full) = (
            addr.clone(),
            stop.clone(),
            served.clone(),
            png.clone(),
            full.clone(),
        );
        let cid = class_id.to_string();
        std::thread::spawn(move || {
            while !stop.load(Ordering::Relaxed) {
                let st = http::get(&addr, "/api/status", T)
                    .ok()
                    .filter(|r| r.status == 200);
                let seg = http::upload(
                    &addr,
                    "/api/segment",
                    &[("class_id", cid.as_str())],
                    Some(&png),
                    T,
                )
                .ok()
                .filter(|r| r.status == 200);
                let mut s = served.lock().unwrap();
                match (&st, &seg) {
                    (Some(_), Some(_)) => s.0 += 1,
                    _ => s.1 += 1,
                }
                if full.load(Ordering::Relaxed)
                    && st
                        .and_then(|r| r.json())
                        .is_some_and(|v| v["store"]["state"] == "disk_full")
                {
                    s.2 = true;
                }
                drop(s);
                std::thread::sleep(Duration::from_millis(100));
            }
        })
    };
    // New images while it fills: prototypes whose files are new each time (the same PNG
    // with other bytes after its end, which decoders ignore), so every one is a write.
    let uploader = {
        let (addr, stop, seen, png, class) = (
            addr.clone(),
            stop.clone(),
            seen.clone(),
            png.clone(),
            class.clone(),
        );
        std::thread::spawn(move || {
            let mut k = 0u64;
            while !stop.load(Ordering::Relaxed) {
                k += 1;
                let mut img = png.clone();
                img.extend_from_slice(format!("needle-disk-{k}").as_bytes());
                let r = http::upload(
                    &addr,
                    "/api/prototypes",
                    &[("class_name", class.as_str())],
                    Some(&img),
                    T,
                );
                let mut s = seen.lock().unwrap();
                match r {
                    Ok(r) if r.status == 201 || r.status == 200 => s.images.0 += 1,
                    Ok(r) if r.status == 507 => s.images.1 += 1,
                    Ok(r) => {
                        eprintln!("disk: an upload answered {} {}", r.status, r.text());
                        s.images.2 += 1
                    }
                    Err(e) => {
                        eprintln!("disk: an upload failed: {e}");
                        s.images.2 += 1
                    }
                }
                drop(s);
                std::thread::sleep(Duration::from_millis(250));
            }
        })
    };
    let classes = vec![class_id];
    let savers: Vec<_> = (0..8)
        .map(|c| {
            let (addr, stop, seen, full, classes) = (
                addr.clone(),
                stop.clone(),
                seen.clone(),
                full.clone(),
                classes.clone(),
            );
            let f = 1 + c as i64;
            let seed = cfg.seed ^ (c as u64 + 501);
            std::thread::spawn(move || {
                let mut rng = Rng::new(seed);
                let mut version = 0i64;
                while !stop.load(Ordering::Relaxed) {
                    if let Some(v) = http::get(&addr, &format!("/api/frames/{f}/labels"), T)
                        .ok()
                        .filter(|r| r.status == 200)
                        .and_then(|r| r.json())
                    {
                        version = v["labels_version"].as_i64().unwrap_or(version);
                    }
                    let labels: Vec<serde_json::Value> = (0..rng.range(1, 6))
                        .map(|_| {
                            json!({
                                "class_id": *rng.pick(&classes),
                                "x": rng.range(5, 150) as f64 + 0.25,
                                "y": rng.range(5, 110) as f64 + 0.5,
                                "radius": rng.range(4, 30) as f64,
                            })
                        })
                        .collect();
                    let was_full = full.load(Ordering::Relaxed);
                    let body = json!({ "version": version, "labels": labels });
                    let r = http::json(&addr, "PUT", &format!("/api/frames/{f}/labels"), &body, T);
                    let mut s = seen.lock().unwrap();
                    match r {
                        Ok(r) if r.status == 200 => {
                            let v = r.json().unwrap();
                            let ver = v["labels_version"].as_i64().unwrap();
                            version = ver;
                            s.acked.insert(f, (ver, canon(&v["labels"])));
                            s.ok += 1;
                            if was_full && full.load(Ordering::Relaxed) {
                                s.ok_while_full += 1;
                            }
                        }
                        Ok(r) if r.status == 409 => s.conflicts += 1,
                        Ok(r) if r.status == 507 => {
                            s.full += 1;
                            let clear = r
                                .json()
                                .and_then(|v| v["error"].as_str().map(String::from))
                                .is_some_and(|e| e.contains("disk is full") && !e.contains('\n'));
                            if !clear {
                                s.unclear += 1;
                            }
                        }
                        Ok(r) => {
                            if s.other < 3 {
                                eprintln!("disk: a save answered {} {}", r.status, r.text());
                            }
                            s.other += 1;
                        }
                        Err(e) => {
                            if s.other < 3 {
                                eprintln!("disk: a save failed: {e}");
                            }
                            s.other += 1;
                        }
                    }
                    drop(s);
                    std::thread::sleep(Duration::from_millis(50));
                }
            })
        })
        .collect();

    std::thread::sleep(Duration::from_secs(2));
    let filler = mount.0.join("filler");
    let mut held = 0;
    for _ in 0..cfg.disk_fills {
        full.store(true, Ordering::Relaxed);
        held = fill(&filler);
        // Held full; topped up as the station frees temp files.
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs_f64(cfg.disk_full_s) {
            std::thread::sleep(Duration::from_millis(500));
            held += fill(&mount.0.join(format!("filler-{}", t.elapsed().as_millis())));
        }
        full.store(false, Ordering::Relaxed);
        for e in std::fs::read_dir(&mount.0).into_iter().flatten().flatten() {
            if e.file_name().to_string_lossy().starts_with("filler") {
                let _ = std::fs::remove_file(e.path());
            }
        }
        std::thread::sleep(Duration::from_secs(2));
    }
    // Room again: a save goes through within a few seconds.
    let t_room = Instant::now();
    let recovered = loop {
        let cur = http::get(&addr, "/api/frames/1/labels", T)
            .ok()
            .and_then(|r| r.json());
        let version = cur
            .as_ref()
            .and_then(|v| v["labels_version"].as_i64())
            .unwrap_or(0);
        let body = json!({ "version": version, "labels": [{"class_id": class_id, "x": 20.0, "y": 20.0, "radius": 8.0}] });
        match http::json(&addr, "PUT", "/api/frames/1/labels", &body, T) {
            Ok(r) if r.status == 200 => {
                let v = r.json().unwrap();
                seen.lock().unwrap().acked.insert(
                    1,
                    (v["labels_version"].as_i64().unwrap(), canon(&v["labels"])),
                );
                break Some(t_room.elapsed());
            }
            _ if t_room.elapsed() > Duration::from_secs(20) => break None,
            _ => std::thread::sleep(Duration::from_millis(200)),
        }
    };
    stop.store(true, Ordering::Relaxed);
    for t in savers {
        let _ = t.join();
    }
    let _ = watcher.join();
    let _ = uploader.join();
    // What became of the training: it failed with one line (its exit 1 and message), or
    // it is still going (it never hit the full disk at a checkpoint).
    let still = matches!(trainer.try_wait(), Ok(None));
    let _ = trainer.kill();
    let status = trainer.wait().ok();
    let err = trainer_log.join().unwrap_or_default();
    let err = err.trim().to_string();
    let run_line = if still {
        "still training".to_string()
    } else {
        format!("exit {:?}: {}", status.and_then(|s| s.code()), err)
    };
    // Its error is its one `needle:` line (the lines before it are its progress).
    let errors: Vec<&str> = err.lines().filter(|l| l.starts_with("needle:")).collect();
    let run_line = match (still, errors.last()) {
        (false, Some(e)) => format!("exit {:?}: {e}", status.and_then(|s| s.code())),
        _ => run_line,
    };
    let run_clear = still
        || (errors.len() == 1
            && (errors[0].contains("disk is full") || errors[0].contains("No space left")));
    // Nothing acknowledged lost, and the file consistent after a kill -9.
    let s = seen.lock().unwrap();
    let mut lost = 0;
    for (f, (ver, want)) in &s.acked {
        let v = http::get(&addr, &format!("/api/frames/{f}/labels"), T)
            .ok()
            .and_then(|r| r.json());
        if !v.is_some_and(|v| {
            v["labels_version"].as_i64() == Some(*ver) && canon(&v["labels"]) == *want
        }) {
            lost += 1;
        }
    }
    let panicked = server.panicked();
    drop(server);
    let integrity = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
        .block_on(async {
            let store = needle::store::Store::open(&home.join("needle.db"))
                .await
                .ok()?;
            let ok = store.integrity_check().await.ok();
            store.close().await;
            ok
        });
    let (served_ok, served_failed, shown) = *served.lock().unwrap();
    drop(mount);
    vec![
        Figure::new(
            "disk",
            format!("label saves: acknowledged / 409 / 507 disk full / other ({} fill(s) of a {} MB disk, {held} bytes taken)", cfg.disk_fills, cfg.disk_mb),
            format!("{} / {} / {} / {}", s.ok, s.conflicts, s.full, s.other),
            "other 0, some 507",
            s.other == 0 && s.full > 0,
        ),
        Figure::new(
            "disk",
            "image uploads (new prototypes): stored / 507 disk full / other",
            format!("{} / {} / {}", s.images.0, s.images.1, s.images.2),
            "other 0, some 507",
            s.images.2 == 0 && s.images.1 > 0 && s.images.0 > 0,
        ),
        Figure::new(
            "disk",
            "507 answers without one clear line",
            s.unclear.to_string(),
            "0",
            s.unclear == 0,
        ),
        Figure::new(
            "disk",
            "frames that lost an acknowledged save",
            format!("{lost}/{}", s.acked.len()),
            "0",
            lost == 0 && !s.acked.is_empty(),
        ),
        Figure::new(
            "disk",
            "needle.db integrity_check afterwards",
            match integrity {
                Some(true) => "ok",
                Some(false) => "FAILED",
                None => "could not open",
            },
            "ok",
            integrity == Some(true),
        ),
        Figure::new(
            "disk",
            "status and segment requests answered / failed, all along",
            format!("{served_ok} / {served_failed}"),
            "0 failed",
            served_failed == 0 && served_ok > 0,
        ),
        Figure::new(
            "disk",
            "the station's status said disk full while it was",
            if shown { "yes" } else { "no" },
            "yes",
            shown,
        ),
        Figure::new(
            "disk",
            "first acknowledged save once there was room again",
            recovered.map(|d| format!("{:.1} s", d.as_secs_f64())).unwrap_or_else(|| "never".into()),
            "<= 10 s",
            recovered.is_some_and(|d| d <= Duration::from_secs(10)),
        ),
        Figure::new(
            "disk",
            "the re-training run during it",
            run_line.trim().to_string(),
            "failed with one line, or running",
            run_clear,
        ),
        Figure::new(
            "disk",
            "station: panics or internal errors in its log",
            if panicked { "yes" } else { "none" },
            "none",
            !panicked,
        ),
    ]
}
