//! 32 label-saving clients at an open-loop rate (each save: read the frame's version, then
//! write the whole frame with it). Several clients share each frame, so some saves are
//! stale: those must be 409s carrying the frame as it is now, never a silent overwrite.
//! After the run, each frame must hold exactly what its last acknowledged save wrote.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::json;

use super::http;
use super::server::Server;
use super::{canon, Canon};
use super::{percentile, Config, Ctx, Figure, Rng};

const T: Duration = Duration::from_secs(30);

/// Each frame's last acknowledged (labels_version, circles).
type Frames = HashMap<i64, (i64, Canon)>;

pub fn run(ctx: &Ctx, cfg: &Config) -> Vec<Figure> {
    let home = ctx.home_with_fixture("labels");
    let server = Server::start(&ctx.bin, &home, &[], false);
    let addr = server.addr.clone();
    let classes: Vec<i64> = http::get(&addr, "/api/classes", T)
        .unwrap()
        .json()
        .unwrap()
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["id"].as_i64().unwrap())
        .collect();
    let frames: Vec<i64> = (1..=8).collect();
    let n = cfg.label_clients;
    let per_client = cfg.label_rate / n as f64;
    let saves = (cfg.label_rate * cfg.label_seconds) as usize;
    // (frame -> (version, canon)) of every 200, and the latencies.
    let acked: Arc<Mutex<Frames>> = Default::default();
    let lat = Arc::new(Mutex::new(Vec::new()));
    let counts = Arc::new(Mutex::new((0usize, 0usize, 0usize, 0usize))); // ok, 409, other, 409 without current
    let t0 = Instant::now() + Duration::from_millis(200);
    let threads: Vec<_> = (0..n)
        .map(|c| {
            let (addr, acked, lat, counts, classes) = (
                addr.clone(),
                acked.clone(),
                lat.clone(),
                counts.clone(),
                classes.clone(),
            );
            let frames = frames.clone();
            let seed = cfg.seed ^ (c as u64 + 1);
            std::thread::spawn(move || {
                let mut rng = Rng::new(seed);
                let mine = saves / n + usize::from(c < saves % n);
                for k in 0..mine {
                    // Open loop: the k-th save of client c is due at a fixed time.
                    let due =
                        t0 + Duration::from_secs_f64((k as f64 + c as f64 / n as f64) / per_client);
                    let now = Instant::now();
                    if due > now {
                        std::thread::sleep(due - now);
                    }
                    let f = frames[c % frames.len()];
                    let Ok(cur) = http::get(&addr, &format!("/api/frames/{f}/labels"), T) else {
                        counts.lock().unwrap().2 += 1;
                        continue;
                    };
                    let version = cur
                        .json()
                        .and_then(|v| v["labels_version"].as_i64())
                        .unwrap_or(0);
                    let labels: Vec<serde_json::Value> = (0..rng.range(1, 4))
                        .map(|_| {
                            json!({
                                "class_id": *rng.pick(&classes),
                                "x": rng.range(5, 150) as f64 + 0.25,
                                "y": rng.range(5, 110) as f64 + 0.5,
                                "radius": rng.range(4, 30) as f64,
                            })
                        })
                        .collect();
                    let body = json!({ "version": version, "labels": labels });
                    // The latency of a save counts from when it was due (no coordinated
                    // omission), its read included.
                    let r = http::json(&addr, "PUT", &format!("/api/frames/{f}/labels"), &body, T);
                    let ms = Instant::now().saturating_duration_since(due).as_secs_f64() * 1e3;
                    match r {
                        Ok(r) if r.status == 200 => {
                            let v = r.json().unwrap();
                            let ver = v["labels_version"].as_i64().unwrap();
                            let mut a = acked.lock().unwrap();
                            let e = a.entry(f).or_insert((0, Vec::new()));
                            if ver > e.0 {
                                *e = (ver, canon(&v["labels"]));
                            }
                            counts.lock().unwrap().0 += 1;
                            lat.lock().unwrap().push(ms);
                        }
                        Ok(r) if r.status == 409 => {
                            let mut c = counts.lock().unwrap();
                            c.1 += 1;
                            if r.json()
                                .is_none_or(|v| v["current"]["labels_version"].as_i64().is_none())
                            {
                                c.3 += 1;
                            }
                            lat.lock().unwrap().push(ms);
                        }
                        _ => counts.lock().unwrap().2 += 1,
                    }
                }
            })
        })
        .collect();
    for t in threads {
        let _ = t.join();
    }
    let wall = t0.elapsed().as_secs_f64();
    // Then one save per frame on a version known to be stale: whatever the timing gave the
    // concurrent clients, the 409 path is exercised, and must carry the frame as it is now.
    for &f in &frames {
        let version = http::get(&addr, &format!("/api/frames/{f}/labels"), T)
            .ok()
            .and_then(|r| r.json())
            .and_then(|v| v["labels_version"].as_i64())
            .unwrap_or(0);
        if version < 1 {
            continue;
        }
        let body = json!({ "version": version - 1, "labels": [] });
        let r = http::json(&addr, "PUT", &format!("/api/frames/{f}/labels"), &body, T);
        let mut c = counts.lock().unwrap();
        match r {
            Ok(r) if r.status == 409 => {
                c.1 += 1;
                if r.json()
                    .is_none_or(|v| v["current"]["labels_version"].as_i64().is_none())
                {
                    c.3 += 1;
                }
            }
            _ => c.2 += 1,
        }
    }
    // Nothing lost: every frame holds its last acknowledged save.
    let mut lost = 0;
    for (f, (ver, want)) in acked.lock().unwrap().iter() {
        let now = http::get(&addr, &format!("/api/frames/{f}/labels"), T)
            .ok()
            .and_then(|r| r.json());
        match now {
            Some(v)
                if v["labels_version"].as_i64() == Some(*ver) && canon(&v["labels"]) == *want => {}
            _ => lost += 1,
        }
    }
    let lat = lat.lock().unwrap().clone();
    let (ok, conflicts, other, bare) = *counts.lock().unwrap();
    let (p50, p99) = (percentile(&lat, 50.0), percentile(&lat, 99.0));
    vec![
        Figure::new(
            "labels",
            format!(
                "save latency p50 / p99 ({n} clients, {:.0} saves/s offered, {} saves in {wall:.0} s)",
                cfg.label_rate,
                ok + conflicts + other
            ),
            format!("{p50:.1} / {p99:.1} ms"),
            "p99 <= 50 ms",
            p99 <= 50.0,
        )
        .timed(),
        Figure::new(
            "labels",
            "saves: acknowledged / stale (409 with the current frame) / other",
            format!("{ok} / {conflicts} / {other}"),
            "other 0, every 409 carries the frame",
            other == 0 && bare == 0 && conflicts > 0,
        ),
        Figure::new(
            "labels",
            "frames whose last acknowledged save is not what they hold",
            format!("{lost}/{}", frames.len()),
            "0",
            lost == 0,
        ),
    ]
}
