//! The one-shot network: its layers ([`ops`]), presets ([`preset`]), the Siamese gated
//! network itself ([`net`]), the losses ([`losses`]), the weighting of the four tasks
//! ([`weighting`]) and weight (de)serialisation ([`weights`]).
//!
//! Tensors in, tensors out: this module never sees a path, SQL, a terminal or HTTP. Files,
//! checkpoints' crash safety and the optimizer belong to `train`. Every heavy op goes through
//! [`ops`], the one seam where faster kernels can replace candle's.
//!
//! Variable names (the checkpoint keys, `vb.pp()` paths):
//! - `stack{1..6}.conv{i}.{weight,bias}`: the gated 3x3 stacks (weights `[Cout, Cin, 3, 3]`).
//! - `stack7.conv0` (the code's `conp7_0`, VALID, kernel = pool6 size), `stack7.conv1`
//!   (`conv7_1`, 1x1), `stack8.conv{i}`: the 1x1 convs that make the needle vector.
//! - `decoder.decv{2,3,4}.{weight,bias}`: transposed convs (weights `[Cin, Cout, k, k]`).
//! - `aux.fc0`, `aux.fc1`, `aux.out`: the auxiliary weighting network ([`weighting::AuxNet`]),
//!   meant for its own `VarMap` so that a network checkpoint holds the network alone.

pub mod backbone;
pub mod compare;
pub mod kernels;
pub mod layers;
pub mod losses;
pub mod net;
pub mod ops;
pub mod preset;
pub mod weighting;
pub mod weights;

pub use compare::CompareNet;
pub use losses::TaskSet;
pub use net::{init_weights, input_tensor, OneShotNet};
pub use preset::{Channels, CompareTable, GateNorm, Method, ModelConfig, Preset};
pub use weighting::{combine, AuxNet, LossStats, Weighting};

/// Errors of the model layer.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("{0}")]
    Invalid(String),
}

pub(crate) fn invalid<T>(msg: impl Into<String>) -> Result<T, ModelError> {
    Err(ModelError::Invalid(msg.into()))
}

#[cfg(test)]
pub(crate) mod test_util {
    use crate::domain::Rng;
    use candle_core::{DType, Device, Tensor};

    /// A tensor of uniform values in [lo, hi) from a seeded generator.
    pub fn uniform(shape: &[usize], lo: f32, hi: f32, seed: u64, dtype: DType) -> Tensor {
        let mut r = Rng::new(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| r.range(lo, hi)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu)
            .unwrap()
            .to_dtype(dtype)
            .unwrap()
    }

    pub fn vec_f64(t: &Tensor) -> Vec<f64> {
        t.to_dtype(DType::F64)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap()
    }

    /// Central finite differences of the scalar `f` at `x` (f64) against candle's gradient.
    /// Returns the largest absolute difference relative to max(1, |grad|).
    pub fn grad_check(x: &Tensor, f: impl Fn(&Tensor) -> Tensor, h: f64) -> f64 {
        let var = candle_core::Var::from_tensor(x).unwrap();
        let y = f(var.as_tensor());
        let grads = y.backward().unwrap();
        let g = vec_f64(grads.get(var.as_tensor()).unwrap());
        let base = vec_f64(x);
        let shape = x.dims().to_vec();
        let mut worst = 0f64;
        for i in 0..base.len() {
            let mut p = base.clone();
            p[i] += h;
            let mut m = base.clone();
            m[i] -= h;
            let tp = Tensor::from_vec(p, shape.as_slice(), &Device::Cpu).unwrap();
            let tm = Tensor::from_vec(m, shape.as_slice(), &Device::Cpu).unwrap();
            let fp = f(&tp).to_scalar::<f64>().unwrap();
            let fm = f(&tm).to_scalar::<f64>().unwrap();
            let num = (fp - fm) / (2.0 * h);
            let err = (num - g[i]).abs() / g[i].abs().max(1.0);
            worst = worst.max(err);
        }
        worst
    }
}
