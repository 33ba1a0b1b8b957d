//! The layer interface of the network: every heavy op the model runs goes through these
//! functions, and nothing else in `model` calls candle's convolutions or pooling directly.
//!
//! **This is the seam where the fast kernels plug in.** Stock candle is slow on CPU (its
//! conv2d input gradient is a naive transposed-convolution loop); [`super::kernels`] has
//! custom ops with their own backward passes. Each function here checks shapes, then runs
//! the [`Backend`] in force: `Fast` (the default where the kernels are available; they fall
//! back to candle's ops on other devices and dtypes) or `Candle` (stock ops: the reference,
//! chosen with `NEEDLE_KERNELS=candle` or [`with_backend`]). Each function is differentiable,
//! works on NCHW f32 (f64 in tests) and on any `Device`; a mismatch is an error, not a panic.

use std::cell::Cell;
use std::sync::OnceLock;

use candle_core::{bail, DType, Result, Tensor};

use super::kernels;
use crate::domain::Rng;

/// Which implementation the ops use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// candle's stock ops.
    Candle,
    /// needle's CPU kernels ([`super::kernels`]).
    Fast,
}

thread_local! {
    static OVERRIDE: Cell<Option<Backend>> = const { Cell::new(None) };
}

/// The process default: `NEEDLE_KERNELS=candle|fast`, else `Fast` where available.
fn default_backend() -> Backend {
    static DEFAULT: OnceLock<Backend> = OnceLock::new();
    *DEFAULT.get_or_init(|| {
        if kernels::forced_off() || !kernels::is_available() {
            Backend::Candle
        } else {
            Backend::Fast
        }
    })
}

/// The backend in force on this thread.
pub fn backend() -> Backend {
    OVERRIDE.with(|o| o.get()).unwrap_or_else(default_backend)
}

/// Runs `f` with `b` as this thread's backend (the model's ops run on the calling thread,
/// so a training run or a test can pin one without touching others).
pub fn with_backend<R>(b: Backend, f: impl FnOnce() -> R) -> R {
    let prev = OVERRIDE.with(|o| o.replace(Some(b)));
    let r = f();
    OVERRIDE.with(|o| o.set(prev));
    r
}

fn fast() -> bool {
    backend() == Backend::Fast
}

fn check_bias(w_out: usize, b: &Tensor) -> Result<()> {
    let n = b.dims1()?;
    if n != w_out {
        bail!("bias has {n} elements, the kernel has {w_out} output channels")
    }
    Ok(())
}

/// 3x3 convolution, stride 1, SAME (padding 1), with bias.
///
/// x `[B, Cin, H, W]`, w `[Cout, Cin, 3, 3]`, b `[Cout]` → `[B, Cout, H, W]`.
pub fn conv3x3(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    let (_, _, kh, kw) = w.dims4()?;
    if (kh, kw) != (3, 3) {
        bail!("conv3x3 got a {kh}x{kw} kernel")
    }
    if fast() {
        check_conv(x, w, b, 1)?;
        return kernels::conv3x3(x, w, b);
    }
    conv(x, w, b, 1)
}

/// [`conv3x3`] then [`leaky_relu`], fused into one pass by the fast kernels.
pub fn conv3x3_lrelu(x: &Tensor, w: &Tensor, b: &Tensor, alpha: f64) -> Result<Tensor> {
    let (_, _, kh, kw) = w.dims4()?;
    if (kh, kw) != (3, 3) {
        bail!("conv3x3 got a {kh}x{kw} kernel")
    }
    if fast() {
        check_conv(x, w, b, 1)?;
        return kernels::conv3x3_lrelu(x, w, b, alpha);
    }
    leaky_relu(&conv(x, w, b, 1)?, alpha)
}

fn check_conv(x: &Tensor, w: &Tensor, b: &Tensor, padding: usize) -> Result<()> {
    let (_, cin, h, wd) = x.dims4()?;
    let (cout, wcin, kh, kw) = w.dims4()?;
    if cin != wcin {
        bail!("conv: input has {cin} channels, the kernel expects {wcin}")
    }
    if h + 2 * padding < kh || wd + 2 * padding < kw {
        bail!("conv: {kh}x{kw} kernel is larger than the padded {h}x{wd} input")
    }
    check_bias(cout, b)
}

