//! The frozen pretrained backbone that describes candidate parts: EfficientNet-Lite0 with
//! its ImageNet weights, up to stage 6 ([`arch`]: its layer table, the folded weights, the
//! padding rule).
//!
//! Tensors (or plain buffers) in, tensors out: no IO beyond the weights built into the
//! binary.

pub mod arch;

pub use arch::{FoldedBackbone, FoldedBlock, FoldedConv};
