//! The controls that say whether a one-shot accuracy is the needle's doing, computed beside
//! every accuracy:
//! - **needle shuffle**: each query asked with a needle of another kind (accuracy must fall
//!   to about the needle-agnostic baseline: a model that follows the needle loses its lead);
//! - **no-learning matcher**: the model's own candidates ranked by a colour histogram of
//!   each candidate's disc against the needle part's, times an area-ratio term: the floor a
//!   learned comparison must clear;
//! - **oracle candidates**: the true parts as the candidates (proposal errors removed, so
//!   what is left is matching);
//! - **same instance**: the needle cut from the haystack itself, around the asked-for part
//!   (an upper bound: the same pixels).
//!
//! Plus the 95 % interval of a share (Wilson). Pure: pixels and numbers in, numbers out.

use serde::{Deserialize, Serialize};

/// Bins per channel of the colour histogram (4 → 64 bins).
const BINS: usize = 4;
/// A pixel of a disc counts as the part's (for the area term) when it differs from the
/// disc's surrounding ring by more than this (sum of absolute RGB differences).
const FOREGROUND_L1: i32 = 45;

/// A disc's colour histogram (normalised to sum 1) and its foreground area in pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct ColourSig {
    pub hist: Vec<f32>,
    pub area: f32,
}

/// The signature of the disc of radius `r` at (cx, cy) in an HWC u8 image `w × h`: the
/// histogram of its foreground pixels (those unlike the median of the ring from r to 1.5 r;
/// all of the disc when none is) and their count.
pub fn signature(rgb: &[u8], w: usize, h: usize, cx: f32, cy: f32, r: f32) -> ColourSig {
    let mut disc = Vec::new();
    let mut ring: [Vec<u8>; 3] = [Vec::new(), Vec::new(), Vec::new()];
    let outer = 1.5 * r;
    let y0 = (cy - outer).floor().max(0.0) as usize;
    let y1 = ((cy + outer).ceil().max(0.0) as usize).min(h);
    let x0 = (cx - outer).floor().max(0.0) as usize;
    let x1 = ((cx + outer).ceil().max(0.0) as usize).min(w);
    for y in y0..y1 {
        for x in x0..x1 {
            let d = (x as f32 + 0.5 - cx).hypot(y as f32 + 0.5 - cy);
            let k = 3 * (y * w + x);
            if k + 2 >= rgb.len() {
                continue;
            }
            let px = [rgb[k], rgb[k + 1], rgb[k + 2]];
            if d <= r {
                disc.push(px);
            } else if d <= outer {
                for c in 0..3 {
                    ring[c].push(px[c]);
                }
            }
        }
    }
    let median = |v: &mut Vec<u8>| -> i32 {
        if v.is_empty() {
            return -1000;
        }
        v.sort_unstable();
        v[v.len() / 2] as i32
    };
    let bg = [
        median(&mut ring[0]),
        median(&mut ring[1]),
        median(&mut ring[2]),
    ];
    let fg: Vec<[u8; 3]> = disc
        .iter()
        .copied()
        .filter(|p| (0..3).map(|c| (p[c] as i32 - bg[c]).abs()).sum::<i32>() > FOREGROUND_L1)
        .collect();
    let used = if fg.is_empty() { &disc } else { &fg };
    let mut hist = vec![0f32; BINS * BINS * BINS];
    for p in used {
        let b = |v: u8| (v as usize * BINS / 256).min(BINS - 1);
        hist[(b(p[0]) * BINS + b(p[1])) * BINS + b(p[2])] += 1.0;
    }
    let n = used.len().max(1) as f32;
    hist.iter_mut().for_each(|v| *v /= n);
    ColourSig {
        hist,
        area: fg.len() as f32,
    }
}

/// The matcher's score of a candidate for a needle: histogram intersection (0..1) times
/// min(area)/max(area) (1 when both areas are zero).
pub fn histogram_score(needle: &ColourSig, candidate: &ColourSig) -> f32 {
    let inter: f32 = needle
        .hist
        .iter()
        .zip(&candidate.hist)
        .map(|(a, b)| a.min(*b))
        .sum();
    let (a, b) = (needle.area, candidate.area);
    let ratio = if a.max(b) <= 0.0 {
        1.0
    } else {
        a.min(b) / a.max(b)
    };
    inter * ratio
}

