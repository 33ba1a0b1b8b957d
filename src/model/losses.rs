//! The losses of the four tasks and the pickup-point metric, as pure differentiable tensor
//! functions (any float dtype, any device), plus the set of active tasks.
//!
//! - Tasks 1-3: [`soft_iou_loss`] of a belief map against a circle mask (which map and
//!   which mask is the training loop's business: T1 gated haystack vs the needle class,
//!   T2 ungated haystack vs all parts, T3 the needle image gated by its own vector).
//! - Task 4: [`vector_spread_loss`], the paper's arccos/π form (not the code's squared one).
//! - [`similarity_loss`] (not the paper's; `--similarity-loss`): the similarity gate's
//!   cosine map against the Task 1 mask, a balanced binary cross-entropy.
//! - Pickup: [`pickup_points`] / [`pickup_distance`], the belief map's weighted centroid.

use std::fmt;
use std::str::FromStr;

use candle_core::{bail, DType, Result, Tensor};
use serde::{Deserialize, Serialize};

use super::ModelError;

fn check_map(name: &str, t: &Tensor) -> Result<(usize, usize, usize)> {
    match t.dims() {
        &[b, 1, h, w] if b > 0 && h > 0 && w > 0 => Ok((b, h, w)),
        d => bail!("{name} is {d:?}, expected [B, 1, H, W]"),
    }
}

/// Per-image min-max normalisation (the code's `normalizeWeights`): x `[B, 1, H, W]` →
/// (x − min)/(max − min + 1e-6) per image, in [0, 1). A constant map gives zeros (the code
/// gave NaN, then 1), never NaN.
pub fn min_max_normalize(x: &Tensor) -> Result<Tensor> {
    let (b, _, _) = check_map("belief map", x)?;
    let flat = x.reshape((b, ()))?;
    let lo = flat.min_keepdim(1)?;
    let hi = flat.max_keepdim(1)?;
    let range = ((hi - &lo)? + 1e-6)?;
    flat.broadcast_sub(&lo)?
        .broadcast_div(&range)?
        .reshape(x.shape())
}

/// Batch-pooled soft IoU loss, as the code's `ioULoss`: pred, target `[B, 1, H, W]` in 0..1,
/// I = Σ p·t, U = Σ (p + t − p·t) over the whole batch, loss = 1 − (I + ε)/(U + ε), ε = 1e-6
/// (so an empty prediction of an empty target is 0, not 0/0). A scalar.
pub fn soft_iou_loss(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    check_map("prediction", pred)?;
    if pred.dims() != target.dims() {
        bail!(
            "target is {:?}, prediction {:?}",
            target.dims(),
            pred.dims()
        )
    }
    let pt = (pred * target)?;
    let i = pt.sum_all()?;
    let u = ((pred + target)? - &pt)?.sum_all()?;
    let ratio = ((i + 1e-6)? / (u + 1e-6)?)?;
    ratio.affine(-1.0, 1.0)
}

/// The similarity loss's sharpness: cos − 0.5 is scaled by this before the sigmoid, so a
/// cosine of 0.5 is the boundary and ±0.3 around it reaches p ≈ 0.05 / 0.95.
pub const SIMILARITY_TAU: f64 = 10.0;
/// A cell of the cosine map is a positive when at least this share of its pixels is mask.
pub const SIMILARITY_POSITIVE: f32 = 0.5;

/// The mask's share of each `cell`×`cell` block, mask `[B, 1, H, W]` → `[B, 1, ⌈H/cell⌉,
/// ⌈W/cell⌉]`, blocks from the top left as the TF SAME pools make them (a block cut by the
/// bottom or right edge averages over its pixels inside the image). Not differentiated.
pub fn area_downsample(mask: &Tensor, cell: usize) -> Result<Tensor> {
    let (b, h, w) = check_map("mask", mask)?;
    if cell == 0 {
        bail!("cell size 0")
    }
    let (oh, ow) = (h.div_ceil(cell), w.div_ceil(cell));
    let block_sums = |t: &Tensor| -> Result<Tensor> {
        t.pad_with_zeros(2, 0, oh * cell - h)?
            .pad_with_zeros(3, 0, ow * cell - w)?
            .reshape((b, 1, oh, cell, ow, cell))?
            .sum(5)?
            .sum(3)
    };
    let mask = mask.detach();
    block_sums(&mask)? / block_sums(&mask.ones_like()?)?
}

