//! Leaky ReLU, the selector gate and 2x2 max pooling as candle custom ops.
//!
//! Each is one pass over memory, split across the worker threads by channel planes (candle's
//! own elementwise ops mostly run on one core; stack-notes: 2 threads gave 1.7x), written so
//! that the compiler vectorises the inner loops. Max pooling is here because candle's
//! `max_pool2d` backward scales the gradient by 1/4; ours gives the whole gradient to the
//! first maximum of each window, and pads odd sizes with −inf (TF SAME).

use super::{cpu_slice, par_chunks_mut, par_for, tensor_from, threads, with_data, SyncPtr};
use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};

/// Elements per parallel task of the flat elementwise loops.
const CHUNK: usize = 1 << 15;

/// Leaky ReLU forward.
pub struct LeakyRelu {
    pub alpha: f32,
}

impl CustomOp1 for LeakyRelu {
    fn name(&self) -> &'static str {
        "needle-leaky-relu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let _prof = super::profile::scope("leaky_relu.fwd");
        let x = cpu_slice(s, l, "leaky_relu")?;
        let a = self.alpha;
        let mut out = vec![0f32; x.len()];
        par_chunks_mut(&mut out, CHUNK, |i, o| {
            for (o, &v) in o.iter_mut().zip(&x[i * CHUNK..]) {
                *o = if v > 0.0 { v } else { v * a };
            }
            Ok(())
        })?;
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let _prof = super::profile::scope("leaky_relu.bwd");
        Ok(Some(arg.apply_op2_no_bwd(
            &grad.contiguous()?,
            &LeakyReluBwd { alpha: self.alpha },
        )?))
    }
}

/// Leaky ReLU backward: `grad · (x > 0 ? 1 : alpha)` from (x, grad).
struct LeakyReluBwd {
    alpha: f32,
}

impl CustomOp2 for LeakyReluBwd {
    fn name(&self) -> &'static str {
        "needle-leaky-relu-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = cpu_slice(s1, l1, "leaky_relu bwd")?;
        let g = cpu_slice(s2, l2, "leaky_relu bwd")?;
        if x.len() != g.len() {
            bail!("leaky_relu bwd: gradient size mismatch");
        }
        let a = self.alpha;
        let mut out = vec![0f32; x.len()];
        par_chunks_mut(&mut out, CHUNK, |i, o| {
            let (x, g) = (&x[i * CHUNK..], &g[i * CHUNK..]);
            for ((o, &v), &d) in o.iter_mut().zip(x).zip(g) {
                *o = if v > 0.0 { d } else { d * a };
            }
            Ok(())
        })?;
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// The gate `x[b, c, :, :] · g[b, c]`.
pub struct Gate;

/// `x · g` per plane, into a new buffer (shared by the forward and the input gradient).
fn gate_planes(x: &[f32], g: &[f32], plane: usize) -> Result<Vec<f32>> {
    let mut out = vec![0f32; x.len()];
    if plane == 0 {
        return Ok(out);
    }
    if g.len() * plane != x.len() {
        bail!("gate: sizes do not fit");
    }
    par_chunks_mut(&mut out, plane, |i, o| {
        let s = g[i];
        for (o, &v) in o.iter_mut().zip(&x[i * plane..]) {
            *o = v * s;
        }
        Ok(())
    })?;
    Ok(out)
}

impl CustomOp2 for Gate {
    fn name(&self) -> &'static str {
        "needle-gate"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let _prof = super::profile::scope("gate.fwd");
        let x = cpu_slice(s1, l1, "gate")?;
        let g = cpu_slice(s2, l2, "gate")?;
        let dims = l1.shape().dims();
        if dims.len() != 4 || g.len() != dims[0] * dims[1] {
            bail!(
                "gate: shapes {:?} and {:?} do not fit",
                dims,
                l2.shape().dims()
            );
        }
        let out = gate_planes(x, g, dims[2] * dims[3])?;
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        g: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let _prof = super::profile::scope("gate.bwd");
        let grad = grad.contiguous()?;
        let dims = x.dims().to_vec();
        let plane = dims[2] * dims[3];
        let dx = if x.track_op() {
            let v = with_data(&grad, "gate bwd", |d| {
                with_data(g, "gate bwd", |g| gate_planes(d, g, plane))
            })?;
            Some(tensor_from(v, &dims)?)
        } else {
            None
        };
        let dg = if g.track_op() {
            let v = with_data(&grad, "gate bwd", |d| {
                with_data(x, "gate bwd", |x| {
                    let mut dg = vec![0f32; dims[0] * dims[1]];
                    if plane > 0 {
                        par_chunks_mut(&mut dg, 1, |i, o| {
                            let r = i * plane..(i + 1) * plane;
                            o[0] = dot(&d[r.clone()], &x[r]);
                            Ok(())
                        })?;
                    }
                    Ok(dg)
                })
            })?;
            Some(tensor_from(v, &dims[..2])?)
        } else {
            None
        };
        Ok((dx, dg))
    }
}

