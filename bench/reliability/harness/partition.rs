//! A worker cut off from the plant's database for longer than its lease, while a second
//! worker takes its run over: the first worker runs in a network namespace of its own (a
//! veth pair, addresses on this machine only) and is cut with `iptables` inside it; the
//! database is a throw-away server of the section's own. Each repetition asks:
//! - exactly one model is registered for the run (the cut-off worker's late writes, its
//!   checkpoints, progress and model, are refused by the lease's epoch);
//! - the run's recorded progress and its stored checkpoints never go backwards;
//! - the fenced worker stops the run, with one line, once it hears from the store again.
//!
//! Needs root (namespaces, veth, iptables): without it the section says so in one line,
//! and under `CI=true` that is a failing figure.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::{skipped, Config, Ctx, Figure};
use needle::store::test_server::OwnServer;
use needle::store::{Origin, RunStatus, SharedOptions, Store};

/// The lease of both workers (and how long the cut lasts beyond it).
const LEASE_S: u64 = 3;

/// A network namespace with a veth pair to this machine: `host` on this side, `inside`
/// in the namespace. Removed when dropped.
struct Netns {
    name: String,
    host_if: String,
    host: String,
    inside: String,
}

fn ip(args: &[&str]) -> Result<(), String> {
    let o = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("cannot run ip: {e}"))?;
    if o.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&o.stderr).trim()
        ))
    }
}

impl Netns {
    fn new() -> Result<Netns, String> {
        let id = std::process::id() % 100_000;
        let net = 1 + std::process::id() % 250;
        let n = Netns {
            name: format!("needle-p{id}"),
            host_if: format!("nph{id}"),
            host: format!("10.213.{net}.1"),
            inside: format!("10.213.{net}.2"),
        };
        let peer = format!("npn{id}");
        let _ = ip(&["netns", "del", &n.name]);
        let _ = ip(&["link", "del", &n.host_if]);
        ip(&["netns", "add", &n.name])?;
        ip(&[
            "link", "add", &n.host_if, "type", "veth", "peer", "name", &peer,
        ])?;
        ip(&["link", "set", &peer, "netns", &n.name])?;
        ip(&["addr", "add", &format!("{}/30", n.host), "dev", &n.host_if])?;
        ip(&["link", "set", &n.host_if, "up"])?;
        let inside = format!("{}/30", n.inside);
        ip(&[
            "netns", "exec", &n.name, "ip", "addr", "add", &inside, "dev", &peer,
        ])?;
        ip(&["netns", "exec", &n.name, "ip", "link", "set", &peer, "up"])?;
        ip(&["netns", "exec", &n.name, "ip", "link", "set", "lo", "up"])?;
        // iptables must work in it too (the cut).
        n.iptables("-L", false)?;
        Ok(n)
    }

    /// `iptables -A/-D` the rules that drop everything between the namespace and the host.
    fn iptables(&self, op: &str, rules: bool) -> Result<(), String> {
        let run = |args: &[&str]| -> Result<(), String> {
            let o = Command::new("ip")
                .args(["netns", "exec", &self.name, "iptables"])
                .args(args)
                .output()
                .map_err(|e| format!("cannot run iptables: {e}"))?;
            if o.status.success() {
                Ok(())
            } else {
                Err(format!(
                    "iptables {}: {}",
                    args.join(" "),
                    String::from_utf8_lossy(&o.stderr).trim()
                ))
            }
        };
        if !rules {
            return run(&[op, "OUTPUT", "-n"]).map(|_| ());
        }
        run(&[op, "OUTPUT", "-d", &self.host, "-j", "DROP"])?;
        run(&[op, "INPUT", "-s", &self.host, "-j", "DROP"])
    }

    fn cut(&self) -> Result<(), String> {
        self.iptables("-A", true)
    }

    fn heal(&self) -> Result<(), String> {
        self.iptables("-D", true)
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        let _ = ip(&["link", "del", &self.host_if]);
        let _ = ip(&["netns", "del", &self.name]);
    }
}

/// A `needle worker` child: its session, its stderr in a file.
struct Worker {
    child: Child,
    session: String,
    log: std::path::PathBuf,
}