/// The similarity loss (`needle train --similarity-loss`): cos `[B, 1, h, w]` the raw cosine
/// map of the gated haystack pass (cells of `cell` input pixels), mask `[B, 1, H, W]` the
/// Task 1 target at input size. A cell is a positive when the mask covers at least
/// [`SIMILARITY_POSITIVE`] of it ([`area_downsample`]), else a negative. With
/// p = sigmoid(τ·(cos − 0.5)), τ = [`SIMILARITY_TAU`], per haystack: ½ (mean over positive
/// cells of −log p + mean over negative cells of −log(1 − p)); a haystack without a positive
/// (or without a negative) cell takes the other mean alone. Then the mean over the batch.
/// A scalar.
pub fn similarity_loss(cos: &Tensor, mask: &Tensor, cell: usize) -> Result<Tensor> {
    let (b, h, w) = check_map("cosine map", cos)?;
    let (mb, mh, mw) = check_map("mask", mask)?;
    if mb != b || mh.div_ceil(cell.max(1)) != h || mw.div_ceil(cell.max(1)) != w {
        bail!(
            "mask {:?} with cells of {cell} px does not match the cosine map {:?}",
            mask.dims(),
            cos.dims()
        )
    }
    // A hard split, not the share as a soft target: the balancing needs each cell in one
    // set, and a soft target's cross-entropy never reaches 0 on the edge cells, so the
    // logged value would not show how well the parts are told apart.
    let share = area_downsample(mask, cell)?
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let n = h * w;
    let (mut pos_w, mut neg_w) = (vec![0f32; b * n], vec![0f32; b * n]);
    for i in 0..b {
        let cells = &share[i * n..(i + 1) * n];
        let npos = cells.iter().filter(|&&s| s >= SIMILARITY_POSITIVE).count();
        let nneg = n - npos;
        // Each set's cells share weight 1 (their mean), halved when both sets are present.
        let half = if npos > 0 && nneg > 0 { 0.5 } else { 1.0 };
        for (j, &s) in cells.iter().enumerate() {
            if s >= SIMILARITY_POSITIVE {
                pos_w[i * n + j] = half / npos as f32;
            } else {
                neg_w[i * n + j] = half / nneg as f32;
            }
        }
    }
    let dev = cos.device();
    let pos_w = Tensor::from_vec(pos_w, cos.shape(), dev)?.to_dtype(cos.dtype())?;
    let neg_w = Tensor::from_vec(neg_w, cos.shape(), dev)?.to_dtype(cos.dtype())?;
    // −log p = softplus(−z), −log(1 − p) = softplus(z); |z| ≤ 15 here, so exp cannot
    // overflow.
    let z = cos.affine(SIMILARITY_TAU, -0.5 * SIMILARITY_TAU)?;
    let softplus = |t: &Tensor| -> Result<Tensor> { (t.exp()? + 1.0)?.log() };
    let pos = (softplus(&z.neg()?)? * pos_w)?.sum_all()?;
    let neg = (softplus(&z)? * neg_w)?.sum_all()?;
    (pos + neg)? / b as f64
}

/// Coefficients of Abramowitz & Stegun 4.4.46: acos(x) = √(1 − x)·Σ aₖxᵏ on 0 ≤ x ≤ 1,
/// |error| ≤ 2e-8.
const ACOS_COEFFS: [f64; 8] = [
    1.570_796_305_0,
    -0.214_598_801_6,
    0.088_978_987_4,
    -0.050_174_304_6,
    0.030_891_881_0,
    -0.017_088_125_6,
    0.006_670_090_1,
    -0.001_262_491_1,
];

/// Clamp applied before [`acos`]: its derivative is infinite at ±1.
pub const ACOS_CLAMP: f64 = 1.0 - 1e-6;

