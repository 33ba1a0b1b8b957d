//! EfficientNet-Lite0's layer table (up to stage 6), its frozen weights with batch-norm
//! folded into each convolution, and the "same" padding rule: the contract between the
//! weights' loader, candle's forward pass and the fast CPU kernels.
//!
//! Lite0 is EfficientNet-B0 without squeeze-excitation and with ReLU6. The stem is a 3x3
//! stride-2 convolution to 32 channels; then 16 MBConv blocks in 7 stages (the table
//! [`STAGES`]). A block: 1x1 expand + ReLU6 (absent when the expansion is 1), depthwise kxk +
//! ReLU6, 1x1 project (no activation), plus its input when its stride is 1 and its input and
//! output channels agree. The outputs needle describes candidates with are those of stage 2
//! (40 channels, stride 8), stage 4 (112, stride 16) and stage 6 (320, stride 32): the outputs
//! of blocks [`STAGE_OUTPUTS`].
//!
//! Plain data and arithmetic only: no tensors, no IO.

/// One stage of MBConv blocks: (repeats, kernel, stride of the first block, expansion,
/// output channels), EfficientNet-B0's table.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StageSpec {
    pub repeats: usize,
    pub kernel: usize,
    pub stride: usize,
    pub expand: usize,
    pub out: usize,
}

pub const STEM_OUT: usize = 32;

pub const STAGES: [StageSpec; 7] = [
    StageSpec {
        repeats: 1,
        kernel: 3,
        stride: 1,
        expand: 1,
        out: 16,
    },
    StageSpec {
        repeats: 2,
        kernel: 3,
        stride: 2,
        expand: 6,
        out: 24,
    },
    StageSpec {
        repeats: 2,
        kernel: 5,
        stride: 2,
        expand: 6,
        out: 40,
    },
    StageSpec {
        repeats: 3,
        kernel: 3,
        stride: 2,
        expand: 6,
        out: 80,
    },
    StageSpec {
        repeats: 3,
        kernel: 5,
        stride: 1,
        expand: 6,
        out: 112,
    },
    StageSpec {
        repeats: 4,
        kernel: 5,
        stride: 2,
        expand: 6,
        out: 192,
    },
    StageSpec {
        repeats: 1,
        kernel: 3,
        stride: 1,
        expand: 6,
        out: 320,
    },
];

/// The blocks (0..16) whose outputs are stage 2, stage 4 and stage 6.
pub const STAGE_OUTPUTS: [usize; 3] = [4, 10, 15];
/// Channels and stride (input pixels per output pixel) of those outputs.
pub const STAGE_CHANNELS: [usize; 3] = [40, 112, 320];
pub const STAGE_STRIDES: [usize; 3] = [8, 16, 32];

/// The shape of one block, derived from [`STAGES`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BlockSpec {
    pub input: usize,
    /// Channels after the expansion (= `input` when the expansion is 1).
    pub hidden: usize,
    pub out: usize,
    pub kernel: usize,
    pub stride: usize,
    /// Whether the block adds its input to its output.
    pub residual: bool,
}

/// The 16 blocks in order.
pub fn blocks() -> Vec<BlockSpec> {
    let mut v = Vec::with_capacity(16);
    let mut input = STEM_OUT;
    for s in STAGES {
        for r in 0..s.repeats {
            let stride = if r == 0 { s.stride } else { 1 };
            v.push(BlockSpec {
                input,
                hidden: input * s.expand,
                out: s.out,
                kernel: s.kernel,
                stride,
                residual: stride == 1 && input == s.out,
            });
            input = s.out;
        }
    }
    v
}

pub use crate::model::kernels::avx2::same_pad;

/// Multiply-accumulates of one `h` x `w` crop up to stage 6 (stem, and per block its
/// expansion, depthwise and projection), to state GFLOP/s.
pub fn macs(h: usize, w: usize) -> u64 {
    let (mut h, mut w) = (same_pad(h, 3, 2).0, same_pad(w, 3, 2).0);
    let mut total = (h * w * 27 * STEM_OUT) as u64;
    for b in blocks().iter().take(STAGE_OUTPUTS[2] + 1) {
        let (ho, wo) = (
            same_pad(h, b.kernel, b.stride).0,
            same_pad(w, b.kernel, b.stride).0,
        );
        if b.hidden != b.input {
            total += (h * w * b.input * b.hidden) as u64;
        }
        total += (ho * wo * b.hidden * (b.kernel * b.kernel + b.out)) as u64;
        (h, w) = (ho, wo);
    }
    total
}