/// A dot product with 16 independent partial sums (so it vectorises).
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let mut ca = a.chunks_exact(16);
    let mut cb = b.chunks_exact(16);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for i in 0..16 {
            acc[i] += x[i] * y[i];
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ca.remainder().iter().zip(cb.remainder()) {
        s += x * y;
    }
    s
}

/// Pools one plane of `x · s` (2x2/2, TF SAME: missing elements of the last row/column are
/// −inf), writing each window's maximum and the position of its first maximum (0..4 for
/// (0,0), (0,1), (1,0), (1,1)).
fn pool_plane(x: &[f32], h: usize, w: usize, s: f32, out: &mut [f32], idx: &mut [u8]) {
    let wo = w.div_ceil(2);
    let w2 = w / 2;
    for oy in 0..h.div_ceil(2) {
        let r0 = &x[2 * oy * w..2 * oy * w + w];
        let (orow, irow) = (
            &mut out[oy * wo..(oy + 1) * wo],
            &mut idx[oy * wo..(oy + 1) * wo],
        );
        if 2 * oy + 1 < h {
            let r1 = &x[(2 * oy + 1) * w..(2 * oy + 2) * w];
            for ox in 0..w2 {
                let (a0, a1) = (r0[2 * ox] * s, r0[2 * ox + 1] * s);
                let (b0, b1) = (r1[2 * ox] * s, r1[2 * ox + 1] * s);
                let (mut m, mut k) = (a0, 0u8);
                if a1 > m {
                    (m, k) = (a1, 1);
                }
                if b0 > m {
                    (m, k) = (b0, 2);
                }
                if b1 > m {
                    (m, k) = (b1, 3);
                }
                orow[ox] = m;
                irow[ox] = k;
            }
            if w % 2 == 1 {
                let (a0, b0) = (r0[w - 1] * s, r1[w - 1] * s);
                (orow[w2], irow[w2]) = if b0 > a0 { (b0, 2) } else { (a0, 0) };
            }
        } else {
            for ox in 0..w2 {
                let (a0, a1) = (r0[2 * ox] * s, r0[2 * ox + 1] * s);
                (orow[ox], irow[ox]) = if a1 > a0 { (a1, 1) } else { (a0, 0) };
            }
            if w % 2 == 1 {
                (orow[w2], irow[w2]) = (r0[w - 1] * s, 0);
            }
        }
    }
}

/// The pooled planes and argmax positions of `x` ([planes, h, w]), each plane scaled by
/// `scales[plane]` (the gate) when given.
fn pool_fwd(
    x: &[f32],
    planes: usize,
    h: usize,
    w: usize,
    scales: Option<&[f32]>,
) -> Result<(Vec<f32>, Vec<u8>)> {
    let (ho, wo) = (h.div_ceil(2), w.div_ceil(2));
    let op = ho * wo;
    let mut out = vec![0f32; planes * op];
    let mut idx = vec![0u8; planes * op];
    if op == 0 {
        return Ok((out, idx));
    }
    if x.len() != planes * h * w || scales.is_some_and(|g| g.len() != planes) {
        bail!("max_pool2x2: sizes do not fit");
    }
    let iptr = SyncBytes(idx.as_mut_ptr());
    par_chunks_mut(&mut out, op, |i, o| {
        // SAFETY: plane i of `idx` is written by this task only; idx outlives the loop.
        let ix = unsafe { std::slice::from_raw_parts_mut(iptr.get().add(i * op), op) };
        let s = scales.map_or(1.0, |g| g[i]);
        pool_plane(&x[i * h * w..(i + 1) * h * w], h, w, s, o, ix);
        Ok(())
    })?;
    Ok((out, idx))
}

