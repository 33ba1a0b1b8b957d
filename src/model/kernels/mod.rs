//! Fast CPU kernels for the layers the network spends its time in, as candle custom ops with
//! their own backward passes (so they are differentiable through candle's autograd).
//!
//! What this module owns: the public op functions below (the contract `src/model/ops.rs`
//! dispatches to: [`conv3x3`], [`conv3x3_lrelu`], [`conv`], [`conv_transpose`],
//! [`max_pool2x2`], [`leaky_relu`], [`gate`], the fused [`gate_max_pool2x2`],
//! [`is_available`]), their fall-back to candle's stock ops on non-CPU devices and non-f32
//! dtypes, [`tune_allocator`], an opt-in per-kernel [`profile`], and the benchmark of the
//! network's layer stack ([`bench`](mod@bench)). It owns no model structure, no parameters and no IO.
//!
//! Submodules:
//! - [`elementwise`]: leaky ReLU, the per-sample-per-channel gate, 2x2 max pooling (TF SAME,
//!   gradient to the argmax: candle's `max_pool2d` backward wrongly scales it by 1/4), gate +
//!   pool fused, and the padding / scratch-buffer helpers.
//! - [`gemm_conv`]: im2col / col2im + the `gemm` crate (AVX-512 micro-kernels): any small
//!   kernel (1x1, the head's VALID kxk), the 3x3 convs on maps narrower than 16, and the
//!   transposed convs; small maps batch all images into one product.
//! - [`direct`]: the AVX-512 direct 3x3 convolution (forward, input gradient, weight
//!   gradient), NCHW, vectorised along W, register-blocked over 8 output channels: at the
//!   network's small channel counts on big images im2col+GEMM is memory bound (the column
//!   matrix is 9x the input), while this kernel reads each input vector once per 8 outputs
//!   (measured 3.5x faster than im2col+GEMM at 8→8 on 192x256).
//! - [`avx2`]: channels-last (NHWC) inference kernels for AVX2 + FMA with scalar paths:
//!   the 1x1 convolution as a packed GEMM, depthwise convolutions and the stem, what the
//!   frozen backbone (`backbone::fast`) runs on.
//! - [`amx`]: the direct 3x3 convolution's forward pass and input gradient on Intel AMX
//!   (bf16 products, fp32 sums), where the CPU has it.
//! - `tiling`: the 3x3 convolution's shapes, vector positions and work chunks, which
//!   `direct` and `amx` share (so that `amx` does not import `direct`).
//! - [`reference`](mod@reference): the same ops built from candle's stock ops (the baseline and test oracle).
//! - [`bench`](mod@bench): [`bench::bench_stack`], [`bench::bench_conv_layers`],
//!   [`bench::matmul_ceiling_gflops`].
//!
//! All parallel loops run on candle's own CPU thread pool (not rayon's; see `threads`). Algorithm
//! choices and the measurements behind them are in `bench/KERNELS.md`.

pub mod amx;
pub mod avx2;
pub mod bench;
pub mod direct;
pub mod elementwise;
pub mod gemm_conv;
pub mod reference;
#[cfg(test)]
mod tests;
mod tiling;

use candle_core::{bail, CpuStorage, DType, Layout, Result, Storage, Tensor};

/// Whether the fast kernels can run here: on x86_64 (the direct 3x3 conv additionally needs
/// AVX-512 at run time and otherwise uses the portable GEMM path). Each op also falls back to
/// candle's stock op for non-CPU tensors or non-f32 dtypes, so calling them is always safe.
pub fn is_available() -> bool {
    cfg!(target_arch = "x86_64")
}

/// Keeps freed tensor memory in the process heap for reuse (glibc only; a no-op elsewhere).
///
/// A training iteration allocates and frees the same large activation and gradient buffers
/// each time. By default glibc serves buffers above its (adaptive) mmap threshold with fresh
/// mappings and trims the heap top, so each iteration pays a page fault and a page clear for
/// every 4 KiB of them (measured: `bench/KERNELS.md`). This raises the mmap threshold to
/// 32 MiB (glibc's maximum) and the trim threshold to 1 GiB. Call it once at start-up of a
/// process that trains or benchmarks; the cost is that the process keeps its peak heap.
/// What every needle process does first, before it starts a thread: [`tune_allocator`], and
/// the tensor code's thread count fixed once. candle asks for its thread count on every
/// parallel op and, unless `RAYON_NUM_THREADS` is set, recounts the physical cores by
/// reading `/proc/cpuinfo` each time (5 % of a training iteration measured here); the
/// count is set to the available parallelism when the user has not set it.
pub fn tune_runtime() {
    tune_allocator();
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let n = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1);
        // SAFETY (of the environment): called at the start of main, before any other
        // thread exists, so nothing reads the environment concurrently.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
}

