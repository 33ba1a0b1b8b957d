//! kill -9 at random moments. Label saves: a server with four clients saving whole frames
//! as fast as they can, killed after a random delay; then the store is opened directly:
//! it must open, pass `integrity_check`, and hold every save the server acknowledged (a
//! frame at the acknowledged version holds exactly that content; a later version can only
//! come from a save whose answer the kill swallowed). Training: `needle train` killed at a
//! random moment, then resumed (and killed again): each resume must start at or after the
//! last checkpoint the killed run announced, and the store must stay whole.

use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::json;

use super::http;
use super::server::Server;
use super::Canon;
use super::{pause, Config, Ctx, Figure, Rng};

const T: Duration = Duration::from_secs(10);

/// Each frame's (labels_version, circles).
type Frames = HashMap<i64, (i64, Canon)>;
/// What a training run announced: (last checkpoint, start iteration, when it started).
type Seen = (Option<u64>, Option<u64>, Option<Instant>);

fn canon_rows(rows: &[needle::store::LabelRow]) -> Canon {
    rows.iter()
        .map(|l| {
            (
                l.class_id,
                (l.x * 100.0).round() as i64,
                (l.y * 100.0).round() as i64,
                (l.radius * 100.0).round() as i64,
            )
        })
        .collect()
}

/// Opens the store as a restarted process would; (opened, integrity ok, frames' state).
fn inspect(db: &std::path::Path, frames: &[i64]) -> (bool, bool, Frames) {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let Ok(store) = needle::store::Store::open(db).await else {
            return (false, false, HashMap::new());
        };
        let ok = store.integrity_check().await.unwrap_or(false);
        let mut state = HashMap::new();
        for f in frames {
            if let Ok(fl) = store.frame_labels(*f).await {
                state.insert(*f, (fl.labels_version, canon_rows(&fl.labels)));
            }
        }
        store.close().await;
        (true, ok, state)
    })
}

fn label_kills(ctx: &Ctx, cfg: &Config) -> Vec<Figure> {
    let home = ctx.home_with_fixture("kills-labels");
    let db = home.join("needle.db");
    let frames: Vec<i64> = (1..=4).collect();
    let mut rng = Rng::new(cfg.seed ^ 0xC0FFEE);
    let classes: Vec<i64> = {
        let s = Server::start(&ctx.bin, &home, &[], false);
        http::get(&s.addr, "/api/classes", T)
            .unwrap()
            .json()
            .unwrap()
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c["id"].as_i64().unwrap())
            .collect()
    };
    // The last acknowledged save of each frame, over all kills.
    let acked: Arc<Mutex<Frames>> = Default::default();
    let (mut total_acked, mut lost, mut open_fail, mut integrity_fail, mut kills) = (0, 0, 0, 0, 0);
    let t0 = Instant::now();
    for _ in 0..cfg.label_kills {
        let mut server = Server::start(&ctx.bin, &home, &[], false);
        let stop = Arc::new(AtomicBool::new(false));
        let count = Arc::new(Mutex::new(0usize));
        let savers: Vec<_> = frames
            .iter()
            .map(|&f| {
                let (addr, stop, acked, count, classes) = (
                    server.addr.clone(),
                    stop.clone(),
                    acked.clone(),
                    count.clone(),
                    classes.clone(),
                );
                let mut r = Rng::new(rng.next_u64());
                std::thread::spawn(move || {
                    while !stop.load(Ordering::SeqCst) {
                        let Ok(cur) = http::get(&addr, &format!("/api/frames/{f}/labels"), T)
                        else {
                            return;
                        };
                        let Some(version) = cur.json().and_then(|v| v["labels_version"].as_i64())
                        else {
                            return;
                        };
                        let labels: Vec<serde_json::Value> = (0..r.range(1, 5))
                            .map(|_| {
                                json!({
                                    "class_id": *r.pick(&classes),
                                    "x": r.range(1, 159) as f64 + 0.5,
                                    "y": r.range(1, 119) as f64 + 0.25,
                                    "radius": r.range(3, 40) as f64,
                                })
                            })
                            .collect();
                        let body = json!({ "version": version, "labels": labels });
                        match http::json(&addr, "PUT", &format!("/api/frames/{f}/labels"), &body, T)
                        {
                            Ok(resp) if resp.status == 200 => {
                                let v = resp.json().unwrap();
                                let ver = v["labels_version"].as_i64().unwrap();
                                acked
                                    .lock()
                                    .unwrap()
                                    .insert(f, (ver, super::canon(&v["labels"])));
                                *count.lock().unwrap() += 1;
                            }
                            _ => return,
                        }
                    }
                })
            })
            .collect();
        // A random moment: mostly while saves are in flight.
        pause(Duration::from_millis(rng.range(5, 400)));
        server.kill9();
        kills += 1;
        stop.store(true, Ordering::SeqCst);
        for s in savers {
            let _ = s.join();
        }
        total_acked += *count.lock().unwrap();
        let (opened, ok, state) = inspect(&db, &frames);
        if !opened {
            open_fail += 1;
            continue;
        }
        if !ok {
            integrity_fail += 1;
        }
        for (f, (ver, want)) in acked.lock().unwrap().iter() {
            match state.get(f) {
                Some((v, got)) if v == ver && got == want => {}
                // A later version: a save that committed but whose answer was cut off.
                Some((v, _)) if v > ver => {}
                _ => lost += 1,
            }
        }
        // The next round starts from what the store holds.
        let mut a = acked.lock().unwrap();
        for (f, st) in state {
            a.insert(f, st);
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    vec![
        Figure::new(
            "kills",
            format!("label saves: kill -9 x {kills} ({total_acked} saves acknowledged, {secs:.0} s): acknowledged saves lost"),
            lost.to_string(),
            "0",
            lost == 0 && kills == cfg.label_kills,
        ),
        Figure::new(
            "kills",
            "label saves: the store failed to open / integrity_check not ok",
            format!("{open_fail} / {integrity_fail}"),
            "0 / 0",
            open_fail == 0 && integrity_fail == 0,
        ),
    ]
}

/// Runs `needle ARGS` and kills it `delay` after its `started` event (or when it ends);
/// returns (last checkpoint iteration announced, start iteration, finished on its own).
fn train_and_kill(
    ctx: &Ctx,
    home: &std::path::Path,
    args: &[&str],
    delay: Duration,
) -> (Option<u64>, Option<u64>, bool, String) {
    let mut child = Command::new(&ctx.bin)
        .arg("--home")
        .arg(home)
        .args(args)
        .env_remove("NEEDLE_HOME")
        .env("NEEDLE_BUNDLED", "off")
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let out = child.stdout.take().unwrap();
    let mut err = child.stderr.take().unwrap();
    let seen: Arc<Mutex<Seen>> = Default::default();
    let reader = {
        let seen = seen.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                let Ok(v) = serde_json::from_str::<serde_json::Value>(&line) else {
                    continue;
                };
                let mut s = seen.lock().unwrap();
                match v["event"].as_str() {
                    Some("started") => {
                        s.1 = v["start_iteration"].as_u64();
                        s.2 = Some(Instant::now());
                    }
                    Some("checkpoint") => s.0 = v["iteration"].as_u64(),
                    _ => {}
                }
            }
        })
    };
    let err_reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = std::io::Read::read_to_string(&mut err, &mut s);
        s
    });
    let give_up = Instant::now() + Duration::from_secs(120);
    let finished = loop {
        if let Ok(Some(_)) = child.try_wait() {
            break true;
        }
        let started = seen.lock().unwrap().2;
        if started.is_some_and(|t| t.elapsed() >= delay) || Instant::now() > give_up {
            let _ = child.kill();
            let _ = child.wait();
            break false;
        }
        pause(Duration::from_millis(5));
    };
    let _ = reader.join();
    let stderr = err_reader.join().unwrap_or_default();
    let s = seen.lock().unwrap();
    (s.0, s.1, finished, stderr)
}

