//! The evaluation's metrics as plain functions of maps, masks and points: IoU (soft and
//! hard), the paper's accuracy decision and the code's nearest-point variant, pickup errors
//! in pixels and centimetres, the pickup-success estimate, the confusion matrix with
//! per-class precision and recall, the switch test's share and needle-vector retrieval.
//!
//! No tensors, no IO: maps are [`Map`]s (or slices) at one resolution, points are in that
//! map's pixels (pixel centres at integer coordinates, as the labels). Every function is
//! total: empty or degenerate inputs give a documented value (often `None`), never NaN or a
//! panic.

use serde::{Deserialize, Serialize};

use super::geometry::Map;
use super::ClassId;

/// Threshold of the hard IoU and of binarised masks: a pixel is "on" when its belief is
/// strictly above it (the code's `> 0.5`).
pub const HARD_THRESHOLD: f32 = 0.5;

/// Radians per pixel at 256 px across the camera's field of view (the code's
/// `Utils.pixelDistInCm`: 70°/256).
pub const RAD_PER_PX_AT_256: f64 = 0.004_772_38;
/// The code's linear fit from pixels (at 256 wide) to cm where no depth is known:
/// `cm = 0.1927323 · d − 0.114962`, clamped at 0.
pub const LINEAR_CM_PER_PX: f64 = 0.192_732_3;
pub const LINEAR_CM_OFFSET: f64 = -0.114_962;

/// Soft IoU of a belief map `pred` (values in 0..1) and a mask `target` (0/1 or soft):
/// I = Σ p·t, U = Σ (p + t − p·t), IoU = I / U. Summed over the shorter of the two when
/// their lengths differ. When U = 0 (nothing predicted, nothing to find) the IoU is 0: an
/// empty prediction never earns credit. Values outside 0..1 are clamped first.
pub fn soft_iou(pred: &[f32], target: &[f32]) -> f64 {
    let (mut i, mut u) = (0f64, 0f64);
    for (&p, &t) in pred.iter().zip(target) {
        let p = clamp01(p) as f64;
        let t = clamp01(t) as f64;
        i += p * t;
        u += p + t - p * t;
    }
    if u > 0.0 {
        i / u
    } else {
        0.0
    }
}

/// Hard IoU: pred binarised at `threshold` (strictly above), target at
/// [`HARD_THRESHOLD`]; |P ∩ T| / |P ∪ T|, 0 when the union is empty.
pub fn hard_iou(pred: &[f32], target: &[f32], threshold: f32) -> f64 {
    let (mut i, mut u) = (0u64, 0u64);
    for (&p, &t) in pred.iter().zip(target) {
        let p = p > threshold;
        let t = t > HARD_THRESHOLD;
        i += (p && t) as u64;
        u += (p || t) as u64;
    }
    if u > 0 {
        i as f64 / u as f64
    } else {
        0.0
    }
}

fn clamp01(v: f32) -> f32 {
    if v.is_nan() {
        0.0
    } else {
        v.clamp(0.0, 1.0)
    }
}

/// The belief-weighted centroid (x, y) of a map (negative, NaN and infinite values count
/// as 0);
/// `None` for an empty (all-zero) map.
pub fn weighted_centroid(map: &Map) -> Option<(f32, f32)> {
    let (mut m, mut sx, mut sy) = (0f64, 0f64, 0f64);
    for y in 0..map.height {
        for x in 0..map.width {
            let v = map.data.get(y * map.width + x).copied().unwrap_or(0.0);
            let v = if v.is_finite() {
                v.max(0.0) as f64
            } else {
                0.0
            };
            m += v;
            sx += v * x as f64;
            sy += v * y as f64;
        }
    }
    (m > 0.0).then(|| ((sx / m) as f32, (sy / m) as f32))
}

