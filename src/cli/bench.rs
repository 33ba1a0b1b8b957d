//! `needle bench`: this machine's training iteration, inference per frame and GFLOP/s, or
//! (`--live`) the live engine's frame rate and a front end's latency.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use needle::infer::BundledModel;
use needle::model::preset::Preset;

use super::{device, parse_channels, parse_wxh, runtime, BadInput};

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Presets to measure, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "cpu")]
    pub preset: Vec<String>,
    #[arg(long, default_value = "rgb")]
    pub channels: String,
    /// Also scaled variants of the paper's table, as WIDTH@WxH (e.g. 0.125@128x96), to choose
    /// a preset by measurement.
    #[arg(long, value_delimiter = ',')]
    pub scaled: Vec<String>,
    /// Timed training iterations (after one warm-up).
    #[arg(long, default_value_t = 5)]
    pub iterations: usize,
    /// Timed inference frames.
    #[arg(long, default_value_t = 20)]
    pub frames: usize,
    /// Instead: the live engine's frame rate and a front end's request latency, alone and
    /// while a training job runs (the bundled model, the synthetic camera, a throw-away home).
    #[arg(long)]
    pub live: bool,
    /// Instead: the frozen backbone's forward (EfficientNet-Lite0 to stage 6, the built-in
    /// weights) on 8 x 128², 1 x 128² and 8 x 96² crops, on the fast kernels and on
    /// candle's pass.
    #[arg(long)]
    pub backbone: bool,
    /// Timed forwards per work of --backbone (after two untimed ones).
    #[arg(long, default_value_t = 15)]
    pub runs: usize,
    /// --backbone without candle's (slow) pass.
    #[arg(long)]
    pub no_candle: bool,
    /// --backbone: also run PyTorch's peer (`bench/peer_backbone.py`, batch-norm folded,
    /// channels-last, fp32, the same thread count) with this Python interpreter, right
    /// after needle's runs, and print needle / PyTorch per work.
    #[arg(long, value_name = "PYTHON")]
    pub peer: Option<PathBuf>,
    /// The peer script --peer runs.
    #[arg(long, default_value = "bench/peer_backbone.py")]
    pub peer_script: PathBuf,
    /// Seconds per phase of --live.
    #[arg(long, default_value_t = 15.0)]
    pub live_seconds: f64,
    /// The model file --live serves (default the bundled one, built into the binary).
    #[arg(long)]
    pub model: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

pub(super) fn run(a: BenchArgs) -> Result<()> {
    if a.live {
        return live(a);
    }
    if a.backbone {
        return backbone(a);
    }
    let channels = parse_channels(&a.channels)?;
    let dev = device()?;
    needle::model::kernels::tune_allocator();
    let mut presets = Vec::new();
    for name in &a.preset {
        presets.push(Preset::by_name(name).ok_or_else(|| {
            BadInput(format!(
                "unknown preset {name:?} (known: {})",
                Preset::names().join(", ")
            ))
        })?);
    }
    for spec in &a.scaled {
        let bad = || {
            BadInput(format!(
                "--scaled {spec:?}: expected WIDTH@WxH, e.g. 0.125@128x96"
            ))
        };
        let (m, size) = spec.split_once('@').ok_or_else(bad)?;
        let (w, h) = parse_wxh(size).ok_or_else(bad)?;
        let m: f64 = m.parse().map_err(|_| bad())?;
        let mut p = Preset::scaled(&format!("scaled-{spec}"), m, w, h);
        p.lr = Preset::cpu().lr;
        p.validate().map_err(|e| BadInput(e.to_string()))?;
        presets.push(p);
    }
    // The machine's f32 matrix-product ceiling, measured now, beside the achieved figures.
    let ceiling = needle::model::kernels::bench::matmul_ceiling_gflops();
    if a.json {
        println!("{}", serde_json::json!({"matmul_ceiling_gflops": ceiling}));
    } else {
        println!("f32 matrix-product ceiling of this machine (2048³, gemm): {ceiling:.0} GFLOP/s");
    }
    // How fast one-shot episodes render, beside the training iterations they feed.
    for (w, h) in [(128, 96), (256, 192)] {
        let r = needle::data::synth::episode_rate(w, h, false, 100);
        if a.json {
            println!("{}", serde_json::to_string(&r)?);
        } else {
            println!(
                "episodes {w}x{h} (needle + haystack, RGB): {:.0}/s on 1 thread ({:.1} ms each), {:.0}/s streamed on {} threads",
                r.one_thread,
                1e3 / r.one_thread,
                r.stream,
                r.threads
            );
        }
    }
    for preset in presets {
        let r = needle::bench::run(&preset, channels, a.iterations.max(1), a.frames, &dev)?;

        if a.json {
            println!("{}", serde_json::to_string(&r)?);
        } else {
            println!(
                "{} ({}x{}, {}, {} parameters, batch {}, {} kernels):\n  training iteration  {:>9.3} s   ({:.2} iterations/s, {:.1} GFLOP/s, {:.2} of the ceiling)\n  one haystack frame  {:>9.2} ms  ({:.1} GFLOP/s, {:.2} of the ceiling; prototype cached)\n  320x240 camera frame{:>9.2} ms  (resize, pass, instances; one prototype)\n  4000 iterations     {:>9.1} min",
                r.preset, r.input.0, r.input.1, r.channels, r.parameters, r.batch, r.kernels,
                r.train_iteration_s, 1.0 / r.train_iteration_s, r.train_gflops, r.train_gflops / ceiling, r.inference_ms,
                r.inference_gflops, r.inference_gflops / ceiling, r.frame_320x240_ms,
                r.train_iteration_s * 4000.0 / 60.0
            );
        }
    }
    Ok(())
}

