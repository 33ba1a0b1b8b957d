//! The extent of a part found at a point: the pixels round it that stand out from what it
//! lies on, connected to the point. A method whose instances are candidate points (compare,
//! match: their region is the label disc, which is not the part) gets each instance's real
//! `area` from it, and one detection per part: a candidate whose point lies on a better
//! one's extent is the same part (several peaks along one long shaft).
//!
//! Classical and class-agnostic, so that it holds on photographs as on rendered scenes: the
//! local background is the median colour of a ring round the point, the part is what
//! differs from it by more than the ring's own spread, grown from the point. Where the
//! part does not stand out (its colour is the bin's, or the ring is not background), the
//! extent is unknown: the instance keeps its disc, and only candidates closer than half a
//! label circle are merged. Two touching parts of one colour are one extent: the better
//! keeps its point and the other is merged, which the README lists among the limits. Pure;
//! no tensors.

use image::RgbImage;

use super::instances::Instance;

/// The work grid has about this many cells per label radius: enough for a part's outline,
/// and a 640 px frame costs a few thousand cells per instance.
const CELLS_PER_RADIUS: f32 = 12.0;
/// A part lies within this many label radii of its pickup point...
const REACH: f32 = 1.8;
/// ...and its background is read on the ring from `REACH` out to this.
const RING: f32 = 2.4;
/// A pixel is the part when its colour is this many times the ring's median distance from
/// the background colour away from it, and at least `MIN_CONTRAST` (0..255 units).
const CONTRAST: f32 = 3.0;
const MIN_CONTRAST: f32 = 18.0;
/// An extent that runs along more than this share of its window's edge did not separate
/// from its surroundings: unknown.
const MAX_EDGE_SHARE: f32 = 0.5;
/// An extent smaller than this share of the label disc is a speck of texture or glare, not
/// a part (a label circle is drawn round the part): unknown.
const MIN_DISC_SHARE: f32 = 0.125;

/// One part's extent: its cells on the frame's work grid.
#[derive(Debug, Clone, PartialEq)]
pub struct Extent {
    /// Frame pixels.
    pub area: f32,
    /// Work-grid cells (column, row), sorted.
    cells: Vec<(i32, i32)>,
    /// Work-grid cells per frame pixel.
    scale: f32,
}

impl Extent {
    /// The frame pixels of a `width` x `height` frame the part covers (row-major indices):
    /// where the depth under it is read.
    pub fn pixels(&self, width: u32, height: u32) -> Vec<usize> {
        let mut out = Vec::new();
        for &(u, v) in &self.cells {
            let x0 = ((u as f32 / self.scale).floor() as i64).max(0);
            let y0 = ((v as f32 / self.scale).floor() as i64).max(0);
            let x1 = (((u + 1) as f32 / self.scale).ceil() as i64).min(width as i64);
            let y1 = (((v + 1) as f32 / self.scale).ceil() as i64).min(height as i64);
            for y in y0..y1 {
                for x in x0..x1 {
                    out.push((y * width as i64 + x) as usize);
                }
            }
        }
        out.sort_unstable();
        out.dedup();
        out
    }

    /// Whether the frame point (x, y) lies on the part.
    pub fn contains(&self, x: f32, y: f32) -> bool {
        let c = (
            (x * self.scale).floor() as i32,
            (y * self.scale).floor() as i32,
        );
        self.cells.binary_search(&c).is_ok()
    }
}

/// The work grid's cells per frame pixel for a label radius (frame pixels): never finer
/// than the frame.
fn grid_scale(radius: f32) -> f32 {
    if radius > 0.0 {
        (CELLS_PER_RADIUS / radius).min(1.0)
    } else {
        1.0
    }
}

/// The mean colour of work cell (u, v): the frame pixels it covers.
fn cell_colour(rgb: &RgbImage, scale: f32, u: i32, v: i32) -> Option<[f32; 3]> {
    let (w, h) = (rgb.width() as i32, rgb.height() as i32);
    let x0 = ((u as f32 / scale).floor() as i32).max(0);
    let y0 = ((v as f32 / scale).floor() as i32).max(0);
    let x1 = (((u + 1) as f32 / scale).ceil() as i32).min(w).max(x0 + 1);
    let y1 = (((v + 1) as f32 / scale).ceil() as i32).min(h).max(y0 + 1);
    if x0 >= w || y0 >= h || u < 0 || v < 0 {
        return None;
    }
    let mut s = [0f32; 3];
    for y in y0..y1 {
        for x in x0..x1 {
            let p = rgb.get_pixel(x as u32, y as u32).0;
            for k in 0..3 {
                s[k] += p[k] as f32;
            }
        }
    }
    let n = ((x1 - x0) * (y1 - y0)) as f32;
    Some(s.map(|v| v / n))
}

