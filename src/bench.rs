//! The arithmetic of the network (multiply-accumulates per pass, from the preset's table),
//! so that benchmarks can state achieved GFLOP/s against the machine's ceiling.

use crate::model::preset::{Channels, CompareTable, Preset};

/// Multiply-accumulates of one image through each pass.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Macs {
    /// Encoder stacks 1-6 (shared by both passes).
    pub encoder: u64,
    /// Stacks 7-8: the needle vector's head.
    pub head: u64,
    /// The transposed-conv decoder.
    pub decoder: u64,
}

impl Macs {
    pub fn needle_pass(&self) -> u64 {
        self.encoder + self.head
    }
    pub fn gated_pass(&self) -> u64 {
        self.encoder + self.decoder
    }
    /// One training iteration with all four tasks at `batch`: the needle pass, three gated
    /// passes (Tasks 1-3), each forward plus about twice that backward.
    pub fn train_iteration_flops(&self, batch: usize) -> f64 {
        let fwd = self.needle_pass() + 3 * self.gated_pass();
        2.0 * 3.0 * fwd as f64 * batch as f64
    }
}

/// The compare method's arithmetic at input (H, W): the encoder, the decoder with its
/// centre head (`decoder`), and no needle head (a needle is the same pass on a window).
pub fn compare_macs(t: &CompareTable, (h, w): (usize, usize), channels: Channels) -> Macs {
    let f = t.space_to_depth;
    let mut cin = (channels.in_channels() * f * f) as u64;
    let (mut hh, mut ww) = (h / f, w / f);
    let mut encoder = 0u64;
    let mut outs = Vec::new();
    for (k, stage) in t.encoder.iter().enumerate() {
        if k > 0 {
            (hh, ww) = (hh / 2, ww / 2);
        }
        for &c in stage {
            encoder += 9 * cin * c as u64 * (hh * ww) as u64;
            cin = c as u64;
        }
        outs.push((cin, hh * ww));
    }
    let mut decoder = 0u64;
    let mut d = cin;
    for (i, skip) in [3usize, 2, 1].into_iter().enumerate() {
        let (sc, area) = outs[skip];
        let wd = t.decoder[i] as u64;
        decoder += (d + sc) * wd * area as u64 + 9 * wd * wd * area as u64;
        d = wd;
    }
    decoder += d * 3 * outs[1].1 as u64;
    Macs {
        encoder,
        head: 0,
        decoder,
    }
}

