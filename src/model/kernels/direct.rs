//! The direct 3x3 convolution (stride 1, SAME) with AVX-512: forward, input gradient and
//! weight gradient, as one candle custom op.
//!
//! Layout and algorithm (chosen by measurement, `bench/KERNELS.md`): tensors stay NCHW (no
//! layout conversion passes); each input is copied once into a zero-padded
//! [C, H+2, W+2] buffer so that the kernels have no border cases. Output pixels are taken 16
//! at a time along W (one zmm vector, masked at the row end); a *tile* is CB output channels
//! x XB such vectors (8 x 3 = 24 accumulators): per input channel and tap it does XB vector
//! loads and CB weight broadcasts for CB·XB FMAs, so it is FMA-bound, not memory-bound like
//! im2col (whose column matrix is 9x the input) at the network's small channel counts.
//! Rows are processed in chunks sized to stay in L2; chunks are shared out across threads.
//!
//! - input gradient = the same forward kernel on the padded output gradient with the kernel
//!   flipped and transposed (`w'[ci][co][t] = w[co][ci][8 − t]`);
//! - weight gradient: per (3 output channels, 1 input channel) all 9 taps in 27 registers,
//!   summed over the pixels of a chunk, so each loaded input vector feeds 3·9 FMAs;
//! - bias gradient: summed while the output gradient is padded; with the fused leaky ReLU
//!   the activation mask (read off the output) is applied in that same pass.

use super::elementwise::pad_planes;
pub use super::tiling::avx512_available;
use super::tiling::{chunks, positions, Dims, Pos};
use super::{cpu_slice, par_for, par_parts, tensor_from, with_data, SyncPtr};
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

/// The output-channel blocks of the forward kernel: (first channel, channels, kernel CB).
fn fwd_blocks(co: usize) -> Vec<(usize, usize, usize)> {
    let mut v = Vec::new();
    let mut c0 = 0;
    while c0 < co {
        let n = (co - c0).min(8);
        let cb = match n {
            5..=8 => 8,
            3 | 4 => 4,
            2 => 2,
            _ => 1,
        };
        v.push((c0, n, cb));
        c0 += n;
    }
    v
}

/// Weights `wt` [co][ci][9] of block (c0, n, cb) packed as [ci][9][cb] (zero beyond n).
fn pack_block(wt: &[f32], ci: usize, c0: usize, n: usize, cb: usize) -> Vec<f32> {
    let mut p = vec![0f32; ci * 9 * cb];
    for c in 0..ci {
        for t in 0..9 {
            for o in 0..n {
                p[(c * 9 + t) * cb + o] = wt[((c0 + o) * ci + c) * 9 + t];
            }
        }
    }
    p
}

