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

/// Per-channel sums of a [B, C, plane] buffer, summed over B: the bias gradient.
pub(crate) fn channel_sums(d: &[f32], b: usize, c: usize, plane: usize) -> Vec<f32> {
    let mut per = vec![0f32; b * c];
    if plane > 0 && d.len() >= b * c * plane {
        let _ = par_chunks_mut(&mut per, 1, |i, o| {
            o[0] = d[i * plane..(i + 1) * plane].iter().sum::<f32>();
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

/// Copies each plane of `src` ([planes, h, w]) into the centre of a zero-padded
/// [planes, h + 2, w + 2] buffer. With `mask = Some((y, alpha))` each
/// element is first multiplied by the leaky ReLU derivative read off the activation `y`
/// (1 where y > 0, else alpha): the fused backward of conv + leaky ReLU. Returns the buffer
/// and, when `sums` is set, the sum of each (masked) plane.
pub(crate) fn pad_planes(
    src: &[f32],
    planes: usize,
    h: usize,
    w: usize,
    mask: Option<(&[f32], f32)>,
    sums: bool,
) -> (Vec<f32>, Vec<f32>) {
    let (hp, wp) = (h + 2, w + 2);
    let mut out = vec![0f32; planes * hp * wp];
    let mut psum = vec![0f32; if sums { planes } else { 0 }];
    let optr = SyncPtr(out.as_mut_ptr());
    let sptr = SyncPtr(psum.as_mut_ptr());
    let ranges = split_ranges(planes, 4 * threads());
    par_for(ranges.len(), |ri| {
        for p in ranges[ri].clone() {
            // SAFETY: plane `p` of `out` ([p*hp*wp, (p+1)*hp*wp)) and `psum[p]` are written
            // by this task only; both buffers outlive the parallel loop.
            let o = unsafe { std::slice::from_raw_parts_mut(optr.get().add(p * hp * wp), hp * wp) };
            let s = &src[p * h * w..(p + 1) * h * w];
            let mut total = 0f32;
            for y in 0..h {
                let orow = &mut o[(y + 1) * wp + 1..(y + 1) * wp + 1 + w];
                let srow = &s[y * w..(y + 1) * w];
                match mask {
                    Some((act, a)) => {
                        let arow = &act[p * h * w + y * w..p * h * w + (y + 1) * w];
                        for ((o, &v), &m) in orow.iter_mut().zip(srow).zip(arow) {
                            *o = if m > 0.0 { v } else { v * a };
                        }
                    }
                    None => orow.copy_from_slice(srow),
                }
                if sums {
                    total += orow.iter().sum::<f32>();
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