pub fn macs(p: &Preset, channels: Channels) -> Macs {
    if let Some(t) = &p.compare {
        return compare_macs(t, (p.input_height, p.input_width), channels);
    }
    let sizes = p.stack_sizes();
    let mut cin = channels.in_channels() as u64;
    let mut encoder = 0u64;
    for (k, stack) in p.stacks.iter().enumerate() {
        let (h, w) = sizes[k];
        for &cout in stack {
            encoder += 9 * cin * cout as u64 * (h * w) as u64;
            cin = cout as u64;
        }
    }
    let c6 = cin;
    let (kh, kw) = p.head_kernel();
    let mut head = 0u64;
    for (i, &cout) in p.head.iter().enumerate() {
        let k = if i == 0 { (kh * kw) as u64 } else { 1 };
        head += k * cin * cout as u64;
        cin = cout as u64;
    }
    let v = p.gate_len() as u64;
    for _ in 0..p.vector_convs {
        head += cin * v;
        cin = v;
    }
    let area = |k: usize| (sizes[k].0 * sizes[k].1) as u64;
    let (d0, d1) = (p.decoder[0] as u64, p.decoder[1] as u64);
    let decoder = 16 * c6 * d0 * area(5) + 16 * d0 * d1 * area(4) + 256 * d1 * 2 * area(3);
    Macs {
        encoder,
        head,
        decoder,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_preset_has_the_codes_arithmetic() {
        // original-code.md §2: needle pass ≈ 29.28 GMAC, gated haystack pass ≈ 31.62 GMAC.
        let m = macs(&Preset::paper(), Channels::Rgbd);
        let g = |x: u64| x as f64 / 1e9;
        assert!((g(m.encoder) - 29.10).abs() < 0.01, "{}", g(m.encoder));
        assert!(
            (g(m.needle_pass()) - 29.28).abs() < 0.01,
            "{}",
            g(m.needle_pass())
        );
        assert!(
            (g(m.gated_pass()) - 31.62).abs() < 0.01,
            "{}",
            g(m.gated_pass())
        );
        assert!((g(m.decoder) - 2.517).abs() < 0.002);
    }
}

/// What `needle bench` measures for one preset.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BenchReport {
    pub preset: String,
    pub channels: String,
    pub batch: usize,
    pub input: (usize, usize),
    pub parameters: usize,
    /// Median seconds of one training iteration (all four tasks).
    pub train_iteration_s: f64,
    /// Median milliseconds of one haystack frame with a cached needle vector.
    pub inference_ms: f64,
    /// Median milliseconds of the live path for one 320x240 camera frame and one cached
    /// prototype: the frame resized to the input, the pass, the instances.
    #[serde(default)]
    pub frame_320x240_ms: f64,
    pub train_gflops: f64,
    pub inference_gflops: f64,
    pub macs: Macs,
    /// Which ops ran: "fast" (needle's fp32 kernels), "fast+amx" (the 3x3 convs' products
    /// in bf16 on AMX where the CPU has it; NEEDLE_AMX=0 turns it off) or "candle" (stock;
    /// NEEDLE_KERNELS=candle).
    pub kernels: String,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

/// Times training iterations through the real training loop (on random images with
/// circles, so no dataset is needed) and single-frame inference with a cached needle
/// vector.
pub fn run(
    preset: &Preset,
    channels: Channels,
    train_iters: usize,
    infer_frames: usize,
    device: &candle_core::Device,
) -> Result<BenchReport, crate::train::TrainError> {
    use crate::domain::{Circle, ClassId, ClassTable, Rng};
    use crate::train::{Sample, TrainConfig, TrainEvent, TrainSet};
    use candle_core::Tensor;

    let (w, h) = (preset.input_width, preset.input_height);
    let c = channels.in_channels();
    let mut rng = Rng::new(99);
    let rand_input = |rng: &mut Rng| -> Result<Tensor, crate::train::TrainError> {
        let v: Vec<f32> = (0..c * w * h).map(|_| rng.normal()).collect();
        Ok(Tensor::from_vec(v, (1, c, h, w), device)?)
    };
    let r = preset.circle_radius();
    let circle = |k: u32, x: f32, y: f32| Circle {
        class: ClassId(k),
        x,
        y,
        radius: r,
    };
    let mut samples = Vec::new();
    for k in 0..6u32 {
        samples.push(Sample {
            id: format!("n{k}"),
            input: rand_input(&mut rng)?,
            circles: vec![circle(k, w as f32 / 2.0, h as f32 / 2.0)],
            needle: None,
        });
        samples.push(Sample {
            id: format!("h{k}"),
            input: rand_input(&mut rng)?,
            circles: vec![
                circle(k, w as f32 * 0.25, h as f32 * 0.3),
                circle((k + 1) % 6, w as f32 * 0.7, h as f32 * 0.6),
            ],
            needle: None,
        });
    }
    let set = TrainSet {
        classes: ClassTable::new((0..6).map(|k| format!("c{k}")).collect()),
        samples,
    };
    let mut cfg = TrainConfig::new(preset.clone(), channels);
    cfg.iterations = train_iters as u64 + 1;
    cfg.checkpoint_every = u64::MAX;
    let dir = std::env::temp_dir().join(format!("needle-bench-{}", std::process::id()));
    let stop = std::sync::atomic::AtomicBool::new(false);
    let mut times = Vec::new();
    let mut last = std::time::Instant::now();
    let mut parameters = 0;
    let mut on_event = |e: TrainEvent| match e {
        TrainEvent::Started { parameters: p, .. } => {
            parameters = p;
            last = std::time::Instant::now();
        }
        TrainEvent::Iteration { iteration, .. } => {
            // The first iteration pays for allocation warm-up.
            if iteration > 1 {
                times.push(last.elapsed().as_secs_f64());
            }
            last = std::time::Instant::now();
        }
        _ => {}
    };
    let result = crate::train::methods::trainer(&cfg, Some(&set), device).and_then(|mut t| {
        crate::train::train(
            &cfg,
            &mut *t,
            None,
            &dir,
            false,
            &stop,
            device,
            None,
            &mut on_event,
        )
    });
    let _ = std::fs::remove_dir_all(&dir);
    let outcome = result?;

    let mcfg = crate::model::preset::ModelConfig {
        preset: preset.clone(),
        channels,
    };
    // Inference as every caller runs it (`infer`): a needle's prototype once, then the
    // haystack's map for it, frame after frame.
    let model = crate::infer::Model::from_weights(&mcfg, &outcome.weights, device)?;
    let rand_frame = |rng: &mut Rng, w: usize, h: usize| crate::data::Frame {
        rgb: image::RgbImage::from_fn(w as u32, h as u32, |_, _| {
            image::Rgb([
                rng.below(256) as u8,
                rng.below(256) as u8,
                rng.below(256) as u8,
            ])
        }),
        depth: (channels == Channels::Rgbd)
            .then(|| (0..w * h).map(|_| 400 + rng.below(400) as u16).collect()),
    };
    let proto = model.prototype(&rand_frame(&mut rng, w, h), None)?;
    let frame = model.input(&rand_frame(&mut rng, w, h))?;
    let _ = model.maps(&[&frame], &[&proto])?;
    let mut infer = Vec::new();
    for _ in 0..infer_frames.max(1) {
        let t = std::time::Instant::now();
        let _ = model.maps(&[&frame], &[&proto])?;
        infer.push(t.elapsed().as_secs_f64());
    }
    let camera = rand_frame(&mut rng, 320, 240);
    let mut live = Vec::new();
    for _ in 0..infer_frames.max(1) {
        let t = std::time::Instant::now();
        let x = model.input(&camera)?;
        let _ = model.answer(&x, &[&proto], crate::infer::MATCH_THRESHOLD)?;
        live.push(t.elapsed().as_secs_f64());
    }
    let macs = macs(preset, channels);
    let train_flops = match &preset.compare {
        None => macs.train_iteration_flops(cfg.batch),
        // A haystack pass and a needle window's pass per episode, forward and backward.
        Some(t) => {
            let win = compare_macs(t, (t.needle_size, t.needle_size), channels);
            6.0 * (macs.gated_pass() + win.gated_pass()) as f64 * cfg.batch as f64
        }
    };
    let train_s = median(times);
    let infer_s = median(infer);
    Ok(BenchReport {
        preset: preset.name.clone(),
        channels: channels.to_string(),
        batch: cfg.batch,
        input: (w, h),
        parameters,
        train_iteration_s: train_s,
        inference_ms: infer_s * 1e3,
        frame_320x240_ms: median(live) * 1e3,
        train_gflops: train_flops / train_s / 1e9,
        inference_gflops: 2.0 * macs.gated_pass() as f64 / infer_s / 1e9,
        macs,
        kernels: match crate::model::ops::backend() {
            crate::model::ops::Backend::Fast if crate::model::kernels::amx::available() => {
                "fast+amx".to_string()
            }
            b => format!("{b:?}").to_lowercase(),
        },
    })
}

/// The backbone's work `needle bench --backbone` measures: (crops, size) of 8 x 128², 1 x
/// 128² and 8 x 96², the batches a frame's candidates make (the peer,
/// `bench/peer_backbone.py`, runs the same).
pub const BACKBONE_WORKS: [(usize, usize); 3] = [(8, 128), (1, 128), (8, 96)];

/// One backbone forward measured on one path.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct BackboneBench {
    /// "fast-avx2", "fast-scalar", "candle" (needle) or "pytorch" (the peer).
    pub path: String,
    pub batch: usize,
    pub size: usize,
    pub threads: usize,
    pub runs: usize,
    pub median_ms: f64,
    pub min_ms: f64,
    /// At the median.
    pub gflops: f64,
    pub gflop_per_forward: f64,
}

