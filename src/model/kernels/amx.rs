//! The 3x3 convolution on Intel AMX, bf16 factors and fp32 sums: the forward pass (and so
//! the input gradient, the same kernel on the output gradient) and the weight gradient
//! (`dw`, below).
//!
//! Why: on this machine one core's fp32 FMA ceiling is about 150-200 GFLOP/s and the direct
//! kernel already runs at 0.8 of it; AMX's `tdpbf16ps` peaks at about 2.6 TFLOP/s per core
//! (`bench/KERNELS.md`). AVX512-BF16's `vdpbf16ps` is no help: it issues once a cycle, so it
//! is half as fast as two fp32 FMAs (measured 103 against 208 GFLOP/s).
//!
//! Algorithm: an implicit GEMM per tap. The padded fp32 planes are rounded to bf16 once and
//! stored channel-pair-interleaved, `[C/2][H+2][W+2][2]`, so that 16 output pixels of one
//! row and 32 input channels of one tap are a single B tile (16 rows of 64 bytes, one per
//! channel pair, a plane apart: `tileloadd` takes the plane as its stride). The weights are
//! packed as A tiles, 16 output channels x 32 input channels per tap. Four accumulator tiles
//! hold 32 output channels x 32 pixels; bias and the leaky ReLU are applied when they are
//! written out. Rows of a last, partial 16-pixel vector read on into the next row (their
//! results are dropped by the store mask), so the buffer has a vector of slack at its end.
//!
//! Accuracy: each product has both factors rounded to bf16 (8 significant bits: relative
//! error at most 2^-8 each), so a sum's error is at most about 2^-7 of Σ|w·x| plus the fp32
//! accumulation's (the products themselves are exact in fp32);
//! the tests check exactly that bound, and `BENCHMARKS.md` shows a training run's loss
//! curve with and without AMX. `NEEDLE_AMX=0` turns it off.

use super::tiling::{avx512_available, chunks, positions, Dims, Pos};
use super::{par_for, SyncPtr};
use candle_core::{bail, Result};

/// Output channels per A tile, and input channels (bf16) per tile row.
const TM: usize = 16;
const TK: usize = 32;

/// Whether AMX-BF16 can be used: the CPU has it, the kernel granted this process the tile
/// state, and `NEEDLE_AMX` is not `0`. Checked once.
pub fn available() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    !OFF.with(|o| o.get())
        && *ON.get_or_init(|| std::env::var("NEEDLE_AMX").as_deref() != Ok("0") && enable())
}

