//! Weighting of the four task losses into one total: the paper's auxiliary network
//! ([`AuxNet`]), the code's variance weighting ([`Weighting::Kgc`]) or plain sums, with the
//! loss statistics (moving averages and variances) that feed them.
//!
//! The auxnet's variables are named `aux.fc0`, `aux.fc1`, `aux.out` (`AuxNet::new` adds the
//! `aux` prefix itself). Give it its own `VarMap`: a network checkpoint then holds the
//! network alone and the engine can load it without the auxnet; training saves both and
//! hands both maps' variables to its optimizer (the same Adam step, as the paper).

use std::fmt;
use std::str::FromStr;

use candle_core::{DType, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::layers::Linear;
use super::ops;
use super::{invalid, ModelError};

/// Decay of the moving averages, as the code's `ExponentialMovingAverage(0.9)`.
pub const EMA_DECAY: f32 = 0.9;
/// Floor of σ² in the KGC weighting: at σ² ≈ 0 (the first steps, or a loss that stopped
/// moving) the code's L/(2σ² + 1e-8) multiplies a loss by up to 5e7 and training explodes.
/// 1e-2 caps the multiplier at 50.
pub const KGC_VAR_FLOOR: f32 = 1e-2;

/// Moving averages and variances of the four task losses (per task; a task that is not
/// trained keeps zeros).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LossStats {
    ema: [f32; 4],
    var: [f32; 4],
    /// Number of updates.
    steps: u64,
    /// Updates that carried each task (its first value seeds its EMA).
    seen: [u64; 4],
}

impl LossStats {
    pub fn new() -> Self {
        Self::default()
    }

    /// Folds in one step's losses (None: task inactive this step). EMA first, then the
    /// variance as the EMA of (EMA − x)² with the updated EMA, as the code. Unlike the
    /// code's zero-initialised average, a task's first value seeds its EMA, so early
    /// variances are not dominated by the distance from 0.
    pub fn update(&mut self, losses: [Option<f32>; 4]) {
        for (k, l) in losses.iter().enumerate() {
            let Some(x) = *l else { continue };
            if !x.is_finite() {
                continue;
            }
            if self.seen[k] == 0 {
                self.ema[k] = x;
                self.var[k] = 0.0;
            } else {
                self.ema[k] = EMA_DECAY * self.ema[k] + (1.0 - EMA_DECAY) * x;
                let dev = self.ema[k] - x;
                self.var[k] = EMA_DECAY * self.var[k] + (1.0 - EMA_DECAY) * dev * dev;
            }
            self.seen[k] += 1;
        }
        self.steps += 1;
    }

    pub fn ema(&self) -> [f32; 4] {
        self.ema
    }

    pub fn var(&self) -> [f32; 4] {
        self.var
    }

    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The auxnet's input: [current losses (4), EMAs (4), variances (4)].
    pub fn as_input(&self, current: [f32; 4]) -> [f32; 12] {
        let mut out = [0f32; 12];
        out[..4].copy_from_slice(&current);
        out[4..8].copy_from_slice(&self.ema);
        out[8..].copy_from_slice(&self.var);
        out
    }
}

/// How the task losses are combined.
/// Serialised lowercase; read back through [`FromStr`], so any case the flag took reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase", try_from = "String")]
pub enum Weighting {
    /// The paper's auxiliary network, trained jointly.
    Aux,
    /// The code's Kendall-Gal-Cipolla-style weighting by the (non-learned) EMA variance.
    Kgc,
    /// Plain sum.
    Equal,
}

impl FromStr for Weighting {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Self, ModelError> {
        match s.to_ascii_lowercase().as_str() {
            "aux" => Ok(Weighting::Aux),
            "kgc" => Ok(Weighting::Kgc),
            "equal" => Ok(Weighting::Equal),
            _ => invalid(format!(
                "unknown weighting '{s}', expected aux, kgc or equal"
            )),
        }
    }
}

impl TryFrom<String> for Weighting {
    type Error = ModelError;
    fn try_from(s: String) -> Result<Self, ModelError> {
        s.parse()
    }
}

impl fmt::Display for Weighting {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Weighting::Aux => "aux",
            Weighting::Kgc => "kgc",
            Weighting::Equal => "equal",
        })
    }
}

/// Width of the auxnet's hidden layers (the paper's two layers of 64).
pub const AUX_HIDDEN: usize = 64;
const AUX_ALPHA: f64 = 0.02;