pub fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; it is thread-safe in glibc.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
}

/// Whether `NEEDLE_KERNELS=candle` switches the fast kernels off everywhere (read once): the
/// model's ops then run candle's stock ops, the frozen backbone candle's forward pass, and
/// the channels-last kernels ([`avx2`]) their scalar path.
pub fn forced_off() -> bool {
    static OFF: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OFF.get_or_init(|| std::env::var("NEEDLE_KERNELS").as_deref() == Ok("candle"))
}

/// True when `t` can take a fast path: f32 on the CPU.
fn fast_ok(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == DType::F32
}

/// Which implementation a 3x3 convolution uses (exposed so tests and benches can force one).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConvPath {
    /// Choose by the measured heuristic ([`choose_conv3x3_path`]).
    Auto,
    /// The AVX-512 direct kernel (falls back to `Gemm` where AVX-512 is missing).
    Direct,
    /// The direct kernel with its forward pass, input gradient and weight gradient on AMX in
    /// bf16 (fp32 sums) where a layer is wide enough (`amx::takes`, `amx::takes_dw`);
    /// `Direct` elsewhere.
    Amx,
    /// im2col + gemm.
    Gemm,
}

/// The image width from which the direct kernel beats im2col+GEMM (measured, see
/// `bench/KERNELS.md`): below it a 16-lane vector along W is mostly masked off.
pub const DIRECT_MIN_W: usize = 16;

/// The path `ConvPath::Auto` takes for an input of width `w` with `ci` → `co` channels:
/// AMX where the CPU has it (and `NEEDLE_AMX` is not `0`), also on maps narrower than a
/// vector when the layer is wide enough for AMX to take all three of its products (half an
/// AMX tile still beats im2col + fp32 GEMM there: `bench/KERNELS.md`).
pub fn choose_conv3x3_path(w: usize, ci: usize, co: usize) -> ConvPath {
    let avx = direct::avx512_available();
    if avx && amx::available() && (w >= DIRECT_MIN_W || (ci >= amx::MIN_CI && co >= amx::MIN_CI)) {
        ConvPath::Amx
    } else if avx && w >= DIRECT_MIN_W {
        ConvPath::Direct
    } else {
        ConvPath::Gemm
    }
}

/// 3x3 convolution, stride 1, padding 1 (SAME), with bias.
/// `x`: `[B, Cin, H, W]`, `w`: `[Cout, Cin, 3, 3]`, `b`: `[Cout]` → `[B, Cout, H, W]`.
pub fn conv3x3(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    conv3x3_with(x, w, b, None, ConvPath::Auto)
}

/// [`conv3x3`] followed by leaky ReLU `max(z, alpha z)` in one pass; the backward is fused too
/// (the activation's mask is applied while the output gradient is padded). `alpha` in [0, 1].
pub fn conv3x3_lrelu(x: &Tensor, w: &Tensor, b: &Tensor, alpha: f64) -> Result<Tensor> {
    conv3x3_with(x, w, b, Some(alpha), ConvPath::Auto)
}

/// [`conv3x3`] / [`conv3x3_lrelu`] with the implementation chosen by the caller.
pub fn conv3x3_with(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    alpha: Option<f64>,
    path: ConvPath,
) -> Result<Tensor> {
    let (_, cin, _, width) = dims4(x, "conv3x3 input")?;
    let (cout, wcin, kh, kw) = dims4(w, "conv3x3 weight")?;
    if (kh, kw) != (3, 3) || wcin != cin {
        bail!(
            "conv3x3: weight {:?} does not fit input {:?}",
            w.dims(),
            x.dims()
        );
    }
    if b.dims() != [cout] {
        bail!("conv3x3: bias {:?} is not [{cout}]", b.dims());
    }
    if let Some(a) = alpha {
        if !(0.0..=1.0).contains(&a) {
            bail!("conv3x3_lrelu: alpha {a} is outside [0, 1]");
        }
    }
    if !(fast_ok(x) && fast_ok(w) && fast_ok(b)) {
        let z = reference::conv3x3(x, w, b)?;
        return match alpha {
            Some(a) => reference::leaky_relu(&z, a),
            None => Ok(z),
        };
    }
    let path = match path {
        ConvPath::Auto => choose_conv3x3_path(width, cin, cout),
        ConvPath::Direct | ConvPath::Amx if !direct::avx512_available() => ConvPath::Gemm,
        ConvPath::Amx if !amx::available() => ConvPath::Direct,
        p => p,
    };
    let (x, w, b) = (x.contiguous()?, w.contiguous()?, b.contiguous()?);
    match path {
        ConvPath::Direct | ConvPath::Amx => x.apply_op3(
            &w,
            &b,
            direct::Conv3x3::new(alpha.map(|a| a as f32), w.track_op(), path == ConvPath::Amx),
        ),
        _ => {
            let z = x.apply_op3(
                &w,
                &b,
                gemm_conv::Conv2d {
                    pad: 1,
                    alpha: alpha.map(|a| a as f32),
                },
            )?;
            Ok(z)
        }
    }
}