/// out[b][co] = conv3x3(xp[b], wt) (+ bias, + leaky ReLU). `xp` is the padded input
/// [b·ci][h+2][w+2]; `wt` is [co][ci][9]; returns `out` [b][co][h][w]. The output is not
/// zeroed first (every element is written once by the tiles): no memset of a buffer that
/// is as large as the activations.
fn fwd_driver(
    xp: &[f32],
    d: Dims,
    wt: &[f32],
    bias: Option<&[f32]>,
    alpha: Option<f32>,
    amx: bool,
) -> Result<Vec<f32>> {
    let n_out = d.b * d.co * d.h * d.w;
    if xp.len() < d.b * d.ci * d.plane_in()
        || wt.len() != d.co * d.ci * 9
        || bias.is_some_and(|b| b.len() != d.co)
    {
        bail!("conv3x3 direct: buffer sizes do not fit the shapes");
    }
    if !avx512_available() {
        bail!("conv3x3 direct: this CPU has no AVX-512");
    }
    if amx && super::amx::takes(&d) {
        return super::amx::fwd(xp, d, wt, bias, alpha);
    }
    let blocks: Vec<(usize, usize, usize, Vec<f32>)> = fwd_blocks(d.co)
        .into_iter()
        .map(|(c0, n, cb)| (c0, n, cb, pack_block(wt, d.ci, c0, n, cb)))
        .collect();
    let work = chunks(d.b, d.h, d.ci * d.wp() + d.co * d.w);
    let mut out: Vec<std::mem::MaybeUninit<f32>> = Vec::with_capacity(n_out);
    // SAFETY: MaybeUninit<f32> needs no initialisation.
    unsafe { out.set_len(n_out) };
    let optr = SyncPtr(out.as_mut_ptr().cast::<f32>());
    let (wp, plane_in, plane_out) = (d.wp(), d.plane_in(), d.h * d.w);
    par_for(work.len(), |wi| {
        let (bi, rows) = &work[wi];
        let pos = positions(d.w, wp, rows.clone());
        // SAFETY: `xin` points at image bi of xp, whose length was checked above.
        let xin = unsafe { xp.as_ptr().add(bi * d.ci * plane_in) };
        for (c0, n, cb, packed) in &blocks {
            let mut bv = [0f32; 8];
            if let Some(b) = bias {
                bv[..*n].copy_from_slice(&b[*c0..c0 + n]);
            }
            // SAFETY: the output planes c0..c0+n of image bi, rows `rows`, are written by this
            // task only (chunks are disjoint) and `out` outlives the parallel loop.
            let obase = unsafe { optr.get().add((bi * d.co + c0) * plane_out) };
            let args = TileArgs {
                xin,
                plane_in,
                wp,
                ci: d.ci,
                wpk: packed.as_ptr(),
                out: obase,
                plane_out,
                n_co: *n,
                alpha,
            };
            #[cfg(target_arch = "x86_64")]
            // SAFETY: AVX-512F was detected above; every position in `pos` lies in rows
            // `rows` of an h x w image, so its padded reads (≤ 2 rows and 2 columns on, lanes
            // masked at w) stay inside image bi of xp and its masked writes inside the
            // output planes; `packed` holds ci·9·cb weights.
            unsafe {
                match cb {
                    8 => run_tiles::<8, 3>(&args, &pos, &bv),
                    4 => run_tiles::<4, 6>(&args, &pos, &bv),
                    2 => run_tiles::<2, 8>(&args, &pos, &bv),
                    _ => run_tiles::<1, 8>(&args, &pos, &bv),
                }
            }
            #[cfg(not(target_arch = "x86_64"))]
            let _ = (args, cb);
        }
    });
    let mut out = std::mem::ManuallyDrop::new(out);
    let (ptr, len, cap) = (out.as_mut_ptr().cast::<f32>(), out.len(), out.capacity());
    // SAFETY: every element was written: the blocks cover channels 0..co, the chunks rows
    // 0..h of every image, and each row's vector positions lanes 0..w exactly; MaybeUninit<f32>
    // and f32 have the same layout, so the allocation is reused as is.
    Ok(unsafe { Vec::from_raw_parts(ptr, len, cap) })
}

/// The pointers and sizes one forward tile needs.
struct TileArgs {
    xin: *const f32,
    plane_in: usize,
    wp: usize,
    ci: usize,
    wpk: *const f32,
    out: *mut f32,
    plane_out: usize,
    n_co: usize,
    alpha: Option<f32>,
}

/// Runs the forward tiles over `pos`, XB positions at a time.
///
/// SAFETY (for callers): AVX-512F present; the pointers in `a` valid for every position.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn run_tiles<const CB: usize, const XB: usize>(a: &TileArgs, pos: &[Pos], bias: &[f32; 8]) {
    let mut b = [0f32; CB];
    b.copy_from_slice(&bias[..CB]);
    for grp in pos.chunks(XB) {
        let mut pin = [0usize; XB];
        let mut pout = [0usize; XB];
        let mut masks = [0u16; XB];
        for (j, p) in grp.iter().enumerate() {
            pin[j] = p.pin;
            pout[j] = p.pout;
            masks[j] = p.mask;
        }
        // SAFETY: forwarded from the caller; unused slots have mask 0 (no access).
        unsafe { simd::fwd_tile::<CB, XB>(a, &pin, &pout, &masks, &b) };
    }
}

// The AVX-512 intrinsics are stable since Rust 1.89; the crate's declared rust-version (1.85)
// is below what its dependencies already need (sqlx 0.9.1: 1.94), so this is no new limit.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::incompatible_msrv)]
mod simd {
    use super::TileArgs;
    use std::arch::x86_64::*;

