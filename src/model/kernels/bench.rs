//! Benchmarks of the network's layer stack, built directly from this module's ops (or from
//! candle's stock ops, for the baseline), and of the machine's matrix-product ceiling.
//!
//! The stack is the haystack pass of the paper's network at width multiplier m (the code's
//! table, §2 of reference/original-code.md): six VGG-like stacks of 3x3 convs + leaky ReLU
//! (0.02), each followed by the gate and a 2x2 max pool (stacks 1-5); the head (pool6, the
//! VALID conv over pool6's whole extent, the 1x1 convs of stacks 7-8); the decoder (4x4/2
//! transposed convs fused with pool4 and pool3, then the 16x16/8 one). RGB input, no dropout.
//! `bench/peer_pytorch.py` builds the same stack layer for layer. The loss is
//! Σ out·R + Σ head·R' with fixed random R, R'; one train iteration = forward + backward
//! (gradients of every weight, bias and gate; no optimiser step), as on the PyTorch side.
//! Forward-only timings run without gradient tracking (inference).

use super::gemm_conv::{matmul, Mat};
use super::{conv, conv3x3_with, conv_transpose, gate, leaky_relu, max_pool2x2, reference};
use super::{threads, ConvPath};
use candle_core::{DType, Device, Result, Tensor, Var};
use serde::Serialize;
use std::time::Instant;

/// The code's stack widths at full size.
const STACKS: [&[usize]; 6] = [
    &[64, 64],
    &[128, 128],
    &[256, 256, 256, 256],
    &[512, 512, 512, 1024],
    &[1024, 1024, 1024, 1024],
    &[2048, 2048],
];
/// Head widths at full size: conv7_0 (VALID), conv7_1, conv8_0..2 (1x1).
const HEAD: [usize; 5] = [4096, 4096, 4544, 4544, 4544];
const ALPHA: f64 = 0.02;

fn scaled(c: usize, m: f64) -> usize {
    ((c as f64 * m).round() as usize).max(1)
}

/// Which implementation the stack runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Imp {
    Fast,
    Stock,
}

impl Imp {
    fn conv3x3_lrelu(self, x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
        match self {
            Imp::Fast => conv3x3_with(x, w, b, Some(ALPHA), ConvPath::Auto),
            Imp::Stock => reference::leaky_relu(&reference::conv3x3(x, w, b)?, ALPHA),
        }
    }
    fn conv(self, x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
        match self {
            Imp::Fast => conv(x, w, b, 0),
            Imp::Stock => reference::conv(x, w, b, 0),
        }
    }
    fn lrelu(self, x: &Tensor) -> Result<Tensor> {
        match self {
            Imp::Fast => leaky_relu(x, ALPHA),
            Imp::Stock => reference::leaky_relu(x, ALPHA),
        }
    }
    fn gate(self, x: &Tensor, g: &Tensor) -> Result<Tensor> {
        match self {
            Imp::Fast => gate(x, g),
            Imp::Stock => reference::gate(x, g),
        }
    }
    fn gate_pool(self, x: &Tensor, g: &Tensor) -> Result<Tensor> {
        match self {
            Imp::Fast => super::gate_max_pool2x2(x, g),
            Imp::Stock => reference::max_pool2x2(&reference::gate(x, g)?),
        }
    }
    fn pool(self, x: &Tensor) -> Result<Tensor> {
        match self {
            Imp::Fast => max_pool2x2(x),
            Imp::Stock => reference::max_pool2x2(x),
        }
    }
    fn up(self, x: &Tensor, w: &Tensor, b: &Tensor, s: usize, p: usize) -> Result<Tensor> {
        match self {
            Imp::Fast => conv_transpose(x, w, b, s, p),
            Imp::Stock => reference::conv_transpose(x, w, b, s, p),
        }
    }
}

/// A weight + bias pair.
struct Layer {
    w: Var,
    b: Var,
}

