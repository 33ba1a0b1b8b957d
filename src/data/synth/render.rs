//! One synthetic scene, from the random draw to pixels: the table, the placement of parts
//! (with the visible-share rule), shading, height-field shadows, lighting, blur and noise,
//! the depth image with its sensor faults, and the ground truth from the instance mask.
//! Pure: the output depends only on (config, seed, index).

use super::noise;
use super::parts::{self, Part, V3};
use super::{SynthConfig, SynthScene};
use crate::data::ObjectMeta;
use crate::domain::camera::{Calibration, Intrinsics};
use crate::domain::{Circle, Rng, ROBOCUP_CLASSES};
use nalgebra::{Point3, Vector3};

/// Placement keeps every earlier part at least this share visible, comfortably above the
/// 25 % below which a label stops meaning much.
pub(super) const MIN_VISIBLE: f32 = 0.4;

/// Whether a part covering `inside` pixels may go down, `overlap[k + 1]` of them on placed
/// part k (`(visible, full)` pixels): at most half of it on others, and no placed part left
/// with `MIN_VISIBLE` of itself or less. The share lying on others when it may.
pub(super) fn overlap_share(
    inside: u32,
    overlap: &[u32],
    placed: impl Iterator<Item = (u32, u32)>,
) -> Option<f32> {
    let covered: u32 = overlap[1..].iter().sum();
    let share = covered as f32 / inside as f32;
    if share > 0.5 {
        return None;
    }
    let mut placed = placed.enumerate();
    let hides = placed.any(|(k, (vis, full))| {
        (vis - overlap[k + 1].min(vis)) as f32 <= MIN_VISIBLE * full as f32
    });
    (!hides).then_some(share)
}
/// Focal length in pixels at 640 wide (about a 55° horizontal field of view).
const FOCAL_640: f32 = 620.0;

pub(super) struct Rendered {
    pub scene: SynthScene,
    /// Pixels each object would cover unoccluded and uncropped, in object order (for the
    /// visible-share checks of the tests).
    #[cfg_attr(not(test), allow(dead_code))]
    pub full_area: Vec<u32>,
}

/// Haystack size: 2 to 12, geometric-like so that most scenes hold 2 to 4 parts.
pub(super) fn haystack_count(rng: &mut Rng) -> usize {
    let mut n = 2;
    while n < 12 && rng.chance(0.6) {
        n += 1;
    }
    n
}

impl Look {
    /// Ambient plus Lambert from the lamp at table point (x, y, z) mm with normal n.
    fn lit(&self, x: f32, y: f32, z: f32, n: V3, _shin: i32) -> f32 {
        let l = unit([self.lamp[0] - x, self.lamp[1] - y, self.lamp[2] - z]);
        self.ambient + self.kd * dot(n, l).max(0.0)
    }

    /// Blinn-Phong highlight toward the camera.
    fn lit_spec(&self, x: f32, y: f32, z: f32, n: V3, shin: i32) -> f32 {
        let l = unit([self.lamp[0] - x, self.lamp[1] - y, self.lamp[2] - z]);
        let v = unit([self.eye[0] - x, self.eye[1] - y, self.eye[2] - z]);
        let hv = unit([l[0] + v[0], l[1] + v[1], l[2] + v[2]]);
        dot(n, hv).max(0.0).powi(shin)
    }
}