/// General convolution, stride 1, zero padding `padding` on each side, with bias: small
/// kernels (1x1, the head's VALID kh x kw). `w`: [Cout, Cin, kh, kw].
pub fn conv(x: &Tensor, w: &Tensor, b: &Tensor, padding: usize) -> Result<Tensor> {
    let (_, cin, h, wd) = dims4(x, "conv input")?;
    let (cout, wcin, kh, kw) = dims4(w, "conv weight")?;
    if wcin != cin || h + 2 * padding < kh || wd + 2 * padding < kw {
        bail!(
            "conv: weight {:?} does not fit input {:?} with padding {padding}",
            w.dims(),
            x.dims()
        );
    }
    if b.dims() != [cout] {
        bail!("conv: bias {:?} is not [{cout}]", b.dims());
    }
    if !(fast_ok(x) && fast_ok(w) && fast_ok(b)) {
        return reference::conv(x, w, b, padding);
    }
    let (x, w, b) = (x.contiguous()?, w.contiguous()?, b.contiguous()?);
    x.apply_op3(
        &w,
        &b,
        gemm_conv::Conv2d {
            pad: padding,
            alpha: None,
        },
    )
}

/// Transposed convolution with bias: `x` [B, Cin, H, W], `w` [Cin, Cout, k, k] →
/// [B, Cout, (H−1)·s − 2p + k, (W−1)·s − 2p + k].
pub fn conv_transpose(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    let (_, cin, h, wd) = dims4(x, "conv_transpose input")?;
    let (wcin, cout, kh, kw) = dims4(w, "conv_transpose weight")?;
    if wcin != cin || kh != kw || stride == 0 {
        bail!(
            "conv_transpose: weight {:?} does not fit input {:?}",
            w.dims(),
            x.dims()
        );
    }
    if (h.max(1) - 1) * stride + kh < 2 * padding + 1
        || (wd.max(1) - 1) * stride + kw < 2 * padding + 1
    {
        bail!("conv_transpose: padding {padding} leaves an empty output");
    }
    if b.dims() != [cout] {
        bail!("conv_transpose: bias {:?} is not [{cout}]", b.dims());
    }
    if !(fast_ok(x) && fast_ok(w) && fast_ok(b)) {
        return reference::conv_transpose(x, w, b, stride, padding);
    }
    let (x, w, b) = (x.contiguous()?, w.contiguous()?, b.contiguous()?);
    x.apply_op3(
        &w,
        &b,
        gemm_conv::ConvTranspose2d {
            stride,
            pad: padding,
        },
    )
}

/// 2x2 max pooling, stride 2, TF SAME: odd sizes are padded at the bottom/right with −inf
/// (output ceil(H/2) x ceil(W/2)); the gradient goes, whole, to the first maximum of each
/// window (row-major order).
pub fn max_pool2x2(x: &Tensor) -> Result<Tensor> {
    dims4(x, "max_pool2x2 input")?;
    if !fast_ok(x) {
        return reference::max_pool2x2(x);
    }
    x.contiguous()?
        .apply_op1(elementwise::MaxPool2x2::default())
}

/// The gate then 2x2 max pooling in one op: `max_pool2x2(gate(x, g))`, without the full-size
/// gated tensor. `x` [B, C, H, W], `g` [B, C] → [B, C, ceil(H/2), ceil(W/2)].
pub fn gate_max_pool2x2(x: &Tensor, g: &Tensor) -> Result<Tensor> {
    let (b, c, _, _) = dims4(x, "gate_max_pool2x2 input")?;
    if g.dims() != [b, c] {
        bail!("gate_max_pool2x2: g {:?} is not [{b}, {c}]", g.dims());
    }
    if !(fast_ok(x) && fast_ok(g)) {
        return reference::max_pool2x2(&reference::gate(x, g)?);
    }
    x.contiguous()?
        .apply_op2(&g.contiguous()?, elementwise::GatePool2x2::default())
}