/// arccos from candle primitives (candle has none), elementwise, differentiable: the input
/// is clamped to ±(1 − 1e-6), then A&S 4.4.46 on |x| and acos(x) = π − acos(−x) for x < 0.
/// Accurate to about 1e-7 in f64 (the polynomial's 2e-8 plus rounding), ~3e-7 in f32.
pub fn acos(x: &Tensor) -> Result<Tensor> {
    let x = x.clamp(-ACOS_CLAMP, ACOS_CLAMP)?;
    let a = x.abs()?;
    let mut poly = a.affine(ACOS_COEFFS[7], ACOS_COEFFS[6])?;
    for &c in ACOS_COEFFS[..6].iter().rev() {
        poly = (poly * &a)?.affine(1.0, c)?;
    }
    let r = (a.affine(-1.0, 1.0)?.sqrt()? * poly)?;
    let neg = r.affine(-1.0, std::f64::consts::PI)?;
    x.ge(&x.zeros_like()?)?.where_cond(&r, &neg)
}

/// The paper's vector spread loss (eq. 2-3): v `[B, V]` needle vectors, `classes[i]` the
/// class of row i. cos_ij = vᵢ·vⱼ/(‖vᵢ‖‖vⱼ‖), d_ij = acos(cos_ij)/π; D_ij = d_ij for the same
/// class and 1 − d_ij otherwise; loss = Σ D_ij / B² (the diagonal included: with the clamp
/// its d is ~4.5e-4). A scalar.
pub fn vector_spread_loss(v: &Tensor, classes: &[u32]) -> Result<Tensor> {
    let (b, _) = v.dims2()?;
    if classes.len() != b {
        bail!("{} classes for {b} vectors", classes.len())
    }
    let n = super::ops::l2_normalize(v)?;
    let cos = n.matmul(&n.t()?)?;
    let d = (acos(&cos)? / std::f64::consts::PI)?;
    let same: Vec<f32> = classes
        .iter()
        .flat_map(|ci| {
            classes
                .iter()
                .map(move |cj| if ci == cj { 1.0 } else { 0.0 })
        })
        .collect();
    let same = Tensor::from_vec(same, (b, b), v.device())?.to_dtype(v.dtype())?;
    // D = same·d + (1 − same)·(1 − d) = (1 − same) + d·(2·same − 1)
    let dd = (same.affine(-1.0, 1.0)? + (d * same.affine(2.0, -1.0)?)?)?;
    dd.mean_all()
}

/// Pixel-coordinate grids `[1, 1, H, W]` of x and y (0-based pixel centres).
fn grids(h: usize, w: usize, like: &Tensor) -> Result<(Tensor, Tensor)> {
    let dev = like.device();
    let xs = Tensor::arange(0u32, w as u32, dev)?
        .to_dtype(like.dtype())?
        .reshape((1, 1, 1, w))?
        .broadcast_as((1, 1, h, w))?;
    let ys = Tensor::arange(0u32, h as u32, dev)?
        .to_dtype(like.dtype())?
        .reshape((1, 1, h, 1))?
        .broadcast_as((1, 1, h, w))?;
    Ok((xs, ys))
}

/// Pickup points: the belief map's weighted centroid, pred `[B, 1, H, W]` (≥ 0) →
/// `[B, 2]` as (x, y) in 0-based pixel coordinates (pixel centres at integers, as the
/// labels; the code's +1 is not copied): x = Σ p·x / (Σ p + 1e-12), so an all-zero map
/// gives (0, 0) instead of NaN.
pub fn pickup_points(pred: &Tensor) -> Result<Tensor> {
    let (b, h, w) = check_map("prediction", pred)?;
    let (xs, ys) = grids(h, w, pred)?;
    let mass = (pred.reshape((b, ()))?.sum_keepdim(1)? + 1e-12)?;
    let sx = pred.broadcast_mul(&xs)?.reshape((b, ()))?.sum_keepdim(1)?;
    let sy = pred.broadcast_mul(&ys)?.reshape((b, ()))?.sum_keepdim(1)?;
    Tensor::cat(&[sx.broadcast_div(&mass)?, sy.broadcast_div(&mass)?], 1)
}

