//! `cargo run --release --example reliability -- [--short|--full] [--scale F]
//! [--only SECTION,...] [--seed N] [--bin PATH] [--out FILE]`: the reliability figures of issue 20 (see
//! `harness/mod.rs`), printed as a markdown table and written to `--out`.

#[path = "harness/mod.rs"]
mod harness;

use std::path::PathBuf;

fn main() {
    let mut cfg = harness::Config::full();
    let mut only: Vec<String> = Vec::new();
    let mut out: Option<PathBuf> = None;
    let mut scale: Option<f64> = None;
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    // The example lives in target/release/examples; the binary beside it, one up.
    let mut bin = std::env::current_exe()
        .ok()
        .and_then(|p| Some(p.parent()?.parent()?.join("needle")))
        .unwrap_or_else(|| root.join("target/release/needle"));
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--short" => cfg = harness::Config::short(),
            "--full" => cfg = harness::Config::full(),
            "--only" => {
                only = args
                    .next()
                    .unwrap_or_default()
                    .split(',')
                    .map(str::to_string)
                    .collect()
            }
            "--bin" => bin = PathBuf::from(args.next().expect("--bin PATH")),
            "--out" => out = Some(PathBuf::from(args.next().expect("--out FILE"))),
            "--scale" => {
                let f: f64 = args.next().and_then(|s| s.parse().ok()).expect("--scale F");
                assert!(f > 0.0, "--scale must be positive");
                scale = Some(f);
            }
            "--seed" => cfg.seed = args.next().and_then(|s| s.parse().ok()).expect("--seed N"),
            other => {
                eprintln!("reliability: unknown argument {other:?}");
                std::process::exit(2);
            }
        }
    }
    if let Some(f) = scale {
        let seed = cfg.seed;
        cfg = cfg.scaled(f);
        cfg.seed = seed;
    }
    assert!(
        bin.exists(),
        "no needle binary at {} (cargo build --release first)",
        bin.display()
    );
    let work = tempfile::tempdir().expect("a scratch folder");
    let ctx = harness::Ctx {
        bin,
        fixture: root.join("datasets/fixture"),
        work: work.path().to_path_buf(),
    };
    let t0 = std::time::Instant::now();
    let figs = harness::run(&ctx, &cfg, &only);
    let table = harness::table(&figs);
    let failed = figs.iter().filter(|f| !f.pass).count();
    let report = format!(
        "Configuration `{}`{} (seed {}), {:.0} s, {} figures, {} not holding.\n\n{table}",
        cfg.name,
        scale.map(|f| format!(" scaled by {f}")).unwrap_or_default(),
        cfg.seed,
        t0.elapsed().as_secs_f64(),
        figs.len(),
        failed
    );
    println!("{report}");
    if let Some(p) = out {
        std::fs::write(&p, &report).expect("write --out");
    }
    std::process::exit(if failed == 0 { 0 } else { 1 });
}