/// The pixel of the highest belief (the first in row-major order on a tie); `None` when the
/// map is empty or has no positive value.
pub fn argmax(map: &Map) -> Option<(f32, f32)> {
    let mut best: Option<(usize, f32)> = None;
    for (i, &v) in map.data.iter().enumerate() {
        if v > 0.0 && best.is_none_or(|(_, b)| v > b) {
            best = Some((i, v));
        }
    }
    best.filter(|_| map.width > 0)
        .map(|(i, _)| ((i % map.width) as f32, (i / map.width) as f32))
}

/// One candidate mask of the paper's accuracy decision: a class and its mask.
#[derive(Debug, Clone)]
pub struct ClassMask<'a> {
    pub class: ClassId,
    pub mask: &'a [f32],
}

/// The outcome of classifying one prediction.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Decision {
    /// The class the prediction points at; `None` when there is no unique answer (a tie
    /// between classes, an empty prediction, no candidates).
    pub predicted: Option<ClassId>,
    /// `predicted == Some(needle class)`.
    pub correct: bool,
}

impl Decision {
    fn new(predicted: Option<ClassId>, needle: ClassId) -> Self {
        Self {
            predicted,
            correct: predicted == Some(needle),
        }
    }
}

/// The paper's accuracy decision: the prediction is correct when its IoU with the needle's
/// desired mask is higher than its IoU with every other object's mask.
///
/// `candidates` are the masks to compare (the caller passes the needle class's desired mask
/// and one mask per other object); IoU is [`soft_iou`]. The predicted class is the class of
/// the candidate with the highest IoU. Defined edge cases:
/// - a tie for the highest IoU between candidates of different classes is no prediction
///   (`None`), so a tie is never correct;
/// - an empty prediction (best IoU 0) is no prediction, so never correct;
/// - a needle class that has no candidate (the part is missing from the haystack) cannot
///   be correct; the best other class is still the prediction.
pub fn paper_decision(pred: &[f32], candidates: &[ClassMask<'_>], needle: ClassId) -> Decision {
    let scores: Vec<(ClassId, f64)> = candidates
        .iter()
        .map(|c| (c.class, soft_iou(pred, c.mask)))
        .collect();
    Decision::new(unique_best(&scores, |a, b| a > b), needle)
}

/// The class with the best score by `better`; `None` when the best is shared by different
/// classes, when no score is better than 0, or when there are no scores.
fn unique_best(scores: &[(ClassId, f64)], better: impl Fn(f64, f64) -> bool) -> Option<ClassId> {
    let mut best: Option<(ClassId, f64)> = None;
    let mut tied = false;
    for &(c, s) in scores {
        if !s.is_finite() {
            continue;
        }
        match best {
            None => best = Some((c, s)),
            Some((bc, bs)) => {
                if better(s, bs) {
                    best = Some((c, s));
                    tied = false;
                } else if s == bs && c != bc {
                    tied = true;
                }
            }
        }
    }
    match best {
        Some((c, s)) if !tied && better(s, 0.0) => Some(c),
        _ => None,
    }
}

/// The code's accuracy variant: the predicted class is the class of the ground-truth pickup
/// point nearest to the map's weighted centroid. `None` (not correct) for an empty map, no
/// points, or an exact distance tie between points of different classes.
pub fn code_decision(pred: &Map, points: &[(ClassId, f32, f32)], needle: ClassId) -> Decision {
    let Some((cx, cy)) = weighted_centroid(pred) else {
        return Decision::new(None, needle);
    };
    // Higher is better: the negated distance.
    let scores: Vec<(ClassId, f64)> = points
        .iter()
        .map(|&(c, x, y)| (c, -dist((cx, cy), (x, y))))
        .collect();
    let mut best: Option<(ClassId, f64)> = None;
    let mut tied = false;
    for &(c, s) in &scores {
        match best {
            None => best = Some((c, s)),
            Some((bc, bs)) => {
                if s > bs {
                    best = Some((c, s));
                    tied = false;
                } else if s == bs && c != bc {
                    tied = true;
                }
            }
        }
    }
    Decision::new(best.filter(|_| !tied).map(|(c, _)| c), needle)
}

/// Euclidean distance in pixels.
pub fn dist(a: (f32, f32), b: (f32, f32)) -> f64 {
    let dx = (a.0 - b.0) as f64;
    let dy = (a.1 - b.1) as f64;
    (dx * dx + dy * dy).sqrt()
}

/// Distance from `p` to the nearest of `targets`; `None` when there is none.
pub fn nearest_distance(p: (f32, f32), targets: &[(f32, f32)]) -> Option<f64> {
    targets.iter().map(|&t| dist(p, t)).reduce(f64::min)
}

/// A pixel distance measured at `net_width` px across, as pixels of a 256-wide image (the
/// width both cm formulas were made for).
pub fn px_at_256(d_px: f64, net_width: usize) -> f64 {
    if net_width == 0 {
        return d_px;
    }
    d_px * 256.0 / net_width as f64
}

/// A pickup error in cm from a distance in 256-wide pixels: `depth_cm · tan(d · 0.00477238)`
/// where the depth at the point is known (positive), else the code's linear fit
/// `0.1927323 · d − 0.114962`, clamped at 0.
pub fn px_to_cm(d_px_at_256: f64, depth_cm: Option<f64>) -> f64 {
    let d = d_px_at_256.max(0.0);
    match depth_cm.filter(|z| z.is_finite() && *z > 0.0) {
        Some(z) => z * (d * RAD_PER_PX_AT_256).min(1.5).tan(),
        None => (LINEAR_CM_PER_PX * d + LINEAR_CM_OFFSET).max(0.0),
    }
}

/// The paper's pickup-success estimate: the mean over the correctly classified samples of
/// 1 / (1 + c²), c = their pickup error in cm. `None` when no sample was correct.
pub fn pickup_success(correct_errors_cm: &[f64]) -> Option<f64> {
    let v: Vec<f64> = correct_errors_cm
        .iter()
        .copied()
        .filter(|c| c.is_finite())
        .collect();
    (!v.is_empty()).then(|| v.iter().map(|c| 1.0 / (1.0 + c * c)).sum::<f64>() / v.len() as f64)
}

/// Mean of finite values; `None` when there are none.
pub fn mean(v: impl IntoIterator<Item = f64>) -> Option<f64> {
    let (mut s, mut n) = (0f64, 0usize);
    for x in v {
        if x.is_finite() {
            s += x;
            n += 1;
        }
    }
    (n > 0).then(|| s / n as f64)
}

/// The confusion matrix in the paper's Table 1 layout: rows are the true (needle) class,
/// columns the predicted class; one more column counts samples with no prediction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Confusion {
    pub classes: usize,
    /// `classes` rows of `classes + 1` counts (the last column: no prediction).
    pub matrix: Vec<Vec<u64>>,
}