fn training_kills(ctx: &Ctx, cfg: &Config) -> Vec<Figure> {
    let home = ctx.dir("kills-train").join("home");
    let data = ctx.fixture.to_str().unwrap().to_string();
    let mut rng = Rng::new(cfg.seed ^ 0x7EA1);
    let (mut kills, mut behind, mut resume_errors, mut store_bad) = (0, 0, 0, 0);
    let mut last_checkpoint: Option<u64> = None;
    let mut fresh = true;
    let mut examples = Vec::new();
    let t0 = Instant::now();
    while kills < cfg.training_kills {
        let delay = Duration::from_millis(rng.range(20, 1500));
        let args: Vec<&str> = if fresh {
            vec![
                "train",
                "--preset",
                "tiny",
                "--iterations",
                "100000",
                "--checkpoint-every",
                "3",
                "--data",
                &data,
                "--json",
                "--promote",
                "never",
            ]
        } else {
            vec![
                "train",
                "--resume",
                "--data",
                &data,
                "--json",
                "--promote",
                "never",
            ]
        };
        let (ckpt, start, finished, err) = train_and_kill(ctx, &home, &args, delay);
        if !fresh {
            match (start, last_checkpoint) {
                (Some(s), Some(c)) if s < c => {
                    behind += 1;
                    if examples.len() < 3 {
                        examples.push(format!("resumed at {s} after checkpoint {c}"));
                    }
                }
                (None, Some(c)) => {
                    resume_errors += 1;
                    if examples.len() < 3 {
                        examples.push(format!("no resume after checkpoint {c}: {}", err.trim()));
                    }
                }
                _ => {}
            }
        }
        if !finished {
            kills += 1;
        }
        // The next step resumes what this one left (a run killed before its first
        // checkpoint has nothing to resume: start a new one).
        match ckpt.or(if fresh { None } else { last_checkpoint }) {
            Some(c) => {
                last_checkpoint = Some(c);
                fresh = false;
            }
            None => {
                last_checkpoint = None;
                fresh = true;
            }
        }
        let (opened, ok, _) = inspect(&home.join("needle.db"), &[]);
        if !opened || !ok {
            store_bad += 1;
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    vec![
        Figure::new(
            "kills",
            format!("training: kill -9 x {kills} ({secs:.0} s): resumes that started before the last announced checkpoint / could not resume"),
            format!(
                "{behind} / {resume_errors}{}",
                if examples.is_empty() { String::new() } else { format!("; {}", examples.join("; ")) }
            ),
            "0 / 0",
            behind == 0 && resume_errors == 0,
        ),
        Figure::new(
            "kills",
            "training: the store failed to open or integrity_check after a kill",
            store_bad.to_string(),
            "0",
            store_bad == 0,
        ),
    ]
}

pub fn run(ctx: &Ctx, cfg: &Config) -> Vec<Figure> {
    let mut f = label_kills(ctx, cfg);
    f.extend(training_kills(ctx, cfg));
    f
}
