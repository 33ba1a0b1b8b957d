//! Adam whose whole state (step count and both moments of every variable) can be written
//! into a checkpoint and read back, so that a resumed run continues exactly where it
//! stopped. candle's AdamW keeps its moments private and cannot be saved.

use std::collections::{BTreeMap, HashMap};

use candle_core::{backprop::GradStore, Device, Tensor, Var};
use serde::{Deserialize, Serialize};

use super::TrainError;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AdamParams {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl AdamParams {
    /// The paper's settings with the given learning rate (β = 0.9/0.999, ε = 1e-8).
    pub fn with_lr(lr: f64) -> Self {
        Self {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// Variables by checkpoint name, in name order so every run updates them in one order.
pub type NamedVars = BTreeMap<String, Var>;

pub struct Adam {
    pub params: AdamParams,
    pub step: u64,
    m: BTreeMap<String, Tensor>,
    v: BTreeMap<String, Tensor>,
}

impl Adam {
    pub fn new(params: AdamParams) -> Self {
        Self {
            params,
            step: 0,
            m: BTreeMap::new(),
            v: BTreeMap::new(),
        }
    }

    /// One update of every variable that has a gradient.
    pub fn step(&mut self, vars: &NamedVars, grads: &GradStore) -> Result<(), TrainError> {
        self.step += 1;
        let p = self.params;
        let t = self.step as i32;
        let bc1 = 1.0 - p.beta1.powi(t);
        let bc2 = 1.0 - p.beta2.powi(t);
        // lr·m̂/(√v̂+ε) with the bias corrections folded into two scalars.
        let step_size = p.lr / bc1;
        for (name, var) in vars {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let g = g.detach();
            let m = match self.m.get(name) {
                Some(m) => ((m * p.beta1)? + (&g * (1.0 - p.beta1))?)?,
                None => (&g * (1.0 - p.beta1))?,
            };
            let g2 = g.sqr()?;
            let v = match self.v.get(name) {
                Some(v) => ((v * p.beta2)? + (&g2 * (1.0 - p.beta2))?)?,
                None => (&g2 * (1.0 - p.beta2))?,
            };
            let denom = ((&v / bc2)?.sqrt()? + p.eps)?;
            let update = ((&m / &denom)? * step_size)?;
            var.set(&(var.as_tensor() - update)?)?;
            self.m.insert(name.clone(), m);
            self.v.insert(name.clone(), v);
        }
        Ok(())
    }

    /// The moments as named tensors (`m.NAME`, `v.NAME`) for a safetensors file.
    pub fn state_tensors(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for (k, t) in &self.m {
            out.insert(format!("m.{k}"), t.clone());
        }
        for (k, t) in &self.v {
            out.insert(format!("v.{k}"), t.clone());
        }
        out
    }

    /// Restores from [`Adam::state_tensors`]; every moment must name a known variable with
    /// its shape.
    pub fn restore(
        params: AdamParams,
        step: u64,
        tensors: HashMap<String, Tensor>,
        vars: &NamedVars,
        device: &Device,
    ) -> Result<Self, TrainError> {
        let mut adam = Self::new(params);
        adam.step = step;
        for (k, t) in tensors {
            let (kind, name) = k
                .split_once('.')
                .ok_or_else(|| TrainError::Checkpoint(format!("bad optimizer entry {k:?}")))?;
            let var = vars.get(name).ok_or_else(|| {
                TrainError::Checkpoint(format!("optimizer state names an unknown variable {name}"))
            })?;
            if t.dims() != var.dims() {
                return Err(TrainError::Checkpoint(format!(
                    "optimizer state for {name} has shape {:?}, expected {:?}",
                    t.dims(),
                    var.dims()
                )));
            }
            let t = t.to_device(device)?;
            match kind {
                "m" => adam.m.insert(name.to_string(), t),
                "v" => adam.v.insert(name.to_string(), t),
                _ => return Err(TrainError::Checkpoint(format!("bad optimizer entry {k:?}"))),
            };
        }
        Ok(adam)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_a_hand_computed_adam_step() {
        let dev = Device::Cpu;
        let x = Var::from_vec(vec![1.0f32, -2.0], 2, &dev).unwrap();
        let mut vars = NamedVars::new();
        vars.insert("x".into(), x.clone());
        let mut adam = Adam::new(AdamParams::with_lr(0.1));
        // loss = sum(x^2): grad = 2x.
        let mut expect = [1.0f64, -2.0];
        let (mut m, mut v) = ([0.0f64; 2], [0.0f64; 2]);
        for t in 1..=3 {
            let loss = x.as_tensor().sqr().unwrap().sum_all().unwrap();
            let grads = loss.backward().unwrap();
            adam.step(&vars, &grads).unwrap();
            for i in 0..2 {
                let g = 2.0 * expect[i];
                m[i] = 0.9 * m[i] + 0.1 * g;
                v[i] = 0.999 * v[i] + 0.001 * g * g;
                let mh = m[i] / (1.0 - 0.9f64.powi(t));
                let vh = v[i] / (1.0 - 0.999f64.powi(t));
                expect[i] -= 0.1 * mh / (vh.sqrt() + 1e-8);
            }
        }
        let got = x.as_tensor().to_vec1::<f32>().unwrap();
        for i in 0..2 {
            assert!(
                (got[i] as f64 - expect[i]).abs() < 1e-5,
                "{got:?} {expect:?}"
            );
        }
    }

    #[test]
    fn saved_state_resumes_exactly() {
        let dev = Device::Cpu;
        let run = |split: Option<usize>| {
            let x = Var::from_vec(vec![0.5f32, 1.5, -1.0], 3, &dev).unwrap();
            let mut vars = NamedVars::new();
            vars.insert("x".into(), x.clone());
            let mut adam = Adam::new(AdamParams::with_lr(0.05));
            for i in 0..6 {
                if Some(i) == split {
                    let st = adam.state_tensors();
                    adam = Adam::restore(adam.params, adam.step, st, &vars, &dev).unwrap();
                }
                let loss = (x.as_tensor().sqr().unwrap().sum_all().unwrap()
                    + x.as_tensor().sum_all().unwrap())
                .unwrap();
                adam.step(&vars, &loss.backward().unwrap()).unwrap();
            }
            x.as_tensor().to_vec1::<f32>().unwrap()
        };
        assert_eq!(run(None), run(Some(3)));
    }
}