/// Precision and recall of one class; `None` where the denominator is 0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassScores {
    pub class: ClassId,
    pub precision: Option<f64>,
    pub recall: Option<f64>,
    /// Row sum: samples whose needle is of this class.
    pub support: u64,
}

impl Confusion {
    pub fn new(classes: usize) -> Self {
        Self {
            classes,
            matrix: vec![vec![0; classes + 1]; classes],
        }
    }

    /// Counts one sample; a class outside the table is ignored.
    pub fn add(&mut self, truth: ClassId, predicted: Option<ClassId>) {
        let col = match predicted {
            Some(p) if p.index() < self.classes => p.index(),
            Some(_) => return,
            None => self.classes,
        };
        if let Some(row) = self.matrix.get_mut(truth.index()) {
            row[col] += 1;
        }
    }

    pub fn total(&self) -> u64 {
        self.matrix.iter().flatten().sum()
    }

    /// precision_c = M[c,c] / column sum, recall_c = M[c,c] / row sum (the row includes
    /// the no-prediction column); 0/0 is `None`.
    pub fn scores(&self) -> Vec<ClassScores> {
        (0..self.classes)
            .map(|c| {
                let diag = self.matrix[c][c];
                let col: u64 = self.matrix.iter().map(|r| r[c]).sum();
                let row: u64 = self.matrix[c].iter().sum();
                ClassScores {
                    class: ClassId(c as u32),
                    precision: ratio(diag, col),
                    recall: ratio(diag, row),
                    support: row,
                }
            })
            .collect()
    }
}