/// The index of the highest score (the first of equals); `None` for none.
pub fn argmax(scores: &[f32]) -> Option<usize> {
    let mut best: Option<usize> = None;
    for (i, s) in scores.iter().enumerate() {
        if s.is_finite() && best.is_none_or(|b| *s > scores[b]) {
            best = Some(i);
        }
    }
    best
}

/// The Wilson score interval at 95 % of `k` successes in `n` trials; `None` for n = 0.
pub fn wilson(k: usize, n: usize) -> Option<[f64; 2]> {
    if n == 0 {
        return None;
    }
    let z = 1.959_963_984_540_054f64;
    let (k, n) = (k as f64, n as f64);
    let p = k / n;
    let z2 = z * z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = z * ((p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt()) / (1.0 + z2 / n);
    // At 0 or n successes the bound is exactly 0 or 1 (not a rounding error away).
    let lo = if k == 0.0 {
        0.0
    } else {
        (centre - half).max(0.0)
    };
    let hi = if k == n {
        1.0
    } else {
        (centre + half).min(1.0)
    };
    Some([lo, hi])
}

/// One control's figure over a group of queries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControlFigure {
    /// `needle_shuffle`, `histogram_matcher`, `oracle_candidates`, `same_instance`.
    pub control: String,
    /// `held_out` or `known` (the query group), or `all`.
    pub group: String,
    pub queries: usize,
    /// The paper's accuracy of the control's maps, with its 95 % interval.
    pub accuracy: Option<f64>,
    pub ci95: Option<[f64; 2]>,
    /// Share of queries whose best point lands on the asked-for kind.
    pub point_hit: Option<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_by_hand() {
        // 8 of 10: the textbook interval 0.490 to 0.943.
        let [lo, hi] = wilson(8, 10).unwrap();
        assert!(
            (lo - 0.4902).abs() < 1e-3 && (hi - 0.9433).abs() < 1e-3,
            "{lo} {hi}"
        );
        let [lo, hi] = wilson(0, 20).unwrap();
        assert_eq!(lo, 0.0);
        assert!((hi - 0.1611).abs() < 1e-3, "{hi}");
        assert!(wilson(0, 0).is_none());
    }

    /// A 20x20 grey image with a red square (6x6) at (4..10, 4..10) and a blue one at
    /// (12..18, 12..18).
    fn image() -> Vec<u8> {
        let (w, h) = (20, 20);
        let mut v = vec![128u8; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                let k = 3 * (y * w + x);
                if (4..10).contains(&x) && (4..10).contains(&y) {
                    v[k..k + 3].copy_from_slice(&[220, 20, 20]);
                }
                if (12..18).contains(&x) && (12..18).contains(&y) {
                    v[k..k + 3].copy_from_slice(&[20, 20, 220]);
                }
            }
        }
        v
    }

    #[test]
    fn the_histogram_finds_the_same_colour_and_area() {
        let img = image();
        let red = signature(&img, 20, 20, 7.0, 7.0, 4.0);
        let blue = signature(&img, 20, 20, 15.0, 15.0, 4.0);
        // Only the square's pixels are foreground: the disc of radius 4 holds 36 of them
        // at most; the grey ring is the background.
        assert!(red.area > 20.0 && red.area <= 36.0, "{}", red.area);
        let red_bin = (3 * BINS) * BINS;
        assert!(red.hist[red_bin] > 0.99, "{:?}", red.hist);
        assert!((histogram_score(&red, &red) - 1.0).abs() < 1e-6);
        assert!(histogram_score(&red, &blue) < 0.01);
        // The area term halves a match of half the area.
        let half = ColourSig {
            hist: red.hist.clone(),
            area: red.area / 2.0,
        };
        assert!((histogram_score(&red, &half) - 0.5).abs() < 1e-6);
        assert_eq!(argmax(&[0.1, 0.7, 0.7, f32::NAN]), Some(1));
        assert_eq!(argmax(&[]), None);
    }
}