    /// CB output channels x XB vectors of 16 output pixels: accumulate over all input
    /// channels and the 9 taps in registers, then add the bias, apply the activation and
    /// store (masked).
    ///
    /// SAFETY (for callers): AVX-512F present; for each j with masks[j] != 0, the lanes set in
    /// masks[j] of `xin + c·plane_in + pin[j] + ky·wp + kx` (c < ci, ky, kx < 3) are readable,
    /// and those of `out + o·plane_out + pout[j]` (o < n_co) writable; `wpk` holds ci·9·CB.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn fwd_tile<const CB: usize, const XB: usize>(
        a: &TileArgs,
        pin: &[usize; XB],
        pout: &[usize; XB],
        masks: &[u16; XB],
        bias: &[f32; CB],
    ) {
        let mut acc = [[_mm512_setzero_ps(); XB]; CB];
        let wp = a.wp;
        for c in 0..a.ci {
            // SAFETY: within image's padded planes by the caller's contract.
            let base = unsafe { a.xin.add(c * a.plane_in) };
            // SAFETY: c < ci, so c·9·CB + 9·CB ≤ len(wpk).
            let wc = unsafe { a.wpk.add(c * 9 * CB) };
            for ky in 0..3 {
                for kx in 0..3 {
                    let t = ky * 3 + kx;
                    let off = ky * wp + kx;
                    let mut v = [_mm512_setzero_ps(); XB];
                    for j in 0..XB {
                        // SAFETY: masked load of lanes the caller guarantees readable.
                        v[j] = unsafe { _mm512_maskz_loadu_ps(masks[j], base.add(pin[j] + off)) };
                    }
                    for (o, acc_o) in acc.iter_mut().enumerate() {
                        // SAFETY: t·CB + o < 9·CB.
                        let wv = _mm512_set1_ps(unsafe { *wc.add(t * CB + o) });
                        for j in 0..XB {
                            acc_o[j] = _mm512_fmadd_ps(wv, v[j], acc_o[j]);
                        }
                    }
                }
            }
        }
        for (o, acc_o) in acc.iter().enumerate().take(a.n_co) {
            let bv = _mm512_set1_ps(bias[o]);
            for j in 0..XB {
                let mut r = _mm512_add_ps(acc_o[j], bv);
                if let Some(al) = a.alpha {
                    let neg = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(r, _mm512_setzero_ps());
                    r = _mm512_mask_mul_ps(r, neg, r, _mm512_set1_ps(al));
                }
                // SAFETY: masked store to lanes the caller guarantees writable.
                unsafe { _mm512_mask_storeu_ps(a.out.add(o * a.plane_out + pout[j]), masks[j], r) };
            }
        }
    }

    /// Weight-gradient tile: CB output channels x 9 taps of one input channel, summed over
    /// `pos`; adds the 9·CB sums into `acc_out` ([o][t]).
    ///
    /// SAFETY (for callers): AVX-512F present; for each position, the masked lanes of
    /// `xin + pin + ky·wp + kx` and of `dz + o·dz_plane + pout` (o < n_co) are readable.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn dw_tile<const CB: usize>(
        xin: *const f32,
        wp: usize,
        dz: *const f32,
        dz_plane: usize,
        n_co: usize,
        pos: &[super::Pos],
        acc_out: &mut [f32],
    ) {
        let mut acc = [[_mm512_setzero_ps(); 9]; CB];
        for p in pos {
            let mut d = [_mm512_setzero_ps(); CB];
            for (o, d_o) in d.iter_mut().enumerate() {
                if o < n_co {
                    // SAFETY: masked load, readable by the caller's contract.
                    *d_o = unsafe { _mm512_maskz_loadu_ps(p.mask, dz.add(o * dz_plane + p.pout)) };
                }
            }
            for ky in 0..3 {
                for kx in 0..3 {
                    // SAFETY: masked load, readable by the caller's contract.
                    let v = unsafe { _mm512_maskz_loadu_ps(p.mask, xin.add(p.pin + ky * wp + kx)) };
                    for o in 0..CB {
                        acc[o][ky * 3 + kx] = _mm512_fmadd_ps(d[o], v, acc[o][ky * 3 + kx]);
                    }
                }
            }
        }
        for o in 0..CB.min(n_co) {
            for t in 0..9 {
                acc_out[o * 9 + t] += _mm512_reduce_add_ps(acc[o][t]);
            }
        }
    }
}

