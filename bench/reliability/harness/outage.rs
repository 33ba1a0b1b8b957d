//! The plant's database goes away and comes back: a throw-away PostgreSQL server of the
//! section's own (`needle::store::test_server::OwnServer`, never CI's shared cluster) is
//! killed with -9 and started again, cycle after cycle, while a station serves uploaded
//! frames to a steady segmentation load and 32 clients save labels.
//! - segmentation of uploads must never fail (the station serves from the model it holds);
//! - a save during the outage is refused with a 503 within 5 s, "not saved" or, when the
//!   connection died during the commit, "outcome unknown" (counted apart);
//! - nothing acknowledged is lost: every frame holds its last acknowledged save, or a
//!   later one whose outcome the client was told is unknown;
//! - connections come back by themselves: the time from the server's return to the
//!   station's first answered store read (p50, max);
//! - `LISTEN` is subscribed again: a promote made after the return reaches the station
//!   within 2 s (p50, max).

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::json;

use super::http;
use super::server::Server;
use super::{canon, Canon};
use super::{percentile, skipped, Config, Ctx, Figure, Rng};
use needle::store::test_server::OwnServer;

const T: Duration = Duration::from_secs(30);

/// What the savers saw.
#[derive(Default)]
struct Saves {
    /// frame -> (version, circles) of its newest acknowledged save.
    acked: HashMap<i64, (i64, Canon)>,
    /// frame -> saves answered "outcome unknown" (they may hold a later version).
    unknown: HashMap<i64, usize>,
    ok: usize,
    conflicts: usize,
    refused: usize,
    unknown_n: usize,
    other: usize,
    /// How long each refusal took, ms.
    refusal_ms: Vec<f64>,
}