fn dot(a: V3, b: V3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn unit(v: V3) -> V3 {
    let n = dot(v, v).sqrt().max(1e-6);
    [v[0] / n, v[1] / n, v[2] / n]
}

struct Look {
    scale: f32,
    cam: f32,
    /// Direction toward the light from the middle of the table (for shadows).
    light: V3,
    /// The lamp, in table mm (x right, y down, z up); the camera sits at `eye`.
    lamp: V3,
    eye: V3,
    /// Sheen of the table itself.
    table_ks: f32,
    ambient: f32,
    kd: f32,
    ks: f32,
    tint: V3,
}

enum Table {
    Wood {
        base: V3,
        dark: V3,
        c: f32,
        s: f32,
        freq: f32,
        plank: f32,
        seed: u32,
    },
    Plain {
        base: V3,
        amp: f32,
        grain: f32,
        seed: u32,
    },
    Speckle {
        base: V3,
        alt: V3,
        density: f32,
        size: f32,
        seed: u32,
    },
}

impl Table {
    fn draw(rng: &mut Rng) -> Table {
        let seed = rng.next_u64() as u32;
        match rng.below(10) {
            0..=2 => {
                // Beech, oak, birch plywood, and now and then a dark stained top.
                const WOODS: [V3; 4] = [
                    [0.74, 0.62, 0.48],
                    [0.66, 0.53, 0.38],
                    [0.78, 0.69, 0.55],
                    [0.45, 0.34, 0.26],
                ];
                let pick = WOODS[rng.below(4)];
                let b = rng.range(0.85, 1.1);
                let hue = rng.range(-0.03, 0.03);
                let base = [pick[0] * b, (pick[1] + hue) * b, (pick[2] + hue) * b];
                let ang = rng.range(0.0, std::f32::consts::PI);
                let k = rng.range(0.7, 0.85);
                Table::Wood {
                    base,
                    dark: [base[0] * k, base[1] * k * 0.9, base[2] * k * 0.8],
                    c: ang.cos(),
                    s: ang.sin(),
                    freq: rng.range(0.35, 0.9),
                    plank: rng.range(200.0, 600.0),
                    seed,
                }
            }
            3..=5 => {
                let g = rng.range(0.3, 0.62);
                let t = rng.range(-0.03, 0.03);
                Table::Plain {
                    base: [g * (1.0 + t), g, g * (1.0 - t)],
                    amp: rng.range(0.03, 0.1),
                    grain: rng.range(0.01, 0.04),
                    seed,
                }
            }
            6..=7 => {
                let g = rng.range(0.78, 0.93);
                let t = rng.range(-0.02, 0.02);
                Table::Plain {
                    base: [g * (1.0 + t), g, g * (1.0 - t)],
                    amp: rng.range(0.02, 0.06),
                    grain: rng.range(0.005, 0.02),
                    seed,
                }
            }
            _ => {
                let g = rng.range(0.18, 0.55);
                // Grey, green-grey or blue-grey mats and stone-like laminate.
                let (tg, tb) = match rng.below(3) {
                    0 => (1.0, 1.0),
                    1 => (1.08, 0.98),
                    _ => (1.02, 1.08),
                };
                let base = [g, g * tg, g * tb];
                let f = if rng.chance(0.5) {
                    rng.range(1.15, 1.4)
                } else {
                    rng.range(0.7, 0.85)
                };
                Table::Speckle {
                    base,
                    alt: [base[0] * f, base[1] * f, base[2] * f],
                    density: rng.range(0.05, 0.25),
                    size: rng.range(0.5, 1.5),
                    seed,
                }
            }
        }
    }

    /// The low-frequency part of the texture at (x, y) mm, sampled on a coarse grid.
    /// Rough mean albedo, for the camera's auto exposure.
    fn mean(&self) -> f32 {
        let m = |c: V3| (c[0] + c[1] + c[2]) / 3.0;
        match *self {
            Table::Wood { base, dark, .. } => 0.6 * m(base) + 0.4 * m(dark),
            Table::Plain { base, .. } => m(base),
            Table::Speckle {
                base, alt, density, ..
            } => m(base) * (1.0 - density) + m(alt) * density,
        }
    }

    fn low(&self, x: f32, y: f32) -> f32 {
        match *self {
            Table::Wood { c, s, seed, .. } => {
                let along = x * c + y * s;
                let across = -x * s + y * c;
                noise::fbm(along * 0.0025, across * 0.008, seed, 3) * 40.0
            }
            Table::Plain { seed, .. } => noise::fbm(x * 0.006, y * 0.006, seed, 3) - 0.5,
            Table::Speckle { seed, .. } => noise::fbm(x * 0.01, y * 0.01, seed ^ 3, 2) - 0.5,
        }
    }

    /// Albedo at table position (x, y) in mm, so the texture keeps its physical size;
    /// `low` is [`Table::low`] there.
    fn albedo(&self, x: f32, y: f32, px: i32, py: i32, low: f32) -> V3 {
        match *self {
            Table::Wood {
                base,
                dark,
                c,
                s,
                freq,
                plank,
                seed,
            } => {
                let along = x * c + y * s;
                let across = -x * s + y * c;
                let warp = low;
                let ring = (0.5 + 0.5 * (across * freq + warp).sin()).powi(3);
                let fine = noise::value(along * 0.015, across * 1.2, seed ^ 0x55);
                let plank_i = noise::floor_i(across / plank);
                let tone = 0.95 + 0.1 * noise::hash01(plank_i, 7, seed);
                let off = across - plank_i as f32 * plank;
                let seam = off.min(plank - off);
                let mut t = ring * 0.45 + fine * 0.45;
                if seam < 0.5 {
                    t = 1.3;
                }
                let mut out = [0.0; 3];
                for i in 0..3 {
                    out[i] = (base[i] + (dark[i] - base[i]) * t) * tone;
                }
                out
            }
            Table::Plain {
                base,
                amp,
                grain,
                seed,
            } => {
                let g = 1.0 + 2.0 * amp * low + grain * noise::gauss(px, py, seed ^ 0xa5);
                [base[0] * g, base[1] * g, base[2] * g]
            }
            Table::Speckle {
                base,
                alt,
                density,
                size,
                seed,
            } => {
                let n = noise::value(x / size, y / size, seed);
                let low = 1.0 + 0.12 * low;
                let g = 1.0 + 0.05 * noise::gauss(px, py, seed ^ 0x17);
                if n < density {
                    [alt[0] * g, alt[1] * g, alt[2] * g]
                } else {
                    [base[0] * g * low, base[1] * g * low, base[2] * g * low]
                }
            }
        }
    }
}

struct Pose {
    cx: f32,
    cy: f32,
    c: f32,
    s: f32,
    inv: f32,
}

impl Pose {
    fn local(&self, px: i32, py: i32) -> (f32, f32) {
        let dx = (px as f32 - self.cx) * self.inv;
        let dy = (py as f32 - self.cy) * self.inv;
        (dx * self.c + dy * self.s, -dx * self.s + dy * self.c)
    }

    fn to_image(&self, n: V3) -> V3 {
        [
            n[0] * self.c - n[1] * self.s,
            n[0] * self.s + n[1] * self.c,
            n[2],
        ]
    }

    /// Visits the pixels of the rotated box (hu, hv) mm, row by row with an exact span per
    /// row, so that thin rotated parts do not cost their whole bounding square.
    fn for_each(&self, hu: f32, hv: f32, clip: Option<(i32, i32)>, mut f: impl FnMut(i32, i32)) {
        let scale = 1.0 / self.inv;
        let (hu, hv) = (hu * scale + 1.5, hv * scale + 1.5);
        let r = hu.hypot(hv);
        let mut y0 = (self.cy - r).floor() as i32;
        let mut y1 = (self.cy + r).ceil() as i32;
        if let Some((_, h)) = clip {
            y0 = y0.max(0);
            y1 = y1.min(h - 1);
        }
        for py in y0..=y1 {
            let dy = py as f32 - self.cy;
            let (mut lo, mut hi) = (-r, r);
            // |dx c + dy s| <= hu and |-dx s + dy c| <= hv
            for (a, b, lim) in [(self.c, dy * self.s, hu), (-self.s, dy * self.c, hv)] {
                if a.abs() > 1e-6 {
                    let p = (-lim - b) / a;
                    let q = (lim - b) / a;
                    lo = lo.max(p.min(q));
                    hi = hi.min(p.max(q));
                } else if b.abs() > lim {
                    hi = lo - 1.0;
                }
            }
            if hi < lo {
                continue;
            }
            let mut x0 = (self.cx + lo).floor() as i32;
            let mut x1 = (self.cx + hi).ceil() as i32;
            if let Some((w, _)) = clip {
                x0 = x0.max(0);
                x1 = x1.min(w - 1);
            }
            for px in x0..=x1 {
                f(px, py);
            }
        }
    }
}

struct Placed {
    class: usize,
    full: u32,
    vis: u32,
    cx: f32,
    cy: f32,
    reach: f32,
}

pub(super) fn render(cfg: &SynthConfig, seed: u64, index: u64) -> Rendered {
    let mut rng = Rng::derive(seed, index);
    let (w, h) = (cfg.width as usize, cfg.height as usize);
    let (wi, hi) = (w as i32, h as i32);
    let size = cfg.width as f32 / 640.0;
    let cam = rng.range(400.0, 600.0);
    let scale = FOCAL_640 * size / cam;
    let aa = 1.0 / scale;

    let az = rng.range(0.0, std::f32::consts::TAU);
    let el = rng.range(0.7, 1.3);
    let light = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
    // A lamp at finite distance, so that highlights sit where the mirror angle is met
    // instead of lighting whole flat faces.
    let (mx, my) = (w as f32 * 0.5 / scale, h as f32 * 0.5 / scale);
    let lz = rng.range(700.0, 1400.0);
    let ld = lz * el.cos() / el.sin();
    let lamp = [mx + ld * az.cos(), my + ld * az.sin(), lz];
    let warm = rng.range(-0.06, 0.06);
    let look = Look {
        scale,
        cam,
        light,
        lamp,
        eye: [mx, my, cam],
        table_ks: if rng.chance(0.5) {
            rng.range(0.03, 0.15)
        } else {
            0.0
        },
        ambient: rng.range(0.35, 0.5),
        kd: rng.range(0.45, 0.7),
        ks: rng.range(0.5, 0.9),
        tint: [1.0 + warm, 1.0, 1.0 - warm],
    };
    let table = Table::draw(&mut rng);

    let needle = rng.chance(cfg.needle_share);
    let count = if needle { 1 } else { haystack_count(&mut rng) };
    let mut classes: Vec<usize> = Vec::with_capacity(count);
    for i in 0..count {
        let c = if i > 0 && rng.chance(0.15) {
            classes[rng.below(i)]
        } else {
            rng.below(parts::CLASS_COUNT)
        };
        classes.push(c);
    }

    let n = w * h;
    let mut rgb = vec![[0.0f32; 3]; n];
    let mut height = vec![0.0f32; n];
    let mut owner = vec![0u8; n];
    let mut spec = vec![0.0f32; n];

    let table_shade = look.ambient + look.kd * look.light[2];
    let low = noise::coarse(w, h, 4, |x, y| table.low(x / scale, y / scale));
    // The table's shading changes slowly: evaluate it on the coarse grid too.
    let tshade = noise::coarse(w, h, 8, |x, y| {
        look.lit(x / scale, y / scale, 0.0, [0.0, 0.0, 1.0], 10)
    });
    let tspec = noise::coarse(w, h, 8, |x, y| {
        look.table_ks * look.lit_spec(x / scale, y / scale, 0.0, [0.0, 0.0, 1.0], 10)
    });
    for py in 0..hi {
        for px in 0..wi {
            let p = py as usize * w + px as usize;
            let a = table.albedo(px as f32 / scale, py as f32 / scale, px, py, low[p]);
            for ch in 0..3 {
                rgb[p][ch] = (a[ch] * tshade[p] + tspec[p]) * look.tint[ch];
            }
        }
    }

    let mut placed: Vec<Placed> = Vec::new();
    let mut overlap = vec![0u32; count + 1];
    for &class in &classes {
        let part = Part::new(class, &mut rng);
        let reach = part.half[0].hypot(part.half[1]) * scale;
        for _attempt in 0..40 {
            let theta = rng.range(0.0, std::f32::consts::TAU);
            let (cx, cy) = if !placed.is_empty() && rng.chance(0.45) {
                let k = rng.below(placed.len());
                let ang = rng.range(0.0, std::f32::consts::TAU);
                let d = (placed[k].reach + reach) * 0.5 * rng.range(0.45, 1.1);
                (placed[k].cx + d * ang.cos(), placed[k].cy + d * ang.sin())
            } else if needle {
                let mx = (reach * 0.8).min(w as f32 * 0.5);
                let my = (reach * 0.8).min(h as f32 * 0.5);
                (
                    rng.range(mx, (w as f32 - mx).max(mx + 1.0)),
                    rng.range(my, (h as f32 - my).max(my + 1.0)),
                )
            } else {
                // Parts lie in the table area in front of the arm: mostly around the
                // middle of the frame, some toward the edges.
                let gx = (0.5 + 0.2 * rng.normal()).clamp(0.04, 0.96);
                let gy = (0.5 + 0.2 * rng.normal()).clamp(0.04, 0.96);
                (gx * w as f32, gy * h as f32)
            };
            let pose = Pose {
                cx,
                cy,
                c: theta.cos(),
                s: theta.sin(),
                inv: aa,
            };
            // Footprint: what this pose would cover, and whom it would hide.
            overlap.iter_mut().for_each(|o| *o = 0);
            let (mut full, mut inside, mut under_max) = (0u32, 0u32, 0.0f32);
            pose.for_each(part.half[0], part.half[1], None, |px, py| {
                let (u, v) = pose.local(px, py);
                if part.outline(u, v) < 0.0 {
                    full += 1;
                    if px >= 0 && py >= 0 && px < wi && py < hi {
                        inside += 1;
                        let p = py as usize * w + px as usize;
                        overlap[owner[p] as usize] += 1;
                        under_max = under_max.max(height[p]);
                    }
                }
            });
            let min_in = if needle { 0.97 } else { 0.7 };
            if full == 0
                || (inside as f32) < min_in * full as f32
                || inside < (12.0 * size * size) as u32
            {
                continue;
            }
            let Some(share) =
                overlap_share(inside, &overlap, placed.iter().map(|p| (p.vis, p.full)))
            else {
                continue;
            };
            // Paint: a part resting on others is lifted by part of their height.
            let base = under_max * (share * 2.0).min(1.0) * 0.85;
            let id = (placed.len() + 1) as u8;
            pose.for_each(part.half[0], part.half[1], Some((wi, hi)), |px, py| {
                let (u, v) = pose.local(px, py);
                let Some(hit) = part.eval(u, v, aa) else {
                    return;
                };
                let cov = (0.5 - hit.sd / aa).clamp(0.0, 1.0);
                if cov <= 0.0 {
                    return;
                }
                let nrm = pose.to_image(hit.n);
                let (xm, ym, z) = (px as f32 * aa, py as f32 * aa, base + hit.height);
                let diffuse = look.lit(xm, ym, z, nrm, part.shininess);
                let sp = hit.spec * look.ks * look.lit_spec(xm, ym, z, nrm, part.shininess);
                let p = py as usize * w + px as usize;
                for ((o, a), t) in rgb[p].iter_mut().zip(hit.albedo).zip(look.tint) {
                    let c = (a * diffuse + sp) * t;
                    *o += (c - *o) * cov;
                }
                if hit.sd < 0.0 {
                    owner[p] = id;
                    height[p] = base + hit.height;
                    spec[p] = sp;
                }
            });
            for (k, pl) in placed.iter_mut().enumerate() {
                pl.vis -= overlap[k + 1].min(pl.vis);
            }
            placed.push(Placed {
                class: part.class,
                full,
                vis: inside,
                cx,
                cy,
                reach,
            });
            break;
        }
    }

    shadows(&mut rng, &look, w, h, &height, &mut rgb);
    // Auto exposure pulls the table toward mid grey, but only part of the way.
    let lum = (table.mean() * table_shade).max(0.05);
    let exposure = (rng.range(0.45, 0.65) / lum).powf(0.6).clamp(0.8, 1.35);
    let rgb8 = finish_rgb(&mut rng, w, h, size, exposure, rgb);
    let (true_depth, depth, tilt) = depth_image(&mut rng, cfg, &look, w, h, size, &height, &spec);
    let camera = camera_of(&look, w, h, tilt);

    // Ground truth from the instance mask: the pickup point is the centre of gravity of
    // what is visible.
    let k = placed.len();
    let cents = mask_centroids(&owner, w, k);
    let radius = Circle::default_radius(cfg.width);
    let mut dsum = vec![(0.0f64, 0u64); k];
    for (p, &o) in owner.iter().enumerate() {
        if o > 0 {
            let (cx, cy) = cents[o as usize - 1];
            let dx = (p % w) as f32 - cx;
            let dy = (p / w) as f32 - cy;
            if dx * dx + dy * dy < radius * radius {
                let d = &mut dsum[o as usize - 1];
                d.0 += true_depth[p] as f64;
                d.1 += 1;
            }
        }
    }
    let objects = placed
        .iter()
        .enumerate()
        .map(|(i, pl)| {
            let (x, y) = cents[i];
            let (xi, yi) = (x.round() as usize, y.round() as usize);
            let at = yi.min(h - 1) * w + xi.min(w - 1);
            // The depth of the part itself at the pickup point; where that point falls in
            // a hole (a nut's bore), the mean of the part's own pixels around it.
            let depth_mm = if owner[at] as usize == i + 1 {
                true_depth[at]
            } else if dsum[i].1 > 0 {
                (dsum[i].0 / dsum[i].1 as f64) as f32
            } else {
                look.cam
            };
            // Where this renderer put the point on the table (its pixels are the table's
            // millimetres times `scale`, the table tilted in depth only).
            let on_table = camera.as_ref().map(|c| {
                let (tx, ty) = tilt;
                let plane = look.cam + tx * (x / w as f32 - 0.5) + ty * (y / h as f32 - 0.5);
                let p = Point3::new(
                    ((x - w as f32 * 0.5) / look.scale) as f64,
                    ((y - h as f32 * 0.5) / look.scale) as f64,
                    plane as f64,
                );
                c.to_robot(&p)
            });
            ObjectMeta {
                class: ROBOCUP_CLASSES[pl.class].to_string(),
                x,
                y,
                radius,
                depth_mm: Some((depth_mm * 10.0).round() / 10.0),
                robot_mm: camera
                    .as_ref()
                    .and_then(|c| super::truth_mm(c, x, y, depth_mm)),
                table_mm: on_table.map(|p| [super::mm(p.x), super::mm(p.y)]),
            }
        })
        .collect();
    let full_area = placed.iter().map(|p| p.full).collect();
    let mask = image::GrayImage::from_raw(cfg.width, cfg.height, owner).unwrap_or_default();
    Rendered {
        scene: SynthScene {
            rgb: rgb8,
            depth: if cfg.depth { Some(depth) } else { None },
            mask,
            objects,
            calibration: camera,
        },
        full_area,
    }
}

/// Soft shadows by marching the height field toward the light, plus contact darkening
/// where parts meet the table.
fn shadows(rng: &mut Rng, look: &Look, w: usize, h: usize, height: &[f32], rgb: &mut [[f32; 3]]) {
    let hmax = height.iter().cloned().fold(0.0f32, f32::max);
    let strength = rng.range(0.3, 0.6);
    let soft = (rng.range(2.0, 6.0) * look.scale).max(1.0) as usize;
    if hmax <= 0.5 {
        return;
    }
    let horiz = look.light[0].hypot(look.light[1]).max(1e-3);
    let (dx, dy) = (look.light[0] / horiz, look.light[1] / horiz);
    let per_mm = look.scale * horiz / look.light[2].max(0.2);
    const STEPS: [f32; 11] = [1.0, 2.0, 3.5, 5.0, 7.5, 10.0, 14.0, 19.0, 25.0, 33.0, 45.0];
    // Integer offsets per step: the march needs no rounding per pixel.
    let offs: Vec<(f32, i64, i64)> = STEPS
        .iter()
        .map(|&t| {
            let ox = (dx * t * per_mm).round() as i64;
            let oy = (dy * t * per_mm).round() as i64;
            (t, ox, oy)
        })
        .collect();
    let mut ind = vec![0.0f32; w * h];
    let mut contact = vec![0.0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let p = y * w + x;
            let h0 = height[p];
            contact[p] = if h0 > 3.0 { 1.0 } else { 0.0 };
            for &(t, ox, oy) in offs.iter() {
                if h0 + t > hmax {
                    break;
                }
                let qx = x as i64 + ox;
                let qy = y as i64 + oy;
                if qx < 0 || qy < 0 || qx >= w as i64 || qy >= h as i64 {
                    break;
                }
                if height[qy as usize * w + qx as usize] > h0 + t {
                    ind[p] = 1.0;
                    break;
                }
            }
        }
    }
    box_blur(&mut ind, w, h, soft);
    box_blur(&mut ind, w, h, soft);
    let cr = (3.0 * look.scale).max(1.0) as usize;
    box_blur(&mut contact, w, h, cr);
    for p in 0..w * h {
        let mut f = 1.0 - strength * ind[p];
        if height[p] < 1.0 {
            f *= 1.0 - 0.3 * contact[p];
        }
        for c in rgb[p].iter_mut() {
            *c *= f;
        }
    }
}

