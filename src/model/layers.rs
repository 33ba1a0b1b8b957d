//! The layers and the initialisation every network of `model` shares: a convolution's and a
//! linear layer's variables ([`Conv`], [`Linear`]), and seeded, reproducible initial values
//! for a `VarMap` ([`init_vars`], [`fan_in`]).
//!
//! Variables are created as zeros and filled by [`init_vars`] from needle's own seeded
//! generator: candle's CPU random init cannot be seeded. Tensors in, tensors out.

use candle_core::{Device, Tensor};
use candle_nn::{Init, VarBuilder, VarMap};

use super::{invalid, ModelError};
use crate::domain::Rng;

/// A convolution's weight and bias (the op is the caller's: plain, transposed, fused).
#[derive(Debug, Clone)]
pub struct Conv {
    pub w: Tensor,
    pub b: Tensor,
}

impl Conv {
    /// `weight` of `shape`, `bias` of `bias_len` (the output channels: `shape.0` for a
    /// convolution, `shape.1` for a transposed one), under `vb`.
    pub fn new(
        vb: &VarBuilder,
        shape: (usize, usize, usize, usize),
        bias_len: usize,
    ) -> candle_core::Result<Self> {
        Ok(Conv {
            w: vb.get_with_hints(shape, "weight", Init::Const(0.0))?,
            b: vb.get_with_hints(bias_len, "bias", Init::Const(0.0))?,
        })
    }
}

/// A linear layer: `weight` `[out, in]`, `bias` `[out]`.
#[derive(Debug, Clone)]
pub struct Linear {
    pub w: Tensor,
    pub b: Tensor,
}

impl Linear {
    pub fn new(vb: &VarBuilder, out: usize, inp: usize) -> candle_core::Result<Self> {
        Ok(Linear {
            w: vb.get_with_hints((out, inp), "weight", Init::Const(0.0))?,
            b: vb.get_with_hints(out, "bias", Init::Const(0.0))?,
        })
    }

    /// x `[N, in]` → `[N, out]`.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        x.matmul(&self.w.t()?)?.broadcast_add(&self.b)
    }
}

/// He's fan-in of a weight: a convolution `[Cout, Cin, kh, kw]` → kh·kw·Cin; a linear
/// `[out, in]` → in; `None` for another shape.
pub fn fan_in(dims: &[usize]) -> Option<usize> {
    match dims {
        [_, cin, kh, kw] => Some(cin * kh * kw),
        [_, fan] => Some(*fan),
        _ => None,
    }
}

/// Fills every variable of `varmap` with `value(name, dims, rng)`, in sorted name order from
/// `Rng::new(seed)`, so that an initialisation is a pure function of the seed.
pub fn init_vars(
    varmap: &VarMap,
    seed: u64,
    mut value: impl FnMut(&str, &[usize], &mut Rng) -> Result<Vec<f32>, ModelError>,
) -> Result<(), ModelError> {
    let mut rng = Rng::new(seed);
    let data = varmap
        .data()
        .lock()
        .map_err(|_| ModelError::Invalid("variable map lock poisoned".into()))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        let v = value(name, &dims, &mut rng)?;
        if v.len() != var.elem_count() {
            return invalid(format!("init: {} values for {name} {dims:?}", v.len()));
        }
        let t = Tensor::from_vec(v, dims.as_slice(), &Device::Cpu)?
            .to_device(var.device())?
            .to_dtype(var.dtype())?;
        var.set(&t)?;
    }
    Ok(())
}

/// The fan-in of `name` by [`fan_in`], or a clear error.
pub fn fan_in_of(name: &str, dims: &[usize]) -> Result<usize, ModelError> {
    match fan_in(dims) {
        Some(f) => Ok(f),
        None => invalid(format!("init: no fan-in rule for {name} {dims:?}")),
    }
}
