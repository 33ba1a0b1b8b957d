//! Hot swaps under load: `/api/segment` at a steady open-loop rate while the active model
//! is promoted and rolled back in turn. Every request must succeed, every answer's model
//! id must match the sha256 it reports, and the latency is compared with the same load
//! without swaps.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::json;

use super::http;
use super::server::Server;
use super::{percentile, Config, Ctx, Figure};

const T: Duration = Duration::from_secs(30);

struct Load {
    ok: usize,
    failed: usize,
    mismatched: usize,
    lat: Vec<f64>,
    wall: f64,
}

/// `rate` segment requests a second for `seconds`, on `workers` threads, open loop.
fn load(addr: &str, class: i64, rate: f64, seconds: f64, shas: &HashMap<i64, String>) -> Load {
    let total = (rate * seconds) as usize;
    let workers = 32usize;
    let t0 = Instant::now() + Duration::from_millis(100);
    let out = Arc::new(Mutex::new(Load {
        ok: 0,
        failed: 0,
        mismatched: 0,
        lat: Vec::new(),
        wall: 0.0,
    }));
    let threads: Vec<_> = (0..workers)
        .map(|w| {
            let (addr, out, shas) = (addr.to_string(), out.clone(), shas.clone());
            std::thread::spawn(move || {
                let mut k = w;
                while k < total {
                    let due = t0 + Duration::from_secs_f64(k as f64 / rate);
                    let now = Instant::now();
                    if due > now {
                        std::thread::sleep(due - now);
                    }
                    let image = 1 + (k % 30) as i64;
                    let r = http::json(
                        &addr,
                        "POST",
                        "/api/segment",
                        &json!({ "class_id": class, "image_id": image }),
                        T,
                    );
                    let ms = Instant::now().saturating_duration_since(due).as_secs_f64() * 1e3;
                    let mut o = out.lock().unwrap();
                    match r.ok().filter(|r| r.status == 200).and_then(|r| r.json()) {
                        Some(v) => {
                            o.ok += 1;
                            o.lat.push(ms);
                            let id = v["model_id"].as_i64();
                            let sha = v["model_sha256"].as_str().unwrap_or("");
                            let det_ok = v["detections"]
                                .as_array()
                                .is_some_and(|d| d.iter().all(|d| d["model_id"].as_i64() == id));
                            if id.and_then(|i| shas.get(&i)).map(String::as_str) != Some(sha)
                                || !det_ok
                            {
                                o.mismatched += 1;
                            }
                        }
                        None => o.failed += 1,
                    }
                    drop(o);
                    k += workers;
                }
            })
        })
        .collect();
    for t in threads {
        let _ = t.join();
    }
    let mut o = Arc::try_unwrap(out).ok().unwrap().into_inner().unwrap();
    o.wall = t0.elapsed().as_secs_f64();
    o
}

pub fn run(ctx: &Ctx, cfg: &Config) -> Vec<Figure> {
    let home = ctx.home_with_fixture("swaps");
    let (a, _) = ctx.train_tiny(&home, 2, "always");
    let (b, _) = ctx.train_tiny(&home, 3, "never");
    let server = Server::start(&ctx.bin, &home, &[], false);
    let addr = server.addr.clone();
    let (needle, class_name) = ctx.needle_image();
    let bytes = std::fs::read(&needle).unwrap();
    let r = http::upload(
        &addr,
        "/api/prototypes",
        &[("class_name", &class_name)],
        Some(&bytes),
        T,
    )
    .unwrap();
    assert_eq!(r.status, 201, "{}", r.text());
    let class = r.json().unwrap()["class_id"].as_i64().unwrap();
    let models = http::get(&addr, "/api/models", T).unwrap().json().unwrap();
    let shas: HashMap<i64, String> = models["models"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| {
            (
                m["id"].as_i64().unwrap(),
                m["sha256"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    // Without swaps first: the latency to compare with.
    let base = load(&addr, class, cfg.swap_rate, cfg.swap_seconds / 2.0, &shas);
    // With swaps: promote b, promote a, ... evenly over the run.
    let stop = Arc::new(AtomicBool::new(false));
    let swapper = {
        let (addr, stop) = (addr.clone(), stop.clone());
        let (n, every) = (cfg.swaps, cfg.swap_seconds / cfg.swaps as f64);
        std::thread::spawn(move || {
            let (mut done, mut failed) = (0usize, 0usize);
            let mut took = Vec::with_capacity(n);
            let t0 = Instant::now();
            for i in 0..n {
                let due = t0 + Duration::from_secs_f64(i as f64 * every);
                let now = Instant::now();
                if due > now {
                    std::thread::sleep(due - now);
                }
                if stop.load(Ordering::SeqCst) {
                    break;
                }
                let (to, how) = if i.is_multiple_of(2) {
                    (b, "promote")
                } else {
                    (a, "rollback")
                };
                let t = Instant::now();
                match http::request(
                    &addr,
                    "POST",
                    &format!("/api/models/{to}/{how}"),
                    &[],
                    b"",
                    T,
                ) {
                    Ok(r) if r.status == 200 => {
                        done += 1;
                        took.push(t.elapsed().as_secs_f64() * 1e3);
                    }
                    _ => failed += 1,
                }
            }
            (done, failed, t0.elapsed().as_secs_f64(), took)
        })
    };
    let under = load(&addr, class, cfg.swap_rate, cfg.swap_seconds, &shas);
    stop.store(true, Ordering::SeqCst);
    let (swapped, swap_failed, swap_wall, took) = swapper.join().unwrap();
    let (s50, smax) = (
        percentile(&took, 50.0),
        took.iter().copied().fold(0.0f64, f64::max),
    );
    let (bp50, bp99) = (percentile(&base.lat, 50.0), percentile(&base.lat, 99.0));
    let (p50, p99) = (percentile(&under.lat, 50.0), percentile(&under.lat, 99.0));
    let achieved = (under.ok + under.failed) as f64 / under.wall;
    vec![
        Figure::new(
            "swaps",
            format!(
                "swaps done / failed ({} asked over {swap_wall:.0} s)",
                cfg.swaps
            ),
            format!("{swapped} / {swap_failed}"),
            format!("{} / 0", cfg.swaps),
            swapped == cfg.swaps && swap_failed == 0,
        ),
        Figure::new(
            "swaps",
            "a promote or rollback, answered (p50 / max)",
            format!("{s50:.0} / {smax:.0} ms"),
            "max <= 1000 ms",
            !took.is_empty() && smax <= 1000.0,
        )
        .timed(),
        Figure::new(
            "swaps",
            format!(
                "segment requests failed during the swaps ({:.0}/s offered, {achieved:.0}/s achieved, {} requests)",
                cfg.swap_rate,
                under.ok + under.failed
            ),
            under.failed.to_string(),
            "0",
            under.failed == 0,
        ),
        Figure::new(
            "swaps",
            "answers whose model id does not match their sha256",
            under.mismatched.to_string(),
            "0",
            under.mismatched == 0,
        ),
        Figure::new(
            "swaps",
            "latency p50 / p99 without swaps -> with swaps",
            format!("{bp50:.1} / {bp99:.1} ms -> {p50:.1} / {p99:.1} ms"),
            "p99 up <= 20 %",
            p99 <= bp99 * 1.2 + 1.0,
        )
        .timed(),
    ]
}