/// Separable box blur with radius r, clamped at the borders.
pub(super) fn box_blur(buf: &mut [f32], w: usize, h: usize, r: usize) {
    if r == 0 || w == 0 || h == 0 {
        return;
    }
    let mut tmp = vec![0.0f32; w.max(h)];
    let norm = 1.0 / (2 * r + 1) as f32;
    for y in 0..h {
        let row = &mut buf[y * w..(y + 1) * w];
        let get = |i: i64| row[i.clamp(0, w as i64 - 1) as usize];
        let mut acc: f32 = (-(r as i64)..=r as i64).map(get).sum();
        for (x, t) in tmp.iter_mut().enumerate().take(w) {
            *t = acc * norm;
            acc += get(x as i64 + r as i64 + 1) - get(x as i64 - r as i64);
        }
        row.copy_from_slice(&tmp[..w]);
    }
    // Vertical pass row by row with a running row of sums, which keeps memory access
    // sequential.
    let row = |i: i64| i.clamp(0, h as i64 - 1) as usize * w;
    let mut acc = vec![0.0f32; w];
    for i in -(r as i64)..=r as i64 {
        let o = row(i);
        for x in 0..w {
            acc[x] += buf[o + x];
        }
    }
    let src = buf.to_vec();
    for y in 0..h {
        let (add, sub) = (row(y as i64 + r as i64 + 1), row(y as i64 - r as i64));
        for x in 0..w {
            buf[y * w + x] = acc[x] * norm;
            acc[x] += src[add + x] - src[sub + x];
        }
    }
}