/// The paper's auxiliary network: 12 → 64 → 64 → 4, leaky ReLU (0.02) after each hidden
/// layer, output f = (|o| + 1e-6)/‖|o| + 1e-6‖₂ (one weight per task, unit norm). Its
/// variables are created as zeros under `aux.`: initialise them with
/// [`super::init_weights`] (He) like the network's.
#[derive(Debug, Clone)]
pub struct AuxNet {
    fc0: Linear,
    fc1: Linear,
    out: Linear,
}

impl AuxNet {
    pub fn new(vb: VarBuilder) -> Result<Self, ModelError> {
        let vb = vb.pp("aux");
        Ok(AuxNet {
            fc0: Linear::new(&vb.pp("fc0"), AUX_HIDDEN, 12)?,
            fc1: Linear::new(&vb.pp("fc1"), AUX_HIDDEN, AUX_HIDDEN)?,
            out: Linear::new(&vb.pp("out"), 4, AUX_HIDDEN)?,
        })
    }

    /// stats_input `[12]` (detached: built from numbers, see [`LossStats::as_input`]) →
    /// weights `[4]`, positive, unit L2 norm.
    pub fn weights(&self, stats_input: &Tensor) -> Result<Tensor, ModelError> {
        if stats_input.dims() != [12] {
            return invalid(format!(
                "auxnet input is {:?}, expected [12]",
                stats_input.dims()
            ));
        }
        let x = stats_input.to_dtype(self.fc0.w.dtype())?.reshape((1, 12))?;
        let h = ops::leaky_relu(&self.fc0.forward(&x)?, AUX_ALPHA)?;
        let h = ops::leaky_relu(&self.fc1.forward(&h)?, AUX_ALPHA)?;
        let o = (self.out.forward(&h)?.abs()? + 1e-6)?;
        let n = o.sqr()?.sum_all()?.sqrt()?;
        Ok(o.broadcast_div(&n)?.reshape(4)?)
    }
}