impl Worker {
    fn start(ctx: &Ctx, home: &Path, url: &str, netns: Option<&str>, log: &Path) -> Worker {
        let err = std::fs::File::create(log).expect("a worker log");
        let mut c = match netns {
            Some(ns) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", ns]).arg(&ctx.bin);
                c
            }
            None => Command::new(&ctx.bin),
        };
        c.arg("--home")
            .arg(home)
            .args(["worker", "--poll-seconds", "0.3"])
            .env_remove("NEEDLE_HOME")
            .env("NEEDLE_STORE", url)
            .env("NEEDLE_LEASE_SECONDS", LEASE_S.to_string())
            .env("NEEDLE_BUNDLED", "off")
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::from(err));
        let mut child = c.spawn().expect("start needle worker");
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        let first = lines
            .next()
            .and_then(|l| l.ok())
            .unwrap_or_else(|| panic!("the worker printed nothing: {}", read(log)));
        let session = first
            .split("(session ")
            .nth(1)
            .and_then(|s| s.split(',').next())
            .unwrap_or_else(|| panic!("{first}"))
            .to_string();
        std::thread::spawn(move || for _ in lines.by_ref() {});
        Worker {
            child,
            session,
            log: log.to_path_buf(),
        }
    }

    fn stderr(&self) -> String {
        read(&self.log)
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_default()
}

/// What one repetition found.
#[derive(Default)]
struct Rep {
    models: usize,
    backwards: usize,
    fenced_stopped: bool,
    taken_over: bool,
    fence_lines: usize,
}