/// General convolution, stride 1, with bias; `padding` zeros on every side (0 = VALID).
///
/// x `[B, Cin, H, W]`, w `[Cout, Cin, kh, kw]`, b `[Cout]` →
/// `[B, Cout, H + 2p − kh + 1, W + 2p − kw + 1]`.
pub fn conv(x: &Tensor, w: &Tensor, b: &Tensor, padding: usize) -> Result<Tensor> {
    check_conv(x, w, b, padding)?;
    if fast() {
        return kernels::conv(x, w, b, padding);
    }
    let cout = w.dims4()?.0;
    let y = x.conv2d(w, padding, 1, 1, 1)?;
    y.broadcast_add(&b.reshape((1, cout, 1, 1))?)
}

/// Transposed convolution with bias (candle's layout and size rule).
///
/// x `[B, Cin, H, W]`, w `[Cin, Cout, k, k]`, b `[Cout]` →
/// `[B, Cout, (H − 1)·s − 2p + k, (W − 1)·s − 2p + k]`.
pub fn conv_transpose(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    let (_, cin, h, wd) = x.dims4()?;
    let (wcin, cout, kh, kw) = w.dims4()?;
    if cin != wcin {
        bail!("conv_transpose: input has {cin} channels, the kernel expects {wcin}")
    }
    if h == 0 || wd == 0 || stride == 0 {
        bail!("conv_transpose: empty input or zero stride")
    }
    if (h - 1) * stride + kh <= 2 * padding || (wd - 1) * stride + kw <= 2 * padding {
        bail!("conv_transpose: stride {stride} / padding {padding} leave no output")
    }
    check_bias(cout, b)?;
    if fast() {
        return kernels::conv_transpose(x, w, b, stride, padding);
    }
    let y = x.conv_transpose2d(w, padding, 0, stride, 1)?;
    y.broadcast_add(&b.reshape((1, cout, 1, 1))?)
}

/// 2x2 max pooling, stride 2, TF SAME: an odd height or width is padded at the bottom/right
/// with a very negative value, so the output is `[B, C, ceil(H/2), ceil(W/2)]`.
///
/// Written as a reshape to `(b, c, h/2, 2, w/2, 2)` and two `max`es: candle's `max_pool2d`
/// backward scales the gradient by 1/4. Here the gradient is 1 at each window's maximum
/// (at every tied maximum, which only happens on exactly equal values) and 0 elsewhere.
pub fn max_pool2x2(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    if fast() {
        return kernels::max_pool2x2(x);
    }
    let mut x = x.clone();
    if h % 2 == 1 {
        let pad = Tensor::full(-1e30f32, (b, c, 1, w), x.device())?.to_dtype(x.dtype())?;
        x = Tensor::cat(&[&x, &pad], 2)?;
    }
    let h2 = h.div_ceil(2);
    if w % 2 == 1 {
        let pad = Tensor::full(-1e30f32, (b, c, 2 * h2, 1), x.device())?.to_dtype(x.dtype())?;
        x = Tensor::cat(&[&x, &pad], 3)?;
    }
    let w2 = w.div_ceil(2);
    x.contiguous()?
        .reshape((b, c, h2, 2, w2, 2))?
        .max(5)?
        .max(3)
}

/// Leaky ReLU `max(x, αx)` for 0 ≤ α < 1, as one op (candle_nn's is five).
pub fn leaky_relu(x: &Tensor, alpha: f64) -> Result<Tensor> {
    if fast() {
        return kernels::leaky_relu(x, alpha);
    }
    x.maximum(&x.affine(alpha, 0.0)?)
}

/// The selector gate: x `[B, C, H, W]` times g `[B, C]` (or `[1, C]`, shared by the batch),
/// broadcast over H×W, per sample and channel.
pub fn gate(x: &Tensor, g: &Tensor) -> Result<Tensor> {
    let (b, c, _, _) = x.dims4()?;
    let (gb, gc) = g.dims2()?;
    if gc != c || (gb != b && gb != 1) {
        bail!("gate is [{gb}, {gc}], the feature map is [{b}, {c}, ..]")
    }
    if fast() {
        return kernels::gate(x, &g.broadcast_as((b, c))?.contiguous()?);
    }
    x.broadcast_mul(&g.reshape((gb, c, 1, 1))?)
}

/// [`gate`] then [`max_pool2x2`], fused by the fast kernels (the full-size gated map is
/// never stored).
pub fn gate_max_pool2x2(x: &Tensor, g: &Tensor) -> Result<Tensor> {
    let (b, c, _, _) = x.dims4()?;
    let (gb, gc) = g.dims2()?;
    if gc != c || (gb != b && gb != 1) {
        bail!("gate is [{gb}, {gc}], the feature map is [{b}, {c}, ..]")
    }
    if fast() {
        return kernels::gate_max_pool2x2(x, &g.broadcast_as((b, c))?.contiguous()?);
    }
    max_pool2x2(&gate(x, g)?)
}

