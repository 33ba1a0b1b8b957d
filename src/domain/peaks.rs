//! Class-agnostic part candidates from a centre map: the local maxima of a map whose value
//! is the belief that a part's pickup point lies in that cell (the compare method's
//! objectness head), kept best first with a minimum distance between them. Pure: map
//! cells in, map coordinates out; scaling to network or frame pixels is the caller's.
//!
//! A peak is a cell strictly above the threshold that no 8-neighbour beats; on a plateau
//! of equal values the first cell in row-major order wins, so a flat top gives one peak,
//! not several. Peaks closer than `min_distance` to a better one are dropped (greedy
//! non-maximum suppression): two parts closer than that are indistinguishable to the
//! pooling anyway, since their discs would overlap almost entirely.

use serde::{Deserialize, Serialize};

use super::geometry::Map;

/// How peaks are picked.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PeakParams {
    /// A peak's value must be strictly above this.
    pub threshold: f32,
    /// Minimum distance between two kept peaks, in map cells.
    pub min_distance: f32,
    /// At most this many peaks, the best ones.
    pub max_peaks: usize,
}

/// One candidate: its cell and its value.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Peak {
    /// Column and row of the cell.
    pub col: usize,
    pub row: usize,
    /// The map's value there.
    pub score: f32,
}

impl Peak {
    /// The cell's centre in map coordinates (cell (0, 0) spans [0, 1) × [0, 1)).
    pub fn centre(&self) -> (f32, f32) {
        (self.col as f32 + 0.5, self.row as f32 + 0.5)
    }
}

/// The peaks of `map`, best first (ties in row-major order). Non-finite values count as
/// nothing; a malformed map gives no peaks, never a panic.
pub fn find_peaks(map: &Map, params: &PeakParams) -> Vec<Peak> {
    let (w, h) = (map.width, map.height);
    if w == 0 || h == 0 || map.data.len() != w * h || params.max_peaks == 0 {
        return Vec::new();
    }
    let at = |c: isize, r: isize| -> f32 {
        if c < 0 || r < 0 || c >= w as isize || r >= h as isize {
            return f32::NEG_INFINITY;
        }
        let v = map.data[r as usize * w + c as usize];
        if v.is_finite() {
            v
        } else {
            f32::NEG_INFINITY
        }
    };
    let mut peaks = Vec::new();
    for r in 0..h as isize {
        for c in 0..w as isize {
            let v = at(c, r);
            // Non-finite values were mapped to −∞ above, so this is a plain comparison.
            if v <= params.threshold {
                continue;
            }
            let mut best = true;
            'n: for dr in -1..=1isize {
                for dc in -1..=1isize {
                    if dr == 0 && dc == 0 {
                        continue;
                    }
                    let u = at(c + dc, r + dr);
                    // A neighbour earlier in row-major order wins a tie.
                    let earlier = dr < 0 || (dr == 0 && dc < 0);
                    if u > v || (earlier && u == v) {
                        best = false;
                        break 'n;
                    }
                }
            }
            if best {
                peaks.push(Peak {
                    col: c as usize,
                    row: r as usize,
                    score: v,
                });
            }
        }
    }
    // Stable: equal scores keep row-major order.
    peaks.sort_by(|a, b| b.score.total_cmp(&a.score));
    let d2 = params.min_distance.max(0.0).powi(2);
    let mut kept: Vec<Peak> = Vec::new();
    for p in peaks {
        let far = kept.iter().all(|k| {
            let dx = k.col as f32 - p.col as f32;
            let dy = k.row as f32 - p.row as f32;
            dx * dx + dy * dy >= d2
        });
        if far {
            kept.push(p);
            if kept.len() == params.max_peaks {
                break;
            }
        }
    }
    kept
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map(w: usize, h: usize, cells: &[(usize, usize, f32)]) -> Map {
        let mut m = Map::zeros(w, h);
        for &(c, r, v) in cells {
            m.data[r * w + c] = v;
        }
        m
    }

    fn params(threshold: f32, min_distance: f32) -> PeakParams {
        PeakParams {
            threshold,
            min_distance,
            max_peaks: 16,
        }
    }

    #[test]
    fn two_separate_blobs_give_two_peaks_best_first() {
        // A blob around (2, 2) peaking at 0.9 and one around (8, 4) peaking at 0.7.
        let m = map(
            12,
            7,
            &[
                (1, 2, 0.5),
                (2, 2, 0.9),
                (3, 2, 0.6),
                (2, 1, 0.4),
                (8, 4, 0.7),
                (8, 5, 0.65),
                (9, 4, 0.3),
            ],
        );
        let p = find_peaks(&m, &params(0.2, 2.0));
        assert_eq!(p.len(), 2, "{p:?}");
        assert_eq!((p[0].col, p[0].row, p[0].score), (2, 2, 0.9));
        assert_eq!((p[1].col, p[1].row, p[1].score), (8, 4, 0.7));
        assert_eq!(p[0].centre(), (2.5, 2.5));
    }

    #[test]
    fn below_threshold_and_shoulders_are_not_peaks() {
        let m = map(6, 6, &[(2, 2, 0.3), (3, 2, 0.5), (4, 2, 0.29)]);
        // 0.5 is the only maximum; 0.3 is its shoulder; nothing above 0.5.
        assert_eq!(find_peaks(&m, &params(0.2, 0.0)).len(), 1);
        assert!(find_peaks(&m, &params(0.5, 0.0)).is_empty());
    }

    #[test]
    fn a_plateau_gives_one_peak_at_its_first_cell() {
        let m = map(5, 5, &[(1, 1, 0.8), (2, 1, 0.8), (1, 2, 0.8), (2, 2, 0.8)]);
        let p = find_peaks(&m, &params(0.1, 0.0));
        assert_eq!(p.len(), 1, "{p:?}");
        assert_eq!((p[0].col, p[0].row), (1, 1));
    }

    #[test]
    fn close_peaks_are_suppressed_by_the_better_one() {
        // Two maxima 3 cells apart (a valley between): kept at min_distance 2, merged at 4.
        let m = map(10, 3, &[(2, 1, 0.9), (3, 1, 0.2), (4, 1, 0.1), (5, 1, 0.6)]);
        assert_eq!(find_peaks(&m, &params(0.05, 2.0)).len(), 2);
        let p = find_peaks(&m, &params(0.05, 4.0));
        assert_eq!(p.len(), 1);
        assert_eq!(p[0].col, 2);
    }

    #[test]
    fn max_peaks_keeps_the_best_and_bad_maps_give_none() {
        let m = map(9, 1, &[(0, 0, 0.3), (3, 0, 0.9), (6, 0, 0.6)]);
        let p = find_peaks(
            &m,
            &PeakParams {
                threshold: 0.0,
                min_distance: 0.0,
                max_peaks: 2,
            },
        );
        assert_eq!(p.iter().map(|p| p.col).collect::<Vec<_>>(), vec![3, 6]);
        let bad = Map {
            width: 4,
            height: 4,
            data: vec![0.5; 3],
        };
        assert!(find_peaks(&bad, &params(0.0, 0.0)).is_empty());
        let nan = map(3, 3, &[(1, 1, f32::NAN)]);
        assert!(find_peaks(&nan, &params(-1.0, 0.0))
            .iter()
            .all(|p| p.score.is_finite()));
    }
}
