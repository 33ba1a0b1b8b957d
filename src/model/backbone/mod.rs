//! The frozen pretrained backbone that describes candidate parts: EfficientNet-Lite0 with
//! its ImageNet weights, up to stage 6 ([`arch`]: its layer table, the folded weights, the
//! padding rule).
//!
//! The API the methods build on:
//! - [`Backbone::bundled`]`(&device)`: the weights built into the binary
//!   (`datasets/backbone/efficientnet-lite0.safetensors`, card in
//!   `datasets/backbone/README.md`), checked by sha256, batch-norm folded (epsilon 1e-3) and
//!   packed for the kernels once per process; cheap to call again (the packed weights are
//!   shared). Never downloads anything.
//! - [`Backbone::forward_stages`]`(&x)`: `x` is `[N, 3, H, W]` f32, N crops in one batched
//!   pass, RGB mapped from [0, 1] to [-1, 1] (`2x − 1`; not ImageNet's mean/std). It returns
//!   `[stage 2, stage 4, stage 6]` as NCHW f32 tensors on `x`'s device:
//!   `[N, 40, ⌈H/8⌉, ⌈W/8⌉]`, `[N, 112, ⌈H/16⌉, ⌈W/16⌉]`, `[N, 320, ⌈H/32⌉, ⌈W/32⌉]`.
//!   Inference only (no gradients). A wrong shape, dtype or device is an error, not a panic.
//! - [`Backbone::path`]: which pass runs. On the CPU with AVX2 + FMA it is
//!   [`Path::Fast`] (needle's channels-last kernels, [`fast`]); elsewhere, or with
//!   `NEEDLE_KERNELS=candle`, [`Path::Candle`] (candle's ops, [`candle`], any device). The
//!   two give the same outputs within float rounding (tested).
//!
//! The forward pass follows the weights' reference port (TF "same" padding, which pads a
//! stride-2 layer's extra pixel after; batch-norm epsilon 1e-3) and is tested against its
//! activations (`tests/golden/backbone_reference.safetensors`, `bench/backbone/reference.py`).
//!
//! Tensors (or plain buffers) in, tensors out: no IO beyond the weights built into the
//! binary.

pub mod arch;
pub mod candle;
pub mod fast;
pub mod weights;

#[cfg(test)]
pub(crate) mod reference;

#[cfg(test)]
mod tests;

use std::sync::{Arc, OnceLock};

use candle_core::{DType, Device, Tensor};

pub use arch::{FoldedBackbone, FoldedBlock, FoldedConv};
pub use candle::CandleBackbone;
pub use fast::{FastBackbone, FeatureMap};
pub use weights::folded;

use crate::model::kernels::avx2::Isa;
use crate::model::{invalid, ModelError};

/// Which forward pass a [`Backbone`] runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Path {
    /// needle's channels-last AVX2 + FMA kernels (CPU only).
    Fast,
    /// candle's ops (any device; the fallback).
    Candle,
}

impl Path {
    /// What this process runs on the CPU: `Fast` where the CPU has AVX2 and FMA and
    /// `NEEDLE_KERNELS=candle` is not set.
    pub fn detect() -> Path {
        if FastBackbone::available() {
            Path::Fast
        } else {
            Path::Candle
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Path::Fast => "fast-avx2",
            Path::Candle => "candle",
        }
    }
}

#[derive(Clone)]
enum Pass {
    Fast(Arc<FastBackbone>),
    Candle(CandleBackbone),
}

/// EfficientNet-Lite0 up to stage 6, frozen, ready to describe crops.
#[derive(Clone)]
pub struct Backbone {
    pass: Pass,
    device: Device,
}

impl std::fmt::Debug for Backbone {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Backbone")
            .field("path", &self.path())
            .field("device", &self.device)
            .finish()
    }
}

impl Backbone {
    /// The built-in ImageNet weights on `device`, on the best pass for it ([`Path::detect`]
    /// on the CPU, candle elsewhere). The weights are parsed, checked and packed once per
    /// process.
    pub fn bundled(device: &Device) -> Result<Self, ModelError> {
        let path = if device.is_cpu() {
            Path::detect()
        } else {
            Path::Candle
        };
        Self::bundled_on(device, path)
    }