/// Lighting falloff, lens blur, sensor noise and 8-bit quantisation.
fn finish_rgb(
    rng: &mut Rng,
    w: usize,
    h: usize,
    size: f32,
    exposure: f32,
    mut rgb: Vec<[f32; 3]>,
) -> image::RgbImage {
    let ga = rng.range(0.0, 0.45);
    let gang = rng.range(0.0, std::f32::consts::TAU);
    let (gx, gy) = (gang.cos(), gang.sin());
    let vig = rng.range(0.05, 0.3);
    let (hx, hy, hr, hs) = (
        rng.range(0.0, w as f32),
        rng.range(0.0, h as f32),
        rng.range(0.2, 0.6) * w as f32,
        if rng.chance(0.35) {
            rng.range(0.04, 0.15)
        } else {
            0.0
        },
    );
    let (cx, cy) = (w as f32 * 0.5, h as f32 * 0.5);
    let rmax2 = cx * cx + cy * cy;
    for y in 0..h {
        for x in 0..w {
            let (fx, fy) = (x as f32 - cx, y as f32 - cy);
            let grad = 1.0 + ga * (fx * gx + fy * gy) / w as f32;
            let v = 1.0 - vig * (fx * fx + fy * fy) / rmax2;
            let (ex, ey) = (x as f32 - hx, y as f32 - hy);
            let hot = if hs > 0.0 {
                hs * (-(ex * ex + ey * ey) / (hr * hr)).exp()
            } else {
                0.0
            };
            let g = exposure * (grad * v + hot);
            for c in rgb[y * w + x].iter_mut() {
                *c *= g;
            }
        }
    }
    // Lens blur: a 3-tap kernel, applied twice on some frames.
    let b = rng.range(0.08, 0.3) * size.clamp(0.5, 1.5).min(1.0);
    let passes = if rng.chance(0.25) { 2 } else { 1 };
    for _ in 0..passes {
        blur3(&mut rgb, w, h, b);
    }
    let sigma = rng.range(1.2, 4.5) / 255.0;
    let nseed = rng.next_u64() as u32;
    let mut out = image::RgbImage::new(w as u32, h as u32);
    for (p, px) in out.pixels_mut().enumerate() {
        let (x, y) = ((p % w) as i32, (p / w) as i32);
        let lum = noise::gauss(x, y, nseed);
        for (ch, (o, &v)) in px.0.iter_mut().zip(rgb[p].iter()).enumerate() {
            let chroma = noise::gauss(x, y, nseed ^ ((ch as u32 + 1) * 0x9e37));
            let n = sigma * (0.5 + 0.7 * v.max(0.0).sqrt()) * (lum * 0.7 + 0.5 * chroma);
            // `as u8` saturates, so this clamps too.
            *o = ((v + n) * 255.0 + 0.5) as u8;
        }
    }
    out
}

