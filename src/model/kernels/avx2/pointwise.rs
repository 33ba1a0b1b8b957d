//! The 1x1 convolution of channels-last rows as a packed GEMM: `out[i] = act(x[i] · Wᵀ + b)
//! (+ r[i])` for pixels i, where x[i] (K floats), out[i] and r[i] (N floats) may each lie
//! anywhere (the caller maps a pixel to its three addresses; a pixel's channels are
//! contiguous).
//!
//! The weights are packed once ([`Pointwise::new`]) into panels of 16 output channels (the
//! last 8 wide when N mod 16 is 1 to 8), `[K][16]`, zero beyond N. The AVX2 micro-kernel
//! keeps 6 pixels x 16 channels in 12 accumulators; per k it loads 2 weight vectors and
//! broadcasts 6 inputs for 12 FMAs, so it is FMA-bound while its panel stays in L1/L2. The
//! accumulators start at the bias; ReLU6 and the residual add happen in the store, so the
//! output is written once. Pixels are taken in blocks whose inputs stay in L2 while every
//! panel passes over them.

use super::Isa;

/// Output channels per full panel.
const NR: usize = 16;
/// Pixels per micro-tile.
const MR: usize = 6;
/// Bytes of inputs one pixel block should occupy (a quarter of a Zen 3 core's L2).
const BLOCK_BYTES: usize = 128 << 10;

/// One panel of the packed weights.
#[derive(Debug, Clone, Copy)]
struct Panel {
    /// First output channel.
    n0: usize,
    /// Output channels stored (≤ width).
    cols: usize,
    /// 16 or 8.
    width: usize,
    /// Offset of its `[K][width]` block in `packed`.
    off: usize,
}

/// A 1x1 convolution (a dense layer over each pixel) with its weights packed.
#[derive(Debug, Clone)]
pub struct Pointwise {
    k: usize,
    n: usize,
    panels: Vec<Panel>,
    packed: Vec<f32>,
    /// Bias per packed column (zero beyond N).
    bias: Vec<f32>,
    relu6: bool,
    isa: Isa,
}

impl Pointwise {
    /// Packs `weight` `[n][k]` (PyTorch's `[out, in, 1, 1]`) and `bias` `[n]`. `relu6`
    /// clamps the output to [0, 6] before the residual add. `isa` is what the product runs
    /// with (`Avx2` falls back to `Scalar` where the CPU lacks it).
    pub fn new(
        weight: &[f32],
        bias: &[f32],
        k: usize,
        n: usize,
        relu6: bool,
        isa: Isa,
    ) -> Result<Self, String> {
        if k == 0 || n == 0 {
            return Err(format!("pointwise: empty layer ({k} → {n} channels)"));
        }
        if weight.len() != n * k || bias.len() != n {
            return Err(format!(
                "pointwise: {} weights and {} biases do not make {k} → {n} channels",
                weight.len(),
                bias.len()
            ));
        }
        let mut panels = Vec::new();
        let mut n0 = 0;
        let mut off = 0;
        while n0 < n {
            let left = n - n0;
            let width = if left > 8 { NR } else { 8 };
            let cols = left.min(width);
            panels.push(Panel {
                n0,
                cols,
                width,
                off,
            });
            off += k * width;
            n0 += cols;
        }
        let mut packed = vec![0f32; off];
        let mut pbias = vec![0f32; panels.iter().map(|p| p.width).sum()];
        let mut bcol = 0;
        for p in &panels {
            for kk in 0..k {
                for j in 0..p.cols {
                    packed[p.off + kk * p.width + j] = weight[(p.n0 + j) * k + kk];
                }
            }
            pbias[bcol..bcol + p.cols].copy_from_slice(&bias[p.n0..p.n0 + p.cols]);
            bcol += p.width;
        }
        Ok(Self {
            k,
            n,
            panels,
            packed,
            bias: pbias,
            relu6,
            isa: isa.or_supported(),
        })
    }

    /// Input channels.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Output channels.
    pub fn n(&self) -> usize {
        self.n
    }

    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Multiply-accumulates per pixel.
    pub fn macs(&self) -> usize {
        self.k * self.n
    }