impl Layer {
    fn new(dims: &[usize], fan_in: usize, cout: usize) -> Result<Self> {
        let std = (2.0 / fan_in.max(1) as f64).sqrt();
        Ok(Layer {
            w: Var::from_tensor(&Tensor::randn(0f32, std as f32, dims, &Device::Cpu)?)?,
            b: Var::zeros(cout, DType::F32, &Device::Cpu)?,
        })
    }
}

/// The benchmark network (parameters only; `forward` is the haystack pass + head).
struct Stack {
    convs: Vec<Vec<Layer>>,
    gates: Vec<Var>,
    head: Vec<Layer>,
    dec: [Layer; 3],
    /// MACs of one image's forward pass, (conv3x3 part, everything).
    macs: (f64, f64),
    /// Every conv3x3 layer's (cin, cout, h, w).
    conv_shapes: Vec<(usize, usize, usize, usize)>,
}

impl Stack {
    fn new(m: f64, h: usize, w: usize, batch: usize) -> Result<Self> {
        let (mut hh, mut ww, mut cin) = (h, w, 3);
        let mut convs = Vec::new();
        let mut gates = Vec::new();
        let mut conv_shapes = Vec::new();
        let (mut mac3, mut mac) = (0f64, 0f64);
        let mut widths = Vec::new();
        let mut sizes = Vec::new();
        for (s, st) in STACKS.iter().enumerate() {
            let mut layers = Vec::new();
            for &c in st.iter() {
                let co = scaled(c, m);
                layers.push(Layer::new(&[co, cin, 3, 3], 9 * cin, co)?);
                conv_shapes.push((cin, co, hh, ww));
                mac3 += (hh * ww * 9 * cin * co) as f64;
                cin = co;
            }
            convs.push(layers);
            gates.push(Var::from_tensor(&Tensor::randn(
                1f32,
                0.1,
                (batch, cin),
                &Device::Cpu,
            )?)?);
            widths.push(cin);
            sizes.push((hh, ww));
            if s < 5 {
                hh = hh.div_ceil(2);
                ww = ww.div_ceil(2);
            }
        }
        mac += mac3;
        // Head: pool6, VALID conv over its extent, then 1x1s.
        let (ph, pw) = (hh.div_ceil(2), ww.div_ceil(2));
        let mut head = Vec::new();
        let mut c = cin;
        for (i, &hw) in HEAD.iter().enumerate() {
            let co = scaled(hw, m);
            let (kh, kw) = if i == 0 { (ph, pw) } else { (1, 1) };
            head.push(Layer::new(&[co, c, kh, kw], kh * kw * c, co)?);
            mac += (kh * kw * c * co) as f64;
            c = co;
        }
        // Decoder: stack6 → (+pool4) → (+pool3) → 2 channels at full size.
        let (c6, c4, c3) = (widths[5], widths[3], widths[2]);
        let dec = [
            Layer::new(&[c6, c4, 4, 4], 16 * c6, c4)?,
            Layer::new(&[c4, c3, 4, 4], 16 * c4, c3)?,
            Layer::new(&[c3, 2, 16, 16], 256 * c3, 2)?,
        ];
        let (s6, s5, s4) = (sizes[5], sizes[4], sizes[3]);
        mac += (s6.0 * s6.1 * 16 * c6 * c4 + s5.0 * s5.1 * 16 * c4 * c3) as f64;
        mac += (s4.0 * s4.1 * 256 * c3 * 2) as f64;
        Ok(Stack {
            convs,
            gates,
            head,
            dec,
            macs: (mac3, mac),
            conv_shapes,
        })
    }

    fn vars(&self) -> Vec<&Var> {
        let mut v: Vec<&Var> = Vec::new();
        for l in self
            .convs
            .iter()
            .flatten()
            .chain(&self.head)
            .chain(&self.dec)
        {
            v.push(&l.w);
            v.push(&l.b);
        }
        v.extend(self.gates.iter());
        v
    }

    fn params(&self) -> usize {
        let gates: usize = self.gates.iter().map(|g| g.elem_count()).sum();
        self.vars().iter().map(|v| v.elem_count()).sum::<usize>() - gates
    }