/// Euclidean distance in pixels between each map's pickup point and `points` `[B, 2]`
/// (x, y) → `[B]`; √(d² + 1e-12) keeps the gradient finite at 0.
pub fn pickup_distance(pred: &Tensor, points: &Tensor) -> Result<Tensor> {
    let p = pickup_points(pred)?;
    if p.dims() != points.dims() {
        bail!("points are {:?}, expected {:?}", points.dims(), p.dims())
    }
    let diff = (p - points.to_dtype(pred.dtype())?)?;
    (diff.sqr()?.sum(1)? + 1e-12)?.sqrt()
}

/// Which of the four tasks are trained: `--tasks 1`, `1-3`, `1-4`, `1,2,4`. Serialised as
/// that text (its canonical form), so stored settings read as they were written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct TaskSet {
    pub t1: bool,
    pub t2: bool,
    pub t3: bool,
    pub t4: bool,
}

impl TaskSet {
    pub fn as_array(&self) -> [bool; 4] {
        [self.t1, self.t2, self.t3, self.t4]
    }

    pub fn from_array(a: [bool; 4]) -> Self {
        TaskSet {
            t1: a[0],
            t2: a[1],
            t3: a[2],
            t4: a[3],
        }
    }

    /// Is task `k` (1-based) active?
    pub fn has(&self, k: usize) -> bool {
        (1..=4).contains(&k) && self.as_array()[k - 1]
    }
}

impl Default for TaskSet {
    fn default() -> Self {
        Self::from_array([true; 4])
    }
}

impl FromStr for TaskSet {
    type Err = ModelError;
    fn from_str(s: &str) -> std::result::Result<Self, ModelError> {
        let bad = || {
            ModelError::Invalid(format!(
                "bad task list '{s}': use e.g. 1, 1-3, 1-4 or 1,2,4"
            ))
        };
        let task = |t: &str| match t.trim().parse::<usize>() {
            Ok(k @ 1..=4) => Ok(k),
            _ => Err(bad()),
        };
        let mut a = [false; 4];
        for part in s.split(',') {
            let (lo, hi) = match part.split_once('-') {
                Some((lo, hi)) => (task(lo)?, task(hi)?),
                None => (task(part)?, task(part)?),
            };
            if lo > hi {
                return Err(bad());
            }
            a[lo - 1..hi].iter_mut().for_each(|t| *t = true);
        }
        Ok(Self::from_array(a))
    }
}

impl TryFrom<String> for TaskSet {
    type Error = ModelError;
    fn try_from(s: String) -> std::result::Result<Self, ModelError> {
        s.parse()
    }
}

impl From<TaskSet> for String {
    fn from(t: TaskSet) -> String {
        t.to_string()
    }
}

impl fmt::Display for TaskSet {
    /// Canonical: one contiguous run of two or more as `a-b`, else a comma list.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let ks: Vec<usize> = (1..=4).filter(|&k| self.has(k)).collect();
        let contiguous = ks.windows(2).all(|w| w[1] == w[0] + 1);
        if ks.len() >= 2 && contiguous {
            write!(f, "{}-{}", ks[0], ks[ks.len() - 1])
        } else {
            let s: Vec<String> = ks.iter().map(|k| k.to_string()).collect();
            f.write_str(&s.join(","))
        }
    }
}

