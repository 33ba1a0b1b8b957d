//! Convolutions as im2col / col2im plus the `gemm` crate (the one candle's matmul uses):
//! the general stride-1 convolution (1x1, the head's VALID kxk, and the 3x3 convs on small
//! images with many channels, where the column matrix is small and the products are big
//! enough for gemm's packed micro-kernels), and the decoder's transposed convolutions.
//!
//! A transposed convolution is the adjoint of a strided convolution, so both directions share
//! one `im2col` / `col2im` pair: forward = gemm (Wᵀ·x) then col2im; its input gradient =
//! im2col of the output gradient then gemm (W·col), its weight gradient = x·colᵀ. This
//! replaces candle's transposed conv, a naive loop (stack-notes: ~3x slower than a conv).
//!
//! Batching: up to `BATCH_MAX_P` pixels per image, all images go into one product (columns
//! = B·P), whose output rows are split across the worker threads (one single-threaded gemm
//! each, on candle's pool). On the network's small maps this reads each weight matrix once
//! per call instead of once per image (the head's 1x1 maps made per-image products
//! matrix-vector products). Larger images (only the portable fall-back of the 3x3 conv)
//! take one product per image, images shared out across the threads.

use super::elementwise::channel_sums;
use super::{cpu_slice, par_chunks_mut, par_parts, tensor_from, threads, with_data, SyncPtr};
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use gemm::Parallelism;

/// A row-major matrix view: `data[r * rs + c * cs]`.
#[derive(Clone, Copy)]
pub(crate) struct Mat<'a> {
    data: &'a [f32],
    rs: usize,
    cs: usize,
}

impl<'a> Mat<'a> {
    pub(crate) fn new(data: &'a [f32], rs: usize, cs: usize) -> Self {
        Mat { data, rs, cs }
    }
}

/// `dst[m x n] (+)= lhs[m x k] · rhs[k x n]`, `dst` row-major with row stride `n`.
/// Checks that every index the product touches is inside the slices.
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    accumulate: bool,
    lhs: Mat,
    rhs: Mat,
    parallel: bool,
) -> Result<()> {
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        if !accumulate {
            dst[..m * n].fill(0.0);
        }
        return Ok(());
    }
    let last = |r: usize, c: usize, rs: usize, cs: usize| (r - 1) * rs + (c - 1) * cs;
    if dst.len() < m * n
        || lhs.data.len() <= last(m, k, lhs.rs, lhs.cs)
        || rhs.data.len() <= last(k, n, rhs.rs, rhs.cs)
    {
        bail!("matmul: operand slices are too small for {m}x{k}x{n}");
    }
    let par = if parallel && threads() > 1 {
        Parallelism::Rayon(threads())
    } else {
        Parallelism::None
    };
    // SAFETY: every index gemm reads or writes, (i * rs + j * cs) for i < rows and j < cols,
    // is at most the `last` offset checked above, so all accesses stay inside the slices; dst
    // does not alias lhs or rhs (it is a distinct &mut).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
    Ok(())
}

/// Geometry of a (possibly strided) window gather: image [c, h, w], kernel kh x kw, stride s,
/// zero padding p, `ho x wo` window positions.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Geom {
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub kh: usize,
    pub kw: usize,
    pub s: usize,
    pub p: usize,
    pub ho: usize,
    pub wo: usize,
}

impl Geom {
    fn rows(&self) -> usize {
        self.c * self.kh * self.kw
    }
    fn cols(&self) -> usize {
        self.ho * self.wo
    }
    /// For kernel column kx: the window columns ox whose image column ox·s + kx − p is inside
    /// [0, w), as a range.
    fn valid_ox(&self, kx: usize) -> std::ops::Range<usize> {
        let lo = (self.p.saturating_sub(kx)).div_ceil(self.s);
        // ox·s + kx − p < w  ⇔  ox·s < w + p − kx
        let lim = self.w + self.p;
        let hi = if lim <= kx {
            0
        } else {
            (lim - kx).div_ceil(self.s)
        };
        lo.min(self.wo)..hi.min(self.wo).max(lo.min(self.wo))
    }
    fn iy(&self, oy: usize, ky: usize) -> Option<usize> {
        let v = (oy * self.s + ky).checked_sub(self.p)?;
        (v < self.h).then_some(v)
    }
}