/// The total loss of the active tasks (`losses[k]` Some: scalar tensors) and the
/// multiplier each loss got (0 for inactive tasks), for logging.
///
/// - `Aux`: f = auxnet(stats.as_input(current losses)); total = Σ L_k/(f_k + 1e-6) +
///   ln(1 + f_k); the auxnet is trained by the same optimizer through this total.
/// - `Kgc`: σ²_k = max(EMA variance, [`KGC_VAR_FLOOR`]) as a constant; total = Σ
///   L_k/(2σ²_k) + ln(1 + σ²_k).
/// - `Equal`: Σ L_k.
pub fn combine(
    weighting: &Weighting,
    losses: &[Option<Tensor>; 4],
    aux: Option<&AuxNet>,
    stats: &LossStats,
) -> Result<(Tensor, [f32; 4]), ModelError> {
    let mut current = [0f32; 4];
    let mut first = None;
    for (k, l) in losses.iter().enumerate() {
        if let Some(l) = l {
            if l.elem_count() != 1 {
                return invalid(format!(
                    "loss of task {} is {:?}, not a scalar",
                    k + 1,
                    l.dims()
                ));
            }
            let l = l.reshape(())?;
            current[k] = l.to_dtype(DType::F32)?.to_scalar::<f32>()?;
            first.get_or_insert(l);
        }
    }
    let Some(first) = first else {
        return invalid("no task is active");
    };
    let (device, dtype) = (first.device().clone(), first.dtype());
    let mut used = [0f32; 4];
    let mut total = first.zeros_like()?;
    match weighting {
        Weighting::Equal => {
            for (k, l) in losses.iter().enumerate() {
                if let Some(l) = l {
                    total = (total + l.reshape(())?)?;
                    used[k] = 1.0;
                }
            }
        }
        Weighting::Kgc => {
            let var = stats.var();
            for (k, l) in losses.iter().enumerate() {
                if let Some(l) = l {
                    let s2 = var[k].max(KGC_VAR_FLOOR) as f64;
                    let m = 1.0 / (2.0 * s2);
                    total = (total + l.reshape(())?.affine(m, s2.ln_1p())?)?;
                    used[k] = m as f32;
                }
            }
        }
        Weighting::Aux => {
            let Some(aux) = aux else {
                return invalid("aux weighting needs the auxiliary network");
            };
            let input = Tensor::from_vec(stats.as_input(current).to_vec(), 12, &device)?;
            let f = aux.weights(&input)?.to_dtype(dtype)?;
            let fv = f.to_dtype(DType::F32)?.to_vec1::<f32>()?;
            for (k, l) in losses.iter().enumerate() {
                if let Some(l) = l {
                    let fk = f.narrow(0, k, 1)?.reshape(())?;
                    let fe = (&fk + 1e-6)?;
                    let term = ((l.reshape(())? / &fe)? + (fk + 1.0)?.log()?)?;
                    total = (total + term)?;
                    used[k] = 1.0 / (fv[k] + 1e-6);
                }
            }
        }
    }
    Ok((total, used))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::init_weights;
    use crate::model::test_util::vec_f64;
    use candle_core::{Device, Var};
    use candle_nn::VarMap;

    fn scalar(v: f32) -> Tensor {
        Tensor::new(v, &Device::Cpu).unwrap()
    }

    #[test]
    fn stats_follow_the_codes_ema_and_variance() {
        let mut s = LossStats::new();
        s.update([Some(1.0), None, Some(0.5), None]);
        assert_eq!(s.ema(), [1.0, 0.0, 0.5, 0.0]);
        s.update([Some(0.0), None, Some(0.5), None]);
        assert!((s.ema()[0] - 0.9).abs() < 1e-6);
        assert!((s.var()[0] - 0.1 * 0.81).abs() < 1e-6);
        assert_eq!(s.var()[2], 0.0);
        assert_eq!(s.steps(), 2);
        let i = s.as_input([0.1, 0.2, 0.3, 0.4]);
        assert_eq!(&i[..4], &[0.1, 0.2, 0.3, 0.4]);
        assert_eq!(i[4], s.ema()[0]);
        assert_eq!(i[8], s.var()[0]);
        let j = serde_json::to_string(&s).unwrap();
        assert_eq!(serde_json::from_str::<LossStats>(&j).unwrap(), s);
        assert_eq!("KGC".parse::<Weighting>().unwrap(), Weighting::Kgc);
        assert_eq!(Weighting::Aux.to_string(), "aux");
        assert!("sum".parse::<Weighting>().is_err());
    }

    #[test]
    fn equal_and_kgc_combine_by_their_formulas() {
        let losses = [
            Some(scalar(0.8)),
            None,
            Some(scalar(0.5)),
            Some(scalar(0.2)),
        ];
        let s = LossStats::new();
        let (t, w) = combine(&Weighting::Equal, &losses, None, &s).unwrap();
        assert!((t.to_scalar::<f32>().unwrap() - 1.5).abs() < 1e-6);
        assert_eq!(w, [1.0, 0.0, 1.0, 1.0]);

        let mut s = LossStats::new();
        s.update([Some(1.0), None, Some(0.5), Some(0.2)]);
        s.update([Some(0.0), None, Some(0.1), Some(0.2)]);
        let var = s.var();
        let (t, w) = combine(&Weighting::Kgc, &losses, None, &s).unwrap();
        let mut want = 0.0f64;
        for (k, l) in [(0usize, 0.8f64), (2, 0.5), (3, 0.2)] {
            let s2 = (var[k] as f64).max(1e-2);
            want += l / (2.0 * s2) + (1.0 + s2).ln();
            assert!((w[k] as f64 - 1.0 / (2.0 * s2)).abs() < 1e-3);
        }
        assert!(var[3] == 0.0 && w[3] == 50.0, "the floor");
        assert!((t.to_scalar::<f32>().unwrap() as f64 - want).abs() < 1e-4);
        assert!(combine(&Weighting::Equal, &[None, None, None, None], None, &s).is_err());
        assert!(combine(&Weighting::Aux, &losses, None, &s).is_err());
    }

    #[test]
    fn auxnet_matches_a_hand_computation_and_its_gradient_checks() {
        let vm = VarMap::new();
        let aux = AuxNet::new(VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu)).unwrap();
        init_weights(&vm, 3).unwrap();
        let mut names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        names.sort();
        assert_eq!(
            names,
            [
                "aux.fc0.bias",
                "aux.fc0.weight",
                "aux.fc1.bias",
                "aux.fc1.weight",
                "aux.out.bias",
                "aux.out.weight"
            ]
        );
        let get = |n: &str| vec_f64(vm.data().lock().unwrap()[n].as_tensor());
        let mut s = LossStats::new();
        s.update([Some(0.9), Some(0.7), Some(0.6), Some(0.3)]);
        s.update([Some(0.8), Some(0.6), Some(0.65), Some(0.25)]);
        // Inactive tasks enter the auxnet as 0, as `combine` does.
        let cur = [0.85f32, 0.0, 0.6, 0.2];
        let input: Vec<f64> = s.as_input(cur).iter().map(|&x| x as f64).collect();
        let dense = |x: &[f64], w: &[f64], b: &[f64], lrelu: bool| -> Vec<f64> {
            (0..b.len())
                .map(|o| {
                    let v = b[o] + (0..x.len()).map(|i| w[o * x.len() + i] * x[i]).sum::<f64>();
                    if lrelu {
                        v.max(0.02 * v)
                    } else {
                        v
                    }
                })
                .collect()
        };
        let h = dense(&input, &get("aux.fc0.weight"), &get("aux.fc0.bias"), true);
        let h = dense(&h, &get("aux.fc1.weight"), &get("aux.fc1.bias"), true);
        let o: Vec<f64> = dense(&h, &get("aux.out.weight"), &get("aux.out.bias"), false)
            .iter()
            .map(|v| v.abs() + 1e-6)
            .collect();
        let n = o.iter().map(|v| v * v).sum::<f64>().sqrt();
        let f: Vec<f64> = o.iter().map(|v| v / n).collect();
        let got = vec_f64(
            &aux.weights(&Tensor::from_vec(input.clone(), 12, &Device::Cpu).unwrap())
                .unwrap(),
        );
        for k in 0..4 {
            assert!((got[k] - f[k]).abs() < 1e-9);
        }
        let ls = [Some(0.85f64), None, Some(0.6), Some(0.2)];
        let losses = ls.map(|l| l.map(|v| Tensor::new(v, &Device::Cpu).unwrap()));
        let (t, w) = combine(&Weighting::Aux, &losses, Some(&aux), &s).unwrap();
        let want: f64 = ls
            .iter()
            .enumerate()
            .filter_map(|(k, l)| l.map(|l| l / (f[k] + 1e-6) + (1.0 + f[k]).ln()))
            .sum();
        assert!((t.to_scalar::<f64>().unwrap() - want).abs() < 1e-6);
        assert_eq!(w[1], 0.0);
        assert!((w[0] as f64 - 1.0 / (f[0] + 1e-6)).abs() < 1e-3);

        // The total is differentiable in the losses and in the auxnet's weights.
        let l1 = Var::new(0.85f64, &Device::Cpu).unwrap();
        let losses = [Some(l1.as_tensor().clone()), None, None, None];
        let (t, used) = combine(&Weighting::Aux, &losses, Some(&aux), &s).unwrap();
        let g = t.backward().unwrap();
        let dl = g.get(l1.as_tensor()).unwrap().to_scalar::<f64>().unwrap();
        // The auxnet's input is detached, so ∂total/∂L₁ is exactly the reported weight.
        assert!(
            (dl - used[0] as f64).abs() < 1e-5 * dl.abs(),
            "{dl} {}",
            used[0]
        );
        let w_out = vm.data().lock().unwrap()["aux.out.weight"]
            .as_tensor()
            .clone();
        assert!(g.get(&w_out).is_some());
        // Finite differences through the auxnet: perturb its output layer's weights.
        let fc1_vars = vm.data().lock().unwrap()["aux.out.weight"].clone();
        let base = fc1_vars.as_tensor().copy().unwrap();
        fc1_vars.set(&base).unwrap();
        let (t, _) = combine(&Weighting::Aux, &losses, Some(&aux), &s).unwrap();
        let g = t.backward().unwrap();
        let analytic = vec_f64(g.get(fc1_vars.as_tensor()).unwrap());
        let bv = vec_f64(&base);
        let total_at = |i: usize, d: f64| {
            let mut v = bv.clone();
            v[i] += d;
            fc1_vars
                .set(&Tensor::from_vec(v, base.dims(), &Device::Cpu).unwrap())
                .unwrap();
            let losses = [
                Some(Tensor::new(0.85f64, &Device::Cpu).unwrap()),
                None,
                None,
                None,
            ];
            combine(&Weighting::Aux, &losses, Some(&aux), &s)
                .unwrap()
                .0
                .to_scalar::<f64>()
                .unwrap()
        };
        for i in (0..bv.len()).step_by(17) {
            let num = (total_at(i, 1e-6) - total_at(i, -1e-6)) / 2e-6;
            assert!(
                (num - analytic[i]).abs() < 1e-5 * analytic[i].abs().max(1.0),
                "{i}: {num} {}",
                analytic[i]
            );
        }
        fc1_vars.set(&base).unwrap();
    }
}