pub fn run(ctx: &Ctx, cfg: &Config) -> Vec<Figure> {
    // SAFETY: a plain libc call.
    if unsafe { libc::geteuid() } != 0 {
        return skipped("partition", "network namespaces and iptables need root");
    }
    let ns = match Netns::new() {
        Ok(n) => n,
        Err(why) => return skipped("partition", &why),
    };
    let pg = match OwnServer::start(Some(&ns.host)) {
        Ok(s) => s,
        Err(why) => return skipped("partition", &why),
    };
    let url = pg.create_database("partition").expect("a database");
    let inside_url = pg.url(&ns.host, "partition");
    let dir = ctx.dir("partition");
    let station = dir.join("station");
    let o = ctx.needle_env(
        &station,
        &["import", ctx.fixture.to_str().unwrap()],
        false,
        &[("NEEDLE_STORE", url.as_str())],
    );
    assert!(
        o.status.success(),
        "import: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    let db = rt
        .block_on(Store::connect(&url, &SharedOptions::default()))
        .expect("the harness's store session");
    let mut reps = Vec::new();
    for rep in 0..cfg.partitions {
        let t0 = Instant::now();
        let r = one(ctx, cfg, &rt, &db, &ns, &url, &inside_url, &dir, rep);
        eprintln!(
            "partition {}: {} model(s), {} backward step(s), fenced worker stopped: {}, in {:.0} s",
            rep + 1,
            r.models,
            r.backwards,
            r.fenced_stopped,
            t0.elapsed().as_secs_f64()
        );
        reps.push(r);
    }
    rt.block_on(db.close());
    let n = reps.len();
    let one_model = reps.iter().filter(|r| r.models == 1).count();
    let backwards: usize = reps.iter().map(|r| r.backwards).sum();
    let stopped = reps.iter().filter(|r| r.fenced_stopped).count();
    let taken = reps.iter().filter(|r| r.taken_over).count();
    let lines: usize = reps.iter().map(|r| r.fence_lines).sum();
    vec![
        Figure::new(
            "partition",
            format!("runs taken over by the second worker while the first was cut off (lease {LEASE_S} s)"),
            format!("{taken}/{n}"),
            "all",
            taken == n && n > 0,
        ),
        Figure::new(
            "partition",
            "runs with exactly one model registered",
            format!("{one_model}/{n}"),
            "all",
            one_model == n && n > 0,
        ),
        Figure::new(
            "partition",
            "steps back in a run's progress or its stored checkpoints",
            backwards.to_string(),
            "0",
            backwards == 0,
        ),
        Figure::new(
            "partition",
            "cut-off workers that stopped the run once they heard from the store",
            format!("{stopped}/{n} ({lines} refused writes or lost-lease lines)"),
            "all",
            stopped == n && n > 0,
        ),
    ]
}

#[allow(clippy::too_many_arguments)]
fn one(
    ctx: &Ctx,
    cfg: &Config,
    rt: &tokio::runtime::Runtime,
    db: &Store,
    ns: &Netns,
    url: &str,
    inside_url: &str,
    dir: &Path,
    rep: usize,
) -> Rep {
    let settings = needle::train::TrainSettings {
        preset: Some("tiny".into()),
        iterations: cfg.partition_iterations,
        checkpoint_every: 10,
        ..Default::default()
    };
    let tcfg = settings.config("tiny").unwrap();
    let run = rt
        .block_on(db.queue_run(
            tcfg.iterations as i64,
            &serde_json::to_string(&tcfg).unwrap(),
            Origin::Cli,
        ))
        .expect("a queued run");
    let ckpt = format!("{}/ckpt-", run.checkpoint_dir);
    // Progress and the newest stored checkpoint, sampled all along: never backwards.
    let stop = Arc::new(AtomicBool::new(false));
    let backwards = Arc::new(Mutex::new(0usize));
    let sampler = {
        let (stop, backwards, db, ckpt) =
            (stop.clone(), backwards.clone(), db.clone(), ckpt.clone());
        let h = rt.handle().clone();
        std::thread::spawn(move || {
            let (mut done, mut newest) = (0i64, 0u64);
            while !stop.load(Ordering::Relaxed) {
                if let Ok(r) = h.block_on(db.run(run.id)) {
                    if r.iterations_done < done {
                        eprintln!(
                            "partition: progress went from {done} to {}",
                            r.iterations_done
                        );
                        *backwards.lock().unwrap() += 1;
                    }
                    done = done.max(r.iterations_done);
                }
                if let Ok(files) = h.block_on(db.files_under(&ckpt)) {
                    let top = files
                        .iter()
                        .filter_map(|f| {
                            f.path
                                .strip_prefix(&ckpt)?
                                .strip_suffix(".json")?
                                .parse::<u64>()
                                .ok()
                        })
                        .max();
                    if let Some(t) = top {
                        if t < newest {
                            eprintln!("partition: the newest checkpoint went from {newest} to {t}");
                            *backwards.lock().unwrap() += 1;
                        }
                        newest = newest.max(t);
                    }
                }
                std::thread::sleep(Duration::from_millis(100));
            }
        })
    };
    let row = |rt: &tokio::runtime::Runtime| rt.block_on(db.run(run.id)).ok();
    let wait = |what: &str, limit: Duration, f: &dyn Fn() -> bool| -> bool {
        let t = Instant::now();
        while t.elapsed() < limit {
            if f() {
                return true;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        eprintln!("partition: gave up waiting for {what}");
        false
    };
    let mut found = Rep::default();
    let a = Worker::start(
        ctx,
        &dir.join("worker-a"),
        inside_url,
        Some(&ns.name),
        &dir.join(format!("worker-a-{rep}.log")),
    );
    let trained = wait(
        "the first worker's checkpoints",
        Duration::from_secs(300),
        &|| {
            row(rt).is_some_and(|r| {
                r.lease_owner.as_deref() == Some(&a.session) && r.iterations_done >= 20
            })
        },
    );
    if trained {
        ns.cut().expect("the cut");
        let t_cut = Instant::now();
        let b = Worker::start(
            ctx,
            &dir.join("worker-b"),
            url,
            None,
            &dir.join(format!("worker-b-{rep}.log")),
        );
        found.taken_over = wait(
            "the second worker's claim",
            Duration::from_secs(60),
            &|| row(rt).is_some_and(|r| r.lease_owner.as_deref() == Some(&b.session)),
        );
        // Cut for twice the lease at least, and past the claim.
        let hold = Duration::from_secs(2 * LEASE_S + 2);
        if t_cut.elapsed() < hold {
            std::thread::sleep(hold - t_cut.elapsed());
        }
        ns.heal().expect("the heal");
        wait("the run to finish", Duration::from_secs(600), &|| {
            row(rt).is_some_and(|r| !matches!(r.status, RunStatus::Running | RunStatus::Queued))
        });
        let stopped_line = |s: &str| {
            s.lines()
                .filter(|l| {
                    l.contains("was taken over by another worker")
                        || l.contains("now: stopping it here")
                })
                .count()
        };
        found.fenced_stopped = wait(
            "the cut-off worker's line",
            Duration::from_secs(60),
            &|| stopped_line(&a.stderr()) > 0,
        );
        found.fence_lines = stopped_line(&a.stderr());
        let end = row(rt);
        if end.as_ref().is_none_or(|r| r.status != RunStatus::Finished) {
            eprintln!(
                "partition: the run ended {:?}; worker b: {}",
                end.map(|r| r.status),
                b.stderr()
            );
        }
        drop(b);
    } else {
        eprintln!("partition: worker a: {}", a.stderr());
    }
    drop(a);
    stop.store(true, Ordering::Relaxed);
    let _ = sampler.join();
    found.backwards = *backwards.lock().unwrap();
    found.models = rt
        .block_on(db.models())
        .map(|m| {
            m.iter()
                .filter(|m| m.training_run_id == Some(run.id))
                .count()
        })
        .unwrap_or(0);
    found
}