/// col[(ci·kh + ky)·kw + kx][oy·wo + ox] = img[ci][oy·s + ky − p][ox·s + kx − p] (0 outside).
pub(crate) fn im2col(img: &[f32], g: &Geom, col: &mut [f32]) {
    let cols = g.cols();
    for ci in 0..g.c {
        let plane = &img[ci * g.h * g.w..(ci + 1) * g.h * g.w];
        for ky in 0..g.kh {
            for kx in 0..g.kw {
                let row = (ci * g.kh + ky) * g.kw + kx;
                let dst = &mut col[row * cols..(row + 1) * cols];
                let vx = g.valid_ox(kx);
                for oy in 0..g.ho {
                    let d = &mut dst[oy * g.wo..(oy + 1) * g.wo];
                    let Some(iy) = g.iy(oy, ky) else {
                        d.fill(0.0);
                        continue;
                    };
                    let src = &plane[iy * g.w..(iy + 1) * g.w];
                    d[..vx.start].fill(0.0);
                    d[vx.end..].fill(0.0);
                    if g.s == 1 {
                        let x0 = vx.start + kx - g.p;
                        d[vx.clone()].copy_from_slice(&src[x0..x0 + vx.len()]);
                    } else {
                        for ox in vx.clone() {
                            d[ox] = src[ox * g.s + kx - g.p];
                        }
                    }
                }
            }
        }
    }
}

/// The adjoint of [`im2col`]: img[..] += col[..] over every window position.
pub(crate) fn col2im(col: &[f32], g: &Geom, img: &mut [f32]) {
    let cols = g.cols();
    for ci in 0..g.c {
        let plane = &mut img[ci * g.h * g.w..(ci + 1) * g.h * g.w];
        for ky in 0..g.kh {
            for kx in 0..g.kw {
                let row = (ci * g.kh + ky) * g.kw + kx;
                let src = &col[row * cols..(row + 1) * cols];
                let vx = g.valid_ox(kx);
                for oy in 0..g.ho {
                    let Some(iy) = g.iy(oy, ky) else { continue };
                    let s = &src[oy * g.wo..(oy + 1) * g.wo];
                    let d = &mut plane[iy * g.w..(iy + 1) * g.w];
                    if g.s == 1 {
                        let x0 = vx.start + kx - g.p;
                        for (d, &v) in d[x0..x0 + vx.len()].iter_mut().zip(&s[vx.clone()]) {
                            *d += v;
                        }
                    } else {
                        for ox in vx.clone() {
                            d[ox * g.s + kx - g.p] += s[ox];
                        }
                    }
                }
            }
        }
    }
}

/// Adds the bias per channel plane, then applies leaky ReLU if `alpha` is set.
fn bias_act(out: &mut [f32], bias: &[f32], plane: usize, alpha: Option<f32>) {
    for (co, o) in out.chunks_mut(plane.max(1)).enumerate() {
        let bv = bias[co % bias.len().max(1)];
        match alpha {
            Some(a) => {
                for v in o.iter_mut() {
                    let z = *v + bv;
                    *v = if z > 0.0 { z } else { z * a };
                }
            }
            None => o.iter_mut().for_each(|v| *v += bv),
        }
    }
}

/// Per-image pixel counts up to this batch all images into one product (columns = B·P):
/// on the network's small feature maps (and the head's 1x1 maps, where a per-image product
/// is a matrix-vector product that re-reads the weights once per image) this is the fast
/// form; above it the batched column matrix would be too large.
pub(crate) const BATCH_MAX_P: usize = 4096;
/// For transposed convs (whose column matrix is Cout·k² rows per input pixel): batch up to
/// this many input pixels per image; above it (the 16x16/8 layer) a per-image column matrix
/// stays in L2 while a batched one does not (measured: per image 9.4 vs batched 11.8 ms).
pub(crate) const TBATCH_MAX_P: usize = 256;