    /// (decoder output [B, 2, H, W], head output [B, C8, 1, 1]). With `track` false every
    /// parameter is detached (inference).
    fn forward(&self, imp: Imp, x: &Tensor, track: bool) -> Result<(Tensor, Tensor)> {
        let t = |v: &Var| -> Tensor {
            if track {
                v.as_tensor().clone()
            } else {
                v.as_tensor().detach()
            }
        };
        let mut h = x.clone();
        let mut pools = Vec::new();
        for (s, layers) in self.convs.iter().enumerate() {
            for l in layers {
                h = imp.conv3x3_lrelu(&h, &t(&l.w), &t(&l.b))?;
            }
            if s < 5 {
                h = imp.gate_pool(&h, &t(&self.gates[s]))?;
                pools.push(h.clone());
            } else {
                h = imp.gate(&h, &t(&self.gates[s]))?;
            }
        }
        let s6 = h;
        let mut v = imp.pool(&s6)?;
        for (i, l) in self.head.iter().enumerate() {
            v = imp.conv(&v, &t(&l.w), &t(&l.b))?;
            if i + 1 < self.head.len() {
                v = imp.lrelu(&v)?;
            }
        }
        let d = &self.dec;
        let d2 = (imp.up(&s6, &t(&d[0].w), &t(&d[0].b), 2, 1)? + &pools[3])?;
        let d3 = (imp.up(&d2, &t(&d[1].w), &t(&d[1].b), 2, 1)? + &pools[2])?;
        let out = imp.up(&d3, &t(&d[2].w), &t(&d[2].b), 8, 4)?;
        Ok((out, v))
    }
}

/// What `bench_stack` measured.
#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    /// "needle-kernels" (fp32), "needle-amx" (the 3x3 convs in bf16 on AMX) or
    /// "candle-stock".
    pub implementation: String,
    pub width_mult: f64,
    pub h: usize,
    pub w: usize,
    pub batch: usize,
    pub iters: usize,
    pub threads: usize,
    pub params: usize,
    /// Median seconds of one forward pass without gradient tracking (batch `batch`).
    pub forward_s: f64,
    /// Median seconds of one training iteration (forward + backward).
    pub train_s: f64,
    /// The fastest forward pass and training iteration (the least disturbed by other load on
    /// a shared machine).
    pub forward_min_s: f64,
    pub train_min_s: f64,
    /// GFLOP of one forward pass (2 x MACs, whole batch; all convs, transposed convs, head).
    pub forward_gflop: f64,
    /// The 3x3 convs' share of `forward_gflop`.
    pub conv3x3_gflop: f64,
    /// 3 x forward_gflop / train_s: the usual training-FLOP estimate over the time.
    pub train_gflops: f64,
    /// forward_gflop / forward_s.
    pub forward_gflops: f64,
}

impl BenchReport {
    /// One JSON line.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).unwrap_or_default()
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        0.0
    } else {
        v[v.len() / 2]
    }
}