/// Output channels per weight-gradient tile (3 x 9 taps = 27 accumulators).
const DW_CB: usize = 3;
/// Vector positions per weight-gradient run (measured: 128 beat 1024, `bench/KERNELS.md`).
const DW_RUN: usize = 128;

/// dw[co][ci][t] = Σ_{b,y,x} dz[b][co][y][x] · xp[b][ci][y + t/3][x + t%3], with `xp` and `dzp`
/// both padded [b·c][h+2][w+2].
fn dw_driver(xp: &[f32], dzp: &[f32], d: Dims) -> Result<Vec<f32>> {
    let plane_in = d.plane_in();
    if xp.len() < d.b * d.ci * plane_in || dzp.len() < d.b * d.co * plane_in {
        bail!("conv3x3 direct: buffer sizes do not fit the shapes");
    }
    if !avx512_available() {
        bail!("conv3x3 direct: this CPU has no AVX-512");
    }
    let wp = d.wp();
    // Every vector position of every image, as absolute offsets: `pin` into xp (channel 0 of
    // its image), `pout` into dzp (channel 0 of its image, at the output pixel). Each thread
    // takes a contiguous share, then sweeps it in L2-sized runs, so on small images one
    // register tile sums over many images before its horizontal reduction.
    let mut pos = Vec::with_capacity(d.b * d.h * d.w.div_ceil(16));
    for bi in 0..d.b {
        for p in positions(d.w, wp, 0..d.h) {
            pos.push(Pos {
                pin: bi * d.ci * plane_in + p.pin,
                pout: bi * d.co * plane_in + p.pin + wp + 1,
                mask: p.mask,
            });
        }
    }
    // Runs of DW_RUN positions: one tile's working set (DW_CB dz rows + 1 x row-triple, 16
    // floats per position) then stays in L1 while it is reused across the input channels.
    let run = DW_RUN;
    let parts: Vec<Vec<f32>> = par_parts(pos.len(), |share| {
        let mut acc = vec![0f32; d.co * d.ci * 9];
        let mut tile = [0f32; DW_CB * 9];
        for run_pos in pos[share].chunks(run) {
            let mut c0 = 0;
            while c0 < d.co {
                let n = (d.co - c0).min(DW_CB);
                for c in 0..d.ci {
                    tile.fill(0.0);
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: AVX-512F was detected; every position is a row segment of an
                    // h x w image, so x reads at pin + c·plane + (≤2)·wp + (≤2) (lanes masked
                    // at w) stay inside plane c of its image in xp, and dz reads at
                    // pout + (c0 + o)·plane (o < n) inside the padded planes of its image in
                    // dzp; the lengths were checked above.
                    unsafe {
                        simd::dw_tile::<DW_CB>(
                            xp.as_ptr().add(c * plane_in),
                            wp,
                            dzp.as_ptr().add(c0 * plane_in),
                            plane_in,
                            n,
                            run_pos,
                            &mut tile,
                        );
                    }
                    for o in 0..n {
                        let dst = &mut acc[((c0 + o) * d.ci + c) * 9..][..9];
                        for (a, v) in dst.iter_mut().zip(&tile[o * 9..o * 9 + 9]) {
                            *a += v;
                        }
                    }
                }
                c0 += n;
            }
        }
        Ok(acc)
    })?;
    let mut total = vec![0f32; d.co * d.ci * 9];
    for p in parts {
        for (t, v) in total.iter_mut().zip(p) {
            *t += v;
        }
    }
    Ok(total)
}