/// One row (ci, ky, kx) of the column matrix for one image: dst[oy·wo + ox] =
/// plane[oy·s + ky − p][ox·s + kx − p] (0 outside).
fn im2col_row(plane: &[f32], g: &Geom, ky: usize, kx: usize, dst: &mut [f32]) {
    let vx = g.valid_ox(kx);
    for oy in 0..g.ho {
        let d = &mut dst[oy * g.wo..(oy + 1) * g.wo];
        let Some(iy) = g.iy(oy, ky) else {
            d.fill(0.0);
            continue;
        };
        let src = &plane[iy * g.w..(iy + 1) * g.w];
        d[..vx.start].fill(0.0);
        d[vx.end..].fill(0.0);
        if g.s == 1 {
            let x0 = vx.start + kx - g.p;
            d[vx.clone()].copy_from_slice(&src[x0..x0 + vx.len()]);
        } else {
            for ox in vx.clone() {
                d[ox] = src[ox * g.s + kx - g.p];
            }
        }
    }
}

/// The adjoint of [`im2col_row`]: plane[..] += src[..].
fn col2im_row(src: &[f32], g: &Geom, ky: usize, kx: usize, plane: &mut [f32]) {
    let vx = g.valid_ox(kx);
    for oy in 0..g.ho {
        let Some(iy) = g.iy(oy, ky) else { continue };
        let s = &src[oy * g.wo..(oy + 1) * g.wo];
        let d = &mut plane[iy * g.w..(iy + 1) * g.w];
        if g.s == 1 {
            let x0 = vx.start + kx - g.p;
            for (d, &v) in d[x0..x0 + vx.len()].iter_mut().zip(&s[vx.clone()]) {
                *d += v;
            }
        } else {
            for ox in vx.clone() {
                d[ox * g.s + kx - g.p] += s[ox];
            }
        }
    }
}

/// The batched column matrix [c·kh·kw][b·P] of `b` images (stride `img` floats apart),
/// image i in columns i·P..(i+1)·P; rows filled in parallel.
fn im2col_batched(x: &[f32], b: usize, img: usize, g: &Geom) -> Result<Vec<f32>> {
    let (p, n) = (g.cols(), b * g.cols());
    let mut col = vec![0f32; g.rows() * n];
    let khw = g.kh * g.kw;
    par_chunks_mut(&mut col, n, |r, row| {
        let (ci, ky, kx) = (r / khw, (r / g.kw) % g.kh, r % g.kw);
        for bi in 0..b {
            let plane = &x[bi * img + ci * g.h * g.w..][..g.h * g.w];
            im2col_row(plane, g, ky, kx, &mut row[bi * p..(bi + 1) * p]);
        }
        Ok(())
    })?;
    Ok(col)
}

/// The adjoint of [`im2col_batched`]: images [b][c][h][w] from a batched column matrix,
/// planes filled in parallel.
fn col2im_batched(col: &[f32], b: usize, g: &Geom) -> Result<Vec<f32>> {
    let (p, n, hw) = (g.cols(), b * g.cols(), g.h * g.w);
    let mut out = vec![0f32; b * g.c * hw];
    par_chunks_mut(&mut out, hw, |i, plane| {
        let (bi, ci) = (i / g.c, i % g.c);
        for ky in 0..g.kh {
            for kx in 0..g.kw {
                let r = (ci * g.kh + ky) * g.kw + kx;
                col2im_row(&col[r * n + bi * p..r * n + (bi + 1) * p], g, ky, kx, plane);
            }
        }
        Ok(())
    })?;
    Ok(out)
}