pub(super) fn blur3(rgb: &mut [[f32; 3]], w: usize, h: usize, b: f32) {
    let m = 1.0 - 2.0 * b;
    let mut tmp = rgb.to_vec();
    for y in 0..h {
        for x in 0..w {
            let l = rgb[y * w + x.saturating_sub(1)];
            let c = rgb[y * w + x];
            let r = rgb[y * w + (x + 1).min(w - 1)];
            for ch in 0..3 {
                tmp[y * w + x][ch] = b * (l[ch] + r[ch]) + m * c[ch];
            }
        }
    }
    for y in 0..h {
        for x in 0..w {
            let u = tmp[y.saturating_sub(1) * w + x];
            let c = tmp[y * w + x];
            let d = tmp[(y + 1).min(h - 1) * w + x];
            for ch in 0..3 {
                rgb[y * w + x][ch] = b * (u[ch] + d[ch]) + m * c[ch];
            }
        }
    }
}

/// The true distance per pixel, and the sensor's 16-bit reading of it: a slightly tilted
/// table, Gaussian noise, and invalid (0) pixels in the projector's shadow beside raised
/// edges, at specular glints, in a few random blobs and sometimes in a band at the left.
#[allow(clippy::too_many_arguments)]
fn depth_image(
    rng: &mut Rng,
    cfg: &SynthConfig,
    look: &Look,
    w: usize,
    h: usize,
    size: f32,
    height: &[f32],
    spec: &[f32],
) -> (Vec<f32>, Vec<u16>, (f32, f32)) {
    let tx = rng.range(-15.0, 15.0);
    let ty = rng.range(-15.0, 15.0);
    let sigma = rng.range(0.7, 1.6) * (look.cam / 500.0).powi(2);
    let dseed = rng.next_u64() as u32;
    let band_k = rng.range(0.04, 0.12) * look.scale;
    let blobs = rng.below(4);
    let blob: Vec<(f32, f32, f32)> = (0..blobs)
        .map(|_| {
            (
                rng.range(0.0, w as f32),
                rng.range(0.0, h as f32),
                rng.range(2.0, 7.0) * size,
            )
        })
        .collect();
    let left = if rng.chance(0.4) {
        rng.range(2.0, 24.0) * size
    } else {
        0.0
    };
    let mut truth = vec![0.0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let p = y * w + x;
            let plane =
                look.cam + tx * (x as f32 / w as f32 - 0.5) + ty * (y as f32 / h as f32 - 0.5);
            truth[p] = plane - height[p];
        }
    }
    if !cfg.depth {
        return (truth, Vec::new(), (tx, ty));
    }
    let mut out = vec![0u16; w * h];
    let wobble = noise::coarse(w, h, 8, |x, y| {
        (noise::fbm(x * 0.02, y * 0.02, dseed ^ 9, 2) - 0.5) * 1.6
    });
    for y in 0..h {
        for x in 0..w {
            let p = y * w + x;
            let d = truth[p] + sigma * noise::gauss(x as i32, y as i32, dseed) + wobble[p];
            out[p] = (d + 0.5).clamp(1.0, 65535.0) as u16;
        }
    }
    for y in 0..h {
        for x in 0..w.saturating_sub(1) {
            let p = y * w + x;
            let jump = height[p + 1] - height[p];
            if jump > 6.0 {
                let k =
                    ((jump * band_k).round() as usize).clamp(1, (10.0 * size).max(1.0) as usize);
                for i in 0..k.min(x + 1) {
                    out[p - i] = 0;
                }
            }
            let edge = (height[p + 1] - height[p]).abs() > 4.0
                || (y + 1 < h && (height[p + w] - height[p]).abs() > 4.0);
            if edge && noise::hash01(x as i32, y as i32, dseed ^ 0x33) < 0.45 {
                out[p] = 0;
            }
        }
    }
    let ragged: Vec<f32> = (0..h)
        .map(|y| left + noise::value(y as f32 * 0.2, 0.5, dseed ^ 0x99) * 4.0 * size)
        .collect();
    for (p, d) in out.iter_mut().enumerate() {
        let (x, y) = (p % w, p / w);
        if spec[p] > 0.45 && noise::hash01(x as i32, y as i32, dseed ^ 0x77) < 0.85 {
            *d = 0;
        }
        if left > 0.0 && (x as f32) < ragged[y] {
            *d = 0;
        }
        for &(bx, by, br) in &blob {
            let (ex, ey) = (x as f32 - bx, y as f32 - by);
            if ex * ex + ey * ey > 1.7 * br * br {
                continue;
            }
            let r = br * (0.7 + 0.6 * noise::value(x as f32 * 0.3, y as f32 * 0.3, dseed ^ 0x5a));
            if ex * ex + ey * ey < r * r {
                *d = 0;
            }
        }
    }
    (truth, out, (tx, ty))
}