/// The weight gradient as 9 × B matrix products (one per tap and image), for wide layers
/// on small maps, where the products beat the direct tile (`bench/KERNELS.md`). In the
/// padded planes, the output pixel at flat offset q meets input offset q + s_t for tap t
/// (s_t = ky·wp + kx − wp − 1), so for every (tap, image):
/// dw_t[co][ci] += Σ_q dzp[co][q] · xp[ci][q + s_t], q over the interior rows (dz is zero
/// on the padding, so the border columns in that range add nothing).
fn dw_gemm(xp: &[f32], dzp: &[f32], d: Dims) -> Result<Vec<f32>> {
    let plane = d.plane_in();
    let wp = d.wp();
    if xp.len() < d.b * d.ci * plane || dzp.len() < d.b * d.co * plane {
        bail!("conv3x3 gemm dw: buffer sizes do not fit the shapes");
    }
    let (q0, k) = (wp + 1, plane - 2 * wp - 2);
    // Tasks: (tap, block of output channels); each sums its images into its own block.
    let rows = if d.co >= 64 { 64 } else { d.co };
    let blocks = d.co.div_ceil(rows);
    let tasks = 9 * blocks;
    let parts = par_parts(tasks, |share| {
        let mut out = Vec::new();
        for task in share {
            let (t, blk) = (task / blocks, task % blocks);
            let (ky, kx) = (t / 3, t % 3);
            let c0 = blk * rows;
            let mr = rows.min(d.co - c0);
            let mut dst = vec![0f32; mr * d.ci];
            for bi in 0..d.b {
                let lhs = &dzp[bi * d.co * plane + c0 * plane + q0..];
                let rhs = &xp[bi * d.ci * plane + ky * wp + kx..];
                super::gemm_conv::matmul(
                    mr,
                    d.ci,
                    k,
                    &mut dst,
                    bi > 0,
                    super::gemm_conv::Mat::new(lhs, plane, 1),
                    super::gemm_conv::Mat::new(rhs, 1, plane),
                    false,
                )?;
            }
            out.push((t, c0, mr, dst));
        }
        Ok(out)
    })?;
    let mut dw = vec![0f32; d.co * d.ci * 9];
    for (t, c0, mr, dst) in parts.into_iter().flatten() {
        for r in 0..mr {
            for ci in 0..d.ci {
                dw[((c0 + r) * d.ci + ci) * 9 + t] = dst[r * d.ci + ci];
            }
        }
    }
    Ok(dw)
}

/// Whether the weight gradient goes through [`dw_gemm`]: wide layers on small maps
/// (measured, `kernels::direct::micro`). `NEEDLE_DW=direct|gemm` forces one, to compare.
fn use_dw_gemm(d: &Dims) -> bool {
    static FORCE: std::sync::OnceLock<Option<bool>> = std::sync::OnceLock::new();
    let force = FORCE.get_or_init(|| match std::env::var("NEEDLE_DW").as_deref() {
        Ok("gemm") => Some(true),
        Ok("direct") => Some(false),
        _ => None,
    });
    force.unwrap_or(d.ci >= DW_GEMM_MIN_CI && d.h * d.w <= DW_GEMM_MAX_PIXELS)
}

/// Input channels from which [`dw_gemm`] wins, on maps of at most [`DW_GEMM_MAX_PIXELS`]
/// (`kernels::direct::micro`, single thread, batch 6, best of 10, 2026-12-13: 64→64 at
/// 48x64 94-109 GFLOP/s against the tile's 86-87, 128→128 at 24x32 102 against 84,
/// 256→256 at 12x16 90 against 64; at 32 channels the tile wins, 86-94 against 71-73).
const DW_GEMM_MIN_CI: usize = 64;
const DW_GEMM_MAX_PIXELS: usize = 48 * 64;

/// The direct 3x3 convolution op (x, w, b) with optional fused leaky ReLU.
pub struct Conv3x3 {
    pub alpha: Option<f32>,
    /// Keep the padded input for the backward (training: saves re-padding it there, at the
    /// cost of holding one padded copy of the input until the graph is dropped).
    pub keep_padded: bool,
    /// Run the forward pass, the input gradient and the weight gradient on AMX where the
    /// layer is wide enough.
    pub amx: bool,
    padded: std::sync::Mutex<Option<super::elementwise::Scratch>>,
}

impl Conv3x3 {
    pub fn new(alpha: Option<f32>, keep_padded: bool, amx: bool) -> Self {
        Conv3x3 {
            alpha,
            keep_padded,
            amx,
            padded: std::sync::Mutex::new(None),
        }
    }
}