/// One convolution with its batch-norm folded in: `y = conv(x, weight) + bias`, then ReLU6
/// when `relu6`.
#[derive(Debug, Clone, PartialEq)]
pub struct FoldedConv {
    pub out_ch: usize,
    /// Input channels per group: 1 for a depthwise convolution.
    pub in_ch: usize,
    pub kernel: usize,
    pub stride: usize,
    /// One group per channel (`out_ch` groups, `in_ch` = 1).
    pub depthwise: bool,
    pub relu6: bool,
    /// `[out_ch, in_ch, kernel, kernel]`, row-major (PyTorch's OIHW).
    pub weight: Vec<f32>,
    /// `[out_ch]`.
    pub bias: Vec<f32>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct FoldedBlock {
    pub spec: BlockSpec,
    /// Absent when the expansion is 1 (block 0).
    pub expand: Option<FoldedConv>,
    pub depthwise: FoldedConv,
    pub project: FoldedConv,
}

/// The whole frozen backbone up to stage 6, batch-norm folded.
#[derive(Debug, Clone, PartialEq)]
pub struct FoldedBackbone {
    pub stem: FoldedConv,
    pub blocks: Vec<FoldedBlock>,
}

impl FoldedBackbone {
    /// A backbone of the right shapes with seeded pseudo-random weights of a sensible scale
    /// (He-like), for tests of the forward passes that must not depend on the real weights.
    pub fn random(seed: u64) -> Self {
        let mut rng = crate::domain::Rng::new(seed);
        let mut conv = |out_ch: usize,
                        in_ch: usize,
                        kernel: usize,
                        stride: usize,
                        depthwise: bool,
                        relu6: bool| {
            let fan_in = (in_ch * kernel * kernel) as f32;
            let a = (3.0 / fan_in).sqrt();
            let n = out_ch * in_ch * kernel * kernel;
            FoldedConv {
                out_ch,
                in_ch,
                kernel,
                stride,
                depthwise,
                relu6,
                weight: (0..n).map(|_| rng.range(-a, a)).collect(),
                bias: (0..out_ch).map(|_| rng.range(-0.1, 0.1)).collect(),
            }
        };
        let stem = conv(STEM_OUT, 3, 3, 2, false, true);
        let blocks = blocks()
            .into_iter()
            .map(|spec| FoldedBlock {
                spec,
                expand: (spec.hidden != spec.input)
                    .then(|| conv(spec.hidden, spec.input, 1, 1, false, true)),
                depthwise: conv(spec.hidden, 1, spec.kernel, spec.stride, true, true),
                project: conv(spec.out, spec.hidden, 1, 1, false, false),
            })
            .collect();
        Self { stem, blocks }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_table_gives_lite0s_blocks_and_stage_outputs() {
        let b = blocks();
        assert_eq!(b.len(), 16);
        assert_eq!(
            b[0],
            BlockSpec {
                input: 32,
                hidden: 32,
                out: 16,
                kernel: 3,
                stride: 1,
                residual: false
            }
        );
        assert!(b[2].residual);
        for (i, &k) in STAGE_OUTPUTS.iter().enumerate() {
            assert_eq!(b[k].out, STAGE_CHANNELS[i]);
        }
        let stride: usize = 2 * b[..=STAGE_OUTPUTS[2]]
            .iter()
            .map(|s| s.stride)
            .product::<usize>();
        assert_eq!(stride, STAGE_STRIDES[2]);
    }

    #[test]
    fn same_padding_follows_tensorflow() {
        assert_eq!(same_pad(128, 3, 2), (64, 0, 1));
        assert_eq!(same_pad(128, 5, 2), (64, 1, 2));
        assert_eq!(same_pad(64, 3, 1), (64, 1, 1));
        assert_eq!(same_pad(64, 5, 1), (64, 2, 2));
        assert_eq!(same_pad(7, 3, 2), (4, 1, 1));
    }
}