/// Times the frozen backbone's forward (up to stage 6, the built-in weights, through
/// [`crate::model::backbone::Backbone::forward_stages`], NCHW tensors in and out) on each of
/// [`BACKBONE_WORKS`], on each of `paths`: `runs` timed runs after two untimed ones, crops
/// uniform in [-1, 1].
pub fn backbone(
    runs: usize,
    paths: &[crate::model::backbone::Path],
) -> Result<Vec<BackboneBench>, crate::model::ModelError> {
    use crate::domain::Rng;
    use crate::model::backbone::{Backbone, Path};
    use crate::model::kernels::avx2::Isa;

    let dev = candle_core::Device::Cpu;
    let threads = candle_core::utils::get_num_threads();
    let runs = runs.max(1);
    let mut out = Vec::new();
    for &path in paths {
        let bb = Backbone::bundled_on(&dev, path)?;
        let name = match (path, bb.isa()) {
            (Path::Fast, Some(Isa::Avx2)) => "fast-avx2",
            (Path::Fast, _) => "fast-scalar",
            (Path::Candle, _) => "candle",
        };
        for (batch, size) in BACKBONE_WORKS {
            let mut rng = Rng::new((batch * 1000 + size) as u64);
            let crops: Vec<f32> = (0..batch * size * size * 3)
                .map(|_| rng.range(-1.0, 1.0))
                .collect();
            let x = candle_core::Tensor::from_vec(crops, (batch, 3, size, size), &dev)?;
            let mut v = Vec::with_capacity(runs);
            for i in 0..runs + 2 {
                let t = std::time::Instant::now();
                let y = bb.forward_stages(&x)?;
                std::hint::black_box(&y);
                if i >= 2 {
                    v.push(t.elapsed().as_secs_f64() * 1e3);
                }
            }
            let min_ms = v.iter().copied().fold(f64::INFINITY, f64::min);
            let median_ms = median(v);
            let gflop = Backbone::flops(batch, size, size) / 1e9;
            out.push(BackboneBench {
                path: name.to_string(),
                batch,
                size,
                threads,
                runs,
                median_ms,
                min_ms,
                gflops: gflop / (median_ms * 1e-3),
                gflop_per_forward: gflop,
            });
        }
    }
    Ok(out)
}