    /// The product over `m` pixels stored contiguously: `x` `[m][k]`, `out` `[m][n]`,
    /// `residual` `[m][n]`.
    pub fn run(&self, m: usize, x: &[f32], out: &mut [f32], residual: Option<&[f32]>) {
        assert!(
            x.len() >= m * self.k
                && out.len() >= m * self.n
                && residual.is_none_or(|r| r.len() >= m * self.n),
            "pointwise: buffers too small for {m} pixels"
        );
        let (k, n) = (self.k, self.n);
        let (xp, op) = (x.as_ptr(), out.as_mut_ptr());
        let rp = residual.map(|r| r.as_ptr());
        // SAFETY: pixel i reads x[i·k..(i+1)·k] and residual[i·n..(i+1)·n] and writes
        // out[i·n..(i+1)·n], all inside the slices checked above; `out` is a distinct &mut.
        unsafe {
            self.run_mapped(
                m,
                |i| xp.add(i * k),
                |i| op.add(i * n),
                rp.map(|r| move |i| r.add(i * n)),
            )
        }
    }

    /// The product over `m` pixels, pixel i's input at `x(i)`, its output at `out(i)` and
    /// its residual at `residual(i)`.
    ///
    /// # Safety
    /// For every i < m: `x(i)` points at `k` readable floats, `out(i)` at `n` writable
    /// floats and `residual(i)` (if given) at `n` readable floats; no output overlaps
    /// another output or any input, and nothing else accesses them during the call.
    pub unsafe fn run_mapped<X, O, R>(&self, m: usize, x: X, out: O, residual: Option<R>)
    where
        X: Fn(usize) -> *const f32,
        O: Fn(usize) -> *mut f32,
        R: Fn(usize) -> *const f32,
    {
        let block = (BLOCK_BYTES / (4 * self.k)).clamp(MR, 16 * MR) / MR * MR;
        let mut i0 = 0;
        while i0 < m {
            let i1 = (i0 + block).min(m);
            let mut bcol = 0;
            for p in &self.panels {
                let w = &self.packed[p.off..p.off + self.k * p.width];
                let b = &self.bias[bcol..bcol + p.width];
                bcol += p.width;
                let mut t = i0;
                while t < i1 {
                    let rows = (i1 - t).min(MR);
                    let mut xs = [std::ptr::null::<f32>(); MR];
                    let mut os = [std::ptr::null_mut::<f32>(); MR];
                    let mut rs = [std::ptr::null::<f32>(); MR];
                    for r in 0..rows {
                        xs[r] = x(t + r);
                        // SAFETY (of the offsets): the caller's pointers cover n floats and
                        // p.n0 + p.cols ≤ n.
                        os[r] = unsafe { out(t + r).add(p.n0) };
                        if let Some(res) = &residual {
                            rs[r] = unsafe { res(t + r).add(p.n0) };
                        }
                    }
                    let tile = Tile {
                        k: self.k,
                        w: w.as_ptr(),
                        bias: b.as_ptr(),
                        cols: p.cols,
                        relu6: self.relu6,
                        residual: residual.is_some(),
                    };
                    // SAFETY: forwarded from the caller: rows < MR pointers, each valid for k
                    // inputs and p.cols outputs / residuals; the panel holds k·width weights.
                    unsafe { tile.run(self.isa, p.width, rows, &xs, &os, &rs) };
                    t += rows;
                }
            }
            i0 = i1;
        }
    }
}

/// One micro-tile's operands.
struct Tile {
    k: usize,
    /// The panel, `[k][width]`.
    w: *const f32,
    /// `width` biases.
    bias: *const f32,
    /// Columns to store (≤ width).
    cols: usize,
    relu6: bool,
    residual: bool,
}

impl Tile {
    /// # Safety
    /// `xs[..rows]` valid for `k` reads, `os[..rows]` for `cols` writes, `rs[..rows]` for
    /// `cols` reads when `residual`; `w` holds k·width floats, `bias` width.
    unsafe fn run(
        &self,
        isa: Isa,
        width: usize,
        rows: usize,
        xs: &[*const f32; MR],
        os: &[*mut f32; MR],
        rs: &[*const f32; MR],
    ) {
        #[cfg(target_arch = "x86_64")]
        if isa == Isa::Avx2 {
            // SAFETY: Isa::Avx2 is only kept where the CPU has AVX2 and FMA
            // (`or_supported`); the pointers are the caller's.
            unsafe {
                match (width, rows) {
                    (16, 6) => simd::tile::<6, 2>(self, xs, os, rs),
                    (16, 5) => simd::tile::<5, 2>(self, xs, os, rs),
                    (16, 4) => simd::tile::<4, 2>(self, xs, os, rs),
                    (16, 3) => simd::tile::<3, 2>(self, xs, os, rs),
                    (16, 2) => simd::tile::<2, 2>(self, xs, os, rs),
                    (16, _) => simd::tile::<1, 2>(self, xs, os, rs),
                    (_, 6) => simd::tile::<6, 1>(self, xs, os, rs),
                    (_, 5) => simd::tile::<5, 1>(self, xs, os, rs),
                    (_, 4) => simd::tile::<4, 1>(self, xs, os, rs),
                    (_, 3) => simd::tile::<3, 1>(self, xs, os, rs),
                    (_, 2) => simd::tile::<2, 1>(self, xs, os, rs),
                    _ => simd::tile::<1, 1>(self, xs, os, rs),
                }
            }
            return;
        }
        let _ = isa;
        // SAFETY: the caller's.
        unsafe { self.scalar(width, rows, xs, os, rs) }
    }

