//! Channels-last (NHWC) f32 inference kernels for AVX2 + FMA CPUs, each with a portable
//! scalar path for CPUs without them: what the frozen backbone ([`crate::model::backbone`])
//! is made of.
//!
//! What this module owns:
//! - [`Isa`]: which code runs, chosen once at run time (`is_x86_feature_detected!("avx2")`
//!   and `"fma"`; `NEEDLE_KERNELS=candle` turns the fast code off, see [`super::forced_off`]);
//! - [`pointwise::Pointwise`]: the 1x1 convolution as a GEMM over pixels with its weights
//!   packed once, bias, optional ReLU6 and an optional residual add fused in the store;
//! - [`depthwise::Depthwise`]: depthwise k x k convolutions (any k, any stride; the backbone
//!   uses 3 and 5, strides 1 and 2) over zero-padded rows, bias and optional ReLU6 fused;
//! - [`stem`]: the stem's patch gather (3x3 stride 2 over an RGB image, TF "same" padding),
//!   whose product is a [`pointwise::Pointwise`].
//!
//! The kernels work on rows of pixels, each pixel's channels contiguous: they never see a
//! batch, a tensor or a thread (the caller, e.g. `backbone::fast`, splits the work and owns
//! the buffers). No training, no allocation in the inner loops.

pub mod depthwise;
pub mod pointwise;
pub mod stem;

#[cfg(test)]
mod tests;

/// The instruction set the kernels run with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// 256-bit AVX2 with fused multiply-add.
    Avx2,
    /// Plain Rust loops (the compiler vectorises them for the build's baseline target).
    Scalar,
}

impl Isa {
    /// The fastest this CPU has: `Avx2` where it has AVX2 and FMA and the fast kernels are
    /// not switched off (`NEEDLE_KERNELS=candle`), else `Scalar`.
    pub fn detect() -> Isa {
        if avx2_fma_detected() && !super::forced_off() {
            Isa::Avx2
        } else {
            Isa::Scalar
        }
    }

    /// `self`, or `Scalar` where the CPU cannot run it (so a test or a bench may ask for
    /// `Avx2` anywhere).
    pub fn or_supported(self) -> Isa {
        match self {
            Isa::Avx2 if avx2_fma_detected() => Isa::Avx2,
            _ => Isa::Scalar,
        }
    }
}

/// Whether the CPU has AVX2 and FMA (std caches the detection).
pub fn avx2_fma_detected() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// "Same" padding of one spatial axis: `(output size, padding before, padding after)`.
/// The output is ceil(n / stride); the total padding makes the last window fit, and the
/// extra pixel of an odd total goes after (TensorFlow's rule, which the weights were trained
/// with: a stride-2 3x3 layer on an even size pads 0 before and 1 after).
pub fn same_pad(n: usize, kernel: usize, stride: usize) -> (usize, usize, usize) {
    let out = n.div_ceil(stride);
    let total = ((out - 1) * stride + kernel).saturating_sub(n);
    (out, total / 2, total - total / 2)
}