/// Times forward and forward+backward of the benchmark stack at width multiplier
/// `width_mult` on a `batch` x 3 x `h` x `w` input: the median of `iters` runs after one
/// warm-up. `use_fast` picks this module's kernels, else candle's stock ops.
pub fn bench_stack(
    width_mult: f64,
    h: usize,
    w: usize,
    batch: usize,
    iters: usize,
    use_fast: bool,
) -> Result<BenchReport> {
    let imp = if use_fast { Imp::Fast } else { Imp::Stock };
    let net = Stack::new(width_mult, h, w, batch)?;
    let x = Tensor::randn(0f32, 1.0, (batch, 3, h, w), &Device::Cpu)?;
    let r_out = Tensor::randn(0f32, 1.0, (batch, 2, h, w), &Device::Cpu)?;
    let c8 = net.head.last().map(|l| l.b.elem_count()).unwrap_or(1);
    let r_head = Tensor::randn(0f32, 1.0, (batch, c8, 1, 1), &Device::Cpu)?;
    let vars = net.vars();
    let train = || -> Result<f64> {
        let t0 = Instant::now();
        let (out, v) = net.forward(imp, &x, true)?;
        let loss = ((&out * &r_out)?.sum_all()? + (&v * &r_head)?.sum_all()?)?;
        let grads = loss.backward()?;
        let n = vars
            .iter()
            .filter(|v| grads.get(v.as_tensor()).is_some())
            .count();
        if n != vars.len() {
            candle_core::bail!(
                "bench: {} of {} parameters got no gradient",
                vars.len() - n,
                vars.len()
            );
        }
        Ok(t0.elapsed().as_secs_f64())
    };
    let fwd = || -> Result<f64> {
        let t0 = Instant::now();
        let (out, v) = net.forward(imp, &x, false)?;
        let _ = (
            out.sum_all()?.to_scalar::<f32>()?,
            v.sum_all()?.to_scalar::<f32>()?,
        );
        Ok(t0.elapsed().as_secs_f64())
    };
    let iters = iters.max(1);
    fwd()?;
    let fws = (0..iters).map(|_| fwd()).collect::<Result<Vec<_>>>()?;
    train()?;
    let trs = (0..iters).map(|_| train()).collect::<Result<Vec<_>>>()?;
    let min = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    let (fw_min, tr_min) = (min(&fws), min(&trs));
    let (fw, tr) = (median(fws), median(trs));
    let gf = 2.0 * net.macs.1 * batch as f64 / 1e9;
    Ok(BenchReport {
        implementation: if !use_fast {
            "candle-stock"
        } else if super::amx::available() {
            "needle-amx"
        } else {
            "needle-kernels"
        }
        .into(),
        width_mult,
        h,
        w,
        batch,
        iters,
        threads: threads(),
        params: net.params(),
        forward_s: fw,
        train_s: tr,
        forward_min_s: fw_min,
        train_min_s: tr_min,
        forward_gflop: gf,
        conv3x3_gflop: 2.0 * net.macs.0 * batch as f64 / 1e9,
        train_gflops: 3.0 * gf / tr,
        forward_gflops: gf / fw,
    })
}

/// One 3x3 conv layer's timings (conv + bias + leaky ReLU, fused on the fast path).
#[derive(Clone, Debug, Serialize)]
pub struct LayerReport {
    pub implementation: String,
    pub cin: usize,
    pub cout: usize,
    pub h: usize,
    pub w: usize,
    pub batch: usize,
    pub path: String,
    /// Fastest of the runs, seconds, forward.
    pub forward_s: f64,
    /// Fastest of the runs, seconds, backward only (gradients of x, w, b; includes candle's
    /// backward of the test loss Σ y·R and its gradient accumulation).
    pub backward_s: f64,
    pub forward_gflops: f64,
    /// 2 x forward FLOPs (input + weight gradient) / backward_s.
    pub backward_gflops: f64,
}