/// [b][c][p] → [c][b·p] (channel-major, images side by side).
fn to_channel_major(x: &[f32], b: usize, c: usize, p: usize) -> Result<Vec<f32>> {
    let mut out = vec![0f32; b * c * p];
    par_chunks_mut(&mut out, b * p, |ci, row| {
        for bi in 0..b {
            row[bi * p..(bi + 1) * p].copy_from_slice(&x[(bi * c + ci) * p..][..p]);
        }
        Ok(())
    })?;
    Ok(out)
}

/// [c][b·p] → [b][c][p], adding `bias[c]` and applying leaky ReLU if `alpha` is set.
fn from_channel_major(
    x: &[f32],
    b: usize,
    c: usize,
    p: usize,
    bias: Option<&[f32]>,
    alpha: Option<f32>,
) -> Result<Vec<f32>> {
    let mut out = vec![0f32; b * c * p];
    par_chunks_mut(&mut out, p.max(1), |i, row| {
        let (bi, ci) = (i / c, i % c);
        row.copy_from_slice(&x[ci * b * p + bi * p..][..p]);
        if let Some(bs) = bias {
            bias_act(row, &bs[ci..ci + 1], p, alpha);
        }
        Ok(())
    })?;
    Ok(out)
}

/// dst[m x n] = lhs · rhs, the rows of dst split across the worker threads (each part one
/// single-threaded gemm on candle's pool).
fn par_matmul(m: usize, n: usize, k: usize, dst: &mut [f32], lhs: Mat, rhs: Mat) -> Result<()> {
    if dst.len() < m * n {
        bail!("matmul: destination too small");
    }
    // About 2 parts per worker (grabbed dynamically), unless the product is small.
    let parts = if m * n * k < (1 << 20) {
        1
    } else {
        2 * threads()
    };
    let rows = m.div_ceil(parts).max(1);
    par_chunks_mut(&mut dst[..m * n], rows * n.max(1), |i, d| {
        let r0 = i * rows;
        let mr = d.len() / n.max(1);
        matmul(
            mr,
            n,
            k,
            d,
            false,
            Mat::new(&lhs.data[r0 * lhs.rs..], lhs.rs, lhs.cs),
            rhs,
            false,
        )
    })
}

/// Stride-1 convolution with zero padding `pad`, bias, optional fused leaky ReLU.
pub struct Conv2d {
    pub pad: usize,
    pub alpha: Option<f32>,
}

struct ConvDims {
    b: usize,
    ci: usize,
    co: usize,
    geom: Geom,
}

fn conv_dims(x: &[usize], w: &[usize], pad: usize) -> Result<ConvDims> {
    let (&[b, ci, h, wd], &[co, wci, kh, kw]) = (x, w) else {
        bail!("conv: expected NCHW input and [Cout, Cin, kh, kw] weight");
    };
    if wci != ci || h + 2 * pad < kh || wd + 2 * pad < kw {
        bail!("conv: weight {w:?} does not fit input {x:?}");
    }
    let geom = Geom {
        c: ci,
        h,
        w: wd,
        kh,
        kw,
        s: 1,
        p: pad,
        ho: h + 2 * pad - kh + 1,
        wo: wd + 2 * pad - kw + 1,
    };
    Ok(ConvDims { b, ci, co, geom })
}