fn dims_of(x: &[usize], w: &[usize]) -> Result<Dims> {
    let (&[b, ci, h, wd], &[co, wci, 3, 3]) = (x, w) else {
        bail!("conv3x3: expected NCHW input and [Cout, Cin, 3, 3] weight");
    };
    if wci != ci {
        bail!("conv3x3: weight {w:?} does not fit input {x:?}");
    }
    Ok(Dims {
        b,
        ci,
        co,
        h,
        w: wd,
    })
}

impl CustomOp3 for Conv3x3 {
    fn name(&self) -> &'static str {
        "needle-conv3x3-direct"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let _prof = super::profile::scope("conv3x3.direct.fwd");
        let x = cpu_slice(s1, l1, "conv3x3")?;
        let w = cpu_slice(s2, l2, "conv3x3")?;
        let bias = cpu_slice(s3, l3, "conv3x3")?;
        let d = dims_of(l1.shape().dims(), l2.shape().dims())?;
        let (xp, _) = pad_planes(x, d.b * d.ci, d.h, d.w, None, false);
        let out = fwd_driver(&xp, d, w, Some(bias), self.alpha, self.amx)?;
        if self.keep_padded {
            if let Ok(mut slot) = self.padded.lock() {
                *slot = Some(xp);
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((d.b, d.co, d.h, d.w))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let _prof = super::profile::scope("conv3x3.direct.bwd");
        let d = dims_of(x.dims(), w.dims())?;
        let (need_x, need_w, need_b) = (x.track_op(), w.track_op(), b.track_op());
        let prof = super::profile::scope("conv3x3.direct.bwd.pad_dz");
        let (dzp, sums) = with_data(grad, "conv3x3 bwd", |g| match self.alpha {
            Some(a) => with_data(res, "conv3x3 bwd", |y| {
                Ok(pad_planes(g, d.b * d.co, d.h, d.w, Some((y, a)), need_b))
            }),
            None => Ok(pad_planes(g, d.b * d.co, d.h, d.w, None, need_b)),
        })?;
        drop(prof);
        let db = if need_b {
            let mut v = vec![0f32; d.co];
            for (i, s) in sums.iter().enumerate() {
                v[i % d.co] += s;
            }
            Some(tensor_from(v, &[d.co])?)
        } else {
            None
        };
        let dw = if need_w {
            let prof = super::profile::scope("conv3x3.direct.bwd.pad_x");
            let kept = self.padded.lock().ok().and_then(|mut s| s.take());
            let xp = match kept {
                Some(xp) if xp.len() == d.b * d.ci * d.plane_in() => xp,
                _ => with_data(x, "conv3x3 bwd", |xs| {
                    Ok(pad_planes(xs, d.b * d.ci, d.h, d.w, None, false).0)
                })?,
            };
            drop(prof);
            let _prof = super::profile::scope("conv3x3.direct.bwd.dw");
            let dw = if self.amx && super::amx::takes_dw(&d) {
                super::amx::dw(&xp, &dzp, d)?
            } else if use_dw_gemm(&d) {
                dw_gemm(&xp, &dzp, d)?
            } else {
                dw_driver(&xp, &dzp, d)?
            };
            Some(tensor_from(dw, w.dims())?)
        } else {
            None
        };
        let dx = if need_x {
            let _prof = super::profile::scope("conv3x3.direct.bwd.dx");
            let dd = Dims {
                b: d.b,
                ci: d.co,
                co: d.ci,
                h: d.h,
                w: d.w,
            };
            let v = with_data(w, "conv3x3 bwd", |ws| {
                if self.amx && super::amx::takes(&dd) {
                    let a = super::amx::pack_weights_dx(ws, d.co, d.ci);
                    return super::amx::fwd_packed(&dzp, dd, &a, None, None);
                }
                // w'[ci][co][t] = w[co][ci][8 − t]: the input gradient is a SAME conv of dz.
                let mut wt = vec![0f32; d.ci * d.co * 9];
                for co in 0..d.co {
                    for ci in 0..d.ci {
                        for t in 0..9 {
                            wt[(ci * d.co + co) * 9 + t] = ws[(co * d.ci + ci) * 9 + 8 - t];
                        }
                    }
                }
                fwd_driver(&dzp, dd, &wt, None, None, self.amx)
            })?;
            Some(tensor_from(v, x.dims())?)
        } else {
            None
        };
        Ok((dx, dw, db))
    }
}

#[cfg(test)]
mod micro {
    //! `cargo test --release --lib kernels::direct::micro -- --ignored --nocapture`: the raw
    //! drivers (no candle) on the benchmark stack's shapes, best of 10, GFLOP/s.
    use super::*;