/// The backward of [`pool_fwd`]: dx (each window's gradient, times the plane's scale, to its
/// first maximum; written densely, no scatter) and, with scales, d scale per plane
/// (Σ grad · x at the argmax).
#[allow(clippy::too_many_arguments)]
fn pool_bwd(
    x: &[f32],
    idx: &[u8],
    grad: &[f32],
    planes: usize,
    h: usize,
    w: usize,
    scales: Option<&[f32]>,
    need_dx: bool,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let (ho, wo) = (h.div_ceil(2), w.div_ceil(2));
    let op = ho * wo;
    if x.len() != planes * h * w || idx.len() != planes * op || grad.len() != planes * op {
        bail!("max_pool2x2 bwd: sizes do not fit");
    }
    let mut dx = vec![0f32; if need_dx { planes * h * w } else { 0 }];
    let mut ds = vec![0f32; if scales.is_some() { planes } else { 0 }];
    if op == 0 {
        return Ok((dx, ds));
    }
    let dxp = SyncPtr(dx.as_mut_ptr());
    let dsp = SyncPtr(ds.as_mut_ptr());
    par_for(planes, |i| {
        let s = scales.map_or(1.0, |g| g[i]);
        let (xp, ip, gp) = (
            &x[i * h * w..(i + 1) * h * w],
            &idx[i * op..(i + 1) * op],
            &grad[i * op..(i + 1) * op],
        );
        let mut acc = 0f32;
        let d: &mut [f32] = if need_dx {
            // SAFETY: plane i of dx is written by this task only; dx outlives the loop.
            unsafe { std::slice::from_raw_parts_mut(dxp.get().add(i * h * w), h * w) }
        } else {
            &mut []
        };
        let w2 = w / 2;
        for oy in 0..ho {
            let (r0, r1) = (2 * oy * w, (2 * oy + 1) * w);
            let (irow, grow) = (&ip[oy * wo..(oy + 1) * wo], &gp[oy * wo..(oy + 1) * wo]);
            let full_rows = 2 * oy + 1 < h;
            for ox in 0..wo {
                let (k, g) = (irow[ox] as usize, grow[ox]);
                let (y, xx) = (2 * oy + (k >> 1), 2 * ox + (k & 1));
                acc += g * xp[y * w + xx];
                if !need_dx {
                    continue;
                }
                let gs = g * s;
                let x0 = 2 * ox;
                if full_rows && ox < w2 {
                    // The common case, branch-free: all four cells of the window.
                    let mut v = [0f32; 4];
                    v[k] = gs;
                    d[r0 + x0] = v[0];
                    d[r0 + x0 + 1] = v[1];
                    d[r1 + x0] = v[2];
                    d[r1 + x0 + 1] = v[3];
                } else {
                    // A window cut by the last row or column (odd sizes).
                    d[r0 + x0] = if k == 0 { gs } else { 0.0 };
                    if x0 + 1 < w {
                        d[r0 + x0 + 1] = if k == 1 { gs } else { 0.0 };
                    }
                    if full_rows {
                        d[r1 + x0] = if k == 2 { gs } else { 0.0 };
                        if x0 + 1 < w {
                            d[r1 + x0 + 1] = if k == 3 { gs } else { 0.0 };
                        }
                    }
                }
            }
        }
        if scales.is_some() {
            // SAFETY: element i of ds is this task's alone; ds outlives the loop.
            unsafe { *dsp.get().add(i) = acc };
        }
    });
    Ok((dx, ds))
}

/// A raw byte pointer shared by the tasks of a parallel loop that write disjoint parts.
#[derive(Clone, Copy)]
struct SyncBytes(*mut u8);
// SAFETY: used only for disjoint writes into a buffer that outlives the (joined) loop.
unsafe impl Send for SyncBytes {}
// SAFETY: as above.
unsafe impl Sync for SyncBytes {}
impl SyncBytes {
    fn get(self) -> *mut u8 {
        self.0
    }
}

/// 2x2/2 max pooling, TF SAME. The forward keeps each window's argmax (1 byte per output)
/// for the backward.
#[derive(Default)]
pub struct MaxPool2x2 {
    idx: std::sync::Mutex<Vec<u8>>,
}