/// a / b, `None` when b = 0.
pub fn ratio(a: u64, b: u64) -> Option<f64> {
    (b > 0).then(|| a as f64 / b as f64)
}

/// The switch test's tally: every haystack queried once per kind it contains.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SwitchTally {
    pub queries: u64,
    /// Queries whose best point lands inside a circle of the queried kind.
    pub hits: u64,
    pub haystacks: u64,
    /// Haystacks where every query landed on its kind.
    pub haystacks_all_hit: u64,
}

impl SwitchTally {
    /// Adds one haystack: one `bool` per queried kind (hit or not).
    pub fn add_haystack(&mut self, hits: &[bool]) {
        if hits.is_empty() {
            return;
        }
        self.queries += hits.len() as u64;
        self.hits += hits.iter().filter(|&&h| h).count() as u64;
        self.haystacks += 1;
        self.haystacks_all_hit += hits.iter().all(|&h| h) as u64;
    }

    /// hits / queries; `None` without queries.
    pub fn share(&self) -> Option<f64> {
        ratio(self.hits, self.queries)
    }

    pub fn all_hit_share(&self) -> Option<f64> {
        ratio(self.haystacks_all_hit, self.haystacks)
    }
}

/// Needle-vector retrieval.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Retrieval {
    /// Query vectors (those of the kinds asked about).
    pub queries: u64,
    /// Queries whose nearest other vector (cosine) is of the same kind.
    pub hits: u64,
    /// hits / queries.
    pub share: Option<f64>,
    /// What a random neighbour would score: the mean over queries of the share of other
    /// vectors that are of the same kind.
    pub chance: Option<f64>,
}

/// Cosine similarity; 0 when either vector is zero.
pub fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let (mut ab, mut aa, mut bb) = (0f64, 0f64, 0f64);
    for (&x, &y) in a.iter().zip(b) {
        ab += x as f64 * y as f64;
        aa += x as f64 * x as f64;
        bb += y as f64 * y as f64;
    }
    if aa > 0.0 && bb > 0.0 {
        ab / (aa.sqrt() * bb.sqrt())
    } else {
        0.0
    }
}