/// Times every distinct 3x3 conv layer of the benchmark stack on its own (on the fast side,
/// both the direct and the GEMM path).
pub fn bench_conv_layers(
    width_mult: f64,
    h: usize,
    w: usize,
    batch: usize,
    iters: usize,
    use_fast: bool,
) -> Result<Vec<LayerReport>> {
    let imp = if use_fast { Imp::Fast } else { Imp::Stock };
    let net = Stack::new(width_mult, h, w, batch)?;
    let mut shapes = net.conv_shapes.clone();
    shapes.dedup();
    let mut out = Vec::new();
    let paths: &[ConvPath] = if use_fast {
        &[ConvPath::Direct, ConvPath::Gemm]
    } else {
        &[ConvPath::Auto]
    };
    for (ci, co, hh, ww) in shapes {
        let x = Var::from_tensor(&Tensor::randn(
            0f32,
            1.0,
            (batch, ci, hh, ww),
            &Device::Cpu,
        )?)?;
        let l = Layer::new(&[co, ci, 3, 3], 9 * ci, co)?;
        l.b.set(&Tensor::randn(0f32, 0.1, co, &Device::Cpu)?)?;
        let r = Tensor::randn(0f32, 1.0, (batch, co, hh, ww), &Device::Cpu)?;
        for &path in paths {
            let mut f = Vec::new();
            let mut bw = Vec::new();
            for i in 0..=iters.max(1) {
                let t0 = Instant::now();
                let y = match imp {
                    Imp::Fast => conv3x3_with(
                        x.as_tensor(),
                        l.w.as_tensor(),
                        l.b.as_tensor(),
                        Some(ALPHA),
                        path,
                    )?,
                    Imp::Stock => {
                        imp.conv3x3_lrelu(x.as_tensor(), l.w.as_tensor(), l.b.as_tensor())?
                    }
                };
                let t1 = Instant::now();
                let loss = (&y * &r)?.sum_all()?;
                let t2 = Instant::now();
                let g = loss.backward()?;
                let t3 = Instant::now();
                if g.get(&l.w).is_none() {
                    candle_core::bail!("bench: no weight gradient");
                }
                if i > 0 {
                    f.push((t1 - t0).as_secs_f64());
                    bw.push((t3 - t2).as_secs_f64());
                }
            }
            let gf = 2.0 * (batch * hh * ww * 9 * ci * co) as f64 / 1e9;
            // The fastest run: the least disturbed by other load.
            let min = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
            let (fs, bs) = (min(&f), min(&bw));
            let path = match (imp, path) {
                (Imp::Stock, _) => "candle",
                (_, ConvPath::Direct) => "direct",
                _ => "gemm",
            };
            out.push(LayerReport {
                implementation: if use_fast {
                    "needle-kernels"
                } else {
                    "candle-stock"
                }
                .into(),
                cin: ci,
                cout: co,
                h: hh,
                w: ww,
                batch,
                path: path.into(),
                forward_s: fs,
                backward_s: bs,
                forward_gflops: gf / fs,
                backward_gflops: 2.0 * gf / bs,
            });
        }
    }
    Ok(out)
}

/// The machine's f32 matrix-product ceiling: GFLOP/s of a 2048³ product with the gemm crate
/// on rayon's pool (the pool gemm splits work on; 2 threads here), best of 3 after a warm-up.
pub fn matmul_ceiling_gflops() -> f64 {
    let n = 2048;
    let a: Vec<f32> = (0..n * n).map(|i| ((i % 7) as f32) * 0.1).collect();
    let b: Vec<f32> = (0..n * n).map(|i| ((i % 5) as f32) * 0.1).collect();
    let mut c = vec![0f32; n * n];
    let mut best = f64::MAX;
    for i in 0..4 {
        let t0 = Instant::now();
        if matmul(
            n,
            n,
            n,
            &mut c,
            false,
            Mat::new(&a, n, 1),
            Mat::new(&b, n, 1),
            true,
        )
        .is_err()
        {
            return 0.0;
        }
        if i > 0 {
            best = best.min(t0.elapsed().as_secs_f64());
        }
    }
    2.0 * (n as f64).powi(3) / best / 1e9
}

#[cfg(test)]
mod runs {
    //! `cargo test --release --lib kernels::bench -- --ignored --nocapture` prints JSON lines
    //! (bench/compare.sh parses them). Settings from the environment: NEEDLE_BENCH_WIDTH
    //! (0.125), NEEDLE_BENCH_H (192), NEEDLE_BENCH_W (256), NEEDLE_BENCH_BATCH (6),
    //! NEEDLE_BENCH_ITERS (5), NEEDLE_BENCH_IMPL (fast | stock | both; fast), NEEDLE_BENCH_MALLOC
    //! (`default` to skip [`tune_allocator`](super::super::tune_allocator)).
    use super::*;

    fn env<T: std::str::FromStr>(k: &str, d: T) -> T {
        std::env::var(k)
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(d)
    }

    fn impls() -> Vec<bool> {
        match std::env::var("NEEDLE_BENCH_IMPL").as_deref() {
            Ok("stock") => vec![false],
            Ok("both") => vec![true, false],
            _ => vec![true],
        }
    }