    #[test]
    #[ignore]
    fn drivers() {
        let shapes = [
            (3, 8, 192, 256),
            (8, 8, 192, 256),
            (8, 16, 96, 128),
            (16, 16, 96, 128),
            (32, 32, 48, 64),
            (64, 64, 24, 32),
            (128, 128, 12, 16),
            // Width 1/4 at 256x192: stacks 2-5.
            (32, 32, 96, 128),
            (64, 64, 48, 64),
            (128, 128, 24, 32),
            (128, 256, 24, 32),
            (256, 256, 12, 16),
            // Stack 6 at 1/4, 256x192 (narrower than a vector: AMX or im2col + GEMM).
            (512, 512, 6, 8),
        ];
        let b = 6;
        for (ci, co, h, w) in shapes {
            let d = Dims { b, ci, co, h, w };
            let x: Vec<f32> = (0..b * ci * h * w).map(|i| (i % 13) as f32 * 0.1).collect();
            let dz: Vec<f32> = (0..b * co * h * w).map(|i| (i % 7) as f32 * 0.1).collect();
            let wt: Vec<f32> = (0..co * ci * 9).map(|i| (i % 5) as f32 * 0.1).collect();
            let bias = vec![0.1f32; co];
            let best = |f: &dyn Fn()| {
                (0..10)
                    .map(|_| {
                        let t0 = std::time::Instant::now();
                        f();
                        t0.elapsed().as_secs_f64()
                    })
                    .fold(f64::INFINITY, f64::min)
            };
            let tp = best(&|| {
                let _ = pad_planes(&x, b * ci, h, w, None, false);
            });
            let (xp, _) = pad_planes(&x, b * ci, h, w, None, false);
            let (dzp, _) = pad_planes(&dz, b * co, h, w, None, false);
            let tf = best(&|| {
                fwd_driver(&xp, d, &wt, Some(&bias), Some(0.02), false).unwrap();
            });
            let ta = best(&|| {
                fwd_driver(&xp, d, &wt, Some(&bias), Some(0.02), true).unwrap();
            });
            let tw = best(&|| {
                dw_driver(&xp, &dzp, d).unwrap();
            });
            let tg = best(&|| {
                dw_gemm(&xp, &dzp, d).unwrap();
            });
            let tga = if super::super::amx::takes_dw(&d) {
                best(&|| {
                    super::super::amx::dw(&xp, &dzp, d).unwrap();
                })
            } else {
                f64::NAN
            };
            // The two weight gradients agree (same sums, another order).
            let (a, g) = (
                dw_driver(&xp, &dzp, d).unwrap(),
                dw_gemm(&xp, &dzp, d).unwrap(),
            );
            let scale = a.iter().fold(1f32, |m, v| m.max(v.abs()));
            let err = a
                .iter()
                .zip(&g)
                .fold(0f32, |m, (u, v)| m.max((u - v).abs()));
            assert!(err <= 1e-4 * scale, "dw_gemm differs: {err} of {scale}");
            let gf = 2.0 * (b * h * w * 9 * ci * co) as f64 / 1e9;
            println!(
                "MICRO {ci:>3}->{co:<3} {h:>3}x{w:<3} pad {:6.2} ms  fwd {:6.2} ms {:6.1} GF/s  amx {:6.2} ms {:6.1} GF/s  dw {:6.2} ms {:6.1} GF/s  dw gemm {:6.2} ms {:6.1} GF/s  dw amx {:6.2} ms {:6.1} GF/s",
                tp * 1e3,
                tf * 1e3,
                gf / tf,
                ta * 1e3,
                gf / ta,
                tw * 1e3,
                gf / tw,
                tg * 1e3,
                gf / tg,
                tga * 1e3,
                gf / tga
            );
        }
    }
}