/// Convenience for tests and callers that hold an f32 map: a `[B, 1, H, W]` tensor.
pub fn map_tensor(
    data: Vec<f32>,
    b: usize,
    h: usize,
    w: usize,
    dev: &candle_core::Device,
) -> Result<Tensor> {
    Tensor::from_vec(data, (b, 1, h, w), dev)?.to_dtype(DType::F32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_util::{grad_check, uniform, vec_f64};
    use candle_core::Device;

    #[test]
    fn soft_iou_matches_a_loop_and_pools_the_batch() {
        let p = uniform(&[3, 1, 4, 5], 0.0, 1.0, 1, DType::F32);
        let t = uniform(&[3, 1, 4, 5], 0.0, 1.0, 2, DType::F32)
            .ge(0.6)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap();
        let (pv, tv) = (vec_f64(&p), vec_f64(&t));
        let (mut i, mut u) = (0.0, 0.0);
        for k in 0..pv.len() {
            i += pv[k] * tv[k];
            u += pv[k] + tv[k] - pv[k] * tv[k];
        }
        let want = 1.0 - (i + 1e-6) / (u + 1e-6);
        let got = soft_iou_loss(&p, &t).unwrap().to_scalar::<f32>().unwrap() as f64;
        assert!((got - want).abs() < 1e-5, "{got} {want}");
        // Pooled, not the mean of per-image losses.
        let per: f64 = (0..3)
            .map(|b| {
                let r = b * 20..(b + 1) * 20;
                let i: f64 = r.clone().map(|k| pv[k] * tv[k]).sum();
                let u: f64 = r.map(|k| pv[k] + tv[k] - pv[k] * tv[k]).sum();
                1.0 - i / u
            })
            .sum::<f64>()
            / 3.0;
        assert!((per - want).abs() > 1e-4);
        let z = Tensor::zeros((1, 1, 2, 2), DType::F32, &Device::Cpu).unwrap();
        assert_eq!(
            soft_iou_loss(&z, &z).unwrap().to_scalar::<f32>().unwrap(),
            0.0
        );
        assert!(soft_iou_loss(&p, &z).is_err());
    }

    #[test]
    fn soft_iou_gradient_matches_finite_differences() {
        let p = uniform(&[2, 1, 3, 3], 0.05, 0.95, 3, DType::F64);
        let t = uniform(&[2, 1, 3, 3], 0.0, 1.0, 4, DType::F64)
            .ge(0.5)
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap();
        let err = grad_check(&p, |p| soft_iou_loss(p, &t).unwrap(), 1e-6);
        assert!(err < 1e-6, "{err}");
    }

    #[test]
    fn min_max_matches_a_loop_is_nan_free_and_differentiable() {
        let x = uniform(&[2, 1, 3, 4], -3.0, 3.0, 5, DType::F32);
        let xv = vec_f64(&x);
        let y = vec_f64(&min_max_normalize(&x).unwrap());
        for b in 0..2 {
            let s = &xv[b * 12..(b + 1) * 12];
            let lo = s.iter().cloned().fold(f64::INFINITY, f64::min);
            let hi = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            for k in 0..12 {
                let want = (s[k] - lo) / (hi - lo + 1e-6);
                assert!((y[b * 12 + k] - want).abs() < 1e-5);
            }
        }
        let c = Tensor::full(3.0f32, (2, 1, 2, 2), &Device::Cpu).unwrap();
        assert!(vec_f64(&min_max_normalize(&c).unwrap())
            .iter()
            .all(|&v| v == 0.0));
        let x = uniform(&[2, 1, 3, 3], -1.0, 1.0, 6, DType::F64);
        let w = uniform(&[2, 1, 3, 3], -1.0, 1.0, 7, DType::F64);
        let err = grad_check(
            &x,
            |x| {
                min_max_normalize(x)
                    .unwrap()
                    .mul(&w)
                    .unwrap()
                    .sum_all()
                    .unwrap()
            },
            1e-6,
        );
        assert!(err < 1e-5, "{err}");
    }

    #[test]
    fn acos_is_accurate_over_the_whole_range() {
        let n = 20_001;
        let xs: Vec<f64> = (0..n)
            .map(|i| -1.0 + 2.0 * i as f64 / (n - 1) as f64)
            .collect();
        let t = Tensor::from_vec(xs.clone(), n, &Device::Cpu).unwrap();
        let got = vec_f64(&acos(&t).unwrap());
        let mut worst = 0f64;
        for (x, g) in xs.iter().zip(&got) {
            let want = x.clamp(-ACOS_CLAMP, ACOS_CLAMP).acos();
            worst = worst.max((g - want).abs());
        }
        assert!(worst < 1e-6, "f64 {worst}");
        // f32, as the network uses it.
        let got = vec_f64(&acos(&t.to_dtype(DType::F32).unwrap()).unwrap());
        let worst = xs
            .iter()
            .zip(&got)
            .map(|(x, g)| {
                // The clamp bound itself rounds to f32 (acos' slope there is ~700).
                let c = ACOS_CLAMP as f32 as f64;
                (g - (*x as f32 as f64).clamp(-c, c).acos()).abs()
            })
            .fold(0.0, f64::max);
        assert!(worst < 1e-6, "f32 {worst}");
        // The clamp: acos(±1) is finite and near 0 / π.
        assert!(got[n - 1] < 2e-3 && (got[0] - std::f64::consts::PI).abs() < 2e-3);
    }

    #[test]
    fn acos_gradient_matches_the_analytic_derivative() {
        let xs: Vec<f64> = vec![-0.999, -0.7, -0.3, -1e-3, 0.0, 1e-3, 0.25, 0.6, 0.95, 0.999];
        let var = candle_core::Var::from_tensor(
            &Tensor::from_vec(xs.clone(), xs.len(), &Device::Cpu).unwrap(),
        )
        .unwrap();
        let g = acos(var.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let gv = vec_f64(g.get(var.as_tensor()).unwrap());
        for (x, g) in xs.iter().zip(gv) {
            let want = -1.0 / (1.0 - x * x).sqrt();
            assert!(
                (g - want).abs() < 2e-4 * want.abs().max(1.0),
                "x {x}: {g} vs {want}"
            );
        }
        let x = uniform(&[7], -0.98, 0.98, 8, DType::F64);
        let err = grad_check(&x, |x| acos(x).unwrap().sum_all().unwrap(), 1e-6);
        assert!(err < 1e-6, "{err}");
    }

    fn spread_loop(v: &[f64], b: usize, classes: &[u32]) -> f64 {
        let dim = v.len() / b;
        let mut total = 0.0;
        for i in 0..b {
            for j in 0..b {
                let (vi, vj) = (&v[i * dim..(i + 1) * dim], &v[j * dim..(j + 1) * dim]);
                let dot: f64 = vi.iter().zip(vj).map(|(a, b)| a * b).sum();
                let ni = vi.iter().map(|a| a * a).sum::<f64>().sqrt();
                let nj = vj.iter().map(|a| a * a).sum::<f64>().sqrt();
                let d =
                    (dot / (ni * nj)).clamp(-ACOS_CLAMP, ACOS_CLAMP).acos() / std::f64::consts::PI;
                total += if classes[i] == classes[j] { d } else { 1.0 - d };
            }
        }
        total / (b * b) as f64
    }

    #[test]
    fn vector_spread_matches_the_papers_formula() {
        let classes = [0u32, 1, 0, 2, 1, 3];
        let v = uniform(&[6, 10], -1.0, 1.0, 9, DType::F32);
        let got = vector_spread_loss(&v, &classes)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap() as f64;
        let want = spread_loop(&vec_f64(&v), 6, &classes);
        assert!((got - want).abs() < 1e-5, "{got} {want}");
        // Orthogonal vectors of different classes, identical ones of the same: only the
        // clamped diagonal-like terms remain (d ≈ 4.5e-4 at cos = 1 − 1e-6).
        // The paper's D wants d = 1 across classes: opposite vectors, not orthogonal ones.
        let opp = Tensor::new(&[[1.0f32, 0.0], [-1.0, 0.0], [1.0, 0.0]], &Device::Cpu).unwrap();
        let l = vector_spread_loss(&opp, &[0, 1, 0])
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(l > 0.0 && l < 1e-3, "{l}");
        let eye = Tensor::new(&[[1.0f32, 0.0], [0.0, 1.0]], &Device::Cpu).unwrap();
        let l = vector_spread_loss(&eye, &[0, 1])
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(
            (l - 0.5 * 2.0 / 4.0).abs() < 1e-3,
            "orthogonal: d = 1/2, {l}"
        );
        // A different-class pair pointing the same way costs 1 each.
        let l = vector_spread_loss(&opp, &[0, 1, 2])
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!((l - 2.0 / 9.0).abs() < 1e-3, "{l}");
        assert!(vector_spread_loss(&opp, &[0, 1]).is_err());
    }

    #[test]
    fn vector_spread_gradient_matches_finite_differences() {
        let v = uniform(&[4, 5], -1.0, 1.0, 10, DType::F64);
        let err = grad_check(&v, |v| vector_spread_loss(v, &[0, 1, 0, 2]).unwrap(), 1e-6);
        assert!(err < 1e-5, "{err}");
    }

    #[test]
    fn pickup_points_and_distances_match_a_loop() {
        let (b, h, w) = (2, 5, 7);
        let p = uniform(&[b, 1, h, w], 0.0, 1.0, 11, DType::F32);
        let pv = vec_f64(&p);
        let pts = vec_f64(&pickup_points(&p).unwrap());
        let labels = Tensor::new(&[[1.0f32, 2.0], [6.0, 0.5]], &Device::Cpu).unwrap();
        let dist = vec_f64(&pickup_distance(&p, &labels).unwrap());
        let lv = vec_f64(&labels);
        for k in 0..b {
            let (mut m, mut sx, mut sy) = (0.0, 0.0, 0.0);
            for y in 0..h {
                for x in 0..w {
                    let q = pv[k * h * w + y * w + x];
                    m += q;
                    sx += q * x as f64;
                    sy += q * y as f64;
                }
            }
            let (cx, cy) = (sx / m, sy / m);
            assert!((pts[2 * k] - cx).abs() < 1e-4 && (pts[2 * k + 1] - cy).abs() < 1e-4);
            let d = ((cx - lv[2 * k]).powi(2) + (cy - lv[2 * k + 1]).powi(2)).sqrt();
            assert!((dist[k] - d).abs() < 1e-4);
        }
        // A single hot pixel is its own pickup point: 0-based, no +1.
        let mut one = vec![0f32; h * w];
        one[3 * w + 4] = 1.0;
        let t = map_tensor(one, 1, h, w, &Device::Cpu).unwrap();
        assert_eq!(vec_f64(&pickup_points(&t).unwrap()), vec![4.0, 3.0]);
        let z = map_tensor(vec![0.0; h * w], 1, h, w, &Device::Cpu).unwrap();
        assert!(vec_f64(&pickup_points(&z).unwrap())
            .iter()
            .all(|v| v.is_finite()));
    }

    #[test]
    fn pickup_gradients_match_finite_differences() {
        let p = uniform(&[2, 1, 3, 4], 0.1, 1.0, 12, DType::F64);
        let w = Tensor::new(&[[0.3f64, -0.7], [1.1, 0.4]], &Device::Cpu).unwrap();
        let err = grad_check(
            &p,
            |p| {
                pickup_points(p)
                    .unwrap()
                    .mul(&w)
                    .unwrap()
                    .sum_all()
                    .unwrap()
            },
            1e-6,
        );
        assert!(err < 1e-6, "{err}");
        let pts = Tensor::new(&[[0.5f64, 2.0], [3.0, 0.0]], &Device::Cpu).unwrap();
        let err = grad_check(
            &p,
            |p| pickup_distance(p, &pts).unwrap().sum_all().unwrap(),
            1e-6,
        );
        assert!(err < 1e-6, "{err}");
    }

    #[test]
    fn area_downsample_averages_blocks_cut_by_the_edge_over_their_pixels() {
        let m = Tensor::from_vec(
            vec![1f32, 0., 1., 1., 1., 0., 0., 0., 1.],
            (1, 1, 3, 3),
            &Device::Cpu,
        )
        .unwrap();
        // Blocks: 2x2 (3 of 4), 2x1 (1 of 2), 1x2 (0 of 2), 1x1 (1 of 1).
        let d = area_downsample(&m, 2).unwrap();
        assert_eq!(d.dims(), &[1, 1, 2, 2]);
        assert_eq!(vec_f64(&d), vec![0.75, 0.5, 0.0, 1.0]);
    }

    #[test]
    fn similarity_loss_matches_hand_values() {
        let d = Device::Cpu;
        let sp = |z: f64| (1.0 + z.exp()).ln();
        // Two haystacks, cosine maps of 1x2 cells of 2x2 pixels.
        let cos = Tensor::from_vec(vec![0.5f32, 0.6, 0.5, 0.4], (2, 1, 1, 2), &d).unwrap();
        // Haystack 0: the left cell half covered (a positive: ≥ 0.5), the right one a
        // quarter (a negative). Haystack 1: no mask at all.
        let mask = Tensor::from_vec(
            vec![
                1f32, 0., 1., 0., 1., 0., 0., 0., 0., 0., 0., 0., 0., 0., 0., 0.,
            ],
            (2, 1, 2, 4),
            &d,
        )
        .unwrap();
        // z = 10·(cos − 0.5): 0 and 1, then 0 and −1.
        let h0 = 0.5 * (sp(0.0) + sp(1.0));
        // No positive: the negative mean alone.
        let h1 = (sp(0.0) + sp(-1.0)) / 2.0;
        let got = similarity_loss(&cos, &mask, 2)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap() as f64;
        assert!((got - (h0 + h1) / 2.0).abs() < 1e-6, "{got}");
        let cos = Tensor::from_vec(vec![0.6f32, 0.5, 0.5, 0.5], (1, 1, 1, 4), &d).unwrap();
        let mut m = vec![0f32; 16];
        m[0] = 1.0;
        let mask = Tensor::from_vec(m, (1, 1, 1, 16), &d).unwrap();
        // 1x16 pixels in cells of 4: the first cell is a quarter covered, a negative.
        let got = similarity_loss(&cos, &mask, 4)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap() as f64;
        let all_neg = (sp(1.0) + 3.0 * sp(0.0)) / 4.0;
        assert!((got - all_neg).abs() < 1e-6, "{got}");
        // Covered: one positive against three negatives, each set's mean weighing half.
        let mask = Tensor::from_vec(
            (0..16).map(|i| if i < 4 { 1f32 } else { 0. }).collect(),
            (1, 1, 1, 16),
            &d,
        )
        .unwrap();
        let got = similarity_loss(&cos, &mask, 4)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap() as f64;
        assert!((got - 0.5 * (sp(-1.0) + sp(0.0))).abs() < 1e-6, "{got}");
        // A mask that does not tile the map is an error, not a silent crop.
        assert!(similarity_loss(&cos, &mask, 2).is_err());
        // Its gradient is the analytic one.
        let c = uniform(&[2, 1, 3, 3], -1.0, 1.0, 5, DType::F64);
        let mask = uniform(&[2, 1, 6, 6], 0.0, 1.0, 6, DType::F32)
            .ge(0.5)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap();
        let err = grad_check(&c, |c| similarity_loss(c, &mask, 2).unwrap(), 1e-6);
        assert!(err < 1e-6, "{err}");
    }

    #[test]
    fn task_sets_parse_and_print() {
        for (s, a, canon) in [
            ("1", [true, false, false, false], "1"),
            ("1-3", [true, true, true, false], "1-3"),
            ("1-4", [true; 4], "1-4"),
            ("1,2,4", [true, true, false, true], "1,2,4"),
            (" 2 , 3-4", [false, true, true, true], "2-4"),
        ] {
            let t: TaskSet = s.parse().unwrap();
            assert_eq!(t.as_array(), a, "{s}");
            assert_eq!(t.to_string(), canon);
            assert_eq!(canon.parse::<TaskSet>().unwrap(), t);
        }
        assert_eq!(TaskSet::default().to_string(), "1-4");
        // Stored settings keep the text form, and read back any form the flag takes.
        let t: TaskSet = serde_json::from_str("\"1,2,3\"").unwrap();
        assert_eq!(serde_json::to_string(&t).unwrap(), "\"1-3\"");
        assert!(serde_json::from_str::<TaskSet>("\"7\"").is_err());
        for bad in ["", "0", "5", "3-1", "1-", "a", "1,,2"] {
            assert!(bad.parse::<TaskSet>().is_err(), "{bad}");
        }
    }
}
