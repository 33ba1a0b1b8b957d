//! The frozen backbone's forward pass in candle, on any device: the path every CPU without
//! the fast kernels takes, and the reference the fast kernels are tested against.
//!
//! It owns the order of operations (TF "same" padding done explicitly with
//! [`arch::same_pad`], which pads the extra pixel after; the folded convolution; ReLU6 as a
//! clamp; the residual add) and nothing else: weights come folded from [`super::weights`] (or
//! any [`FoldedBackbone`]), inference only (no variables, no gradients), tensors in, tensors
//! out.

use candle_core::{Device, Tensor};

use super::arch::{self, FoldedBackbone, FoldedConv, STAGE_OUTPUTS};
use crate::model::{invalid, ModelError};

/// One folded convolution on a device.
#[derive(Debug, Clone)]
struct Conv {
    /// `[out, in/groups, k, k]`.
    weight: Tensor,
    /// `[1, out, 1, 1]`, ready to broadcast.
    bias: Tensor,
    kernel: usize,
    stride: usize,
    groups: usize,
    relu6: bool,
}

impl Conv {
    fn new(c: &FoldedConv, device: &Device) -> Result<Self, ModelError> {
        let weight =
            Tensor::from_slice(&c.weight, (c.out_ch, c.in_ch, c.kernel, c.kernel), device)?;
        let bias = Tensor::from_slice(&c.bias, (1, c.out_ch, 1, 1), device)?;
        Ok(Self {
            weight,
            bias,
            kernel: c.kernel,
            stride: c.stride,
            groups: if c.depthwise { c.out_ch } else { 1 },
            relu6: c.relu6,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor, ModelError> {
        let (_, _, h, w) = x.dims4()?;
        let x = if self.kernel > 1 {
            let (_, top, bottom) = arch::same_pad(h, self.kernel, self.stride);
            let (_, left, right) = arch::same_pad(w, self.kernel, self.stride);
            x.pad_with_zeros(2, top, bottom)?
                .pad_with_zeros(3, left, right)?
        } else {
            x.clone()
        };
        let y = x
            .conv2d(&self.weight, 0, self.stride, 1, self.groups)?
            .broadcast_add(&self.bias)?;
        Ok(if self.relu6 { y.clamp(0f32, 6f32)? } else { y })
    }
}

#[derive(Debug, Clone)]
struct Block {
    expand: Option<Conv>,
    depthwise: Conv,
    project: Conv,
    residual: bool,
}

impl Block {
    fn forward(&self, x: &Tensor) -> Result<Tensor, ModelError> {
        let h = match &self.expand {
            Some(e) => e.forward(x)?,
            None => x.clone(),
        };
        let y = self.project.forward(&self.depthwise.forward(&h)?)?;
        Ok(if self.residual { (y + x)? } else { y })
    }
}

/// EfficientNet-Lite0 up to stage 6, frozen, on one device, on candle's ops.
#[derive(Debug, Clone)]
pub struct CandleBackbone {
    stem: Conv,
    blocks: Vec<Block>,
    device: Device,
}

impl CandleBackbone {
    /// The built-in ImageNet weights ([`super::folded`], parsed once per process) on `device`.
    pub fn embedded(device: &Device) -> Result<Self, ModelError> {
        Self::new(super::weights::folded()?, device)
    }

    /// Any folded backbone (the built-in one, or [`FoldedBackbone::random`] in tests) on
    /// `device`.
    pub fn new(f: &FoldedBackbone, device: &Device) -> Result<Self, ModelError> {
        let specs = arch::blocks();
        if f.blocks.len() != specs.len() {
            return invalid(format!(
                "backbone: {} blocks, expected {}",
                f.blocks.len(),
                specs.len()
            ));
        }
        let blocks = f
            .blocks
            .iter()
            .map(|b| {
                Ok(Block {
                    expand: b
                        .expand
                        .as_ref()
                        .map(|e| Conv::new(e, device))
                        .transpose()?,
                    depthwise: Conv::new(&b.depthwise, device)?,
                    project: Conv::new(&b.project, device)?,
                    residual: b.spec.residual,
                })
            })
            .collect::<Result<Vec<_>, ModelError>>()?;
        Ok(Self {
            stem: Conv::new(&f.stem, device)?,
            blocks,
            device: device.clone(),
        })
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// `x`: `[B, 3, H, W]` f32, RGB already mapped from [0, 1] to [-1, 1] (`2x - 1`). Returns
    /// the outputs of stage 2, 4 and 6: `[B, 40, ⌈H/8⌉, ⌈W/8⌉]`, `[B, 112, ⌈H/16⌉, ⌈W/16⌉]`,
    /// `[B, 320, ⌈H/32⌉, ⌈W/32⌉]`.
    pub fn forward(&self, x: &Tensor) -> Result<[Tensor; 3], ModelError> {
        super::check_input(x)?;
        let mut h = self.stem.forward(x)?;
        let mut outs = Vec::with_capacity(3);
        for (n, b) in self.blocks.iter().enumerate() {
            h = b.forward(&h)?;
            if STAGE_OUTPUTS.contains(&n) {
                outs.push(h.clone());
            }
            if n == STAGE_OUTPUTS[2] {
                break;
            }
        }
        outs.try_into()
            .map_err(|_| ModelError::Invalid("backbone: stage outputs missing".into()))
    }
}