pub fn run(ctx: &Ctx, cfg: &Config) -> Vec<Figure> {
    let mut pg = match OwnServer::start(None) {
        Ok(s) => s,
        Err(why) => return skipped("outage", &why),
    };
    let url = pg.create_database("outage").expect("a database");
    let envs = [
        ("NEEDLE_STORE", url.as_str()),
        ("NEEDLE_LEASE_SECONDS", "3"),
    ];
    let home = ctx.dir("outage").join("home");
    let o = ctx.needle_env(
        &home,
        &["import", ctx.fixture.to_str().unwrap()],
        false,
        &envs,
    );
    assert!(
        o.status.success(),
        "import: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    // Two small models, so that each cycle can promote the other one.
    let (m1, _) = ctx.train_tiny_env(&home, 8, "always", &envs);
    let (m2, _) = ctx.train_tiny_env(&home, 8, "never", &envs);
    let server = Server::start_env(&ctx.bin, &home, &[], false, &envs);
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
        "prototype: {} {}",
        r.status,
        r.text()
    );
    let class_id = r.json().unwrap()["class_id"].as_i64().unwrap();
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

    let stop = Arc::new(AtomicBool::new(false));
    // The robot: uploads at a steady rate, from 16 threads.
    let seg = Arc::new(Mutex::new((0usize, 0usize, Vec::<f64>::new())));
    let rate = cfg.outage_rate;
    let workers = 16usize;
    let t0 = Instant::now() + Duration::from_millis(200);
    let robot: Vec<_> = (0..workers)
        .map(|w| {
            let (addr, stop, seg, png) = (addr.clone(), stop.clone(), seg.clone(), png.clone());
            let cid = class_id.to_string();
            std::thread::spawn(move || {
                let mut k = w;
                while !stop.load(Ordering::Relaxed) {
                    let due = t0 + Duration::from_secs_f64(k as f64 / rate);
                    let now = Instant::now();
                    if due > now {
                        std::thread::sleep(due - now);
                    }
                    let r = http::upload(
                        &addr,
                        "/api/segment",
                        &[("class_id", cid.as_str())],
                        Some(&png),
                        T,
                    );
                    let ms = Instant::now().saturating_duration_since(due).as_secs_f64() * 1e3;
                    let mut s = seg.lock().unwrap();
                    match r {
                        Ok(r) if r.status == 200 => s.0 += 1,
                        Ok(r) => {
                            if s.1 < 3 {
                                eprintln!(
                                    "outage: a segment request failed: {} {}",
                                    r.status,
                                    r.text()
                                );
                            }
                            s.1 += 1
                        }
                        Err(e) => {
                            if s.1 < 3 {
                                eprintln!("outage: a segment request failed: {e}");
                            }
                            s.1 += 1
                        }
                    }
                    s.2.push(ms);
                    drop(s);
                    k += workers;
                }
            })
        })
        .collect();
    // The label savers: read the version (the last one known when the read fails), save.
    let saves = Arc::new(Mutex::new(Saves::default()));
    let savers: Vec<_> = (0..cfg.label_clients)
        .map(|c| {
            let (addr, stop, saves, classes) =
                (addr.clone(), stop.clone(), saves.clone(), classes.clone());
            let f = frames[c % frames.len()];
            let every = Duration::from_secs_f64(cfg.label_clients as f64 / cfg.outage_save_rate);
            let seed = cfg.seed ^ (c as u64 + 101);
            std::thread::spawn(move || {
                let mut rng = Rng::new(seed);
                let mut version = 0i64;
                std::thread::sleep(every.mul_f64(rng.unit()));
                while !stop.load(Ordering::Relaxed) {
                    let next = Instant::now() + every;
                    // A short read: during an outage the save itself must be tried.
                    let short = Duration::from_millis(500);
                    if let Some(v) = http::get(&addr, &format!("/api/frames/{f}/labels"), short)
                        .ok()
                        .filter(|r| r.status == 200)
                        .and_then(|r| r.json())
                    {
                        version = v["labels_version"].as_i64().unwrap_or(version);
                    }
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
                    let t = Instant::now();
                    let r = http::json(&addr, "PUT", &format!("/api/frames/{f}/labels"), &body, T);
                    let ms = t.elapsed().as_secs_f64() * 1e3;
                    let mut s = saves.lock().unwrap();
                    match r {
                        Ok(r) if r.status == 200 => {
                            let v = r.json().unwrap();
                            let ver = v["labels_version"].as_i64().unwrap();
                            version = ver;
                            let e = s.acked.entry(f).or_insert((0, Vec::new()));
                            if ver > e.0 {
                                *e = (ver, canon(&v["labels"]));
                            }
                            s.ok += 1;
                        }
                        Ok(r) if r.status == 409 => {
                            if let Some(v) = r.json() {
                                version =
                                    v["current"]["labels_version"].as_i64().unwrap_or(version);
                            }
                            s.conflicts += 1;
                        }
                        Ok(r) if r.status == 503 => {
                            let outcome = r
                                .json()
                                .and_then(|v| v["outcome"].as_str().map(String::from));
                            match outcome.as_deref() {
                                Some("unknown") => {
                                    s.unknown_n += 1;
                                    *s.unknown.entry(f).or_default() += 1;
                                }
                                Some("not_saved") => s.refused += 1,
                                _ => s.other += 1,
                            }
                            s.refusal_ms.push(ms);
                        }
                        Ok(r) => {
                            if s.other < 3 {
                                eprintln!("outage: a save answered {} {}", r.status, r.text());
                            }
                            s.other += 1;
                        }
                        Err(e) => {
                            if s.other < 3 {
                                eprintln!("outage: a save failed: {e}");
                            }
                            s.other += 1;
                        }
                    }
                    drop(s);
                    let now = Instant::now();
                    if next > now {
                        std::thread::sleep(next - now);
                    }
                }
            })
        })
        .collect();

    // The cycles: up a while, kill -9, down a while, start again; then how soon the
    // station reads the store again, and how soon a promote made now reaches it.
    let rt = rt();
    let store = rt.block_on(open_store(&url));
    let mut reconnect_ms = Vec::new();
    let mut reach_ms = Vec::new();
    let mut not_reconnected = 0;
    let mut not_reached = 0;
    let mut outage_shown = 0;
    let mut rng = Rng::new(cfg.seed ^ 0x07a6e);
    let mut promote_to = m2;
    for _ in 0..cfg.outage_cycles {
        std::thread::sleep(Duration::from_secs_f64(cfg.outage_up_s));
        pg.kill9();
        let down = Duration::from_secs_f64(cfg.outage_down_s * (0.5 + rng.unit()));
        let t_down = Instant::now();
        // The station says so while it lasts (its monitor pings each second).
        let mut shown = false;
        while t_down.elapsed() < down.max(Duration::from_millis(2500)) {
            if let Some(v) = http::get(&addr, "/api/status", T)
                .ok()
                .and_then(|r| r.json())
            {
                if v["store"]["state"] == "unreachable" {
                    shown = true;
                    break;
                }
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        outage_shown += usize::from(shown);
        let rest = down.saturating_sub(t_down.elapsed());
        std::thread::sleep(rest);
        pg.restart().expect("the server starts again");
        let t_up = Instant::now();
        let back = loop {
            let r = http::get(&addr, "/api/classes", T);
            if r.is_ok_and(|r| r.status == 200) {
                break Some(t_up.elapsed());
            }
            if t_up.elapsed() > Duration::from_secs(30) {
                break None;
            }
            std::thread::sleep(Duration::from_millis(25));
        };
        match back {
            Some(d) => reconnect_ms.push(d.as_secs_f64() * 1e3),
            None => not_reconnected += 1,
        }
        // A promote from elsewhere in the plant, now that the server is back.
        let t_p = Instant::now();
        let promoted = rt.block_on(store_promote(&store, promote_to));
        if let Err(e) = promoted {
            eprintln!("outage: the promote after the return failed: {e}");
            not_reached += 1;
            continue;
        }
        let reached = loop {
            let v = http::get(&addr, "/api/status", T)
                .ok()
                .and_then(|r| r.json());
            if v.is_some_and(|v| v["model_id"].as_i64() == Some(promote_to)) {
                break Some(t_p.elapsed());
            }
            if t_p.elapsed() > Duration::from_secs(20) {
                break None;
            }
            std::thread::sleep(Duration::from_millis(25));
        };
        match reached {
            Some(d) => reach_ms.push(d.as_secs_f64() * 1e3),
            None => not_reached += 1,
        }
        promote_to = if promote_to == m1 { m2 } else { m1 };
    }
    std::thread::sleep(Duration::from_secs(1));
    stop.store(true, Ordering::Relaxed);
    for t in robot.into_iter().chain(savers) {
        let _ = t.join();
    }

    // Nothing acknowledged lost: each frame holds its newest acknowledged save, or a later
    // version that only a save answered "outcome unknown" can account for.
    let s = saves.lock().unwrap();
    let mut lost = 0;
    for (f, (ver, want)) in &s.acked {
        let now = http::get(&addr, &format!("/api/frames/{f}/labels"), T)
            .ok()
            .and_then(|r| r.json());
        let Some(v) = now else {
            lost += 1;
            continue;
        };
        let cur = v["labels_version"].as_i64().unwrap_or(-1);
        let fine = (cur == *ver && canon(&v["labels"]) == *want)
            || (cur > *ver && s.unknown.get(f).copied().unwrap_or(0) > 0);
        if !fine {
            eprintln!(
                "outage: frame {f} holds version {cur}, its last acknowledged save was {ver}"
            );
            lost += 1;
        }
    }
    let (seg_ok, seg_failed, seg_lat) = {
        let g = seg.lock().unwrap();
        (g.0, g.1, g.2.clone())
    };
    let max_refusal = s.refusal_ms.iter().copied().fold(0.0, f64::max);
    let n = cfg.outage_cycles;
    let figs = vec![
        Figure::new(
            "outage",
            format!("segment requests on uploads failed ({n} kill -9/restart cycles, {rate:.0}/s offered)"),
            format!("{seg_failed} of {}", seg_ok + seg_failed),
            "0",
            seg_failed == 0 && seg_ok > 0,
        ),
        Figure::new(
            "outage",
            "segment latency p50 / p99 across the outages",
            format!("{:.0} / {:.0} ms", percentile(&seg_lat, 50.0), percentile(&seg_lat, 99.0)),
            "reported",
            true,
        )
        .timed(),
        Figure::new(
            "outage",
            format!("label saves ({} clients): acknowledged / 409 / refused 503 not saved / 503 outcome unknown / other", cfg.label_clients),
            format!("{} / {} / {} / {} / {}", s.ok, s.conflicts, s.refused, s.unknown_n, s.other),
            "other 0, some refused",
            s.other == 0 && s.refused + s.unknown_n > 0 && s.ok > 0,
        ),
        Figure::new(
            "outage",
            "slowest refusal of a save during an outage",
            format!("{:.0} ms", max_refusal),
            "<= 5000 ms",
            max_refusal <= 5000.0,
        ),
        Figure::new(
            "outage",
            "frames that lost an acknowledged save",
            format!("{lost}/{}", s.acked.len()),
            "0",
            lost == 0 && !s.acked.is_empty(),
        ),
        Figure::new(
            "outage",
            "outages the station's /api/status showed",
            format!("{outage_shown}/{n}"),
            "all",
            outage_shown == n,
        ),
        Figure::new(
            "outage",
            "reconnect: server back to the station's first answered read, p50 / max",
            format!(
                "{:.0} / {:.0} ms ({not_reconnected} never)",
                percentile(&reconnect_ms, 50.0),
                reconnect_ms.iter().copied().fold(0.0, f64::max)
            ),
            "max <= 5000 ms",
            not_reconnected == 0 && reconnect_ms.iter().all(|&m| m <= 5000.0),
        ),
        Figure::new(
            "outage",
            "a promote after the return reaches the station, p50 / max",
            format!(
                "{:.0} / {:.0} ms ({not_reached} never)",
                percentile(&reach_ms, 50.0),
                reach_ms.iter().copied().fold(0.0, f64::max)
            ),
            "max <= 2000 ms",
            not_reached == 0 && reach_ms.iter().all(|&m| m <= 2000.0),
        ),
        Figure::new(
            "outage",
            "station: panics or internal errors in its log",
            if server.panicked() { "yes" } else { "none" },
            "none",
            !server.panicked(),
        ),
    ];
    drop(server);
    figs
}

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

async fn open_store(url: &str) -> needle::store::Store {
    needle::store::Store::connect(url, &needle::store::SharedOptions::default())
        .await
        .expect("the harness's own store connection")
}

/// A promote by another process of the plant (the harness's own store session).
async fn store_promote(store: &needle::store::Store, id: i64) -> needle::store::Result<()> {
    // The harness's pool may hold connections the kill broke: a few tries.
    let mut last = None;
    for _ in 0..20 {
        match store
            .promote(id, needle::store::Origin::Cli, Some("outage section"))
            .await
        {
            Ok(_) => return Ok(()),
            Err(e) => last = Some(e),
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    Err(last.unwrap())
}