impl CustomOp3 for Conv2d {
    fn name(&self) -> &'static str {
        "needle-conv2d-gemm"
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
        let _prof = super::profile::scope("conv.gemm.fwd");
        let x = cpu_slice(s1, l1, "conv")?;
        let w = cpu_slice(s2, l2, "conv")?;
        let bias = cpu_slice(s3, l3, "conv")?;
        let d = conv_dims(l1.shape().dims(), l2.shape().dims(), self.pad)?;
        if bias.len() != d.co {
            bail!("conv: bias length {} is not {}", bias.len(), d.co);
        }
        let g = d.geom;
        let (k, p) = (g.rows(), g.cols());
        let direct_cols = g.kh == 1 && g.kw == 1 && g.p == 0;
        let in_img = d.ci * g.h * g.w;
        let shape = Shape::from((d.b, d.co, g.ho, g.wo));
        if p <= BATCH_MAX_P {
            let n = d.b * p;
            let col = im2col_batched(x, d.b, in_img, &g)?;
            let mut all = vec![0f32; d.co * n];
            par_matmul(
                d.co,
                n,
                k,
                &mut all,
                Mat::new(w, k, 1),
                Mat::new(&col, n, 1),
            )?;
            let out = from_channel_major(&all, d.b, d.co, p, Some(bias), self.alpha)?;
            return Ok((CpuStorage::F32(out), shape));
        }
        let mut out = vec![0f32; d.b * d.co * p];
        let inner_par = d.b < threads();
        let optr = SyncPtr(out.as_mut_ptr());
        par_parts(d.b, |images| {
            let mut col = vec![0f32; if direct_cols { 0 } else { k * p }];
            for bi in images {
                // SAFETY: image bi of `out` is written by this part only (parts are disjoint)
                // and `out` outlives the parallel loop.
                let o = unsafe {
                    std::slice::from_raw_parts_mut(optr.get().add(bi * d.co * p), d.co * p)
                };
                {
                    let img = &x[bi * in_img..(bi + 1) * in_img];
                    let cm = if direct_cols {
                        img
                    } else {
                        im2col(img, &g, &mut col);
                        col.as_slice()
                    };
                    matmul(
                        d.co,
                        p,
                        k,
                        o,
                        false,
                        Mat::new(w, k, 1),
                        Mat::new(cm, p, 1),
                        inner_par,
                    )?;
                    bias_act(o, bias, p, self.alpha);
                }
            }
            Ok(())
        })?;
        Ok((CpuStorage::F32(out), Shape::from((d.b, d.co, g.ho, g.wo))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let _prof = super::profile::scope("conv.gemm.bwd");
        let d = conv_dims(x.dims(), w.dims(), self.pad)?;
        let g = d.geom;
        let (k, p) = (g.rows(), g.cols());
        // The gradient before the activation.
        let dz: Vec<f32> = with_data(grad, "conv bwd", |gr| match self.alpha {
            Some(a) => with_data(res, "conv bwd", |y| {
                let mut dz = vec![0f32; gr.len()];
                const C: usize = 1 << 15;
                par_chunks_mut(&mut dz, C, |i, o| {
                    for ((o, &v), &m) in o.iter_mut().zip(&gr[i * C..]).zip(&y[i * C..]) {
                        *o = if m > 0.0 { v } else { v * a };
                    }
                    Ok(())
                })?;
                Ok(dz)
            }),
            None => Ok(gr.to_vec()),
        })?;
        if dz.len() != d.b * d.co * p {
            bail!("conv bwd: gradient size mismatch");
        }
        let db = if b.track_op() {
            Some(tensor_from(channel_sums(&dz, d.b, d.co, p), &[d.co])?)
        } else {
            None
        };
        let direct_cols = g.kh == 1 && g.kw == 1 && g.p == 0;
        let in_img = d.ci * g.h * g.w;
        if p <= BATCH_MAX_P {
            let n = d.b * p;
            let dza = to_channel_major(&dz, d.b, d.co, p)?;
            let dw = if w.track_op() {
                let v = with_data(x, "conv bwd", |xs| {
                    let col = im2col_batched(xs, d.b, in_img, &g)?;
                    let mut dw = vec![0f32; d.co * k];
                    par_matmul(
                        d.co,
                        k,
                        n,
                        &mut dw,
                        Mat::new(&dza, n, 1),
                        Mat::new(&col, 1, n),
                    )?;
                    Ok(dw)
                })?;
                Some(tensor_from(v, w.dims())?)
            } else {
                None
            };
            let dx = if x.track_op() {
                let v = with_data(w, "conv bwd", |ws| {
                    let mut colg = vec![0f32; k * n];
                    par_matmul(
                        k,
                        n,
                        d.co,
                        &mut colg,
                        Mat::new(ws, 1, k),
                        Mat::new(&dza, n, 1),
                    )?;
                    col2im_batched(&colg, d.b, &g)
                })?;
                Some(tensor_from(v, x.dims())?)
            } else {
                None
            };
            return Ok((dx, dw, db));
        }
        let inner_par = d.b < threads();
        let dw = if w.track_op() {
            let v = with_data(x, "conv bwd", |xs| {
                let parts: Vec<Vec<f32>> = par_parts(d.b, |r| {
                    let mut acc = vec![0f32; d.co * k];
                    let mut col = vec![0f32; if direct_cols { 0 } else { k * p }];
                    for (n, bi) in r.enumerate() {
                        let img = &xs[bi * in_img..(bi + 1) * in_img];
                        let cm = if direct_cols {
                            img
                        } else {
                            im2col(img, &g, &mut col);
                            col.as_slice()
                        };
                        // acc[co][k] += dz[co][p] · col[k][p]ᵀ
                        matmul(
                            d.co,
                            k,
                            p,
                            &mut acc,
                            n > 0,
                            Mat::new(&dz[bi * d.co * p..(bi + 1) * d.co * p], p, 1),
                            Mat::new(cm, 1, p),
                            inner_par,
                        )?;
                    }
                    Ok(acc)
                })?;
                let mut total = vec![0f32; d.co * k];
                for part in parts {
                    for (t, v) in total.iter_mut().zip(part) {
                        *t += v;
                    }
                }
                Ok(total)
            })?;
            Some(tensor_from(v, w.dims())?)
        } else {
            None
        };
        let dx = if x.track_op() {
            let v = with_data(w, "conv bwd", |ws| {
                let mut dx = vec![0f32; d.b * in_img];
                let dxp = SyncPtr(dx.as_mut_ptr());
                par_parts(d.b, |images| {
                    let mut col = vec![0f32; if direct_cols { 0 } else { k * p }];
                    for bi in images {
                        // SAFETY: image bi of dx is written by this part only (the parts are
                        // disjoint) and dx outlives the parallel loop.
                        let dxi = unsafe {
                            std::slice::from_raw_parts_mut(dxp.get().add(bi * in_img), in_img)
                        };
                        let dzi = &dz[bi * d.co * p..(bi + 1) * d.co * p];
                        // col[k][p] = W[co][k]ᵀ · dz[co][p]
                        let dst: &mut [f32] = if direct_cols { dxi } else { &mut col };
                        matmul(
                            k,
                            p,
                            d.co,
                            dst,
                            false,
                            Mat::new(ws, 1, k),
                            Mat::new(dzi, p, 1),
                            inner_par,
                        )?;
                        if !direct_cols {
                            col2im(&col, &g, dxi);
                        }
                    }
                    Ok(())
                })?;
                Ok(dx)
            })?;
            Some(tensor_from(v, x.dims())?)
        } else {
            None
        };
        Ok((dx, dw, db))
    }
}

/// Transposed convolution, square kernel, with bias. Weight [Cin, Cout, k, k].
pub struct ConvTranspose2d {
    pub stride: usize,
    pub pad: usize,
}

struct TDims {
    b: usize,
    ci: usize,
    co: usize,
    /// The gather over the (large) output image whose window positions are the input pixels.
    geom: Geom,
}

fn tdims(x: &[usize], w: &[usize], s: usize, p: usize) -> Result<TDims> {
    let (&[b, ci, hi, wi], &[wci, co, kh, kw]) = (x, w) else {
        bail!("conv_transpose: expected NCHW input and [Cin, Cout, k, k] weight");
    };
    if wci != ci || kh != kw || s == 0 || hi == 0 || wi == 0 {
        bail!("conv_transpose: weight {w:?} does not fit input {x:?}");
    }
    let (ho, wo) = ((hi - 1) * s + kh, (wi - 1) * s + kw);
    if ho <= 2 * p || wo <= 2 * p {
        bail!("conv_transpose: padding {p} leaves an empty output");
    }
    let geom = Geom {
        c: co,
        h: ho - 2 * p,
        w: wo - 2 * p,
        kh,
        kw,
        s,
        p,
        ho: hi,
        wo: wi,
    };
    Ok(TDims { b, ci, co, geom })
}

impl CustomOp3 for ConvTranspose2d {
    fn name(&self) -> &'static str {
        "needle-conv-transpose2d-gemm"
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
        let _prof = super::profile::scope("conv_transpose.fwd");
        let x = cpu_slice(s1, l1, "conv_transpose")?;
        let w = cpu_slice(s2, l2, "conv_transpose")?;
        let bias = cpu_slice(s3, l3, "conv_transpose")?;
        let d = tdims(l1.shape().dims(), l2.shape().dims(), self.stride, self.pad)?;
        if bias.len() != d.co {
            bail!("conv_transpose: bias length {} is not {}", bias.len(), d.co);
        }
        let g = d.geom;
        let (kt, pi) = (g.rows(), g.cols());
        let out_img = d.co * g.h * g.w;
        let in_img = d.ci * g.ho * g.wo;
        let out = if pi <= TBATCH_MAX_P {
            let n = d.b * pi;
            let xa = to_channel_major(x, d.b, d.ci, pi)?;
            // col[r][n] = W[ci][r]ᵀ · x[ci][n], then the overlapping windows are summed.
            let mut col = vec![0f32; kt * n];
            par_matmul(
                kt,
                n,
                d.ci,
                &mut col,
                Mat::new(w, 1, kt),
                Mat::new(&xa, n, 1),
            )?;
            let mut out = col2im_batched(&col, d.b, &g)?;
            let hw = g.h * g.w;
            par_chunks_mut(&mut out, hw.max(1), |i, plane| {
                let bv = bias[i % d.co];
                plane.iter_mut().for_each(|v| *v += bv);
                Ok(())
            })?;
            out
        } else {
            let inner_par = d.b < threads();
            let mut out = vec![0f32; d.b * out_img];
            let optr = SyncPtr(out.as_mut_ptr());
            par_parts(d.b, |images| {
                let mut col = vec![0f32; kt * pi];
                for bi in images {
                    // SAFETY: image bi of `out` is written by this part only (the parts are
                    // disjoint) and `out` outlives the parallel loop.
                    let o = unsafe {
                        std::slice::from_raw_parts_mut(optr.get().add(bi * out_img), out_img)
                    };
                    // col[r][p] = W[ci][r]ᵀ · x[ci][p]
                    matmul(
                        kt,
                        pi,
                        d.ci,
                        &mut col,
                        false,
                        Mat::new(w, 1, kt),
                        Mat::new(&x[bi * in_img..(bi + 1) * in_img], pi, 1),
                        inner_par,
                    )?;
                    col2im(&col, &g, o);
                    bias_act(o, bias, g.h * g.w, None);
                }
                Ok(())
            })?;
            out
        };
        Ok((CpuStorage::F32(out), Shape::from((d.b, d.co, g.h, g.w))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let _prof = super::profile::scope("conv_transpose.bwd");
        let d = tdims(x.dims(), w.dims(), self.stride, self.pad)?;
        let g = d.geom;
        let (kt, pi) = (g.rows(), g.cols());
        let out_img = d.co * g.h * g.w;
        let (need_x, need_w) = (x.track_op(), w.track_op());
        let db = if b.track_op() {
            let v = with_data(grad, "conv_transpose bwd", |gr| {
                Ok(channel_sums(gr, d.b, d.co, g.h * g.w))
            })?;
            Some(tensor_from(v, &[d.co])?)
        } else {
            None
        };
        if !need_x && !need_w {
            return Ok((None, None, db));
        }
        let in_img = d.ci * g.ho * g.wo;
        let inner_par = d.b < threads();
        let (dxv, dwv) = if pi <= TBATCH_MAX_P {
            let n = d.b * pi;
            let r = with_data(grad, "conv_transpose bwd", |gr| {
                // The gradient's windows, one column per input pixel of every image.
                let dcol = im2col_batched(gr, d.b, out_img, &g)?;
                let dx = if need_x {
                    with_data(w, "conv_transpose bwd", |ws| {
                        // dx[ci][n] = W[ci][r] · dcol[r][n]
                        let mut dxa = vec![0f32; d.ci * n];
                        par_matmul(
                            d.ci,
                            n,
                            kt,
                            &mut dxa,
                            Mat::new(ws, kt, 1),
                            Mat::new(&dcol, n, 1),
                        )?;
                        from_channel_major(&dxa, d.b, d.ci, pi, None, None)
                    })?
                } else {
                    Vec::new()
                };
                let dw = if need_w {
                    with_data(x, "conv_transpose bwd", |xs| {
                        // dW[ci][r] = x[ci][n] · dcol[r][n]ᵀ
                        let xa = to_channel_major(xs, d.b, d.ci, pi)?;
                        let mut dw = vec![0f32; d.ci * kt];
                        par_matmul(
                            d.ci,
                            kt,
                            n,
                            &mut dw,
                            Mat::new(&xa, n, 1),
                            Mat::new(&dcol, 1, n),
                        )?;
                        Ok(dw)
                    })?
                } else {
                    Vec::new()
                };
                Ok((dx, dw))
            })?;
            r
        } else {
            let r = with_data(grad, "conv_transpose bwd", |gr| {
                with_data(x, "conv_transpose bwd", |xs| {
                    with_data(w, "conv_transpose bwd", |ws| {
                        let mut dx = vec![0f32; if need_x { d.b * in_img } else { 0 }];
                        let dxp = SyncPtr(dx.as_mut_ptr());
                        let parts: Vec<Vec<f32>> = par_parts(d.b, |r| {
                            let mut acc = vec![0f32; if need_w { d.ci * kt } else { 0 }];
                            let mut col = vec![0f32; kt * pi];
                            for (n, bi) in r.enumerate() {
                                im2col(&gr[bi * out_img..(bi + 1) * out_img], &g, &mut col);
                                if need_x {
                                    // SAFETY: image bi of dx is written by this task only
                                    // (the ranges are disjoint) and dx outlives the loop.
                                    let dxi = unsafe {
                                        std::slice::from_raw_parts_mut(
                                            dxp.get().add(bi * in_img),
                                            in_img,
                                        )
                                    };
                                    // dx[ci][p] = W[ci][r] · col[r][p]
                                    matmul(
                                        d.ci,
                                        pi,
                                        kt,
                                        dxi,
                                        false,
                                        Mat::new(ws, kt, 1),
                                        Mat::new(&col, pi, 1),
                                        inner_par,
                                    )?;
                                }
                                if need_w {
                                    // dW[ci][r] += x[ci][p] · col[r][p]ᵀ
                                    matmul(
                                        d.ci,
                                        kt,
                                        pi,
                                        &mut acc,
                                        n > 0,
                                        Mat::new(&xs[bi * in_img..(bi + 1) * in_img], pi, 1),
                                        Mat::new(&col, 1, pi),
                                        inner_par,
                                    )?;
                                }
                            }
                            Ok(acc)
                        })?;
                        let mut dw = vec![0f32; if need_w { d.ci * kt } else { 0 }];
                        for part in parts {
                            for (t, v) in dw.iter_mut().zip(part) {
                                *t += v;
                            }
                        }
                        Ok((dx, dw))
                    })
                })
            })?;
            r
        };
        let dx = if need_x {
            Some(tensor_from(dxv, x.dims())?)
        } else {
            None
        };
        let dw = if need_w {
            Some(tensor_from(dwv, w.dims())?)
        } else {
            None
        };
        Ok((dx, dw, db))
    }
}