thread_local! {
    static OFF: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `f` with AMX off on this thread (the ops decide on the calling thread), so a test
/// or benchmark can run the fp32 kernels beside AMX in one process.
pub fn without<R>(f: impl FnOnce() -> R) -> R {
    let prev = OFF.with(|o| o.replace(true));
    let r = f();
    OFF.with(|o| o.set(prev));
    r
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn enable() -> bool {
    // CPUID leaf 7: EDX bit 22 is AMX-BF16, bit 24 AMX-TILE.
    let r = std::arch::x86_64::__cpuid_count(7, 0);
    if r.edx & (1 << 22) == 0
        || r.edx & (1 << 24) == 0
        || !std::arch::is_x86_feature_detected!("avx512bf16")
        || !std::arch::is_x86_feature_detected!("avx512bw")
    {
        return false;
    }
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;
    // SAFETY: arch_prctl with these arguments only asks the kernel for the AMX tile state
    // permission for this process; it fails cleanly on kernels without it.
    unsafe {
        libc::syscall(
            libc::SYS_arch_prctl,
            ARCH_REQ_XCOMP_PERM,
            XFEATURE_XTILEDATA,
        ) == 0
    }
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn enable() -> bool {
    false
}

/// Input channels from which the AMX kernel is used (fewer would leave most of each 32-wide
/// tile row zero) and output channels (an A tile is 16 rows).
pub const MIN_CI: usize = 32;
pub const MIN_CO: usize = 16;

/// Whether [`fwd`] takes this convolution.
pub(super) fn takes(d: &Dims) -> bool {
    d.ci >= MIN_CI && d.co >= MIN_CO && available()
}

/// Whether [`dw`] takes this convolution's weight gradient: K runs along pixels there, so
/// only the 16-channel tile edges need filling.
pub(super) fn takes_dw(d: &Dims) -> bool {
    d.ci >= TM && d.co >= TM && available()
}

/// fp32 → bf16, round to nearest even (NaN stays NaN as long as its payload's top bits do).
#[inline]
pub fn bf16_bits(v: f32) -> u16 {
    let b = v.to_bits();
    ((b + 0x7fff + ((b >> 16) & 1)) >> 16) as u16
}

/// The value a bf16 bit pattern stands for.
#[inline]
pub fn bf16_value(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// Padded fp32 planes `xp` ([b·ci][plane]) → bf16 pairs `[b][pairs][plane][2]`, `pairs` =
/// ci rounded up to a multiple of 32, halved (missing channels are zero); plus the slack.
fn to_pairs(xp: &[f32], b: usize, ci: usize, plane: usize) -> (Vec<u32>, usize) {
    let pairs = ci.div_ceil(TK) * (TK / 2);
    let len = b * pairs * plane + TM;
    let mut out = vec![0u32; len];
    let optr = SyncPtr(out.as_mut_ptr().cast::<f32>());
    par_for(b * pairs, |i| {
        let (bi, p) = (i / pairs, i % pairs);
        let (c0, c1) = (2 * p, 2 * p + 1);
        // SAFETY: row i of `out` (plane u32s at i·plane) is written by this task only.
        let dst = unsafe {
            std::slice::from_raw_parts_mut(optr.get().cast::<u32>().add(i * plane), plane)
        };
        let src = |c: usize| (c < ci).then(|| &xp[(bi * ci + c) * plane..][..plane]);
        match (src(c0), src(c1)) {
            (Some(a), Some(bv)) => pack_rows(dst, a, Some(bv)),
            (Some(a), None) => pack_rows(dst, a, None),
            _ => {}
        }
    });
    (out, pairs)
}

/// dst[q] = bf16(a[q]) | bf16(b[q]) << 16.
fn pack_rows(dst: &mut [u32], a: &[f32], b: Option<&[f32]>) {
    #[cfg(target_arch = "x86_64")]
    if avx512_available() {
        // SAFETY: AVX-512F detected; the slices have equal lengths (checked inside).
        unsafe { simd::pack_rows(dst, a, b) };
        return;
    }
    for (q, d) in dst.iter_mut().enumerate() {
        let hi = b.map_or(0, |b| bf16_bits(b[q]) as u32);
        *d = bf16_bits(a[q]) as u32 | hi << 16;
    }
}

/// Weights [co][ci][9] → A tiles `[co/16][ci/32][9][16][32]` bf16 (zero-padded).
fn pack_weights(wt: &[f32], co: usize, ci: usize) -> Vec<u16> {
    pack(co, ci, |o, c, t| wt[(o * ci + c) * 9 + t])
}

/// The input gradient's A tiles straight from the forward weights [co][ci][9]: its weights
/// are w'[ci][co][t] = w[co][ci][8 − t] (`direct`'s dx), packed as [`pack_weights`] packs.
pub(super) fn pack_weights_dx(wt: &[f32], co: usize, ci: usize) -> Vec<u16> {
    pack(ci, co, |o, c, t| wt[(c * ci + o) * 9 + 8 - t])
}

/// A tiles for `rows` output x `cols` input channels, weight (o, c, t) from `get`; one
/// 16 x 32 block of channels at a time, so reads and writes stay within a few KiB.
fn pack(rows: usize, cols: usize, get: impl Fn(usize, usize, usize) -> f32 + Sync) -> Vec<u16> {
    let (mb, kb) = (rows.div_ceil(TM), cols.div_ceil(TK));
    let blk = 9 * TM * TK;
    let mut p = vec![0u16; mb * kb * blk];
    let optr = SyncPtr(p.as_mut_ptr().cast::<f32>());
    par_for(mb * kb, |i| {
        let (m, g) = (i / kb, i % kb);
        // SAFETY: block (m, g) of `p` is written by this task only.
        let dst =
            unsafe { std::slice::from_raw_parts_mut(optr.get().cast::<u16>().add(i * blk), blk) };
        for r in 0..TM.min(rows - m * TM) {
            let o = m * TM + r;
            for k in 0..TK.min(cols - g * TK) {
                let c = g * TK + k;
                for t in 0..9 {
                    dst[(t * TM + r) * TK + k] = bf16_bits(get(o, c, t));
                }
            }
        }
    });
    p
}

/// out[b][co] = conv3x3(xp[b], wt) (+ bias, + leaky ReLU), as `direct::fwd_driver`, on AMX.
pub(super) fn fwd(
    xp: &[f32],
    d: Dims,
    wt: &[f32],
    bias: Option<&[f32]>,
    alpha: Option<f32>,
) -> Result<Vec<f32>> {
    if !available() {
        bail!("conv3x3 amx: this CPU or kernel offers no AMX");
    }
    let plane = d.plane_in();
    if xp.len() < d.b * d.ci * plane || wt.len() != d.co * d.ci * 9 {
        bail!("conv3x3 amx: buffer sizes do not fit the shapes");
    }
    fwd_packed(xp, d, &pack_weights(wt, d.co, d.ci), bias, alpha)
}

/// [`fwd`] with the weights already packed (by [`pack_weights`] or [`pack_weights_dx`]).
pub(super) fn fwd_packed(
    xp: &[f32],
    d: Dims,
    a: &[u16],
    bias: Option<&[f32]>,
    alpha: Option<f32>,
) -> Result<Vec<f32>> {
    let plane = d.plane_in();
    if xp.len() < d.b * d.ci * plane
        || a.len() != d.co.div_ceil(TM) * d.ci.div_ceil(TK) * 9 * TM * TK
    {
        bail!("conv3x3 amx: buffer sizes do not fit the shapes");
    }
    let (xb, pairs) = to_pairs(xp, d.b, d.ci, plane);
    let kb = d.ci.div_ceil(TK);
    let mb = d.co.div_ceil(TM);
    let mut bv = vec![0f32; mb * TM];
    if let Some(b) = bias {
        bv[..d.co].copy_from_slice(b);
    }
    let n_out = d.b * d.co * d.h * d.w;
    let mut out = vec![0f32; n_out];
    let optr = SyncPtr(out.as_mut_ptr());
    let wp = d.wp();
    let plane_out = d.h * d.w;
    let work = chunks(d.b, d.h, d.ci * wp / 2 + d.co * d.w);
    par_for(work.len(), |wi| {
        let (bi, rows) = &work[wi];
        let pos = positions(d.w, wp, rows.clone());
        let args = Args {
            xb: xb[bi * pairs * plane..].as_ptr(),
            plane,
            wp,
            kb,
            a: a.as_ptr(),
            bias: &bv,
            out: optr,
            out_img: bi * d.co * plane_out,
            plane_out,
            co: d.co,
            alpha,
        };
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AMX was enabled for this process (`available`); `xb` holds `pairs` planes
        // per image plus a vector of slack, so every B row read (pin + tap offset + 16
        // pixels of a plane within image bi) stays inside it; `a` holds mb·kb·9 A tiles;
        // the output rows `rows` of image bi are written by this task only.
        unsafe {
            simd::run(&args, &pos, mb)
        };
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (args, pos, mb);
    });
    Ok(out)
}

/// What one task of [`fwd`] needs.
struct Args<'a> {
    /// Image bi's bf16 pairs.
    xb: *const u32,
    plane: usize,
    wp: usize,
    /// 32-channel groups of the input.
    kb: usize,
    a: *const u16,
    bias: &'a [f32],
    out: SyncPtr,
    out_img: usize,
    plane_out: usize,
    co: usize,
    alpha: Option<f32>,
}

/// The per-plane stride of [`dw`]'s bf16 copies: the padded plane, then zeros, so that a
/// 32-pixel K step that starts in the last row (and a tap's shift of up to a row on) stays
/// inside its own plane.
fn dw_stride(plane: usize) -> usize {
    (plane + 65) & !1
}

/// Padded output-gradient planes `dzp` ([b·co][plane]) → bf16 `[b][co rounded to 16][P]`,
/// zero beyond each plane and in the extra channels: the A operand of [`dw`], K along pixels.
fn dz_rows(dzp: &[f32], b: usize, co: usize, plane: usize) -> Vec<u16> {
    let (cs, p) = (co.div_ceil(TM) * TM, dw_stride(plane));
    let mut out = vec![0u16; b * cs * p];
    let optr = SyncPtr(out.as_mut_ptr().cast::<f32>());
    par_for(b * co, |i| {
        let (bi, c) = (i / co, i % co);
        // SAFETY: row (bi, c) of `out` is written by this task only.
        let dst = unsafe {
            std::slice::from_raw_parts_mut(optr.get().cast::<u16>().add((bi * cs + c) * p), plane)
        };
        let src = &dzp[i * plane..][..plane];
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AMX implies AVX512-BF16 (checked in `available`); equal lengths.
        unsafe {
            simd::to_bf16(dst, src)
        };
        #[cfg(not(target_arch = "x86_64"))]
        for (d, v) in dst.iter_mut().zip(src) {
            *d = bf16_bits(*v);
        }
    });
    out
}

/// Padded input planes `xp` ([b·ci][plane]) → the B operand of [`dw`]:
/// `[b][ci/16][P/2][16]` words, word [g][m][n] = bf16 x[16g + n][2m] | bf16 x[16g + n][2m + 1]
/// << 16 (pixel pairs, channel-minor; zero beyond the plane and in the extra channels).
fn x_pairs(xp: &[f32], b: usize, ci: usize, plane: usize) -> Vec<u32> {
    let (ng, half) = (ci.div_ceil(TM), dw_stride(plane) / 2);
    let mut out = vec![0u32; b * ng * half * TM];
    let optr = SyncPtr(out.as_mut_ptr().cast::<f32>());
    par_for(b * ng, |i| {
        let (bi, g) = (i / ng, i % ng);
        // SAFETY: block (bi, g) of `out` is written by this task only.
        let dst = unsafe {
            std::slice::from_raw_parts_mut(optr.get().cast::<u32>().add(i * half * TM), half * TM)
        };
        let n = TM.min(ci - g * TM);
        let src = &xp[(bi * ci + g * TM) * plane..][..n * plane];
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AMX implies AVX512-BF16 (checked in `available`); `src` holds n planes,
        // `dst` half·16 words with 2·half ≥ plane.
        unsafe {
            simd::pair_transpose(dst, src, n, plane)
        };
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (dst, src, n);
    });
    out
}

/// The weight gradient on AMX: dw[co][ci][t] = Σ_{b,q} dz[b][co][q] · x[b][ci][q + s_t] over
/// the padded planes' interior (q from wp + 1; dz is zero on the padding), s_t = ky·wp + kx −
/// wp − 1, as `direct::dw_gemm`, with bf16 factors. Tasks: (tap, 32 output channels, 32
/// input channels), four accumulator tiles each, summed over every image and pixel.
pub(super) fn dw(xp: &[f32], dzp: &[f32], d: Dims) -> Result<Vec<f32>> {
    if !available() {
        bail!("conv3x3 amx: this CPU or kernel offers no AMX");
    }
    let plane = d.plane_in();
    if xp.len() < d.b * d.ci * plane || dzp.len() < d.b * d.co * plane {
        bail!("conv3x3 amx dw: buffer sizes do not fit the shapes");
    }
    let p = dw_stride(plane);
    let a = dz_rows(dzp, d.b, d.co, plane);
    let bx = x_pairs(xp, d.b, d.ci, plane);
    let (m16, n16) = (d.co.div_ceil(TM), d.ci.div_ceil(TM));
    let (mb, nb) = (m16.div_ceil(2), n16.div_ceil(2));
    let wp = d.wp();
    let q0 = wp + 1;
    // One step more than the interior needs: a tap with an odd shift starts a pixel early
    // (on the zero left padding) so that its x pairs start on an even pixel.
    let steps = (plane - 2 * wp - 1).div_ceil(TK);
    // Tasks: (32 output channels, 32 input channels, a share of the images' K steps), so
    // that small layers still give every thread work; each sums all nine taps over its
    // share, block by block, so a block's dz and x rows are read from L2 nine times, not
    // from memory.
    let total = d.b * steps;
    let shares = (4 * super::threads())
        .div_ceil(mb * nb)
        .clamp(1, total.max(1));
    let per = total.div_ceil(shares);
    let tasks = mb * nb * shares;
    let parts = super::par_parts(tasks, |range| {
        let mut out = Vec::new();
        for task in range {
            let (blk, share) = (task / shares, task % shares);
            let (mi, ni) = (blk / nb, blk % nb);
            let (am, bn) = ((m16 - 2 * mi).min(2), (n16 - 2 * ni).min(2));
            let mut acc = vec![0f32; 9 * 1024];
            let job = DwJob {
                a: a.as_ptr(),
                bx: bx.as_ptr(),
                p,
                m16,
                n16,
                m0: 2 * mi,
                n0: 2 * ni,
                am,
                bn,
                q0,
                wp,
                steps,
                from: share * per,
                to: ((share + 1) * per).min(total),
            };
            #[cfg(target_arch = "x86_64")]
            // SAFETY: AMX enabled (`available`); every A row read is 32 pixels from
            // q0 − 1 + 32·k (k < steps), so at most plane + 31, of a plane of stride P ≥
            // plane + 64 in `a` (channels padded to 16); every B block is 16 pixel-pair rows
            // from (q − q0 + shift) / 2, so up to pixel plane + 31, of a channel group of P/2
            // rows in `bx`; the nine taps' four tiles fit `acc`.
            unsafe {
                simd::dw_task(&job, &mut acc)
            };
            #[cfg(not(target_arch = "x86_64"))]
            let _ = job;
            out.push((mi, ni, acc));
        }
        Ok(out)
    })?;
    let mut dw = vec![0f32; d.co * d.ci * 9];
    for (mi, ni, acc) in parts.into_iter().flatten() {
        for (tt, tile) in acc.chunks(256).enumerate() {
            let (t, ai, bj) = (tt / 4, (tt % 4) / 2, tt % 2);
            for r in 0..TM {
                let co = (2 * mi + ai) * TM + r;
                if co >= d.co {
                    break;
                }
                for n in 0..TM {
                    let ci = (2 * ni + bj) * TM + n;
                    if ci >= d.ci {
                        break;
                    }
                    dw[(co * d.ci + ci) * 9 + t] += tile[r * 16 + n];
                }
            }
        }
    }
    Ok(dw)
}

/// One task of [`dw`].
struct DwJob {
    a: *const u16,
    bx: *const u32,
    p: usize,
    m16: usize,
    n16: usize,
    /// First 16-channel block of the output and of the input channels, and how many (1-2).
    m0: usize,
    n0: usize,
    am: usize,
    bn: usize,
    q0: usize,
    wp: usize,
    /// K steps per image, and this task's share of all images' steps (image-major).
    steps: usize,
    from: usize,
    to: usize,
}

#[cfg(target_arch = "x86_64")]
#[allow(clippy::incompatible_msrv)]
mod simd {
    use super::{Args, DwJob, Pos, TK, TM};
    use std::arch::asm;
    use std::arch::x86_64::*;

    /// See [`super::pack_rows`].
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn pack_rows(dst: &mut [u32], a: &[f32], b: Option<&[f32]>) {
        let n = dst
            .len()
            .min(a.len())
            .min(b.map_or(usize::MAX, |b| b.len()));
        let round = |v: __m512i| {
            let lsb = _mm512_and_si512(_mm512_srli_epi32::<16>(v), _mm512_set1_epi32(1));
            _mm512_add_epi32(_mm512_add_epi32(v, _mm512_set1_epi32(0x7fff)), lsb)
        };
        let mut q = 0;
        while q < n {
            let m: u16 = if n - q >= 16 {
                u16::MAX
            } else {
                (1u16 << (n - q)) - 1
            };
            // SAFETY: lanes q..q+16 masked to n, inside every slice.
            unsafe {
                let lo = round(_mm512_castps_si512(_mm512_maskz_loadu_ps(
                    m,
                    a.as_ptr().add(q),
                )));
                let lo = _mm512_srli_epi32::<16>(lo);
                let v = match b {
                    Some(b) => {
                        let hi = round(_mm512_castps_si512(_mm512_maskz_loadu_ps(
                            m,
                            b.as_ptr().add(q),
                        )));
                        let hi = _mm512_and_si512(hi, _mm512_set1_epi32(0xffff_0000u32 as i32));
                        _mm512_or_si512(lo, hi)
                    }
                    None => lo,
                };
                _mm512_mask_storeu_epi32(dst.as_mut_ptr().add(q).cast(), m, v);
            }
            q += 16;
        }
    }

    /// dst[q] = bf16(src[q]), round to nearest even (AVX512-BF16).
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(super) unsafe fn to_bf16(dst: &mut [u16], src: &[f32]) {
        let n = dst.len().min(src.len());
        let mut q = 0;
        while q < n {
            let m = mask32(n - q);
            // SAFETY: lanes masked to n, inside both slices.
            unsafe {
                let lo = _mm512_maskz_loadu_ps(m as u16, src.as_ptr().add(q));
                let hi = _mm512_maskz_loadu_ps((m >> 16) as u16, src.as_ptr().add(q + 16));
                let v: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
                _mm512_mask_storeu_epi16(dst.as_mut_ptr().add(q).cast(), m, v);
            }
            q += 32;
        }
    }

    /// The first `n` (≤ 32) lanes of a 32-lane mask.
    fn mask32(n: usize) -> u32 {
        if n >= 32 {
            u32::MAX
        } else {
            (1u32 << n) - 1
        }
    }

    /// `n` ≤ 16 planes of `plane` floats → words [m][16]: channel c's pixels 2m, 2m + 1 as a
    /// bf16 pair in word [m][c] (channels n.. and pixels past the plane stay as they are,
    /// zero). 32 pixels at a time: 16 channel rows converted, then transposed by gathers.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(super) unsafe fn pair_transpose(dst: &mut [u32], src: &[f32], n: usize, plane: usize) {
        let mut tmp = [0u32; 256];
        let idx = _mm512_setr_epi32(
            0, 16, 32, 48, 64, 80, 96, 112, 128, 144, 160, 176, 192, 208, 224, 240,
        );
        let half = plane.div_ceil(2);
        let mut q = 0;
        while q < plane {
            let m = mask32(plane - q);
            for c in 0..n {
                // SAFETY: lanes masked to the plane, inside plane c of `src`; row c of tmp.
                unsafe {
                    let row = src.as_ptr().add(c * plane + q);
                    let lo = _mm512_maskz_loadu_ps(m as u16, row);
                    let hi = _mm512_maskz_loadu_ps((m >> 16) as u16, row.add(16));
                    let v: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
                    _mm512_storeu_si512(tmp.as_mut_ptr().add(c * 16).cast(), v);
                }
            }
            let m0 = q / 2;
            for r in 0..16.min(half - m0) {
                // SAFETY: gathers word r of each tmp row (inside the 256 words); the store
                // is word row m0 + r < half of `dst`, 16 words, masked to n channels.
                unsafe {
                    let v = _mm512_i32gather_epi32::<4>(
                        _mm512_add_epi32(idx, _mm512_set1_epi32(r as i32)),
                        tmp.as_ptr().cast(),
                    );
                    let keep = if n >= 16 { u16::MAX } else { (1u16 << n) - 1 };
                    _mm512_mask_storeu_epi32(dst.as_mut_ptr().add((m0 + r) * 16).cast(), keep, v);
                }
            }
            q += 32;
        }
    }

    /// The tile configuration: palette 1, all eight tiles 16 rows x 64 bytes.
    #[repr(C, align(64))]
    struct Config([u8; 64]);

    fn config() -> Config {
        let mut c = Config([0; 64]);
        c.0[0] = 1;
        for i in 0..8 {
            c.0[16 + 2 * i] = 64;
            c.0[48 + i] = 16;
        }
        c
    }

    /// All output blocks of one task: 32 (or a last 16) output channels x 2 vectors.
    ///
    /// SAFETY (for callers): AMX enabled for the process; the pointers in `a` valid for
    /// every position (see `fwd`).
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn run(a: &Args, pos: &[Pos], mb: usize) {
        let cfg = config();
        // SAFETY: the configuration is a valid palette-1 layout (AMX enabled by the caller).
        unsafe { asm!("ldtilecfg [{0}]", in(reg) cfg.0.as_ptr(), options(nostack)) };
        let mut scratch = [0f32; 4 * 256];
        let tile = TM * TK;
        let sb = a.plane * 4; // bytes between channel pairs
        let mut m = 0;
        while m < mb {
            let two = m + 1 < mb;
            for grp in pos.chunks(2) {
                let p0 = grp[0];
                let p1 = if grp.len() > 1 { grp[1] } else { grp[0] };
                // SAFETY: tilezero has no memory operands.
                unsafe {
                    asm!(
                        "tilezero tmm0",
                        "tilezero tmm1",
                        "tilezero tmm2",
                        "tilezero tmm3",
                        options(nostack)
                    )
                };
                for g in 0..a.kb {
                    let xg = unsafe { a.xb.add(g * (TK / 2) * a.plane) };
                    for t in 0..9 {
                        let off = (t / 3) * a.wp + t % 3;
                        // SAFETY: A tiles m (and m+1) of group g, tap t are inside `a.a`; the
                        // B rows start at pixel pin + off of 16 pair planes of group g and
                        // read 16 pixels, inside `xb` (with its slack) by the caller's
                        // contract.
                        unsafe {
                            let a0 = a.a.add(((m * a.kb + g) * 9 + t) * tile);
                            let b0 = xg.add(p0.pin + off);
                            let b1 = xg.add(p1.pin + off);
                            if two {
                                let a1 = a.a.add((((m + 1) * a.kb + g) * 9 + t) * tile);
                                asm!(
                                    "tileloadd tmm4, [{a0} + {sa}*1]",
                                    "tileloadd tmm5, [{a1} + {sa}*1]",
                                    "tileloadd tmm6, [{b0} + {sb}*1]",
                                    "tileloadd tmm7, [{b1} + {sb}*1]",
                                    "tdpbf16ps tmm0, tmm4, tmm6",
                                    "tdpbf16ps tmm1, tmm4, tmm7",
                                    "tdpbf16ps tmm2, tmm5, tmm6",
                                    "tdpbf16ps tmm3, tmm5, tmm7",
                                    a0 = in(reg) a0, a1 = in(reg) a1, b0 = in(reg) b0, b1 = in(reg) b1,
                                    sa = in(reg) 64usize, sb = in(reg) sb,
                                    options(nostack, readonly),
                                );
                            } else {
                                asm!(
                                    "tileloadd tmm4, [{a0} + {sa}*1]",
                                    "tileloadd tmm6, [{b0} + {sb}*1]",
                                    "tileloadd tmm7, [{b1} + {sb}*1]",
                                    "tdpbf16ps tmm0, tmm4, tmm6",
                                    "tdpbf16ps tmm1, tmm4, tmm7",
                                    a0 = in(reg) a0, b0 = in(reg) b0, b1 = in(reg) b1,
                                    sa = in(reg) 64usize, sb = in(reg) sb,
                                    options(nostack, readonly),
                                );
                            }
                        }
                    }
                }
                let s = scratch.as_mut_ptr();
                // SAFETY: four 16 x 64-byte tiles fit the 4·256-float scratch.
                unsafe {
                    asm!(
                        "tilestored [{s0} + {st}*1], tmm0",
                        "tilestored [{s1} + {st}*1], tmm1",
                        "tilestored [{s2} + {st}*1], tmm2",
                        "tilestored [{s3} + {st}*1], tmm3",
                        s0 = in(reg) s, s1 = in(reg) s.add(256), s2 = in(reg) s.add(512),
                        s3 = in(reg) s.add(768), st = in(reg) 64usize,
                        options(nostack),
                    );
                }
                let blocks = if two { 2 } else { 1 };
                for ai in 0..blocks {
                    for (j, p) in grp.iter().enumerate() {
                        // SAFETY: forwarded from the caller: rows of image bi's output.
                        unsafe {
                            store(a, &scratch[(ai * 2 + j) * 256..][..256], (m + ai) * TM, p)
                        };
                    }
                }
            }
            m += if two { 2 } else { 1 };
        }
        // SAFETY: releases this thread's tile state (nothing is kept between tasks).
        unsafe { asm!("tilerelease", options(nostack, nomem)) };
    }

    /// One [`super::dw`] task: for every tap, four (or fewer) accumulator tiles summed over
    /// the task's steps, added into `acc` ([tap][tile][16][16], tile = 2·a + b).
    ///
    /// SAFETY (for callers): AMX enabled; the pointers in `j` valid for every step (see `dw`).
    pub(super) unsafe fn dw_task(j: &DwJob, acc: &mut [f32]) {
        /// Steps per block: 32 dz rows and 32 x channels of 2048 pixels, 256 KiB, stay in L2
        /// while the nine taps sweep them.
        const BLOCK: usize = 64;
        assert!(acc.len() >= 9 * 1024);
        let cfg = config();
        // SAFETY: a valid palette-1 layout (AMX enabled by the caller).
        unsafe { asm!("ldtilecfg [{0}]", in(reg) cfg.0.as_ptr(), options(nostack)) };
        let sa = j.p * 2; // bytes between channels in `a`
        let half = j.p / 2;
        let mut s0 = j.from;
        while s0 < j.to {
            let s1 = (s0 + BLOCK).min(j.to);
            for t in 0..9 {
                let shift = (t / 3) * j.wp + t % 3;
                let c = acc[t * 1024..].as_mut_ptr();
                // SAFETY: tap t's four tiles are inside `acc` (asserted above).
                unsafe {
                    asm!(
                        "tileloadd tmm0, [{c0} + {st}*1]",
                        "tileloadd tmm1, [{c1} + {st}*1]",
                        "tileloadd tmm2, [{c2} + {st}*1]",
                        "tileloadd tmm3, [{c3} + {st}*1]",
                        c0 = in(reg) c, c1 = in(reg) c.add(256), c2 = in(reg) c.add(512),
                        c3 = in(reg) c.add(768), st = in(reg) 64usize,
                        options(nostack, readonly),
                    )
                };
                for s in s0..s1 {
                    let (bi, k) = (s / j.steps, s % j.steps);
                    // q + s_t (= q − q0 + shift) even, so that x pairs start where `bx`'s do.
                    let q = j.q0 - (shift & 1) + k * TK;
                    let m = (q + shift - j.q0) / 2;
                    // SAFETY: inside `a` and `bx` by the caller's contract.
                    unsafe {
                        let a0 = j.a.add((bi * j.m16 + j.m0) * TM * j.p + q);
                        let a1 = a0.add(TM * j.p);
                        let b0 = j.bx.add(((bi * j.n16 + j.n0) * half + m) * TM);
                        let b1 = b0.add(half * TM);
                        match (j.am, j.bn) {
                            (2, 2) => asm!(
                                "tileloadd tmm4, [{a0} + {sa}*1]",
                                "tileloadd tmm5, [{a1} + {sa}*1]",
                                "tileloadd tmm6, [{b0} + {sb}*1]",
                                "tileloadd tmm7, [{b1} + {sb}*1]",
                                "tdpbf16ps tmm0, tmm4, tmm6",
                                "tdpbf16ps tmm1, tmm4, tmm7",
                                "tdpbf16ps tmm2, tmm5, tmm6",
                                "tdpbf16ps tmm3, tmm5, tmm7",
                                a0 = in(reg) a0, a1 = in(reg) a1, b0 = in(reg) b0, b1 = in(reg) b1,
                                sa = in(reg) sa, sb = in(reg) 64usize,
                                options(nostack, readonly),
                            ),
                            (2, _) => asm!(
                                "tileloadd tmm4, [{a0} + {sa}*1]",
                                "tileloadd tmm5, [{a1} + {sa}*1]",
                                "tileloadd tmm6, [{b0} + {sb}*1]",
                                "tdpbf16ps tmm0, tmm4, tmm6",
                                "tdpbf16ps tmm2, tmm5, tmm6",
                                a0 = in(reg) a0, a1 = in(reg) a1, b0 = in(reg) b0,
                                sa = in(reg) sa, sb = in(reg) 64usize,
                                options(nostack, readonly),
                            ),
                            (_, 2) => asm!(
                                "tileloadd tmm4, [{a0} + {sa}*1]",
                                "tileloadd tmm6, [{b0} + {sb}*1]",
                                "tileloadd tmm7, [{b1} + {sb}*1]",
                                "tdpbf16ps tmm0, tmm4, tmm6",
                                "tdpbf16ps tmm1, tmm4, tmm7",
                                a0 = in(reg) a0, b0 = in(reg) b0, b1 = in(reg) b1,
                                sa = in(reg) sa, sb = in(reg) 64usize,
                                options(nostack, readonly),
                            ),
                            _ => asm!(
                                "tileloadd tmm4, [{a0} + {sa}*1]",
                                "tileloadd tmm6, [{b0} + {sb}*1]",
                                "tdpbf16ps tmm0, tmm4, tmm6",
                                a0 = in(reg) a0, b0 = in(reg) b0,
                                sa = in(reg) sa, sb = in(reg) 64usize,
                                options(nostack, readonly),
                            ),
                        }
                    }
                }
                // SAFETY: as the loads above.
                unsafe {
                    asm!(
                        "tilestored [{c0} + {st}*1], tmm0",
                        "tilestored [{c1} + {st}*1], tmm1",
                        "tilestored [{c2} + {st}*1], tmm2",
                        "tilestored [{c3} + {st}*1], tmm3",
                        c0 = in(reg) c, c1 = in(reg) c.add(256), c2 = in(reg) c.add(512),
                        c3 = in(reg) c.add(768), st = in(reg) 64usize,
                        options(nostack),
                    )
                };
            }
            s0 = s1;
        }
        // SAFETY: releases this thread's tile state (nothing is kept between tasks).
        unsafe { asm!("tilerelease", options(nostack, nomem)) };
    }

    /// Writes one accumulator tile (16 output channels from `c0`, 16 pixels at `p`) with
    /// bias and activation, masked to the real channels and pixels.
    #[target_feature(enable = "avx512f")]
    unsafe fn store(a: &Args, tile: &[f32], c0: usize, p: &Pos) {
        let rows = TM.min(a.co.saturating_sub(c0));
        for r in 0..rows {
            // SAFETY: row r of the tile has 16 floats.
            let mut v = unsafe { _mm512_loadu_ps(tile.as_ptr().add(r * 16)) };
            v = _mm512_add_ps(v, _mm512_set1_ps(a.bias[c0 + r]));
            if let Some(al) = a.alpha {
                let neg = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(v, _mm512_setzero_ps());
                v = _mm512_mask_mul_ps(v, neg, v, _mm512_set1_ps(al));
            }
            // SAFETY: channel c0 + r < co of this image, pixels pout.. under the mask.
            unsafe {
                let dst = a.out.get().add(a.out_img + (c0 + r) * a.plane_out + p.pout);
                _mm512_mask_storeu_ps(dst, p.mask, v);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::elementwise::pad_planes;
    use super::*;

    /// Values in [-1, 1) from a fixed-seed splitmix64, different per shape.
    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
                let mut z = s;
                z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
                z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
                ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 23) as f32 - 1.0
            })
            .collect()
    }

    #[test]
    fn bf16_rounding_is_to_nearest_even() {
        assert_eq!(bf16_bits(1.0), 0x3f80);
        assert_eq!(bf16_value(bf16_bits(-2.5)), -2.5);
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties go to the even mantissa (1).
        assert_eq!(bf16_value(bf16_bits(1.0 + 1.0 / 256.0)), 1.0);
        assert_eq!(bf16_value(bf16_bits(1.0 + 3.0 / 256.0)), 1.0 + 4.0 / 256.0);
        let (a, b) = ([1.5f32, -3.0, 0.1], [2.0f32, 0.0, -0.1]);
        let mut d = [0u32; 3];
        pack_rows(&mut d, &a, Some(&b));
        for q in 0..3 {
            assert_eq!(d[q] & 0xffff, bf16_bits(a[q]) as u32);
            assert_eq!(d[q] >> 16, bf16_bits(b[q]) as u32);
        }
    }

    /// Every output against an f64 loop, within the bound bf16 factors allow: each factor
    /// is rounded to 8 significant bits, relative error at most 2^-8, so a product (exact
    /// in fp32) is off by at most 2^-7 + 2^-16 of itself, and a sum of K of them by that
    /// much of Σ|w·x| plus the fp32 accumulation's K·2^-24 of it.
    #[test]
    fn forward_is_within_the_bf16_bound_of_an_exact_sum() {
        if !available() {
            eprintln!("no AMX here: nothing to check");
            return;
        }
        // (batch, cin, cout, h, w): channels not multiples of 16 or 32, widths not of 16.
        for (i, &(b, ci, co, h, w)) in [
            (1, 37, 19, 5, 21),
            (6, 64, 67, 7, 9),
            (2, 16, 48, 3, 33),
            (1, 32, 16, 1, 1),
            (3, 96, 33, 6, 17),
        ]
        .iter()
        .enumerate()
        {
            let seed = 7 + i as u64;
            let x = values(b * ci * h * w, seed);
            let wt = values(co * ci * 9, seed * 31);
            let bias = values(co, seed * 17);
            let d = Dims { b, ci, co, h, w };
            let (xp, _) = pad_planes(&x, b * ci, h, w, None, false);
            let k = (9 * ci) as f64;
            let rel = 2f64.powi(-7) + 2f64.powi(-16) + k * 2f64.powi(-24);
            for alpha in [None, Some(0.02f32)] {
                let out = fwd(&xp, d, &wt, Some(&bias), alpha).unwrap();
                let mut worst = 0f64;
                for bi in 0..b {
                    for o in 0..co {
                        for y in 0..h {
                            for xx in 0..w {
                                let (mut s, mut mag) = (bias[o] as f64, bias[o].abs() as f64);
                                for c in 0..ci {
                                    for t in 0..9 {
                                        let (yy, xs) = (y + t / 3, xx + t % 3);
                                        if yy < 1 || xs < 1 || yy > h || xs > w {
                                            continue;
                                        }
                                        let p = (wt[(o * ci + c) * 9 + t]
                                            * x[((bi * ci + c) * h + yy - 1) * w + xs - 1])
                                            as f64;
                                        s += p;
                                        mag += p.abs();
                                    }
                                }
                                if let Some(a) = alpha {
                                    if s < 0.0 {
                                        s *= a as f64;
                                    }
                                }
                                let got = out[((bi * co + o) * h + y) * w + xx] as f64;
                                let err = (got - s).abs();
                                assert!(
                                    err <= rel * mag + 1e-6,
                                    "{:?} alpha {alpha:?}: [{bi},{o},{y},{xx}] {got} vs {s} (bound {})",
                                    (b, ci, co, h, w),
                                    rel * mag
                                );
                                worst = worst.max(err / mag.max(1e-12));
                            }
                        }
                    }
                }
                // The bf16 path really ran: an fp32 one would be ~2^-20 off, not ~2^-9.
                assert!(
                    worst > 1e-5,
                    "{:?}: error {worst} is fp32-small",
                    (b, ci, co, h, w)
                );
            }
        }
    }

    /// The weight gradient against an f64 loop, within the same bound (K = b·h·w pixels).
    #[test]
    fn weight_gradient_is_within_the_bf16_bound_of_an_exact_sum() {
        if !available() {
            eprintln!("no AMX here: nothing to check");
            return;
        }
        for (i, &(b, ci, co, h, w)) in [
            (1, 17, 19, 5, 21),
            (3, 64, 48, 7, 9),
            (2, 16, 16, 3, 33),
            (1, 33, 40, 1, 1),
            (6, 32, 16, 6, 17),
        ]
        .iter()
        .enumerate()
        {
            let seed = 101 + i as u64;
            let x = values(b * ci * h * w, seed);
            let dz = values(b * co * h * w, seed * 13);
            let d = Dims { b, ci, co, h, w };
            let (xp, _) = pad_planes(&x, b * ci, h, w, None, false);
            let (dzp, _) = pad_planes(&dz, b * co, h, w, None, false);
            let got = dw(&xp, &dzp, d).unwrap();
            let k = (b * h * w) as f64;
            let rel = 2f64.powi(-7) + 2f64.powi(-16) + k * 2f64.powi(-24);
            let mut worst = 0f64;
            for o in 0..co {
                for c in 0..ci {
                    for t in 0..9 {
                        let (mut s, mut mag) = (0f64, 0f64);
                        for bi in 0..b {
                            for y in 0..h {
                                for xx in 0..w {
                                    let (yy, xs) = (y + t / 3, xx + t % 3);
                                    if yy < 1 || xs < 1 || yy > h || xs > w {
                                        continue;
                                    }
                                    let p = (dz[((bi * co + o) * h + y) * w + xx]
                                        * x[((bi * ci + c) * h + yy - 1) * w + xs - 1])
                                        as f64;
                                    s += p;
                                    mag += p.abs();
                                }
                            }
                        }
                        let g = got[(o * ci + c) * 9 + t] as f64;
                        let err = (g - s).abs();
                        assert!(
                            err <= rel * mag + 1e-6,
                            "{:?}: dw[{o},{c},{t}] {g} vs {s} (bound {})",
                            (b, ci, co, h, w),
                            rel * mag
                        );
                        if mag > 0.0 {
                            worst = worst.max(err / mag);
                        }
                    }
                }
            }
            assert!(
                worst > 1e-5,
                "{:?}: error {worst} is fp32-small",
                (b, ci, co, h, w)
            );
        }
    }
}