/// Inverted dropout: each element is zeroed with probability `p` and the rest are scaled by
/// 1/(1 − p), so the expectation is unchanged and eval needs no rescaling. The mask comes
/// from our seeded [`Rng`] (candle's CPU generator cannot be seeded), drawn in row-major
/// order, so a run is reproducible.
pub fn dropout(x: &Tensor, p: f32, rng: &mut Rng) -> Result<Tensor> {
    if !(0.0..1.0).contains(&p) {
        bail!("dropout probability {p} is outside [0, 1)")
    }
    if p == 0.0 {
        return Ok(x.clone());
    }
    let scale = 1.0 / (1.0 - p);
    let mask: Vec<f32> = (0..x.elem_count())
        .map(|_| if rng.f32() < p { 0.0 } else { scale })
        .collect();
    let mask = Tensor::from_vec(mask, x.shape(), x.device())?;
    let mask = if x.dtype() == DType::F32 {
        mask
    } else {
        mask.to_dtype(x.dtype())?
    };
    x.mul(&mask)
}

/// Row-wise L2 normalisation of `[B, V]`, safe for a zero row. Stock candle ops (cheap);
/// here because the network (its needle vector and similarity gate) and the losses (Task 4's
/// angles) both take it, and neither should import the other.
pub fn l2_normalize(v: &Tensor) -> Result<Tensor> {
    let n = (v.sqr()?.sum_keepdim(1)? + 1e-12)?.sqrt()?;
    v.broadcast_div(&n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_util::{grad_check, uniform, vec_f64};
    use candle_core::{Device, Var};

    /// Direct loop: TF SAME 2x2/2 max pool and the index of each window's maximum.
    fn pool_loop(x: &[f32], b: usize, c: usize, h: usize, w: usize) -> (Vec<f32>, Vec<usize>) {
        let (h2, w2) = (h.div_ceil(2), w.div_ceil(2));
        let mut out = vec![];
        let mut arg = vec![];
        for bc in 0..b * c {
            for i in 0..h2 {
                for j in 0..w2 {
                    let mut best = f32::NEG_INFINITY;
                    let mut at = 0;
                    for di in 0..2 {
                        for dj in 0..2 {
                            let (y, xx) = (2 * i + di, 2 * j + dj);
                            if y < h && xx < w {
                                let idx = bc * h * w + y * w + xx;
                                if x[idx] > best {
                                    best = x[idx];
                                    at = idx;
                                }
                            }
                        }
                    }
                    out.push(best);
                    arg.push(at);
                }
            }
        }
        (out, arg)
    }

    #[test]
    fn max_pool_matches_a_loop_on_odd_sizes_with_unit_gradient() {
        for &(h, w) in &[(5usize, 7usize), (4, 6), (3, 3), (1, 2)] {
            let (b, c) = (2, 3);
            let x = uniform(&[b, c, h, w], -1.0, 1.0, 11 + h as u64, DType::F32);
            let xv = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let (want, arg) = pool_loop(&xv, b, c, h, w);
            let var = Var::from_tensor(&x).unwrap();
            let y = max_pool2x2(var.as_tensor()).unwrap();
            assert_eq!(y.dims(), &[b, c, h.div_ceil(2), w.div_ceil(2)]);
            assert_eq!(y.flatten_all().unwrap().to_vec1::<f32>().unwrap(), want);
            let g = y.sum_all().unwrap().backward().unwrap();
            let gv = g
                .get(var.as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let mut expect = vec![0f32; xv.len()];
            for &a in &arg {
                expect[a] = 1.0;
            }
            assert_eq!(gv, expect, "{h}x{w}");
        }
    }

    #[test]
    fn max_pool_gradient_matches_finite_differences() {
        let x = uniform(&[1, 2, 5, 3], -1.0, 1.0, 3, DType::F64);
        let wts = uniform(&[1, 2, 3, 2], -1.0, 1.0, 4, DType::F64);
        let err = grad_check(
            &x,
            |x| {
                max_pool2x2(x)
                    .unwrap()
                    .mul(&wts)
                    .unwrap()
                    .sum_all()
                    .unwrap()
            },
            1e-6,
        );
        assert!(err < 1e-6, "{err}");
    }

    #[test]
    fn leaky_relu_gate_and_dropout_basics() {
        let x = Tensor::new(&[[[[-2.0f32, 0.5], [3.0, -0.1]]]], &Device::Cpu).unwrap();
        let y = vec_f64(&leaky_relu(&x, 0.02).unwrap());
        let want = [-0.04, 0.5, 3.0, -0.002];
        for (a, b) in y.iter().zip(want) {
            assert!((a - b).abs() < 1e-6);
        }

        let x = uniform(&[2, 3, 2, 2], -1.0, 1.0, 5, DType::F32);
        let g = Tensor::new(&[[1.0f32, 0.0, 2.0], [0.5, -1.0, 0.0]], &Device::Cpu).unwrap();
        let y = gate(&x, &g).unwrap();
        let (xv, yv) = (vec_f64(&x), vec_f64(&y));
        let gv = vec_f64(&g);
        for i in 0..xv.len() {
            let (bb, cc) = (i / 12, (i / 4) % 3);
            assert!((yv[i] - xv[i] * gv[bb * 3 + cc]).abs() < 1e-6);
        }
        assert!(gate(&x, &Tensor::ones((2, 4), DType::F32, &Device::Cpu).unwrap()).is_err());
        // A [1, C] gate is shared by the batch.
        let shared = gate(&x, &g.narrow(0, 0, 1).unwrap()).unwrap();
        assert_eq!(shared.dims(), x.dims());

        let x = Tensor::ones((4, 8, 16, 16), DType::F32, &Device::Cpu).unwrap();
        let mut rng = Rng::new(9);
        let y = vec_f64(&dropout(&x, 0.15, &mut rng).unwrap());
        let zeros = y.iter().filter(|&&v| v == 0.0).count() as f64 / y.len() as f64;
        assert!((zeros - 0.15).abs() < 0.02, "{zeros}");
        assert!(y.iter().all(|&v| v == 0.0 || (v - 1.0 / 0.85).abs() < 1e-6));
        let mean = y.iter().sum::<f64>() / y.len() as f64;
        assert!((mean - 1.0).abs() < 0.03);
        let again = vec_f64(&dropout(&x, 0.15, &mut Rng::new(9)).unwrap());
        assert_eq!(y, again, "same seed, same mask");
        assert!(dropout(&x, 1.0, &mut rng).is_err());
    }

    #[test]
    fn conv_shapes_and_errors() {
        let x = uniform(&[2, 3, 6, 8], -1.0, 1.0, 1, DType::F32);
        let w = uniform(&[5, 3, 3, 3], -1.0, 1.0, 2, DType::F32);
        let b = Tensor::zeros(5, DType::F32, &Device::Cpu).unwrap();
        assert_eq!(conv3x3(&x, &w, &b).unwrap().dims(), &[2, 5, 6, 8]);
        let wv = uniform(&[5, 3, 6, 8], -1.0, 1.0, 2, DType::F32);
        assert_eq!(conv(&x, &wv, &b, 0).unwrap().dims(), &[2, 5, 1, 1]);
        assert!(conv(
            &x,
            &w,
            &Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap(),
            1
        )
        .is_err());
        assert!(conv3x3(&x, &uniform(&[5, 4, 3, 3], 0.0, 1.0, 3, DType::F32), &b).is_err());

        let wt = uniform(&[3, 5, 4, 4], -1.0, 1.0, 2, DType::F32);
        assert_eq!(
            conv_transpose(&x, &wt, &b, 2, 1).unwrap().dims(),
            &[2, 5, 12, 16]
        );
        let wt = uniform(&[3, 5, 16, 16], -1.0, 1.0, 2, DType::F32);
        assert_eq!(
            conv_transpose(&x, &wt, &b, 8, 4).unwrap().dims(),
            &[2, 5, 48, 64]
        );
        // Odd input sizes (SAME pooling at 128x96 gives 3x4 at stack 6).
        let x = uniform(&[1, 3, 3, 4], -1.0, 1.0, 1, DType::F32);
        let wt = uniform(&[3, 5, 4, 4], -1.0, 1.0, 2, DType::F32);
        assert_eq!(
            conv_transpose(&x, &wt, &b, 2, 1).unwrap().dims(),
            &[1, 5, 6, 8]
        );
    }

    #[test]
    fn conv_bias_is_added_per_channel() {
        let x = Tensor::zeros((1, 2, 3, 3), DType::F32, &Device::Cpu).unwrap();
        let w = Tensor::ones((2, 2, 3, 3), DType::F32, &Device::Cpu).unwrap();
        let b = Tensor::new(&[1.5f32, -2.0], &Device::Cpu).unwrap();
        let y = vec_f64(&conv3x3(&x, &w, &b).unwrap());
        assert!(y[..9].iter().all(|&v| v == 1.5) && y[9..].iter().all(|&v| v == -2.0));
    }
}
