//! The reliability harness: the real `needle` binary on loopback, driven by plain sockets
//! and child processes, measured against what the issue asks (issue 20):
//! - kill -9 at random moments during label saves and training: acknowledged saves lost,
//!   `integrity_check`, the store opening, checkpoints resumable ([`kills`]);
//! - generated hostile and odd images through `/api/segment` and `needle segment`: no
//!   panic, no 5xx, every refusal a 4xx or exit 2 with one line; peak memory of the server
//!   with 32 clients sending 40-megapixel images ([`hostile`]);
//! - promote/rollback swaps under a steady segmentation load: failed requests, the model id
//!   of every answer matching its sha, latency ([`swaps`]);
//! - 32 concurrent label savers: latency, 409s, nothing lost ([`labels`]);
//! - slow and idle connections: the page still answers, the slow ones are closed
//!   ([`slow`]);
//! - the cross-site matrix: Origin x Sec-Fetch-Site x method x route ([`matrix`]);
//! - a plant's faults (issue 26): its database killed and restarted under load
//!   ([`outage`]), a worker cut off past its lease while another takes its run
//!   ([`partition`]), a home's disk filled while it saves and trains ([`disk`]).
//!
//! Everything is bounded in count and time by a [`Config`]; [`Config::short`] is what CI
//! runs (`tests/reliability.rs`), [`Config::full`] the figures of `RELIABILITY.md`
//! (`bench/reliability/run.sh`). All traffic stays on this machine (127.0.0.1, and a veth
//! pair into a network namespace of the partition section's own).

#![allow(dead_code)]

pub mod disk;
pub mod hostile;
pub mod http;
pub mod kills;
pub mod labels;
pub mod matrix;
pub mod outage;
pub mod partition;
pub mod server;
pub mod slow;
pub mod swaps;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

/// How much of each measurement to run.
#[derive(Debug, Clone)]
pub struct Config {
    pub name: &'static str,
    pub seed: u64,
    pub label_kills: usize,
    pub training_kills: usize,
    pub hostile_http: usize,
    pub hostile_cli: usize,
    /// Concurrent clients sending 40 MP images, and images each sends.
    pub big_clients: usize,
    pub big_rounds: usize,
    pub swaps: usize,
    pub swap_rate: f64,
    pub swap_seconds: f64,
    pub label_clients: usize,
    pub label_rate: f64,
    pub label_seconds: f64,
    pub slow_connections: usize,
    pub header_timeout_s: u64,
    pub body_timeout_s: u64,
    /// kill -9/restart cycles of the plant's database, the uploads per second segmented
    /// meanwhile, the label saves per second (from `label_clients` clients), and how long
    /// the server stays up and down in each cycle.
    pub outage_cycles: usize,
    pub outage_rate: f64,
    pub outage_save_rate: f64,
    pub outage_up_s: f64,
    pub outage_down_s: f64,
    /// Partitions of a worker from the database, and the iterations of each run.
    pub partitions: usize,
    pub partition_iterations: u64,
    /// The small disk: its size, how often it is filled, and how long it stays full.
    pub disk_mb: u64,
    pub disk_fills: usize,
    pub disk_full_s: f64,
}

impl Config {
    /// CI: a minute or two on two cores.
    pub fn short() -> Self {
        Self {
            name: "short",
            seed: 20,
            label_kills: 12,
            training_kills: 4,
            hostile_http: 300,
            hostile_cli: 30,
            big_clients: 8,
            big_rounds: 1,
            swaps: 40,
            swap_rate: 50.0,
            swap_seconds: 8.0,
            label_clients: 32,
            label_rate: 100.0,
            label_seconds: 8.0,
            slow_connections: 100,
            header_timeout_s: 2,
            body_timeout_s: 3,
            outage_cycles: 3,
            outage_rate: 50.0,
            outage_save_rate: 50.0,
            outage_up_s: 1.5,
            outage_down_s: 5.0,
            partitions: 1,
            partition_iterations: 60,
            disk_mb: 48,
            disk_fills: 1,
            disk_full_s: 3.0,
        }
    }

    /// The figures of RELIABILITY.md.
    pub fn full() -> Self {
        Self {
            name: "full",
            seed: 20,
            label_kills: 800,
            training_kills: 200,
            hostile_http: 5000,
            hostile_cli: 5000,
            big_clients: 32,
            big_rounds: 3,
            swaps: 600,
            swap_rate: 200.0,
            swap_seconds: 120.0,
            label_clients: 32,
            label_rate: 100.0,
            label_seconds: 60.0,
            slow_connections: 500,
            header_timeout_s: 10,
            body_timeout_s: 30,
            outage_cycles: 50,
            outage_rate: 200.0,
            outage_save_rate: 100.0,
            outage_up_s: 2.0,
            outage_down_s: 5.0,
            partitions: 20,
            partition_iterations: 60,
            disk_mb: 48,
            disk_fills: 5,
            disk_full_s: 4.0,
        }
    }
}