    /// The built-in weights on an explicitly chosen pass (`Fast` needs the CPU; on a CPU
    /// without AVX2 it runs the kernels' scalar code, slowly, which tests use).
    pub fn bundled_on(device: &Device, path: Path) -> Result<Self, ModelError> {
        match path {
            Path::Fast => {
                static PACKED: OnceLock<Result<Arc<FastBackbone>, String>> = OnceLock::new();
                let packed = PACKED
                    .get_or_init(|| {
                        folded()
                            .and_then(FastBackbone::new)
                            .map(Arc::new)
                            .map_err(|e| e.to_string())
                    })
                    .clone()
                    .map_err(ModelError::Invalid)?;
                Self::from_fast(packed, device)
            }
            Path::Candle => Self::new(folded()?, device, Path::Candle),
        }
    }

    /// Any folded backbone (tests use [`FoldedBackbone::random`]) on `device` and `path`.
    pub fn new(f: &FoldedBackbone, device: &Device, path: Path) -> Result<Self, ModelError> {
        match path {
            Path::Fast => Self::from_fast(Arc::new(FastBackbone::new(f)?), device),
            Path::Candle => Ok(Self {
                pass: Pass::Candle(CandleBackbone::new(f, device)?),
                device: device.clone(),
            }),
        }
    }

    fn from_fast(packed: Arc<FastBackbone>, device: &Device) -> Result<Self, ModelError> {
        if !device.is_cpu() {
            return invalid("the fast backbone runs on the CPU only; use Path::Candle on a GPU");
        }
        Ok(Self {
            pass: Pass::Fast(packed),
            device: device.clone(),
        })
    }

    pub fn path(&self) -> Path {
        match &self.pass {
            Pass::Fast(_) => Path::Fast,
            Pass::Candle(_) => Path::Candle,
        }
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The kernels' instruction set on the fast path (`None` on candle's).
    pub fn isa(&self) -> Option<Isa> {
        match &self.pass {
            Pass::Fast(f) => Some(f.isa()),
            Pass::Candle(_) => None,
        }
    }

    /// Floating-point operations of one forward of `n` crops of `h` x `w` (2 per
    /// multiply-accumulate), to state GFLOP/s.
    pub fn flops(n: usize, h: usize, w: usize) -> f64 {
        2.0 * n as f64 * arch::macs(h, w) as f64
    }

    /// The outputs of stage 2, 4 and 6 of `x` (`[N, 3, H, W]`, RGB in [-1, 1]), NCHW; see
    /// the module's documentation.
    pub fn forward_stages(&self, x: &Tensor) -> Result<[Tensor; 3], ModelError> {
        let (n, h, w) = check_input(x)?;
        if !x.device().same_device(&self.device) {
            return invalid("backbone input is on another device than the backbone");
        }
        match &self.pass {
            Pass::Candle(c) => c.forward(x),
            Pass::Fast(f) => {
                // NCHW → NHWC once for the crops (small beside the network: 3 channels).
                let nhwc = x.permute((0, 2, 3, 1))?.contiguous()?;
                let data = nhwc.flatten_all()?.to_vec1::<f32>()?;
                let maps = f.forward(&data, n, h, w)?;
                let mut out = Vec::with_capacity(3);
                for m in maps {
                    out.push(to_nchw(m, &self.device)?);
                }
                out.try_into()
                    .map_err(|_| ModelError::Invalid("backbone: stage outputs missing".into()))
            }
        }
    }
}

/// `[N, 3, H, W]` f32 with none empty, else the one-line error both passes give.
pub(crate) fn check_input(x: &Tensor) -> Result<(usize, usize, usize), ModelError> {
    let dims = x.dims();
    if dims.len() != 4 || dims[1] != 3 || dims.contains(&0) {
        return invalid(format!(
            "backbone input must be [batch, 3, height, width] with none empty, got {dims:?}"
        ));
    }
    if x.dtype() != DType::F32 {
        return invalid(format!("backbone input must be f32, got {:?}", x.dtype()));
    }
    Ok((dims[0], dims[2], dims[3]))
}

/// A channels-last map as an NCHW tensor (one transposing copy; the stage maps are small).
fn to_nchw(m: FeatureMap, device: &Device) -> Result<Tensor, ModelError> {
    let t = Tensor::from_vec(m.data, (m.batch, m.h, m.w, m.c), device)?;
    Ok(t.permute((0, 3, 1, 2))?.contiguous()?)
}