fn distance(a: [f32; 3], b: [f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn median(v: &mut [f32]) -> f32 {
    if v.is_empty() {
        return 0.0;
    }
    let m = v.len() / 2;
    *v.select_nth_unstable_by(m, f32::total_cmp).1
}

/// The cells (window indices) above contrast `t`, 4-connected to the one nearest the
/// window's centre within half a label radius (`r`, cells) of it; `None` without one.
fn grow(
    away: &[f32],
    colour: &[Option<([f32; 3], f32)>],
    side: usize,
    rows: usize,
    r: f32,
    t: f32,
) -> Option<Vec<usize>> {
    let seed = (0..away.len())
        .filter(|&i| away[i] > t)
        .map(|i| (i, colour[i].map_or(f32::MAX, |(_, d)| d)))
        .filter(|&(_, d)| d <= 0.5 * r + 0.71)
        .min_by(|a, b| a.1.total_cmp(&b.1))?
        .0;
    let mut inside = vec![false; away.len()];
    let mut stack = vec![seed];
    inside[seed] = true;
    let mut out = Vec::new();
    while let Some(i) = stack.pop() {
        out.push(i);
        let (cu, cv) = ((i % side) as i32, (i / side) as i32);
        for (du, dv) in [(-1, 0), (1, 0), (0, -1), (0, 1)] {
            let (nu, nv) = (cu + du, cv + dv);
            if nu < 0 || nv < 0 || nu >= side as i32 || nv >= rows as i32 {
                continue;
            }
            let j = nv as usize * side + nu as usize;
            if !inside[j] && away[j] > t {
                inside[j] = true;
                stack.push(j);
            }
        }
    }
    Some(out)
}

/// The extent of the part at frame point (x, y), for parts of label radius `radius` (frame
/// pixels); `None` where it does not stand out from its surroundings.
pub fn extent(rgb: &RgbImage, (x, y): (f32, f32), radius: f32) -> Option<Extent> {
    if rgb.width() == 0
        || rgb.height() == 0
        || radius.is_nan()
        || radius <= 0.0
        || !x.is_finite()
        || !y.is_finite()
    {
        return None;
    }
    let s = grid_scale(radius);
    let r = radius * s;
    let (cx, cy) = (x * s, y * s);
    let (reach, ring) = (REACH * r, RING * r);
    let (u0, u1) = ((cx - ring).floor() as i32, (cx + ring).ceil() as i32);
    let (v0, v1) = ((cy - ring).floor() as i32, (cy + ring).ceil() as i32);
    let side = (u1 - u0 + 1) as usize;
    let rows = (v1 - v0 + 1) as usize;
    // The window's cells: colour and distance from the point (None off the frame).
    let mut colour = vec![None; side * rows];
    let mut ring_cells = Vec::new();
    for v in v0..=v1 {
        for u in u0..=u1 {
            let d = ((u as f32 + 0.5 - cx).powi(2) + (v as f32 + 0.5 - cy).powi(2)).sqrt();
            let c = cell_colour(rgb, s, u, v);
            if let Some(c) = c {
                if d > reach && d <= ring {
                    ring_cells.push(c);
                }
            }
            colour[(v - v0) as usize * side + (u - u0) as usize] = c.map(|c| (c, d));
        }
    }
    if ring_cells.len() < 8 {
        return None;
    }
    let channel = |k: usize| median(&mut ring_cells.iter().map(|c| c[k]).collect::<Vec<_>>());
    let background = [channel(0), channel(1), channel(2)];
    let spread = median(
        &mut ring_cells
            .iter()
            .map(|c| distance(*c, background))
            .collect::<Vec<_>>(),
    );
    let away: Vec<f32> = colour
        .iter()
        .map(|c| match c {
            Some((c, d)) if *d <= reach => distance(*c, background),
            _ => 0.0,
        })
        .collect();
    let contrast = (CONTRAST * spread).max(MIN_CONTRAST);
    // Grown at the noise floor first; then again at half the part's own typical contrast,
    // which leaves out what stands out only faintly: cells the part half covers, and the
    // part's shadow on the table.
    let grown = |t: f32| grow(&away, &colour, side, rows, r, t);
    let first = grown(contrast)?;
    let mut typical: Vec<f32> = first.iter().map(|&i| away[i]).collect();
    let t = contrast.max(0.5 * median(&mut typical));
    let region = grown(t)?;
    let on_edge = region
        .iter()
        .filter(|&&i| colour[i].is_some_and(|(_, d)| d > reach - 1.0))
        .count();
    let mut cells: Vec<(i32, i32)> = region
        .iter()
        .map(|&i| ((i % side) as i32 + u0, (i / side) as i32 + v0))
        .collect();
    let edge = 2.0 * std::f32::consts::PI * reach;
    if on_edge as f32 > MAX_EDGE_SHARE * edge
        || (region.len() as f32) < MIN_DISC_SHARE * std::f32::consts::PI * r * r
    {
        return None;
    }
    cells.sort_unstable();
    Some(Extent {
        area: cells.len() as f32 / (s * s),
        cells,
        scale: s,
    })
}

/// Two candidates on one extent are one part only this close (label radii): touching
/// parts of one colour share an extent, and their centres lie about two radii apart.
const SAME_PART_REACH: f32 = 1.5;

/// A method's point instances (best first, frame pixels) with their real extent: each
/// instance's `area` is its part's where the part stands out (else its disc's, as before),
/// and a candidate on a better one's part within 1.5 label radii of it, or closer to it
/// than half a label radius, is merged into it (dropped). `radius`: the label circle's,
/// frame pixels.
pub fn measured(rgb: &RgbImage, instances: &[Instance], radius: f32) -> Vec<Instance> {
    let mut kept: Vec<(Instance, Option<Extent>)> = Vec::with_capacity(instances.len());
    for i in instances {
        let same_part = kept.iter().any(|(k, e)| {
            let d = (k.x - i.x).hypot(k.y - i.y);
            d < 0.5 * radius
                || (d < SAME_PART_REACH * radius
                    && e.as_ref().is_some_and(|e| e.contains(i.x, i.y)))
        });
        if same_part {
            continue;
        }
        let e = extent(rgb, (i.x, i.y), radius);
        let area = e.as_ref().map_or(i.area, |e| e.area);
        kept.push((Instance { area, ..*i }, e));
    }
    kept.into_iter().map(|(i, _)| i).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A w x h frame of a noisy grey table (a fixed pattern, no RNG).
    fn table(w: u32, h: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            let n = ((x * 7 + y * 13) % 11) as u8;
            image::Rgb([120 + n, 124 + n, 128 + n])
        })
    }

    fn paint(img: &mut RgbImage, x0: u32, y0: u32, w: u32, h: u32, c: [u8; 3]) {
        for y in y0..y0 + h {
            for x in x0..x0 + w {
                img.put_pixel(x, y, image::Rgb(c));
            }
        }
    }

    fn inst(x: f32, y: f32, score: f32) -> Instance {
        Instance {
            x,
            y,
            area: 1.0,
            score,
            peak: score,
            x_mm: None,
            y_mm: None,
            z_mm: None,
        }
    }

    #[test]
    fn a_part_on_a_table_has_its_own_area() {
        let mut img = table(320, 240);
        // A 30 x 20 dark block: 600 px, well inside a label circle of radius 20.
        paint(&mut img, 100, 100, 30, 20, [40, 40, 45]);
        let e = extent(&img, (115.0, 110.0), 20.0).unwrap();
        assert!((e.area - 600.0).abs() < 60.0, "{}", e.area);
        assert!(e.contains(103.0, 103.0) && !e.contains(140.0, 110.0));
        // Its pixels are the block's, within the grid's rounding.
        let px = e.pixels(320, 240);
        assert!((px.len() as f32 - 600.0).abs() < 90.0, "{}", px.len());
        assert!(px
            .iter()
            .all(|&i| (98..133).contains(&(i % 320)) && (98..123).contains(&(i / 320))));
        // A bright one too (the contrast is a distance, not a sign).
        let mut img = table(320, 240);
        paint(&mut img, 50, 60, 16, 16, [250, 240, 10]);
        let e = extent(&img, (57.0, 68.0), 20.0).unwrap();
        assert!((e.area - 256.0).abs() < 40.0, "{}", e.area);
    }

    #[test]
    fn a_part_that_does_not_stand_out_has_no_extent() {
        let img = table(320, 240);
        assert!(extent(&img, (100.0, 100.0), 20.0).is_none());
        // A speck (a glint, a scratch) is not a part: 2 x 2 pixels under a circle of 20.
        let mut specked = table(320, 240);
        paint(&mut specked, 100, 100, 2, 2, [0, 0, 0]);
        assert!(extent(&specked, (100.5, 100.5), 20.0).is_none());
        // The point on a region that fills the whole window: not separated.
        let mut img = table(320, 240);
        paint(&mut img, 0, 0, 320, 240, [10, 10, 10]);
        paint(&mut img, 0, 0, 1, 1, [200, 200, 200]);
        assert!(extent(&img, (160.0, 120.0), 20.0).is_none());
        // Hostile input: nothing, never a panic.
        assert!(extent(&RgbImage::new(0, 0), (1.0, 1.0), 20.0).is_none());
        assert!(extent(&img, (f32::NAN, 1.0), 20.0).is_none());
        assert!(extent(&img, (1.0, 1.0), 0.0).is_none());
        assert!(extent(&img, (-500.0, 9000.0), 20.0).is_none());
    }

    #[test]
    fn peaks_along_one_long_part_are_one_detection_and_neighbours_stay_apart() {
        let mut img = table(320, 240);
        // A shaft 70 px long and 8 wide, and a separate washer to its right.
        paint(&mut img, 60, 116, 70, 8, [30, 30, 35]);
        paint(&mut img, 170, 112, 16, 16, [200, 60, 50]);
        // And a part of the shaft's colour touching its end, two radii from its point.
        paint(&mut img, 130, 112, 16, 16, [30, 30, 35]);
        let found = measured(
            &img,
            &[
                inst(100.0, 120.0, 0.9),
                inst(72.0, 120.0, 0.8),
                inst(125.0, 119.0, 0.7),
                inst(140.0, 120.0, 0.65),
                inst(178.0, 120.0, 0.6),
            ],
            20.0,
        );
        let xs: Vec<f32> = found.iter().map(|i| i.x).collect();
        assert_eq!(xs, [100.0, 140.0, 178.0], "{found:?}");
        // The shaft's area is the shaft (inside the reach of 36 px: 72 x 8 at most).
        assert!(
            found[0].area > 300.0 && found[0].area < 620.0,
            "{}",
            found[0].area
        );
        assert!((found[2].area - 256.0).abs() < 40.0, "{}", found[2].area);
        // Where nothing stands out, the disc's area stays and only near twins merge.
        let plain = table(320, 240);
        let found = measured(
            &plain,
            &[
                inst(100.0, 100.0, 0.9),
                inst(105.0, 100.0, 0.8),
                inst(160.0, 100.0, 0.7),
            ],
            20.0,
        );
        assert_eq!(found.len(), 2);
        assert!(found.iter().all(|i| i.area == 1.0));
    }

    /// On rendered scenes, against the renderer's own masks: how often the extent is
    /// known, and how its area compares with the part's visible area. A check, not a
    /// tuning: the constants above are not fitted to it.
    #[test]
    fn on_rendered_scenes_the_extent_is_the_parts_size() {
        use crate::data::synth::{render_scene, SynthConfig};
        let cfg = SynthConfig {
            width: 320,
            height: 240,
            needle_share: 0.0,
            depth: false,
        };
        let (mut known, mut total) = (0usize, 0usize);
        let mut ratios = Vec::new();
        for index in 0..24 {
            let scene = render_scene(&cfg, 5, index);
            for (k, o) in scene.objects.iter().enumerate() {
                let id = (k + 1) as u8;
                let truth = scene.mask.pixels().filter(|p| p.0[0] == id).count() as f32;
                if truth < 40.0 {
                    continue;
                }
                total += 1;
                if let Some(e) = extent(&scene.rgb, (o.x, o.y), o.radius) {
                    known += 1;
                    ratios.push(e.area / truth);
                }
            }
        }
        ratios.sort_by(f32::total_cmp);
        let median = ratios[ratios.len() / 2];
        eprintln!(
            "extent known for {known} of {total} parts; area / true area: median {median:.2}, \
             quartiles {:.2} {:.2}",
            ratios[ratios.len() / 4],
            ratios[ratios.len() * 3 / 4]
        );
        assert!(known * 10 >= total * 6, "{known} of {total}");
        assert!((0.6..1.6).contains(&median), "{median}");
    }
}