/// Leaky ReLU: `x` where `x > 0`, else `alpha · x`.
pub fn leaky_relu(x: &Tensor, alpha: f64) -> Result<Tensor> {
    if !fast_ok(x) {
        return reference::leaky_relu(x, alpha);
    }
    x.contiguous()?.apply_op1(elementwise::LeakyRelu {
        alpha: alpha as f32,
    })
}

/// The selector gate: `x` [B, C, H, W] times `g` [B, C] broadcast over H x W.
pub fn gate(x: &Tensor, g: &Tensor) -> Result<Tensor> {
    let (b, c, _, _) = dims4(x, "gate input")?;
    if g.dims() != [b, c] {
        bail!("gate: g {:?} is not [{b}, {c}]", g.dims());
    }
    if !(fast_ok(x) && fast_ok(g)) {
        return reference::gate(x, g);
    }
    x.contiguous()?
        .apply_op2(&g.contiguous()?, elementwise::Gate)
}

/// Opt-in timing of each kernel (set `NEEDLE_KERNELS_PROFILE=1`): seconds and calls per op
/// name, so a benchmark can say how much of an iteration is spent in these kernels and how
/// much in candle's own ops. Off, it costs one load of a cached flag per op.
pub mod profile {
    use std::collections::BTreeMap;
    use std::sync::{Mutex, OnceLock};
    use std::time::Instant;

    static ON: OnceLock<bool> = OnceLock::new();
    /// name → (calls, wall seconds, calling thread's CPU seconds).
    static TABLE: Mutex<BTreeMap<&'static str, (u64, f64, f64)>> = Mutex::new(BTreeMap::new());

    /// Whether profiling is on (read once from the environment).
    pub fn enabled() -> bool {
        *ON.get_or_init(|| std::env::var("NEEDLE_KERNELS_PROFILE").as_deref() == Ok("1"))
    }

    /// CPU seconds of the calling thread (0 where unsupported). Single-threaded
    /// (RAYON_NUM_THREADS=1) it measures the work itself, unaffected by other load on a
    /// shared machine, unlike wall time.
    pub fn thread_cpu_s() -> f64 {
        #[cfg(target_os = "linux")]
        {
            let mut ts = libc::timespec {
                tv_sec: 0,
                tv_nsec: 0,
            };
            // SAFETY: clock_gettime writes only into `ts`, a valid timespec.
            if unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) } == 0 {
                return ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9;
            }
        }
        0.0
    }

    /// Times the rest of the enclosing scope under `name` (when enabled).
    pub struct Scope(Option<(&'static str, Instant, f64)>);

    pub fn scope(name: &'static str) -> Scope {
        Scope(enabled().then(|| (name, Instant::now(), thread_cpu_s())))
    }

    impl Drop for Scope {
        fn drop(&mut self) {
            if let Some((name, t0, c0)) = self.0.take() {
                let cpu = thread_cpu_s() - c0;
                if let Ok(mut t) = TABLE.lock() {
                    let e = t.entry(name).or_insert((0, 0.0, 0.0));
                    e.0 += 1;
                    e.1 += t0.elapsed().as_secs_f64();
                    e.2 += cpu;
                }
            }
        }
    }

    /// The table so far, (name, calls, wall seconds, thread CPU seconds), and clears it.
    pub fn take() -> Vec<(&'static str, u64, f64, f64)> {
        match TABLE.lock() {
            Ok(mut t) => std::mem::take(&mut *t)
                .into_iter()
                .map(|(k, (n, s, c))| (k, n, s, c))
                .collect(),
            Err(_) => Vec::new(),
        }
    }
}

// ---------------------------------------------------------------------------------------
// Helpers shared by the submodules.

/// The four dims of an NCHW tensor, or an error naming `what`.
fn dims4(t: &Tensor, what: &str) -> Result<(usize, usize, usize, usize)> {
    match t.dims() {
        &[a, b, c, d] => Ok((a, b, c, d)),
        d => bail!("{what}: expected 4 dims (NCHW), got {d:?}"),
    }
}

/// The contiguous f32 data a custom op's storage + layout describe.
fn cpu_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(v) => v.as_slice(),
        _ => bail!("{what}: the fast kernels take f32 only"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => bail!("{what}: the fast kernels take contiguous tensors only"),
    }
}