impl Config {
    /// The counts and durations multiplied by `f` (at least one of each, and 2 s), the
    /// rates, concurrency and connection counts kept: the same measurements, shorter, for
    /// a machine that cannot give the full run its time. The figures then say the counts
    /// they were made with.
    pub fn scaled(mut self, f: f64) -> Self {
        let n = |x: usize| ((x as f64 * f).round() as usize).max(1);
        let s = |x: f64| (x * f).max(2.0);
        self.label_kills = n(self.label_kills);
        self.training_kills = n(self.training_kills);
        self.hostile_http = n(self.hostile_http);
        self.hostile_cli = n(self.hostile_cli);
        self.big_rounds = n(self.big_rounds);
        self.swaps = n(self.swaps);
        self.swap_seconds = s(self.swap_seconds);
        self.label_seconds = s(self.label_seconds);
        self.outage_cycles = n(self.outage_cycles);
        self.partitions = n(self.partitions);
        self.disk_fills = n(self.disk_fills);
        self
    }
}

/// What every section needs: the binary, the committed fixture, a scratch folder.
pub struct Ctx {
    pub bin: PathBuf,
    pub fixture: PathBuf,
    pub work: PathBuf,
}

impl Ctx {
    /// A new empty folder under the scratch folder.
    pub fn dir(&self, name: &str) -> PathBuf {
        let d = self.work.join(name);
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("a scratch folder");
        d
    }

    /// `needle ARGS` on `home` (bundled model off unless `bundled`), to completion.
    pub fn needle(&self, home: &Path, args: &[&str], bundled: bool) -> std::process::Output {
        self.needle_env(home, args, bundled, &[])
    }

    /// [`Ctx::needle`] with more environment (a plant's `NEEDLE_STORE`).
    pub fn needle_env(
        &self,
        home: &Path,
        args: &[&str],
        bundled: bool,
        envs: &[(&str, &str)],
    ) -> std::process::Output {
        let mut c = Command::new(&self.bin);
        c.arg("--home").arg(home).args(args);
        c.env_remove("NEEDLE_HOME").env("RUST_LOG", "warn");
        c.envs(envs.iter().copied());
        if !bundled {
            c.env("NEEDLE_BUNDLED", "off");
        }
        c.output().expect("run needle")
    }

    /// A home with the fixture imported (30 labelled frames).
    pub fn home_with_fixture(&self, name: &str) -> PathBuf {
        let home = self.dir(name).join("home");
        let o = self.needle(&home, &["import", self.fixture.to_str().unwrap()], false);
        assert!(
            o.status.success(),
            "import: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        home
    }

    /// Trains a tiny model on `home`'s labels; returns its (id, file relative to home).
    pub fn train_tiny(&self, home: &Path, iterations: u32, promote: &str) -> (i64, String) {
        self.train_tiny_env(home, iterations, promote, &[])
    }

    /// [`Ctx::train_tiny`] with more environment (a plant's store).
    pub fn train_tiny_env(
        &self,
        home: &Path,
        iterations: u32,
        promote: &str,
        envs: &[(&str, &str)],
    ) -> (i64, String) {
        let it = iterations.to_string();
        let o = self.needle_env(
            home,
            &[
                "train",
                "--preset",
                "tiny",
                "--iterations",
                &it,
                "--json",
                "--promote",
                promote,
            ],
            false,
            envs,
        );
        assert!(
            o.status.success(),
            "train: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let out = String::from_utf8_lossy(&o.stdout);
        let m: serde_json::Value = out
            .lines()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .find(|v| v["event"] == "model")
            .expect("a model event");
        (
            m["id"].as_i64().unwrap(),
            m["file"].as_str().unwrap().to_string(),
        )
    }

    /// The fixture's first single-part image (a needle) and its class name.
    pub fn needle_image(&self) -> (PathBuf, String) {
        let d: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(self.fixture.join("dataset.json")).unwrap(),
        )
        .unwrap();
        let s = d["scenes"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["objects"].as_array().unwrap().len() == 1)
            .unwrap();
        (
            self.fixture.join(s["rgb"].as_str().unwrap()),
            s["objects"][0]["class"].as_str().unwrap().to_string(),
        )
    }
}

/// A small seeded generator (xorshift64*): the harness's runs are replayable by seed.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
    pub fn next_u64(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    /// Uniform in `lo..hi` (hi exclusive; lo when empty).
    pub fn range(&mut self, lo: u64, hi: u64) -> u64 {
        if hi <= lo {
            return lo;
        }
        lo + self.next_u64() % (hi - lo)
    }
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    pub fn pick<'a, T>(&mut self, xs: &'a [T]) -> &'a T {
        &xs[self.range(0, xs.len() as u64) as usize]
    }
}