/// This renderer's camera as a calibration: focal length `scale * cam`, the principal
/// point under the eye (the image's middle, `w / 2`), and the table as the plane its depth
/// image draws, `cam + tx (x / w - 0.5) + ty (y / h - 0.5)`, taken in millimetres at the
/// table's distance. The renderer maps pixels to the table orthographically, so a pinhole
/// model matches it to the table's tilt (at most 1.5 % of the distance from the middle).
fn camera_of(look: &Look, w: usize, h: usize, (tx, ty): (f32, f32)) -> Option<Calibration> {
    let f = (look.scale * look.cam) as f64;
    let intr = Intrinsics::ideal(w as u32, h as u32, f, w as f64 * 0.5, h as f64 * 0.5).ok()?;
    let cam = look.cam as f64;
    // dZ/dX = tx / (w / scale) at the table's distance.
    let a = tx as f64 * look.scale as f64 / w as f64;
    let b = ty as f64 * look.scale as f64 / h as f64;
    Calibration::over_table(intr, Vector3::new(-a, -b, 1.0), cam).ok()
}

/// The centre of gravity of each object's visible pixels in an instance mask (`owner`:
/// 0 = table, k = object k - 1), the pickup points of the ground truth.
pub(super) fn mask_centroids(owner: &[u8], w: usize, k: usize) -> Vec<(f32, f32)> {
    let mut sums = vec![(0.0f64, 0.0f64, 0u64); k];
    for (p, &o) in owner.iter().enumerate() {
        if o > 0 {
            let s = &mut sums[o as usize - 1];
            s.0 += (p % w) as f64;
            s.1 += (p / w) as f64;
            s.2 += 1;
        }
    }
    sums.iter()
        .map(|s| {
            let c = s.2.max(1) as f64;
            ((s.0 / c) as f32, (s.1 / c) as f32)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_blur_keeps_constants_and_spreads_a_point() {
        let (w, h) = (9, 7);
        let mut c = vec![2.0f32; w * h];
        box_blur(&mut c, w, h, 2);
        assert!(c.iter().all(|v| (v - 2.0).abs() < 1e-5));
        let mut p = vec![0.0f32; w * h];
        p[3 * w + 4] = 25.0;
        box_blur(&mut p, w, h, 2);
        assert!((p[3 * w + 4] - 1.0).abs() < 1e-5);
        assert!((p[w + 2] - 1.0).abs() < 1e-5);
        assert_eq!(p[0], 0.0);
        assert!((p.iter().sum::<f32>() - 25.0).abs() < 1e-3);
    }
}