impl CustomOp1 for MaxPool2x2 {
    fn name(&self) -> &'static str {
        "needle-max-pool-2x2"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let _prof = super::profile::scope("max_pool.fwd");
        let x = cpu_slice(s, l, "max_pool2x2")?;
        let &[b, c, h, w] = l.shape().dims() else {
            bail!("max_pool2x2: expected NCHW");
        };
        let (out, idx) = pool_fwd(x, b * c, h, w, None)?;
        if let Ok(mut m) = self.idx.lock() {
            *m = idx;
        }
        Ok((
            CpuStorage::F32(out),
            Shape::from((b, c, h.div_ceil(2), w.div_ceil(2))),
        ))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let _prof = super::profile::scope("max_pool.bwd");
        let dims = arg.dims().to_vec();
        let &[b, c, h, w] = dims.as_slice() else {
            bail!("max_pool2x2 bwd: expected NCHW");
        };
        let Ok(idx) = self.idx.lock() else {
            bail!("max_pool2x2 bwd: argmax lost");
        };
        let dx = with_data(grad, "max_pool2x2 bwd", |g| {
            with_data(arg, "max_pool2x2 bwd", |x| {
                Ok(pool_bwd(x, &idx, g, b * c, h, w, None, true)?.0)
            })
        })?;
        Ok(Some(tensor_from(dx, &dims)?))
    }
}

/// The gate followed by 2x2 max pooling, fused: `max_pool2x2(x · g[:, :, None, None])` without
/// the full-size gated tensor (nor its gradient, nor candle's accumulation of that gradient).
#[derive(Default)]
pub struct GatePool2x2 {
    idx: std::sync::Mutex<Vec<u8>>,
}