/// Runs `f` on the contiguous f32 CPU data of `t` (made contiguous first if needed).
fn with_data<R>(t: &Tensor, what: &str, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let t = t.contiguous()?;
    let (s, l) = t.storage_and_layout();
    match &*s {
        Storage::Cpu(cs) => f(cpu_slice(cs, l, what)?),
        _ => bail!("{what}: not a CPU tensor"),
    }
}

/// An f32 CPU tensor from a vector.
fn tensor_from(v: Vec<f32>, dims: &[usize]) -> Result<Tensor> {
    Tensor::from_vec(v, dims, &candle_core::Device::Cpu)
}

/// A raw pointer that may be shared between the threads of a parallel loop, each writing a
/// disjoint part of the buffer it points into.
#[derive(Clone, Copy)]
pub(crate) struct SyncPtr(pub(crate) *mut f32);
// SAFETY: only used for buffers whose parts written by different threads are disjoint, and
// which outlive the parallel loop (the pool joins all tasks before returning).
unsafe impl Send for SyncPtr {}
// SAFETY: as above.
unsafe impl Sync for SyncPtr {}

impl SyncPtr {
    /// The pointer (a method, so closures capture the whole `Sync` wrapper).
    pub(crate) fn get(self) -> *mut f32 {
        self.0
    }
}

/// The number of worker threads: candle's CPU barrier pool (its workers + the calling
/// thread). The kernels run on that pool rather than on rayon's, so that one set of threads
/// serves candle's elementwise ops and ours: with two pools on 2 cores, candle's workers
/// spin (25k pauses, about a millisecond) after each of its ops while ours want the cores.
pub(crate) fn threads() -> usize {
    candle_core::utils::barrier_pool().n_workers() + 1
}

/// Calls `f(i)` for every i in 0..n, in dynamically grabbed chunks on candle's pool.
pub(crate) fn par_for(n: usize, f: impl Fn(usize) + Sync) {
    if n <= 1 {
        (0..n).for_each(f);
        return;
    }
    candle_core::utils::barrier_pool().execute_chunked(n, |r| r.for_each(&f));
}

/// Splits 0..n into contiguous parts (about 4 per worker, grabbed dynamically, so that on a
/// shared machine a descheduled worker's share is taken over instead of waited for), runs
/// `f` on each in parallel and returns the results in order (the first error, if any).
fn par_parts<R: Send>(
    n: usize,
    f: impl Fn(std::ops::Range<usize>) -> Result<R> + Sync,
) -> Result<Vec<R>> {
    let parts = elementwise::split_ranges(n, 4 * threads());
    let slots: Vec<std::sync::Mutex<Option<Result<R>>>> =
        parts.iter().map(|_| std::sync::Mutex::new(None)).collect();
    par_for(parts.len(), |i| {
        let r = f(parts[i].clone());
        if let Ok(mut s) = slots[i].lock() {
            *s = Some(r);
        }
    });
    slots
        .into_iter()
        .map(|s| match s.into_inner() {
            Ok(Some(r)) => r,
            _ => bail!("kernels: a worker task did not finish"),
        })
        .collect()
}

/// Calls `f(i, chunk)` for the consecutive `chunk`-long pieces of `out` (the last may be
/// shorter), in parallel; returns the first error.
fn par_chunks_mut(
    out: &mut [f32],
    chunk: usize,
    f: impl Fn(usize, &mut [f32]) -> Result<()> + Sync,
) -> Result<()> {
    if out.is_empty() {
        return Ok(());
    }
    let chunk = chunk.max(1);
    let n = out.len().div_ceil(chunk);
    let len = out.len();
    let ptr = SyncPtr(out.as_mut_ptr());
    let err = std::sync::Mutex::new(None);
    par_for(n, |i| {
        let start = i * chunk;
        let end = (start + chunk).min(len);
        // SAFETY: the pieces [i·chunk, min((i+1)·chunk, len)) are disjoint for distinct i and
        // inside `out`, which is mutably borrowed for the whole (joined) parallel loop.
        let piece = unsafe { std::slice::from_raw_parts_mut(ptr.get().add(start), end - start) };
        if let Err(e) = f(i, piece) {
            if let Ok(mut slot) = err.lock() {
                slot.get_or_insert(e);
            }
        }
    });
    match err.into_inner() {
        Ok(Some(e)) => Err(e),
        _ => Ok(()),
    }
}
