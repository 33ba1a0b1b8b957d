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

/// 2x2/2 max pooling, TF SAME.
pub struct MaxPool2x2;

impl CustomOp1 for MaxPool2x2 {
    fn name(&self) -> &'static str {
        "needle-max-pool-2x2"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_slice(s, l, "max_pool2x2")?;
        let &[b, c, h, w] = l.shape().dims() else {
            bail!("max_pool2x2: expected NCHW");
        };
        let (ho, wo) = (h.div_ceil(2), w.div_ceil(2));
        let mut out = vec![0f32; b * c * ho * wo];
        if ho * wo > 0 {
            par_chunks_mut(&mut out, ho * wo, |i, o| {
                pool_plane(&x[i * h * w..(i + 1) * h * w], h, w, o);
                Ok(())
            })?;
        }
        Ok((CpuStorage::F32(out), Shape::from((b, c, ho, wo))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(
            arg.apply_op2_no_bwd(&grad.contiguous()?, &MaxPool2x2Bwd)?,
        ))
    }
}

/// Pools one plane; a row pair at a time so the inner loop over output columns vectorises.
fn pool_plane(x: &[f32], h: usize, w: usize, out: &mut [f32]) {
    let wo = w.div_ceil(2);
    let w2 = w / 2;
    for (oy, orow) in out.chunks_mut(wo).enumerate() {
        let r0 = &x[2 * oy * w..2 * oy * w + w];
        let r1 = if 2 * oy + 1 < h {
            &x[(2 * oy + 1) * w..(2 * oy + 2) * w]
        } else {
            r0
        };
        for ox in 0..w2 {
            let a = r0[2 * ox].max(r0[2 * ox + 1]);
            let b = r1[2 * ox].max(r1[2 * ox + 1]);
            orow[ox] = a.max(b);
        }
        if w % 2 == 1 {
            orow[w2] = r0[w - 1].max(r1[w - 1]);
        }
    }
}

/// Max-pool backward from (x, grad): the gradient of each window goes to its first maximum.
struct MaxPool2x2Bwd;

impl CustomOp2 for MaxPool2x2Bwd {
    fn name(&self) -> &'static str {
        "needle-max-pool-2x2-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = cpu_slice(s1, l1, "max_pool2x2 bwd")?;
        let g = cpu_slice(s2, l2, "max_pool2x2 bwd")?;
        let &[b, c, h, w] = l1.shape().dims() else {
            bail!("max_pool2x2 bwd: expected NCHW");
        };
        let (ho, wo) = (h.div_ceil(2), w.div_ceil(2));
        if g.len() != b * c * ho * wo {
            bail!("max_pool2x2 bwd: gradient size mismatch");
        }
        let mut dx = vec![0f32; x.len()];
        if h * w > 0 {
            par_chunks_mut(&mut dx, h * w, |i, dx| {
                let x = &x[i * h * w..(i + 1) * h * w];
                let g = &g[i * ho * wo..(i + 1) * ho * wo];
                {
                    for oy in 0..ho {
                        for ox in 0..wo {
                            let mut best = 2 * oy * w + 2 * ox;
                            for (dy, dxo) in [(0, 1), (1, 0), (1, 1)] {
                                let (y, xx) = (2 * oy + dy, 2 * ox + dxo);
                                if y < h && xx < w && x[y * w + xx] > x[best] {
                                    best = y * w + xx;
                                }
                            }
                            dx[best] += g[oy * wo + ox];
                        }
                    }
                }
                Ok(())
            })?;
        }
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

/// The gate followed by 2x2 max pooling, fused: `max_pool2x2(x · g[:, :, None, None])` without
/// the full-size gated tensor (nor its gradient, nor candle's accumulation of that gradient).
pub struct GatePool2x2;

/// Index (in the plane) of the first maximum of `x · s` in output window (oy, ox).
#[inline]
fn argmax_scaled(x: &[f32], h: usize, w: usize, s: f32, oy: usize, ox: usize) -> usize {
    let mut best = 2 * oy * w + 2 * ox;
    let mut bv = x[best] * s;
    for (dy, dx) in [(0, 1), (1, 0), (1, 1)] {
        let (y, xx) = (2 * oy + dy, 2 * ox + dx);
        if y < h && xx < w {
            let v = x[y * w + xx] * s;
            if v > bv {
                best = y * w + xx;
                bv = v;
            }
        }
    }
    best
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
        let x = cpu_slice(s1, l1, "gate_max_pool2x2")?;
        let g = cpu_slice(s2, l2, "gate_max_pool2x2")?;
        let &[b, c, h, w] = l1.shape().dims() else {
            bail!("gate_max_pool2x2: expected NCHW");
        };
        if g.len() != b * c {
            bail!(
                "gate_max_pool2x2: g has {} elements, not {}",
                g.len(),
                b * c
            );
        }
        let (ho, wo) = (h.div_ceil(2), w.div_ceil(2));
        let mut out = vec![0f32; b * c * ho * wo];
        if ho * wo > 0 {
            par_chunks_mut(&mut out, ho * wo, |i, o| {
                let s = g[i];
                let xs = &x[i * h * w..(i + 1) * h * w];
                if s >= 0.0 {
                    // max(x·s) = max(x)·s for s ≥ 0 (rounding is monotonic).
                    pool_plane(xs, h, w, o);
                    o.iter_mut().for_each(|v| *v *= s);
                } else {
                    for oy in 0..ho {
                        for ox in 0..wo {
                            o[oy * wo + ox] = xs[argmax_scaled(xs, h, w, s, oy, ox)] * s;
                        }
                    }
                }
                Ok(())
            })?;
        }
        Ok((CpuStorage::F32(out), Shape::from((b, c, ho, wo))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        g: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dims = x.dims().to_vec();
        let &[b, c, h, w] = dims.as_slice() else {
            bail!("gate_max_pool2x2 bwd: expected NCHW");
        };
        let (ho, wo) = (h.div_ceil(2), w.div_ceil(2));
        let (need_x, need_g) = (x.track_op(), g.track_op());
        let (dx, dg) = with_data(grad, "gate_max_pool2x2 bwd", |d| {
            with_data(x, "gate_max_pool2x2 bwd", |xs| {
                with_data(g, "gate_max_pool2x2 bwd", |gs| {
                    if d.len() != b * c * ho * wo || gs.len() != b * c {
                        bail!("gate_max_pool2x2 bwd: gradient size mismatch");
                    }
                    let mut dx = vec![0f32; if need_x { xs.len() } else { 0 }];
                    let mut dg = vec![0f32; b * c];
                    let dxp = SyncPtr(dx.as_mut_ptr());
                    par_chunks_mut(&mut dg, 1, |i, dgi| {
                        let s = gs[i];
                        let xp = &xs[i * h * w..(i + 1) * h * w];
                        let dp = &d[i * ho * wo..(i + 1) * ho * wo];
                        let mut acc = 0f32;
                        for oy in 0..ho {
                            for ox in 0..wo {
                                let best = argmax_scaled(xp, h, w, s, oy, ox);
                                let gv = dp[oy * wo + ox];
                                acc += gv * xp[best];
                                if need_x {
                                    // SAFETY: plane i of dx is written by this task only, and
                                    // dx outlives the parallel loop.
                                    unsafe { *dxp.get().add(i * h * w + best) += gv * s };
                                }
                            }
                        }
                        dgi[0] = acc;
                        Ok(())
                    })?;
                    Ok((dx, dg))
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