/// For every vector whose kind passes `is_query`: is its nearest OTHER vector of the pool
/// (highest cosine; the lowest index on a tie) of the same kind? The pool is all vectors.
/// A query with no other vector in the pool is not counted.
pub fn retrieval(
    vectors: &[Vec<f32>],
    kinds: &[ClassId],
    is_query: impl Fn(ClassId) -> bool,
) -> Retrieval {
    let n = vectors.len().min(kinds.len());
    let (mut queries, mut hits) = (0u64, 0u64);
    let mut chance = Vec::new();
    for i in 0..n {
        if !is_query(kinds[i]) || n < 2 {
            continue;
        }
        let mut best: Option<(usize, f64)> = None;
        for j in (0..n).filter(|&j| j != i) {
            let s = cosine(&vectors[i], &vectors[j]);
            if best.is_none_or(|(_, b)| s > b) {
                best = Some((j, s));
            }
        }
        let Some((j, _)) = best else { continue };
        queries += 1;
        hits += (kinds[j] == kinds[i]) as u64;
        let same = (0..n).filter(|&j| j != i && kinds[j] == kinds[i]).count();
        chance.push(same as f64 / (n - 1) as f64);
    }
    Retrieval {
        queries,
        hits,
        share: ratio(hits, queries),
        chance: mean(chance),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map(w: usize, h: usize, data: &[f32]) -> Map {
        Map {
            width: w,
            height: h,
            data: data.to_vec(),
        }
    }

    #[test]
    fn soft_and_hard_iou_by_hand() {
        // pred 1, 0.5, 0, 0 ; target 1, 1, 0, 0
        let p = [1.0, 0.5, 0.0, 0.0];
        let t = [1.0, 1.0, 0.0, 0.0];
        // I = 1 + 0.5 = 1.5 ; U = (1+1-1) + (0.5+1-0.5) = 2 → 0.75
        assert!((soft_iou(&p, &t) - 0.75).abs() < 1e-12);
        // hard: 0.5 is not above 0.5 → P = {0}, T = {0, 1} → 1/2
        assert!((hard_iou(&p, &t, HARD_THRESHOLD) - 0.5).abs() < 1e-12);
        assert!((hard_iou(&p, &t, 0.4) - 1.0).abs() < 1e-12);
        // empty prediction, empty everything
        assert_eq!(soft_iou(&[0.0; 4], &t), 0.0);
        assert_eq!(soft_iou(&[0.0; 4], &[0.0; 4]), 0.0);
        assert_eq!(hard_iou(&[0.0; 4], &[0.0; 4], 0.5), 0.0);
        // NaN and out-of-range beliefs are clamped, never NaN
        assert!(soft_iou(&[f32::NAN, 2.0], &[1.0, 1.0]).is_finite());
        assert!((soft_iou(&[f32::NAN, 2.0], &[1.0, 1.0]) - 0.5).abs() < 1e-12);
    }

    #[test]
    fn centroid_and_argmax() {
        let m = map(3, 2, &[0.0, 1.0, 0.0, 0.0, 0.0, 3.0]);
        let (x, y) = weighted_centroid(&m).unwrap();
        assert!((x - 1.75).abs() < 1e-6 && (y - 0.75).abs() < 1e-6);
        assert_eq!(argmax(&m), Some((2.0, 1.0)));
        assert_eq!(weighted_centroid(&map(2, 2, &[0.0; 4])), None);
        assert_eq!(argmax(&map(2, 2, &[0.0; 4])), None);
        assert_eq!(argmax(&map(0, 0, &[])), None);
        // tie: first in row-major order
        assert_eq!(argmax(&map(2, 1, &[1.0, 1.0])), Some((0.0, 0.0)));
    }

    #[test]
    fn paper_decision_cases() {
        let needle = ClassId(0);
        let a = [1.0, 1.0, 0.0, 0.0, 0.0, 0.0]; // the needle's mask
        let b = [0.0, 0.0, 1.0, 1.0, 0.0, 0.0]; // a distractor of class 1
        let c = [0.0, 0.0, 0.0, 0.0, 1.0, 1.0]; // a distractor of class 2
        let cands = [
            ClassMask {
                class: ClassId(0),
                mask: &a,
            },
            ClassMask {
                class: ClassId(1),
                mask: &b,
            },
            ClassMask {
                class: ClassId(2),
                mask: &c,
            },
        ];
        // on the needle: IoU 1 vs 0, 0
        let d = paper_decision(&a, &cands, needle);
        assert_eq!(
            d,
            Decision {
                predicted: Some(ClassId(0)),
                correct: true
            }
        );
        // mostly on class 2: 1/6·... IoU(a) = 0.5/(…) — hand: p = [0.5,0,0,0,1,1]
        let p = [0.5, 0.0, 0.0, 0.0, 1.0, 1.0];
        // IoU(a) = 0.5 / (2.5 + 2 - 0.5) = 0.125 ; IoU(c) = 2 / (2.5 + 2 - 2) = 0.8
        assert!((soft_iou(&p, &a) - 0.125).abs() < 1e-12);
        assert!((soft_iou(&p, &c) - 0.8).abs() < 1e-12);
        let d = paper_decision(&p, &cands, needle);
        assert_eq!(
            d,
            Decision {
                predicted: Some(ClassId(2)),
                correct: false
            }
        );
        // a tie between the needle and a distractor is not correct
        let p = [1.0, 0.0, 1.0, 0.0, 0.0, 0.0];
        let d = paper_decision(&p, &cands, needle);
        assert_eq!(
            d,
            Decision {
                predicted: None,
                correct: false
            }
        );
        // an empty prediction is not correct
        let d = paper_decision(&[0.0; 6], &cands, needle);
        assert_eq!(
            d,
            Decision {
                predicted: None,
                correct: false
            }
        );
        // two candidates of the same class tying is still that class
        let cands2 = [
            ClassMask {
                class: ClassId(1),
                mask: &b,
            },
            ClassMask {
                class: ClassId(1),
                mask: &b,
            },
            ClassMask {
                class: ClassId(0),
                mask: &a,
            },
        ];
        assert_eq!(
            paper_decision(&b, &cands2, needle).predicted,
            Some(ClassId(1))
        );
        // the needle's part missing from the haystack: cannot be correct
        let d = paper_decision(&a, &cands[1..], needle);
        assert_eq!(
            d,
            Decision {
                predicted: None,
                correct: false
            }
        );
        let d = paper_decision(&b, &cands[1..], needle);
        assert_eq!(
            d,
            Decision {
                predicted: Some(ClassId(1)),
                correct: false
            }
        );
        assert_eq!(paper_decision(&a, &[], needle).predicted, None);
    }

    #[test]
    fn code_decision_cases() {
        let needle = ClassId(3);
        let mut m = Map::zeros(10, 10);
        m.data[2 * 10 + 2] = 1.0; // centroid (2, 2)
        let pts = [(ClassId(3), 2.0, 3.0), (ClassId(5), 8.0, 8.0)];
        assert_eq!(
            code_decision(&m, &pts, needle),
            Decision {
                predicted: Some(ClassId(3)),
                correct: true
            }
        );
        let pts2 = [(ClassId(3), 9.0, 9.0), (ClassId(5), 3.0, 2.0)];
        assert_eq!(code_decision(&m, &pts2, needle).predicted, Some(ClassId(5)));
        // an exact tie between classes, an empty map, no points
        let tie = [(ClassId(3), 2.0, 4.0), (ClassId(5), 2.0, 0.0)];
        assert_eq!(code_decision(&m, &tie, needle).predicted, None);
        assert!(!code_decision(&Map::zeros(10, 10), &pts, needle).correct);
        assert_eq!(code_decision(&m, &[], needle).predicted, None);
        // the needle's part missing from the haystack
        assert!(!code_decision(&m, &pts[1..], needle).correct);
    }

    #[test]
    fn pickup_error_in_cm() {
        // depth 50 cm, 10 px at 256: 50 · tan(0.0477238)
        let cm = px_to_cm(10.0, Some(50.0));
        assert!((cm - 50.0 * (0.0477238f64).tan()).abs() < 1e-9);
        assert!((cm - 2.3887).abs() < 1e-3, "{cm}");
        // no depth: the linear fit, clamped at 0 for tiny distances
        assert!((px_to_cm(10.0, None) - (1.927323 - 0.114962)).abs() < 1e-9);
        assert_eq!(px_to_cm(0.0, None), 0.0);
        assert_eq!(px_to_cm(0.5, None), 0.0);
        assert_eq!(px_to_cm(10.0, Some(0.0)), px_to_cm(10.0, None));
        assert_eq!(px_to_cm(10.0, Some(f64::NAN)), px_to_cm(10.0, None));
        // pixels at 128 wide count double at 256
        assert_eq!(px_at_256(5.0, 128), 10.0);
        assert_eq!(
            nearest_distance((0.0, 0.0), &[(3.0, 4.0), (6.0, 8.0)]),
            Some(5.0)
        );
        assert_eq!(nearest_distance((0.0, 0.0), &[]), None);
    }

    #[test]
    fn pickup_success_by_hand() {
        // c = 0 → 1 ; c = 1 → 0.5 ; c = 3 → 0.1 → mean 0.5333…
        let s = pickup_success(&[0.0, 1.0, 3.0]).unwrap();
        assert!((s - (1.0 + 0.5 + 0.1) / 3.0).abs() < 1e-12);
        assert_eq!(pickup_success(&[]), None);
        assert_eq!(mean([]), None);
        assert_eq!(mean([1.0, f64::NAN, 3.0]), Some(2.0));
    }

    #[test]
    fn confusion_precision_recall() {
        let mut c = Confusion::new(3);
        // class 0: 3 samples, 2 right, 1 → class 1
        c.add(ClassId(0), Some(ClassId(0)));
        c.add(ClassId(0), Some(ClassId(0)));
        c.add(ClassId(0), Some(ClassId(1)));
        // class 1: 2 samples, 1 right, 1 without prediction
        c.add(ClassId(1), Some(ClassId(1)));
        c.add(ClassId(1), None);
        // class 2: none; out-of-table ids are ignored
        c.add(ClassId(7), Some(ClassId(0)));
        c.add(ClassId(0), Some(ClassId(9)));
        assert_eq!(c.total(), 5);
        assert_eq!(c.matrix[0], vec![2, 1, 0, 0]);
        assert_eq!(c.matrix[1], vec![0, 1, 0, 1]);
        let s = c.scores();
        assert_eq!(s[0].precision, Some(1.0));
        assert!((s[0].recall.unwrap() - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(s[1].precision, Some(0.5));
        assert_eq!(s[1].recall, Some(0.5));
        assert_eq!(s[2].precision, None);
        assert_eq!(s[2].recall, None);
        assert_eq!(s[2].support, 0);
        let json = serde_json::to_string(&s).unwrap();
        assert!(json.contains("null") && !json.contains("NaN"));
    }

    #[test]
    fn switch_tally() {
        let mut t = SwitchTally::default();
        assert_eq!(t.share(), None);
        t.add_haystack(&[true, false, true]);
        t.add_haystack(&[true, true]);
        t.add_haystack(&[]);
        assert_eq!(
            (t.queries, t.hits, t.haystacks, t.haystacks_all_hit),
            (5, 4, 2, 1)
        );
        assert_eq!(t.share(), Some(0.8));
        assert_eq!(t.all_hit_share(), Some(0.5));
    }

    #[test]
    fn retrieval_by_hand() {
        let v = vec![
            vec![1.0, 0.0], // kind 0
            vec![0.9, 0.1], // kind 0
            vec![0.0, 1.0], // kind 1
            vec![0.2, 0.9], // kind 2 (nearest: the kind-1 vector)
            vec![0.0, 0.0], // kind 2, zero vector: cosine 0 with all
        ];
        let k = [ClassId(0), ClassId(0), ClassId(1), ClassId(2), ClassId(2)];
        let r = retrieval(&v, &k, |c| c == ClassId(0) || c == ClassId(2));
        // 0 → 1 (hit), 1 → 0 (hit), 3 → 2 (miss), 4 → ties at 0 → index 0 (miss)
        assert_eq!((r.queries, r.hits), (4, 2));
        assert_eq!(r.share, Some(0.5));
        // chance: each query has 1 same-kind among 4 others → 0.25
        assert!((r.chance.unwrap() - 0.25).abs() < 1e-12);
        let r = retrieval(&v[..1], &k[..1], |_| true);
        assert_eq!((r.queries, r.share), (0, None));
        assert_eq!(cosine(&[1.0, 0.0], &[0.0, 0.0]), 0.0);
    }
}