fn backbone(a: BenchArgs) -> Result<()> {
    use needle::bench::BackboneBench;
    use needle::model::backbone::Path;

    needle::model::kernels::tune_allocator();
    if let Some(_py) = &a.peer {
        if !a.peer_script.is_file() {
            return Err(BadInput(format!(
                "--peer: no peer script at {} (run from the repository root, or give --peer-script)",
                a.peer_script.display()
            ))
            .into());
        }
    }
    let avx2 = needle::model::kernels::avx2::avx2_fma_detected();
    let mut paths = vec![Path::detect()];
    if !a.no_candle && paths[0] != Path::Candle {
        paths.push(Path::Candle);
    }
    let mut rows = needle::bench::backbone(a.runs, &paths)?;
    let threads = rows.first().map_or(1, |r| r.threads);
    if let Some(py) = &a.peer {
        let out = std::process::Command::new(py)
            .arg(&a.peer_script)
            .args(["--json", "--threads", &threads.to_string()])
            .args(["--runs", &a.runs.to_string()])
            .output()
            .map_err(|e| BadInput(format!("--peer: cannot run {}: {e}", py.display())))?;
        if !out.status.success() {
            let err = String::from_utf8_lossy(&out.stderr);
            return Err(BadInput(format!(
                "--peer: {} {} failed: {}",
                py.display(),
                a.peer_script.display(),
                err.lines().last().unwrap_or("(no message)")
            ))
            .into());
        }
        for line in String::from_utf8_lossy(&out.stdout).lines() {
            if line.starts_with('{') {
                rows.push(serde_json::from_str::<BackboneBench>(line)?);
            }
        }
    }
    if a.json {
        for r in &rows {
            println!("{}", serde_json::to_string(r)?);
        }
        return Ok(());
    }
    println!(
        "frozen backbone (EfficientNet-Lite0 to stage 6, fp32, forward), {threads} threads, CPU AVX2+FMA: {}, NEEDLE_KERNELS: {}",
        if avx2 { "yes" } else { "no" },
        std::env::var("NEEDLE_KERNELS").unwrap_or_else(|_| "(unset)".into())
    );
    for r in &rows {
        println!(
            "  {:<12} {} x {:>3}x{:<3} {:>8.2} ms median {:>8.2} ms min  ({} runs, {:.2} GFLOP, {:.1} GFLOP/s)",
            r.path, r.batch, r.size, r.size, r.median_ms, r.min_ms, r.runs, r.gflop_per_forward, r.gflops
        );
    }
    let peer = |b: usize, s: usize| {
        rows.iter()
            .find(|r| r.path == "pytorch" && r.batch == b && r.size == s)
    };
    for r in rows.iter().filter(|r| r.path != "pytorch") {
        if let Some(p) = peer(r.batch, r.size) {
            println!(
                "ratio {}/pytorch (<= 1.0: needle at least as fast; target <= 0.7) {} x {}x{}: {:.2} (min {:.2})",
                r.path,
                r.batch,
                r.size,
                r.size,
                r.median_ms / p.median_ms,
                r.min_ms / p.min_ms
            );
        }
    }
    Ok(())
}

fn live(a: BenchArgs) -> Result<()> {
    let model = match a.model.clone() {
        Some(p) if !p.is_file() => {
            return Err(BadInput(format!(
                "{} not found: name a model file with --model",
                p.display()
            ))
            .into())
        }
        Some(p) => BundledModel::File(p),
        None if needle::infer::bundled::switched_off() => {
            return Err(BadInput(format!(
                "the bundled model is switched off ({}=off): name a model with --model",
                needle::infer::bundled::ENV
            ))
            .into())
        }
        None => BundledModel::Embedded,
    };
    let fixture = PathBuf::from("datasets/fixture");
    if !fixture.join("dataset.json").is_file() {
        return Err(BadInput(
            "datasets/fixture not found: run needle bench --live from the source tree".into(),
        )
        .into());
    }
    needle::model::kernels::tune_allocator();
    let home = std::env::temp_dir().join(format!("needle-bench-live-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&home);
    let rt = runtime()?;
    let secs = a.live_seconds.clamp(1.0, 600.0);
    let r = rt.block_on(needle::engine::livebench::live_bench(
        &home, model, &fixture, secs,
    ));
    drop(rt);
    let _ = std::fs::remove_dir_all(&home);
    let r = r?;
    if a.json {
        println!("{}", serde_json::to_string(&r)?);
        return Ok(());
    }
    println!(
        "live engine: {} ({} preset), synthetic camera {}x{}, one prototype",
        r.model, r.preset, r.frame.0, r.frame.1
    );
    for p in &r.phases {
        let train = p
            .train_iterations_per_s
            .map(|t| format!(", training {t:.2} it/s"))
            .unwrap_or_default();
        println!(
            "  {:<20} {:>6.1} frames/s segmented, {:.1} ms each ({} in, {} dropped as stale){train}\n  {:<20} front-end request p50 {:.2} ms, p99 {:.2} ms, max {:.1} ms ({} requests)",
            p.name, p.fps, p.segment_p50_ms, p.frames_in, p.frames_dropped, "", p.probe_p50_ms, p.probe_p99_ms, p.probe_max_ms, p.probes
        );
    }
    Ok(())
}