    /// # Safety
    /// As [`Tile::run`].
    unsafe fn scalar(
        &self,
        width: usize,
        rows: usize,
        xs: &[*const f32; MR],
        os: &[*mut f32; MR],
        rs: &[*const f32; MR],
    ) {
        // SAFETY: the panel holds k·width weights, the bias width.
        let w = unsafe { std::slice::from_raw_parts(self.w, self.k * width) };
        let bias = unsafe { std::slice::from_raw_parts(self.bias, width) };
        for r in 0..rows {
            // SAFETY: the caller's pointers, valid for k inputs and cols outputs.
            let x = unsafe { std::slice::from_raw_parts(xs[r], self.k) };
            let mut acc = [0f32; NR];
            acc[..width].copy_from_slice(bias);
            for (kk, &xv) in x.iter().enumerate() {
                for (a, &wv) in acc[..width]
                    .iter_mut()
                    .zip(&w[kk * width..(kk + 1) * width])
                {
                    *a += xv * wv;
                }
            }
            for (j, &a) in acc[..self.cols].iter().enumerate() {
                let mut v = if self.relu6 { a.clamp(0.0, 6.0) } else { a };
                if self.residual {
                    v += unsafe { *rs[r].add(j) };
                }
                unsafe { *os[r].add(j) = v };
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod simd {
    use super::{Tile, MR};
    use std::arch::x86_64::*;

    /// Lane mask of the first `n` of 8 lanes.
    #[inline(always)]
    unsafe fn mask(n: usize) -> __m256i {
        // SAFETY: AVX (implied by the caller's AVX2).
        unsafe {
            _mm256_cmpgt_epi32(
                _mm256_set1_epi32(n as i32),
                _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
            )
        }
    }

    /// R pixels x NV vectors of 8 channels.
    ///
    /// # Safety
    /// AVX2 and FMA present; the pointers as [`Tile::run`] requires.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn tile<const R: usize, const NV: usize>(
        t: &Tile,
        xs: &[*const f32; MR],
        os: &[*mut f32; MR],
        rs: &[*const f32; MR],
    ) {
        unsafe {
            let mut b = [_mm256_setzero_ps(); NV];
            for (v, bv) in b.iter_mut().enumerate() {
                *bv = _mm256_loadu_ps(t.bias.add(8 * v));
            }
            let mut acc = [b; R];
            let mut w = t.w;
            for kk in 0..t.k {
                let mut wv = [_mm256_setzero_ps(); NV];
                for (v, x) in wv.iter_mut().enumerate() {
                    *x = _mm256_loadu_ps(w.add(8 * v));
                }
                for r in 0..R {
                    let a = _mm256_broadcast_ss(&*xs[r].add(kk));
                    for v in 0..NV {
                        acc[r][v] = _mm256_fmadd_ps(a, wv[v], acc[r][v]);
                    }
                }
                w = w.add(8 * NV);
            }
            let (zero, six) = (_mm256_setzero_ps(), _mm256_set1_ps(6.0));
            #[allow(clippy::needless_range_loop)]
            for r in 0..R {
                for v in 0..NV {
                    let mut y = acc[r][v];
                    if t.relu6 {
                        y = _mm256_min_ps(_mm256_max_ps(y, zero), six);
                    }
                    let c0 = 8 * v;
                    if c0 + 8 <= t.cols {
                        if t.residual {
                            y = _mm256_add_ps(y, _mm256_loadu_ps(rs[r].add(c0)));
                        }
                        _mm256_storeu_ps(os[r].add(c0), y);
                    } else if c0 < t.cols {
                        let m = mask(t.cols - c0);
                        if t.residual {
                            y = _mm256_add_ps(y, _mm256_maskload_ps(rs[r].add(c0), m));
                        }
                        _mm256_maskstore_ps(os[r].add(c0), m, y);
                    }
                }
            }
        }
    }
}