/// A frame's circles as the sections compare them: (class, x, y, radius), in hundredths
/// of a pixel.
pub type Canon = Vec<(i64, i64, i64, i64)>;

/// The circles of a frame's labels JSON, rounded to [`Canon`].
pub fn canon(labels: &serde_json::Value) -> Canon {
    labels
        .as_array()
        .map(|a| {
            a.iter()
                .map(|l| {
                    (
                        l["class_id"].as_i64().unwrap_or(-1),
                        (l["x"].as_f64().unwrap_or(-1.0) * 100.0).round() as i64,
                        (l["y"].as_f64().unwrap_or(-1.0) * 100.0).round() as i64,
                        (l["radius"].as_f64().unwrap_or(-1.0) * 100.0).round() as i64,
                    )
                })
                .collect()
        })
        .unwrap_or_default()
}

/// One line for a section that cannot run here; under `CI=true` it is a failing figure.
pub fn skipped(section: &'static str, why: &str) -> Vec<Figure> {
    let ci = std::env::var("CI").is_ok_and(|v| v == "true");
    eprintln!("note: skipping the reliability section {section}: {why}");
    vec![Figure::new(
        section,
        "section ran",
        format!("skipped: {why}"),
        "ran (CI=true fails a skip)",
        !ci,
    )]
}

/// Percentile (0..=100) of milliseconds, nearest rank.
pub fn percentile(xs: &[f64], p: f64) -> f64 {
    if xs.is_empty() {
        return f64::NAN;
    }
    let mut v = xs.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let rank = ((p / 100.0) * v.len() as f64).ceil().max(1.0) as usize;
    v[rank.min(v.len()) - 1]
}

/// One measured figure: what, the value, the target, whether it holds.
#[derive(Debug, Clone)]
pub struct Figure {
    pub section: &'static str,
    pub what: String,
    pub value: String,
    pub target: String,
    pub pass: bool,
    /// A speed figure: reported beside the others, but judged only in the full run on a
    /// quiet machine (`run.sh`), never by the test suite on a shared one.
    pub timing: bool,
}

impl Figure {
    pub fn new(
        section: &'static str,
        what: impl Into<String>,
        value: impl Into<String>,
        target: impl Into<String>,
        pass: bool,
    ) -> Self {
        Self {
            section,
            what: what.into(),
            value: value.into(),
            target: target.into(),
            pass,
            timing: false,
        }
    }

    /// This figure as a speed figure (see [`Figure::timing`]).
    pub fn timed(mut self) -> Self {
        self.timing = true;
        self
    }
}

/// Markdown of the figures.
pub fn table(figs: &[Figure]) -> String {
    let mut s =
        String::from("| section | measure | value | target | holds |\n|---|---|---|---|---|\n");
    for f in figs {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} |\n",
            f.section,
            f.what,
            f.value,
            f.target,
            if f.pass { "yes" } else { "**no**" }
        ));
    }
    s
}

/// Runs every section (or those named in `only`) and returns the figures.
pub fn run(ctx: &Ctx, cfg: &Config, only: &[String]) -> Vec<Figure> {
    let want = |s: &str| only.is_empty() || only.iter().any(|o| o == s);
    let mut figs = Vec::new();
    let mut section = |name: &'static str, f: &dyn Fn() -> Vec<Figure>| {
        if want(name) {
            let t0 = std::time::Instant::now();
            eprintln!("reliability: {name} ...");
            let got = f();
            eprintln!(
                "reliability: {name} done in {:.0} s",
                t0.elapsed().as_secs_f64()
            );
            for g in &got {
                eprintln!(
                    "  {} {}: {} (target {})",
                    if g.pass { "ok  " } else { "FAIL" },
                    g.what,
                    g.value,
                    g.target
                );
            }
            figs.extend(got);
        }
    };
    section("matrix", &|| matrix::run(ctx, cfg));
    section("slow", &|| slow::run(ctx, cfg));
    section("labels", &|| labels::run(ctx, cfg));
    section("swaps", &|| swaps::run(ctx, cfg));
    section("hostile", &|| hostile::run(ctx, cfg));
    section("kills", &|| kills::run(ctx, cfg));
    section("outage", &|| outage::run(ctx, cfg));
    section("partition", &|| partition::run(ctx, cfg));
    section("disk", &|| disk::run(ctx, cfg));
    figs
}

/// Sleeps; the harness paces load by the clock on purpose (open-loop rates, kill times).
pub fn pause(d: Duration) {
    std::thread::sleep(d)
}
