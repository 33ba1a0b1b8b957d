//! The same ops built from candle's stock ops: the baseline of the benchmarks, the oracle of
//! the tests, and the fall-back for non-CPU tensors (e.g. CUDA) and non-f32 dtypes.
//!
//! These are the fastest stock formulations the stack-notes found: leaky ReLU as one
//! `maximum` (candle_nn's is 5 ops), and 2x2 max pooling as a reshape plus two `max`
//! reductions (correct gradient, unlike `max_pool2d`'s 1/4), padded with −inf to TF SAME.

use candle_core::{bail, Result, Tensor, D};

/// conv2d stride 1, padding 1, plus bias.
pub fn conv3x3(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    conv(x, w, b, 1)
}

/// conv2d stride 1, zero padding `padding`, plus bias.
pub fn conv(x: &Tensor, w: &Tensor, b: &Tensor, padding: usize) -> Result<Tensor> {
    let y = x.conv2d(w, padding, 1, 1, 1)?;
    y.broadcast_add(&b.reshape((1, b.dim(0)?, 1, 1))?)
}

/// conv_transpose2d plus bias; `w` is [Cin, Cout, k, k].
pub fn conv_transpose(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    let y = x.conv_transpose2d(w, padding, 0, stride, 1)?;
    y.broadcast_add(&b.reshape((1, b.dim(0)?, 1, 1))?)
}

/// `max(x, alpha·x)`: leaky ReLU for alpha in [0, 1].
pub fn leaky_relu(x: &Tensor, alpha: f64) -> Result<Tensor> {
    if !(0.0..=1.0).contains(&alpha) {
        bail!("leaky_relu: alpha {alpha} is outside [0, 1]");
    }
    x.maximum(&(x * alpha)?)
}

/// `x · g[:, :, None, None]`.
pub fn gate(x: &Tensor, g: &Tensor) -> Result<Tensor> {
    let (b, c) = g.dims2()?;
    x.broadcast_mul(&g.reshape((b, c, 1, 1))?)
}

/// 2x2/2 max pooling, TF SAME (odd sizes padded at the end with −inf), via reshape + max.
pub fn max_pool2x2(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let mut x = x.clone();
    if h % 2 == 1 {
        let pad = Tensor::full(f32::NEG_INFINITY, (b, c, 1, w), x.device())?.to_dtype(x.dtype())?;
        x = Tensor::cat(&[&x, &pad], 2)?;
    }
    if w % 2 == 1 {
        let hh = x.dim(2)?;
        let pad =
            Tensor::full(f32::NEG_INFINITY, (b, c, hh, 1), x.device())?.to_dtype(x.dtype())?;
        x = Tensor::cat(&[&x, &pad], 3)?;
    }
    let (ho, wo) = (h.div_ceil(2), w.div_ceil(2));
    x.reshape((b, c, ho, 2, wo, 2))?.max(D::Minus1)?.max(3)
}
