//! Weight (de)serialisation as safetensors bytes. Files, temp-file-and-rename and hashes
//! are the caller's: this module only turns a `VarMap` into bytes and back, checking that a
//! checkpoint fits the network exactly before a single variable is changed.

use candle_core::{DType, Tensor};
use candle_nn::VarMap;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use super::{invalid, ModelError};

fn sorted_vars(varmap: &VarMap) -> Result<Vec<(String, candle_core::Var)>, ModelError> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| ModelError::Invalid("variable map lock poisoned".into()))?;
    let mut v: Vec<_> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(v)
}

/// All variables as f32 safetensors, in sorted name order (so equal weights give equal
/// bytes).
pub fn to_safetensors(varmap: &VarMap) -> Result<Vec<u8>, ModelError> {
    let vars = sorted_vars(varmap)?;
    let mut buffers = Vec::with_capacity(vars.len());
    for (name, var) in &vars {
        let vals = var
            .as_tensor()
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let bytes: Vec<u8> = vals.iter().flat_map(|x| x.to_le_bytes()).collect();
        buffers.push((name.clone(), var.dims().to_vec(), bytes));
    }
    let views = buffers
        .iter()
        .map(|(n, shape, bytes)| {
            TensorView::new(Dtype::F32, shape.clone(), bytes)
                .map(|v| (n.clone(), v))
                .map_err(|e| ModelError::Invalid(format!("cannot serialise {n}: {e}")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    safetensors::tensor::serialize(views, None)
        .map_err(|e| ModelError::Invalid(format!("cannot serialise weights: {e}")))
}

/// Loads `bytes` into the existing variables of `varmap` (build the network first). Every
/// expected variable must be present with the same shape, as f32, with finite values, and
/// nothing else may be in the file; otherwise a [`ModelError::Invalid`] names the first
/// problem ("missing stack3.conv1.weight", "shape of X is [..], expected [..]",
/// "X contains NaN", "unexpected variable X") and no variable is changed.
pub fn load_safetensors(varmap: &VarMap, bytes: &[u8]) -> Result<(), ModelError> {
    let st = SafeTensors::deserialize(bytes)
        .map_err(|e| ModelError::Invalid(format!("not a safetensors weights file: {e}")))?;
    let vars = sorted_vars(varmap)?;
    let mut values = Vec::with_capacity(vars.len());
    for (name, var) in &vars {
        let view = st
            .tensor(name)
            .map_err(|_| ModelError::Invalid(format!("missing {name}")))?;
        if view.shape() != var.dims() {
            return invalid(format!(
                "shape of {name} is {:?}, expected {:?}",
                view.shape(),
                var.dims()
            ));
        }
        if view.dtype() != Dtype::F32 {
            return invalid(format!("{name} is {:?}, expected F32", view.dtype()));
        }
        let data: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        if let Some(bad) = data.iter().find(|x| !x.is_finite()) {
            let what = if bad.is_nan() { "NaN" } else { "Inf" };
            return invalid(format!("{name} contains {what}"));
        }
        let t = Tensor::from_vec(data, view.shape(), var.device())?.to_dtype(var.dtype())?;
        values.push(t);
    }
    let mut names: Vec<String> = st.names().into_iter().map(String::from).collect();
    names.sort();
    if let Some(extra) = names.iter().find(|n| {
        vars.binary_search_by(|(k, _)| k.as_str().cmp(n.as_str()))
            .is_err()
    }) {
        return invalid(format!("unexpected variable {extra} in the weights"));
    }
    for ((_, var), t) in vars.iter().zip(values) {
        var.set(&t)?;
    }
    Ok(())
}

/// Number of scalar parameters in `varmap`.
pub fn parameter_count(varmap: &VarMap) -> usize {
    varmap.all_vars().iter().map(|v| v.elem_count()).sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::net::{init_weights, OneShotNet};
    use crate::model::preset::{Channels, ModelConfig, Preset};
    use crate::model::test_util::vec_f64;
    use candle_core::Device;
    use candle_nn::VarBuilder;

    fn tiny(seed: u64) -> VarMap {
        let vm = VarMap::new();
        let cfg = ModelConfig {
            preset: Preset::tiny(),
            channels: Channels::Rgb,
        };
        OneShotNet::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
        init_weights(&vm, seed).unwrap();
        vm
    }

    fn snapshot(vm: &VarMap) -> Vec<(String, Vec<f64>)> {
        sorted_vars(vm)
            .unwrap()
            .into_iter()
            .map(|(n, v)| (n, vec_f64(v.as_tensor())))
            .collect()
    }

    /// Rewrites the safetensors of `vm` with `f` applied to the (name, shape, data) list.
    fn doctored(vm: &VarMap, f: impl Fn(&mut Vec<(String, Vec<usize>, Vec<f32>)>)) -> Vec<u8> {
        let mut list: Vec<_> = sorted_vars(vm)
            .unwrap()
            .into_iter()
            .map(|(n, v)| {
                let d = v
                    .as_tensor()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap();
                (n, v.dims().to_vec(), d)
            })
            .collect();
        f(&mut list);
        let bytes: Vec<Vec<u8>> = list
            .iter()
            .map(|(_, _, d)| d.iter().flat_map(|x| x.to_le_bytes()).collect())
            .collect();
        let views: Vec<_> = list
            .iter()
            .zip(&bytes)
            .map(|((n, s, _), b)| {
                (
                    n.clone(),
                    TensorView::new(Dtype::F32, s.clone(), b).unwrap(),
                )
            })
            .collect();
        safetensors::tensor::serialize(views, None).unwrap()
    }

    #[test]
    fn round_trip_is_exact_and_deterministic() {
        let a = tiny(1);
        let bytes = to_safetensors(&a).unwrap();
        assert_eq!(bytes, to_safetensors(&a).unwrap());
        let b = tiny(2);
        assert_ne!(snapshot(&a), snapshot(&b));
        load_safetensors(&b, &bytes).unwrap();
        assert_eq!(snapshot(&a), snapshot(&b));
        assert_eq!(
            parameter_count(&a),
            Preset::tiny().parameter_count(Channels::Rgb)
        );
    }

    #[test]
    fn bad_checkpoints_name_the_first_problem_and_change_nothing() {
        let a = tiny(1);
        let b = tiny(2);
        let before = snapshot(&b);
        let err = |bytes: Vec<u8>| load_safetensors(&b, &bytes).unwrap_err().to_string();

        let e = err(doctored(&a, |l| {
            l.retain(|(n, _, _)| n != "stack3.conv1.weight")
        }));
        assert_eq!(e, "missing stack3.conv1.weight");
        let e = err(doctored(&a, |l| {
            let x = l
                .iter_mut()
                .find(|(n, _, _)| n == "stack2.conv0.bias")
                .unwrap();
            x.1 = vec![2, 2];
        }));
        assert_eq!(e, "shape of stack2.conv0.bias is [2, 2], expected [4]");
        let e = err(doctored(&a, |l| {
            let x = l
                .iter_mut()
                .find(|(n, _, _)| n == "decoder.decv3.weight")
                .unwrap();
            x.2[5] = f32::NAN;
        }));
        assert_eq!(e, "decoder.decv3.weight contains NaN");
        let e = err(doctored(&a, |l| {
            l[0].2[0] = f32::INFINITY;
        }));
        assert!(e.ends_with("contains Inf"), "{e}");
        let e = err(doctored(&a, |l| {
            l.push(("aux.fc0.weight".into(), vec![1], vec![0.0]))
        }));
        assert_eq!(e, "unexpected variable aux.fc0.weight in the weights");
        let e = err(b"garbage".to_vec());
        assert!(e.starts_with("not a safetensors"), "{e}");
        assert_eq!(
            snapshot(&b),
            before,
            "a failed load must not change the weights"
        );
    }
}