impl CustomOp2 for GatePool2x2 {
    fn name(&self) -> &'static str {
        "needle-gate-max-pool-2x2"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let _prof = super::profile::scope("gate_max_pool.fwd");
        let x = cpu_slice(s1, l1, "gate_max_pool2x2")?;
        let g = cpu_slice(s2, l2, "gate_max_pool2x2")?;
        let &[b, c, h, w] = l1.shape().dims() else {
            bail!("gate_max_pool2x2: expected NCHW");
        };
        let (out, idx) = pool_fwd(x, b * c, h, w, Some(g))?;
        if let Ok(mut m) = self.idx.lock() {
            *m = idx;
        }
        Ok((
            CpuStorage::F32(out),
            Shape::from((b, c, h.div_ceil(2), w.div_ceil(2))),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        g: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let _prof = super::profile::scope("gate_max_pool.bwd");
        let dims = x.dims().to_vec();
        let &[b, c, h, w] = dims.as_slice() else {
            bail!("gate_max_pool2x2 bwd: expected NCHW");
        };
        let (need_x, need_g) = (x.track_op(), g.track_op());
        let Ok(idx) = self.idx.lock() else {
            bail!("gate_max_pool2x2 bwd: argmax lost");
        };
        let (dx, dg) = with_data(grad, "gate_max_pool2x2 bwd", |d| {
            with_data(x, "gate_max_pool2x2 bwd", |xs| {
                with_data(g, "gate_max_pool2x2 bwd", |gs| {
                    pool_bwd(xs, &idx, d, b * c, h, w, Some(gs), need_x)
                })
            })
        })?;
        let dx = if need_x {
            Some(tensor_from(dx, &dims)?)
        } else {
            None
        };
        let dg = if need_g {
            Some(tensor_from(dg, &dims[..2])?)
        } else {
            None
        };
        Ok((dx, dg))
    }
}

/// Per-channel sums of a [B, C, plane] buffer, summed over B: the bias gradient.
pub(crate) fn channel_sums(d: &[f32], b: usize, c: usize, plane: usize) -> Vec<f32> {
    let mut per = vec![0f32; b * c];
    if plane > 0 && d.len() >= b * c * plane {
        let _ = par_chunks_mut(&mut per, 1, |i, o| {
            o[0] = sum16(&d[i * plane..(i + 1) * plane]);
            Ok(())
        });
    }
    let mut out = vec![0f32; c];
    for (i, v) in per.iter().enumerate() {
        out[i % c] += v;
    }
    out
}

/// Splits `0..n` into at most `parts` contiguous ranges of near-equal length.
pub(crate) fn split_ranges(n: usize, parts: usize) -> Vec<std::ops::Range<usize>> {
    let parts = parts.clamp(1, n.max(1));
    (0..parts)
        .map(|i| (i * n / parts)..((i + 1) * n / parts))
        .filter(|r| !r.is_empty())
        .collect()
}

/// A sum with 16 independent partial sums (so it vectorises; a plain `.sum()` of f32 is a
/// serial dependency chain, ~4 cycles per element).
pub(crate) fn sum16(a: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let mut c = a.chunks_exact(16);
    for x in &mut c {
        for i in 0..16 {
            acc[i] += x[i];
        }
    }
    acc.iter().sum::<f32>() + c.remainder().iter().sum::<f32>()
}

/// Copies each plane of `src` ([planes, h, w]) into the centre of a zero-bordered
/// [planes, h + 2, w + 2] scratch buffer (from the pool: no fresh pages, no full memset; the
/// borders are written explicitly). With `mask = Some((y, alpha))` each element is first
/// multiplied by the leaky ReLU derivative read off the activation `y` (1 where y > 0, else
/// alpha): the fused backward of conv + leaky ReLU. Returns the buffer and, when `sums` is
/// set, the sum of each (masked) plane (the bias gradient's parts).
pub(crate) fn pad_planes(
    src: &[f32],
    planes: usize,
    h: usize,
    w: usize,
    mask: Option<(&[f32], f32)>,
    sums: bool,
) -> (Scratch, Vec<f32>) {
    let (hp, wp) = (h + 2, w + 2);
    let mut out = Scratch::take(planes * hp * wp);
    let mut psum = vec![0f32; if sums { planes } else { 0 }];
    let optr = SyncPtr(out.as_mut_ptr());
    let sptr = SyncPtr(psum.as_mut_ptr());
    let ranges = split_ranges(planes, 4 * threads());
    par_for(ranges.len(), |ri| {
        let mut row = vec![0f32; w];
        for p in ranges[ri].clone() {
            // SAFETY: plane `p` of `out` ([p*hp*wp, (p+1)*hp*wp)) and `psum[p]` are written
            // by this task only; both buffers outlive the parallel loop.
            let o = unsafe { std::slice::from_raw_parts_mut(optr.get().add(p * hp * wp), hp * wp) };
            let s = &src[p * h * w..(p + 1) * h * w];
            let mut total = 0f32;
            o[..wp].fill(0.0);
            o[(h + 1) * wp..].fill(0.0);
            for y in 0..h {
                let orow = &mut o[(y + 1) * wp..(y + 2) * wp];
                orow[0] = 0.0;
                orow[w + 1] = 0.0;
                let orow = &mut orow[1..w + 1];
                let srow = &s[y * w..(y + 1) * w];
                match mask {
                    Some((act, a)) => {
                        let arow = &act[p * h * w + y * w..p * h * w + (y + 1) * w];
                        for ((o, &v), &m) in row.iter_mut().zip(srow).zip(arow) {
                            *o = if m > 0.0 { v } else { v * a };
                        }
                        orow.copy_from_slice(&row);
                    }
                    None => orow.copy_from_slice(srow),
                }
                if sums {
                    total += sum16(orow);
                }
            }
            if sums {
                // SAFETY: as above, element p is this task's alone.
                unsafe { *sptr.get().add(p) = total };
            }
        }
    });
    (out, psum)
}

/// A reusable f32 scratch buffer from a small process-wide pool. Training allocates the same
/// few large padded buffers every iteration; taking them from the pool avoids the page
/// faults and zeroing of fresh allocations. Contents on `take` are arbitrary (old data).
pub(crate) struct Scratch {
    buf: Vec<f32>,
    len: usize,
}

static POOL: std::sync::Mutex<Vec<Vec<f32>>> = std::sync::Mutex::new(Vec::new());
/// At most this many buffers are kept.
const POOL_MAX: usize = 8;

impl Scratch {
    /// A buffer of `len` floats (arbitrary contents).
    pub(crate) fn take(len: usize) -> Scratch {
        let found = POOL.lock().ok().and_then(|mut p| {
            // The smallest pooled buffer that is large enough.
            let i = (0..p.len())
                .filter(|&i| p[i].len() >= len)
                .min_by_key(|&i| p[i].len())?;
            Some(p.swap_remove(i))
        });
        let buf = found.unwrap_or_else(|| vec![0f32; len]);
        Scratch { buf, len }
    }
    pub(crate) fn as_mut_ptr(&mut self) -> *mut f32 {
        self.buf.as_mut_ptr()
    }
}

impl std::ops::Deref for Scratch {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.buf[..self.len]
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let buf = std::mem::take(&mut self.buf);
        if let Ok(mut p) = POOL.lock() {
            p.push(buf);
            if p.len() > POOL_MAX {
                // Drop the smallest.
                if let Some(i) = (0..p.len()).min_by_key(|&i| p[i].len()) {
                    p.swap_remove(i);
                }
            }
        }
    }
}