    fn settings() -> (f64, usize, usize, usize, usize) {
        (
            env("NEEDLE_BENCH_WIDTH", 0.125),
            env("NEEDLE_BENCH_H", 192),
            env("NEEDLE_BENCH_W", 256),
            env("NEEDLE_BENCH_BATCH", 6),
            env("NEEDLE_BENCH_ITERS", 5),
        )
    }

    #[test]
    #[ignore]
    fn stack() {
        if std::env::var("NEEDLE_BENCH_MALLOC").as_deref() != Ok("default") {
            crate::model::kernels::tune_allocator();
        }
        let (m, h, w, b, it) = settings();
        for fast in impls() {
            let r = bench_stack(m, h, w, b, it, fast).unwrap();
            println!("BENCH {}", r.to_json());
        }
    }

    #[test]
    #[ignore]
    fn layers() {
        if std::env::var("NEEDLE_BENCH_MALLOC").as_deref() != Ok("default") {
            crate::model::kernels::tune_allocator();
        }
        let (m, h, w, b, it) = settings();
        for fast in impls() {
            for r in bench_conv_layers(m, h, w, b, it, fast).unwrap() {
                println!("LAYER {}", serde_json::to_string(&r).unwrap_or_default());
            }
        }
    }

    /// Where a training iteration's time goes: per kernel (NEEDLE_KERNELS_PROFILE=1 must be
    /// set, else only the total is printed), the rest being candle's own ops and autograd.
    #[test]
    #[ignore]
    fn profile() {
        if std::env::var("NEEDLE_BENCH_MALLOC").as_deref() != Ok("default") {
            crate::model::kernels::tune_allocator();
        }
        let (m, h, w, b, it) = settings();
        let net = Stack::new(m, h, w, b).unwrap();
        let x = Tensor::randn(0f32, 1.0, (b, 3, h, w), &Device::Cpu).unwrap();
        let r = Tensor::randn(0f32, 1.0, (b, 2, h, w), &Device::Cpu).unwrap();
        // NEEDLE_BENCH_FWD=1: the inference forward pass only.
        let fwd_only = std::env::var("NEEDLE_BENCH_FWD").as_deref() == Ok("1");
        let step = || {
            let (out, v) = net.forward(Imp::Fast, &x, !fwd_only).unwrap();
            let loss = ((&out * &r).unwrap().sum_all().unwrap() + v.sum_all().unwrap()).unwrap();
            if !fwd_only {
                loss.backward().unwrap();
            }
        };
        step();
        crate::model::kernels::profile::take();
        let t0 = Instant::now();
        let c0 = crate::model::kernels::profile::thread_cpu_s();
        for _ in 0..it {
            step();
        }
        let n = it as f64;
        let total = t0.elapsed().as_secs_f64() / n;
        let total_cpu = (crate::model::kernels::profile::thread_cpu_s() - c0) / n;
        let table = crate::model::kernels::profile::take();
        let (mut inside, mut inside_cpu) = (0.0, 0.0);
        println!(
            "PROFILE {:<28} {:>5} {:>9} {:>9}",
            "per iteration", "calls", "wall ms", "cpu ms"
        );
        for (name, calls, secs, cpu) in &table {
            if name.matches('.').count() < 3 {
                // Sub-scopes (a.b.c.d) are parts of their op's scope.
                inside += secs / n;
                inside_cpu += cpu / n;
            }
            let c = calls / it as u64;
            println!(
                "PROFILE {name:<28} {c:>5} {:>9.2} {:>9.2}",
                secs / n * 1e3,
                cpu / n * 1e3
            );
        }
        let (a, b) = (inside * 1e3, inside_cpu * 1e3);
        println!(
            "PROFILE {:<28} {:>5} {a:>9.2} {b:>9.2}",
            "kernels total", ""
        );
        let (a, b) = (total * 1e3, total_cpu * 1e3);
        println!("PROFILE {:<28} {:>5} {a:>9.2} {b:>9.2}", "iteration", "");
    }

    #[test]
    #[ignore]
    fn ceiling() {
        println!(
            "CEILING {{\"matmul_f32_gflops\":{:.1},\"threads\":{}}}",
            matmul_ceiling_gflops(),
            threads()
        );
    }
}
