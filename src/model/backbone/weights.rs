//! EfficientNet-Lite0's ImageNet weights, built into the binary
//! (`datasets/backbone/efficientnet-lite0.safetensors`, made once by
//! `bench/backbone/convert.py`; its card is `datasets/backbone/README.md`), checked by sha256
//! every time they are parsed, and folded into a [`FoldedBackbone`]: each batch-norm into the
//! convolution before it, with the reference port's epsilon [`BN_EPS`].
//!
//! It owns the file's layout (the lukemelas EfficientNet-PyTorch key names) and the folding
//! arithmetic; it must not build tensors or run anything (that is [`super::candle`] and the
//! fast kernels). A file that does not match the hash, or lacks a tensor, or has one of the
//! wrong shape or dtype, is a clear error, never a panic.

use std::sync::OnceLock;

use safetensors::{Dtype, SafeTensors};
use sha2::{Digest, Sha256};

use super::arch::{self, BlockSpec, FoldedBackbone, FoldedBlock, FoldedConv, STEM_OUT};
use crate::model::{invalid, ModelError};

/// The converted weights (stem and blocks 0..15, batch-norm unfolded, f32).
pub const WEIGHTS: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/datasets/backbone/efficientnet-lite0.safetensors"
));

/// sha256 of [`WEIGHTS`], as the card states it.
pub const WEIGHTS_SHA256: &str = "ae3b1536af13e8746194e093ae1c2a0eeb8a67c3cc555ebcef62346ed29d5a49";

/// The batch-norm epsilon the weights were trained and are evaluated with: the TensorFlow
/// original's and the lukemelas port's `batch_norm_epsilon` (PyTorch's default, 1e-5, is not
/// it; at the stem's small running variances the two differ visibly).
pub const BN_EPS: f64 = 1e-3;

/// What the built-in copy is called in messages.
const NAME: &str =
    "the built-in backbone weights (datasets/backbone/efficientnet-lite0.safetensors)";

/// The built-in weights, folded, parsed once per process (about 13 MB of f32).
pub fn folded() -> Result<&'static FoldedBackbone, ModelError> {
    static CACHE: OnceLock<Result<FoldedBackbone, String>> = OnceLock::new();
    CACHE
        .get_or_init(|| {
            from_bytes(WEIGHTS, WEIGHTS_SHA256, NAME).map_err(|e| match e {
                ModelError::Invalid(m) => m,
                other => other.to_string(),
            })
        })
        .as_ref()
        .map_err(|m| ModelError::Invalid(m.clone()))
}

/// Checks `bytes` against `sha256` (lowercase hex), parses them and folds every batch-norm.
/// `name` says what the bytes are in messages.
pub fn from_bytes(bytes: &[u8], sha256: &str, name: &str) -> Result<FoldedBackbone, ModelError> {
    let got = hex(&Sha256::digest(bytes));
    if got != sha256 {
        return invalid(format!(
            "{name}: sha256 {got} does not match the expected {sha256} (a damaged or replaced file)"
        ));
    }
    let st = SafeTensors::deserialize(bytes)
        .map_err(|e| ModelError::Invalid(format!("{name}: not a safetensors file: {e}")))?;
    let file = File { st: &st, name };
    let specs = arch::blocks();
    let expected = 5 + specs
        .iter()
        .map(|s| if s.hidden != s.input { 15 } else { 10 })
        .sum::<usize>();
    if st.len() != expected {
        return invalid(format!(
            "{name}: {} tensors, expected {expected} (the stem and 16 blocks, nothing else)",
            st.len()
        ));
    }
    let stem = file.conv("_conv_stem", "_bn0", [STEM_OUT, 3, 3, 3], 2, false, true)?;
    let blocks = specs
        .iter()
        .enumerate()
        .map(|(n, spec)| file.block(n, *spec))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(FoldedBackbone { stem, blocks })
}

struct File<'a, 'd> {
    st: &'a SafeTensors<'d>,
    name: &'a str,
}

impl File<'_, '_> {
    fn block(&self, n: usize, spec: BlockSpec) -> Result<FoldedBlock, ModelError> {
        let p = format!("_blocks.{n}.");
        let expand = if spec.hidden != spec.input {
            Some(self.conv(
                &format!("{p}_expand_conv"),
                &format!("{p}_bn0"),
                [spec.hidden, spec.input, 1, 1],
                1,
                false,
                true,
            )?)
        } else {
            None
        };
        let depthwise = self.conv(
            &format!("{p}_depthwise_conv"),
            &format!("{p}_bn1"),
            [spec.hidden, 1, spec.kernel, spec.kernel],
            spec.stride,
            true,
            true,
        )?;
        let project = self.conv(
            &format!("{p}_project_conv"),
            &format!("{p}_bn2"),
            [spec.out, spec.hidden, 1, 1],
            1,
            false,
            false,
        )?;
        Ok(FoldedBlock {
            spec,
            expand,
            depthwise,
            project,
        })
    }

    /// One bias-free convolution `conv` and its batch-norm `bn`, folded:
    /// w' = w·γ/√(var+ε), b' = β − mean·γ/√(var+ε), in f64.
    fn conv(
        &self,
        conv: &str,
        bn: &str,
        shape: [usize; 4],
        stride: usize,
        depthwise: bool,
        relu6: bool,
    ) -> Result<FoldedConv, ModelError> {
        let [out_ch, in_ch, kernel, _] = shape;
        let w = self.f32s(&format!("{conv}.weight"), &shape)?;
        let gamma = self.f32s(&format!("{bn}.weight"), &[out_ch])?;
        let beta = self.f32s(&format!("{bn}.bias"), &[out_ch])?;
        let mean = self.f32s(&format!("{bn}.running_mean"), &[out_ch])?;
        let var = self.f32s(&format!("{bn}.running_var"), &[out_ch])?;
        if let Some(v) = var.iter().find(|v| v.is_nan() || **v < 0.0) {
            return invalid(format!(
                "{}: {bn}.running_var holds {v}, not a variance",
                self.name
            ));
        }
        let per_out = in_ch * kernel * kernel;
        let scale: Vec<f64> = (0..out_ch)
            .map(|o| gamma[o] as f64 / (var[o] as f64 + BN_EPS).sqrt())
            .collect();
        let weight = w
            .iter()
            .enumerate()
            .map(|(i, &x)| (x as f64 * scale[i / per_out]) as f32)
            .collect();
        let bias = (0..out_ch)
            .map(|o| (beta[o] as f64 - mean[o] as f64 * scale[o]) as f32)
            .collect();
        Ok(FoldedConv {
            out_ch,
            in_ch,
            kernel,
            stride,
            depthwise,
            relu6,
            weight,
            bias,
        })
    }

    /// The named tensor as f32 values, after checking its dtype, its shape and that every
    /// value is finite.
    fn f32s(&self, key: &str, shape: &[usize]) -> Result<Vec<f32>, ModelError> {
        let name = self.name;
        let t = self
            .st
            .tensor(key)
            .map_err(|_| ModelError::Invalid(format!("{name}: no tensor {key}")))?;
        if t.dtype() != Dtype::F32 {
            return invalid(format!("{name}: {key} is {:?}, expected F32", t.dtype()));
        }
        if t.shape() != shape {
            return invalid(format!(
                "{name}: {key} has shape {:?}, expected {shape:?}",
                t.shape()
            ));
        }
        let v: Vec<f32> = t
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        if v.iter().any(|x| !x.is_finite()) {
            return invalid(format!("{name}: {key} holds a value that is not finite"));
        }
        Ok(v)
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}
