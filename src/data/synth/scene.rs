//! One randomised scene of an episode, from a list of parts to pixels: a camera 38 to 65 cm
//! above the table with a slightly varied focal length and a small tilt (perspective), a
//! lamp of random direction and colour with an occasional fill light, a random table,
//! placement with the visible-share rule, shading, height-field shadows, lighting falloff,
//! white balance, blur, sensor noise, JPEG artefacts, and a depth image consistent with
//! the RGB (the plane seen through the same camera, less each part's height field).
//! Pure: the output depends only on the items and the random stream it is given. The
//! RoboCup@Work datasets of `needle synth --scenes` are `render.rs`, untouched by this.

use image::RgbImage;

use super::jpeg;
use super::noise;
use super::parts::{Part, V3};
use super::procedural::{luma, KindParams, Material, Palette, Slot};
use super::render::overlap_share;
use super::surface::Table;
use super::SynthScene;
use crate::data::ObjectMeta;
use crate::domain::camera::{Calibration, Intrinsics};
use crate::domain::{Circle, Rng};

/// Focal length in pixels at 640 wide (about a 55° horizontal field of view).
const FOCAL_640: f32 = 620.0;

/// A part to place: a RoboCup@Work part or a procedural kind, in some material.
#[derive(Debug, Clone)]
pub(super) enum Solid {
    /// `paint`, when given, replaces the part's colours (random-colour episodes, and the
    /// "same colour, other shape" distractor).
    Robocup { part: Part, paint: Option<Material> },
    Proc {
        kind: Box<KindParams>,
        palette: Palette,
        tex: u32,
    },
}

/// One part of a scene with its class name.
#[derive(Debug, Clone)]
pub(super) struct Item {
    pub class: String,
    pub solid: Solid,
}

struct Shaded {
    sd: f32,
    albedo: V3,
    spec: f32,
    shin: i32,
    n: V3,
    height: f32,
}

fn mul(c: V3, f: f32) -> V3 {
    [c[0] * f, c[1] * f, c[2] * f]
}

impl Solid {
    pub fn half(&self) -> [f32; 2] {
        match self {
            Solid::Robocup { part, .. } => part.half,
            Solid::Proc { kind, .. } => kind.half,
        }
    }

    fn outline(&self, u: f32, v: f32) -> f32 {
        match self {
            Solid::Robocup { part, .. } => part.outline(u, v),
            Solid::Proc { kind, .. } => kind.outline(u, v),
        }
    }

    /// The body material as drawn, so that another part can be drawn in it.
    pub fn material(&self) -> Material {
        match self {
            Solid::Robocup { part, paint } => paint.unwrap_or_else(|| {
                let (albedo, spec, shininess, brushed, env) = part.material();
                Material {
                    albedo,
                    spec,
                    shininess,
                    brushed,
                    env,
                }
            }),
            Solid::Proc { palette, .. } => palette.main,
        }
    }

    fn shade(&self, u: f32, v: f32, aa: f32) -> Option<Shaded> {
        match self {
            Solid::Robocup { part, paint } => {
                let hit = part.eval(u, v, aa)?;
                let (albedo, spec, shin) = match paint {
                    None => (hit.albedo, hit.spec, part.shininess),
                    Some(m) => {
                        let (col, base_spec, ..) = part.material();
                        let k = (luma(&hit.albedo) / luma(&col).max(0.03)).min(2.5);
                        (
                            mul(m.albedo, k),
                            m.spec * (hit.spec / base_spec.max(0.05)).min(1.5),
                            m.shininess,
                        )
                    }
                };
                Some(Shaded {
                    sd: hit.sd,
                    albedo,
                    spec,
                    shin,
                    n: hit.n,
                    height: hit.height,
                })
            }
            Solid::Proc { kind, palette, tex } => {
                let s = kind.eval(u, v, aa)?;
                let m = palette.slot(s.slot);
                let mut a = mul(m.albedo, s.shade);
                if m.brushed > 0.0 && matches!(s.slot, Slot::Main | Slot::Dark) {
                    let st = noise::value(u * 0.08, v * 2.5, *tex) - 0.5;
                    a = mul(a, 1.0 + m.brushed * 2.0 * st);
                }
                if let (Some(x), true) = (s.cyl, m.env > 0.0) {
                    // A polished curve mirrors the room: bright and dark bands across it.
                    let band = 0.5 + 0.5 * (x * 3.2 + (*tex % 7) as f32).cos();
                    a = mul(a, 1.0 - m.env * 0.5 + m.env * band * 0.8);
                }
                Some(Shaded {
                    sd: s.sd,
                    albedo: a,
                    spec: m.spec * s.spec_k,
                    shin: m.shininess.max(1),
                    n: s.n,
                    height: s.height,
                })
            }
        }
    }
}

/// A pinhole camera looking down, tilted a little: pixel <-> table millimetres (origin
/// under the image centre, x right, y down).
struct Cam {
    cx: f32,
    cy: f32,
    /// Millimetres per pixel at the image centre.
    k: f32,
    /// Perspective terms: the table's distance grows across the image.
    gx: f32,
    gy: f32,
    /// Distance to the table along the optical axis at the centre.
    dist: f32,
}

impl Cam {
    #[inline]
    fn wq(&self, px: f32, py: f32) -> f32 {
        1.0 + self.gx * (px - self.cx) + self.gy * (py - self.cy)
    }

    #[inline]
    fn table(&self, px: f32, py: f32) -> (f32, f32, f32) {
        let wq = self.wq(px, py);
        let f = self.k / wq;
        ((px - self.cx) * f, (py - self.cy) * f, wq)
    }

    fn pixel(&self, x: f32, y: f32) -> (f32, f32) {
        let (a, b) = (x / self.k, y / self.k);
        let d = (1.0 - self.gx * a - self.gy * b).max(0.2);
        (self.cx + a / d, self.cy + b / d)
    }

    /// This camera as a calibration: a pinhole of focal length `dist / k` (both axes), the
    /// principal point at (cx, cy), no distortion, and the table `gx f X + gy f Y + Z =
    /// dist` in the camera's frame (what `plane` draws).
    fn calibration(&self, width: u32, height: u32) -> Option<Calibration> {
        let f = (self.dist / self.k) as f64;
        let intr = Intrinsics::ideal(width, height, f, self.cx as f64, self.cy as f64).ok()?;
        let normal = nalgebra::Vector3::new(self.gx as f64 * f, self.gy as f64 * f, 1.0);
        Calibration::over_table(intr, normal, self.dist as f64).ok()
    }

    /// Distance of the bare table at a pixel, along the optical axis.
    #[inline]
    fn plane(&self, px: f32, py: f32) -> f32 {
        self.dist / self.wq(px, py)
    }
}

struct Light {
    lamp: V3,
    eye: V3,
    /// Toward the lamp from the middle of the table (for shadows).
    dir: V3,
    ambient: f32,
    kd: f32,
    ks: f32,
    fill: V3,
    fill_k: f32,
    tint: V3,
}

fn dot(a: V3, b: V3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn unit(v: V3) -> V3 {
    let n = dot(v, v).sqrt().max(1e-6);
    [v[0] / n, v[1] / n, v[2] / n]
}

impl Light {
    fn draw(rng: &mut Rng, cam_dist: f32) -> Light {
        let az = rng.range(0.0, std::f32::consts::TAU);
        let el = rng.range(0.5, 1.4);
        let dir = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
        let lz = rng.range(600.0, 1500.0);
        let ld = lz * el.cos() / el.sin();
        let warm = rng.range(-0.12, 0.12);
        let mut tint = [1.0 + warm, 1.0, 1.0 - warm];
        if rng.chance(0.15) {
            // Odd lamps: a green or magenta cast.
            let g = rng.range(-0.07, 0.07);
            tint = [tint[0] - g * 0.5, tint[1] + g, tint[2] - g * 0.5];
        }
        let fa = rng.range(0.0, std::f32::consts::TAU);
        let fe = rng.range(0.6, 1.4);
        Light {
            lamp: [ld * az.cos(), ld * az.sin(), lz],
            eye: [0.0, 0.0, cam_dist],
            dir,
            ambient: rng.range(0.22, 0.5),
            kd: rng.range(0.45, 0.8),
            ks: rng.range(0.4, 1.0),
            fill: [fe.cos() * fa.cos(), fe.cos() * fa.sin(), fe.sin()],
            fill_k: if rng.chance(0.4) {
                rng.range(0.08, 0.3)
            } else {
                0.0
            },
            tint,
        }
    }

    /// Diffuse and specular light at table point p (mm) with normal n.
    #[inline]
    fn at(&self, p: V3, n: V3, shin: i32) -> (f32, f32) {
        let l = unit([
            self.lamp[0] - p[0],
            self.lamp[1] - p[1],
            self.lamp[2] - p[2],
        ]);
        let v = unit([self.eye[0] - p[0], self.eye[1] - p[1], self.eye[2] - p[2]]);
        let hv = unit([l[0] + v[0], l[1] + v[1], l[2] + v[2]]);
        let d =
            self.ambient + self.kd * dot(n, l).max(0.0) + self.fill_k * dot(n, self.fill).max(0.0);
        (d, dot(n, hv).max(0.0).powi(shin))
    }
}

struct Pose {
    x: f32,
    y: f32,
    c: f32,
    s: f32,
}

impl Pose {
    #[inline]
    fn local(&self, tx: f32, ty: f32) -> (f32, f32) {
        let (dx, dy) = (tx - self.x, ty - self.y);
        (dx * self.c + dy * self.s, -dx * self.s + dy * self.c)
    }

    fn to_table(&self, n: V3) -> V3 {
        [
            n[0] * self.c - n[1] * self.s,
            n[0] * self.s + n[1] * self.c,
            n[2],
        ]
    }

    /// The pixel quadrilateral of the part's box (half extents in mm plus a margin).
    fn quad(&self, cam: &Cam, half: [f32; 2], margin: f32) -> [(f32, f32); 4] {
        let (hu, hv) = (half[0] + margin, half[1] + margin);
        let mut q = [(0.0, 0.0); 4];
        for (i, (su, sv)) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
            .into_iter()
            .enumerate()
        {
            let (u, v) = (su * hu, sv * hv);
            let tx = self.x + u * self.c - v * self.s;
            let ty = self.y + u * self.s + v * self.c;
            q[i] = cam.pixel(tx, ty);
        }
        q
    }
}

/// Visits the pixels of a convex quadrilateral row by row, optionally clipped to the frame.
fn for_quad(q: &[(f32, f32); 4], clip: Option<(i32, i32)>, mut f: impl FnMut(i32, i32)) {
    let ymin = q.iter().map(|p| p.1).fold(f32::MAX, f32::min).floor() as i32;
    let ymax = q.iter().map(|p| p.1).fold(f32::MIN, f32::max).ceil() as i32;
    let (y0, y1) = match clip {
        Some((_, h)) => (ymin.max(0), ymax.min(h - 1)),
        None => (ymin, ymax),
    };
    for py in y0..=y1 {
        let yc = py as f32;
        let (mut lo, mut hi) = (f32::MAX, f32::MIN);
        for i in 0..4 {
            let (a, b) = (q[i], q[(i + 1) % 4]);
            if (a.1 - yc) * (b.1 - yc) <= 0.0 {
                if (b.1 - a.1).abs() < 1e-6 {
                    lo = lo.min(a.0.min(b.0));
                    hi = hi.max(a.0.max(b.0));
                } else {
                    let x = a.0 + (yc - a.1) * (b.0 - a.0) / (b.1 - a.1);
                    lo = lo.min(x);
                    hi = hi.max(x);
                }
            }
        }
        if lo > hi {
            continue;
        }
        let (mut x0, mut x1) = (lo.floor() as i32, hi.ceil() as i32);
        if let Some((w, _)) = clip {
            x0 = x0.max(0);
            x1 = x1.min(w - 1);
        }
        for px in x0..=x1 {
            f(px, py);
        }
    }
}

/// A smooth field sampled every 8 pixels and interpolated row by row, for the slowly
/// varying parts of a frame (table shading, lighting falloff, depth wobble) that would be
/// wasteful to evaluate per pixel.
struct Field<const N: usize> {
    gw: usize,
    nodes: Vec<[f32; N]>,
    /// The current row's values at the grid columns.
    row: Vec<[f32; N]>,
}

const STEP: usize = 8;

impl<const N: usize> Field<N> {
    fn new(w: usize, h: usize, f: impl Fn(f32, f32) -> [f32; N]) -> Field<N> {
        let gw = w / STEP + 2;
        let gh = h / STEP + 2;
        let mut nodes = Vec::with_capacity(gw * gh);
        for gy in 0..gh {
            for gx in 0..gw {
                nodes.push(f((gx * STEP) as f32, (gy * STEP) as f32));
            }
        }
        Field {
            gw,
            nodes,
            row: vec![[0.0; N]; gw],
        }
    }

    /// The interpolated values along row `y`, one per pixel.
    fn row_into(&mut self, y: usize, out: &mut [[f32; N]]) {
        let gy = y / STEP;
        let ty = (y % STEP) as f32 / STEP as f32;
        let (a, b) = self.nodes[gy * self.gw..(gy + 2) * self.gw].split_at(self.gw);
        for ((r, p), q) in self.row.iter_mut().zip(a).zip(b) {
            for k in 0..N {
                r[k] = p[k] + (q[k] - p[k]) * ty;
            }
        }
        for (gx, chunk) in out.chunks_mut(STEP).enumerate() {
            let (p, q) = (self.row[gx], self.row[gx + 1]);
            let mut d = [0.0; N];
            for k in 0..N {
                d[k] = (q[k] - p[k]) / STEP as f32;
            }
            let mut v = p;
            for o in chunk.iter_mut() {
                *o = v;
                for k in 0..N {
                    v[k] += d[k];
                }
            }
        }
    }
}

struct Placed {
    item: usize,
    full: u32,
    vis: u32,
    x: f32,
    y: f32,
    reach: f32,
}

pub(super) struct Rendered {
    pub scene: SynthScene,
    /// For each object of the scene, the index of the item it shows.
    pub placed: Vec<usize>,
}

/// Renders `items` in order (later ones on top); a needle scene shows its one part whole
/// and clear of the frame's edge. Items that find no place are left out (`placed` says
/// which made it).
pub(super) fn render(
    width: u32,
    height: u32,
    depth: bool,
    items: &[Item],
    needle: bool,
    rng: &mut Rng,
) -> Rendered {
    let (w, h) = (width as usize, height as usize);
    let (wi, hi) = (w as i32, h as i32);
    let size = width as f32 / 640.0;
    let dist = rng.range(380.0, 650.0);
    let focal = FOCAL_640 * size * rng.range(0.92, 1.08);
    let tilt = if rng.chance(0.7) {
        rng.range(0.0, 0.12)
    } else {
        0.0
    };
    let ta = rng.range(0.0, std::f32::consts::TAU);
    let cam = Cam {
        cx: (w as f32 - 1.0) * 0.5,
        cy: (h as f32 - 1.0) * 0.5,
        k: dist / focal,
        gx: tilt * ta.cos() / focal,
        gy: tilt * ta.sin() / focal,
        dist,
    };
    let scale = 1.0 / cam.k;
    let light = Light::draw(rng, dist);
    let extent = (w as f32 * 0.5 * cam.k, h as f32 * 0.5 * cam.k);
    let table = Table::draw(rng, extent);

    let n = w * h;
    let mut rgb: Vec<[f32; 3]> = Vec::with_capacity(n);
    let mut hgt = vec![0.0f32; n];
    let mut owner = vec![0u8; n];
    let mut spec_map = if depth { vec![0.0f32; n] } else { Vec::new() };

    let up = [0.0, 0.0, 1.0];
    // Table texture's low frequencies, its shading and its sheen.
    let mut field = Field::new(w, h, |x, y| {
        let (tx, ty, _) = cam.table(x, y);
        let (d, sp) = light.at([tx, ty, 0.0], up, 12);
        [table.low(tx, ty), d, table.sheen * light.ks * sp]
    });
    let mut at = vec![(0.0f32, 0.0f32, 0.0f32); w];
    let mut lows = vec![0.0f32; w];
    let mut light_row = vec![[0.0f32; 3]; w];
    let mut albedo = vec![[0.0f32; 3]; w];
    for py in 0..h {
        field.row_into(py, &mut light_row);
        for (px, (a, (l, f))) in at
            .iter_mut()
            .zip(lows.iter_mut().zip(&light_row))
            .enumerate()
        {
            let (tx, ty, wq) = cam.table(px as f32, py as f32);
            *a = (tx, ty, cam.k / wq);
            *l = f[0];
        }
        table.paint_row(py as i32, &at, &lows, &mut albedo);
        rgb.extend(albedo.iter().zip(&light_row).map(|(a, f)| {
            let (shade, sheen) = (f[1], f[2]);
            [
                a[0] * shade + sheen,
                a[1] * shade + sheen,
                a[2] * shade + sheen,
            ]
        }));
    }

    let mut placed: Vec<Placed> = Vec::new();
    let mut overlap = vec![0u32; items.len() + 1];
    let margin_px = (0.03 * w as f32).max(2.0);
    for (idx, item) in items.iter().enumerate() {
        if placed.len() >= 254 {
            break;
        }
        let half = item.solid.half();
        let reach = half[0].hypot(half[1]);
        let attempts = if needle { 80 } else { 60 };
        for attempt in 0..attempts {
            let theta = rng.range(0.0, std::f32::consts::TAU);
            let (c, s) = (theta.cos(), theta.sin());
            let (tx, ty) = if needle {
                // Keep the rotated box inside the frame with a margin; late attempts take
                // the frame's long axis, which always fits.
                let (c, s) = if attempt >= attempts / 2 {
                    (1.0, 0.0)
                } else {
                    (c, s)
                };
                let ex = (half[0] * c).abs() + (half[1] * s).abs();
                let ey = (half[0] * s).abs() + (half[1] * c).abs();
                let (ex, ey) = (ex * scale * 1.1 + margin_px, ey * scale * 1.1 + margin_px);
                let px = range_or_mid(rng, ex, w as f32 - 1.0 - ex);
                let py = range_or_mid(rng, ey, h as f32 - 1.0 - ey);
                let (tx, ty, _) = cam.table(px, py);
                (tx, ty)
            } else if !placed.is_empty() && rng.chance(0.45) {
                let k = rng.below(placed.len());
                let ang = rng.range(0.0, std::f32::consts::TAU);
                let d = (placed[k].reach + reach) * 0.5 * rng.range(0.45, 1.1);
                (placed[k].x + d * ang.cos(), placed[k].y + d * ang.sin())
            } else {
                let gx = (0.5 + 0.2 * rng.normal()).clamp(0.04, 0.96);
                let gy = (0.5 + 0.2 * rng.normal()).clamp(0.04, 0.96);
                let (tx, ty, _) = cam.table(gx * w as f32, gy * h as f32);
                (tx, ty)
            };
            let (c, s) = if needle && attempt >= attempts / 2 {
                (1.0, 0.0)
            } else {
                (c, s)
            };
            let pose = Pose { x: tx, y: ty, c, s };
            let quad = pose.quad(&cam, half, 2.0 * cam.k);
            overlap.iter_mut().for_each(|o| *o = 0);
            let (mut full, mut inside, mut under_max) = (0u32, 0u32, 0.0f32);
            let (mut bx0, mut by0, mut bx1, mut by1) = (i32::MAX, i32::MAX, i32::MIN, i32::MIN);
            for_quad(&quad, None, |px, py| {
                let (qx, qy, _) = cam.table(px as f32, py as f32);
                let (u, v) = pose.local(qx, qy);
                if item.solid.outline(u, v) < 0.0 {
                    full += 1;
                    bx0 = bx0.min(px);
                    by0 = by0.min(py);
                    bx1 = bx1.max(px);
                    by1 = by1.max(py);
                    if px >= 0 && py >= 0 && px < wi && py < hi {
                        inside += 1;
                        let p = py as usize * w + px as usize;
                        overlap[owner[p] as usize] += 1;
                        under_max = under_max.max(hgt[p]);
                    }
                }
            });
            if full == 0 {
                continue;
            }
            if needle {
                let m = margin_px.floor() as i32;
                if inside < full || bx0 < m || by0 < m || bx1 >= wi - m || by1 >= hi - m {
                    continue;
                }
            } else if (inside as f32) < 0.7 * full as f32 || inside < (12.0 * size * size) as u32 {
                continue;
            }
            let Some(share) =
                overlap_share(inside, &overlap, placed.iter().map(|p| (p.vis, p.full)))
            else {
                continue;
            };
            // A part resting on others is lifted by part of their height.
            let base = under_max * (share * 2.0).min(1.0) * 0.85;
            let id = (placed.len() + 1) as u8;
            for_quad(&quad, Some((wi, hi)), |px, py| {
                let (qx, qy, wq) = cam.table(px as f32, py as f32);
                let aa = cam.k / wq;
                let (u, v) = pose.local(qx, qy);
                let Some(sh) = item.solid.shade(u, v, aa) else {
                    return;
                };
                let cov = (0.5 - sh.sd / aa).clamp(0.0, 1.0);
                if cov <= 0.0 {
                    return;
                }
                let nrm = pose.to_table(sh.n);
                let z = base + sh.height;
                let (diffuse, sp) = light.at([qx, qy, z], nrm, sh.shin);
                let sp = sh.spec * light.ks * sp;
                let p = py as usize * w + px as usize;
                for (o, a) in rgb[p].iter_mut().zip(sh.albedo) {
                    let c = a * diffuse + sp;
                    *o += (c - *o) * cov;
                }
                if sh.sd < 0.0 {
                    owner[p] = id;
                    hgt[p] = z;
                    if depth {
                        spec_map[p] = sp;
                    }
                }
            });
            for (k, pl) in placed.iter_mut().enumerate() {
                pl.vis -= overlap[k + 1].min(pl.vis);
            }
            placed.push(Placed {
                item: idx,
                full,
                vis: inside,
                x: tx,
                y: ty,
                reach,
            });
            break;
        }
    }

    shadows(rng, &light, scale, w, h, &hgt, &mut rgb);
    let lum = (table.mean() * (light.ambient + light.kd * light.dir[2])).max(0.05);
    let exposure = (rng.range(0.42, 0.68) / lum).powf(0.6).clamp(0.75, 1.4);
    let rgb8 = finish(rng, w, h, size, exposure, light.tint, rgb);
    let depth_img = if depth {
        Some(depth_image(rng, &cam, w, h, size, &hgt, &spec_map))
    } else {
        None
    };

    // Ground truth from the instance mask: the pickup point is the centre of gravity of
    // what is visible.
    let calibration = cam.calibration(width, height);
    let k = placed.len();
    let cents = super::render::mask_centroids(&owner, w, k);
    let truth = |p: usize| cam.plane((p % w) as f32, (p / w) as f32) - hgt[p];
    let radius = Circle::default_radius(width);
    let mut dsum = vec![(0.0f64, 0u64); k];
    for (p, &o) in owner.iter().enumerate() {
        if o > 0 {
            let (cx, cy) = cents[o as usize - 1];
            let dx = (p % w) as f32 - cx;
            let dy = (p / w) as f32 - cy;
            if dx * dx + dy * dy < radius * radius {
                let d = &mut dsum[o as usize - 1];
                d.0 += truth(p) as f64;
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
            let depth_mm = if owner[at] as usize == i + 1 {
                truth(at)
            } else if dsum[i].1 > 0 {
                (dsum[i].0 / dsum[i].1 as f64) as f32
            } else {
                dist
            };
            // Where the renderer put the point on the table, through its own camera.
            let on_table = calibration.as_ref().map(|c| {
                let (tx, ty, _) = cam.table(x, y);
                let p = c.to_robot(&nalgebra::Point3::new(
                    tx as f64,
                    ty as f64,
                    cam.plane(x, y) as f64,
                ));
                [super::mm(p.x), super::mm(p.y)]
            });
            ObjectMeta {
                class: items[pl.item].class.clone(),
                x,
                y,
                radius,
                depth_mm: Some((depth_mm * 10.0).round() / 10.0),
                robot_mm: calibration
                    .as_ref()
                    .and_then(|c| super::truth_mm(c, x, y, depth_mm)),
                table_mm: on_table,
            }
        })
        .collect();
    let mask = image::GrayImage::from_raw(width, height, owner).unwrap_or_default();
    Rendered {
        scene: SynthScene {
            rgb: rgb8,
            depth: depth_img,
            mask,
            objects,
            calibration,
        },
        placed: placed.iter().map(|p| p.item).collect(),
    }
}

fn range_or_mid(rng: &mut Rng, lo: f32, hi: f32) -> f32 {
    if hi > lo {
        rng.range(lo, hi)
    } else {
        (lo + hi) * 0.5
    }
}

/// Soft shadows from the height field, cast away from the light, plus contact darkening
/// where parts meet the table. Each raised pixel marks the pixels its height hides from
/// the lamp, and the blurs run only in a window round the parts, so the cost follows the
/// parts' area, not the frame's.
fn shadows(
    rng: &mut Rng,
    light: &Light,
    scale: f32,
    w: usize,
    h: usize,
    height: &[f32],
    rgb: &mut [[f32; 3]],
) {
    let strength = rng.range(0.25, 0.65);
    let soft = (rng.range(1.5, 6.0) * scale).max(1.0) as usize;
    let cr = (3.0 * scale).max(1.0) as usize;
    let horiz = light.dir[0].hypot(light.dir[1]).max(1e-3);
    let (dx, dy) = (light.dir[0] / horiz, light.dir[1] / horiz);
    let per_mm = scale * horiz / light.dir[2].max(0.2);
    const STEPS: [f32; 11] = [1.0, 2.0, 3.5, 5.0, 7.5, 10.0, 14.0, 19.0, 25.0, 33.0, 45.0];
    let offs: Vec<(f32, i64, i64)> = STEPS
        .iter()
        .map(|&t| {
            (
                t,
                (dx * t * per_mm).round() as i64,
                (dy * t * per_mm).round() as i64,
            )
        })
        .collect();
    let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
    let mut hmax = 0.0f32;
    for (y, row) in height.chunks_exact(w).enumerate() {
        for (x, &hq) in row.iter().enumerate() {
            if hq > 0.5 {
                x0 = x0.min(x);
                x1 = x1.max(x);
                y0 = y0.min(y);
                y1 = y1.max(y);
                hmax = hmax.max(hq);
            }
        }
    }
    if x0 > x1 {
        return;
    }
    // The window: the parts, their longest shadow, and the blurs' reach.
    let reach = (hmax.min(45.0) * per_mm).ceil() as usize + 1;
    let pad = 2 * soft + cr + 2;
    let wx0 = x0.saturating_sub(if dx > 0.0 { reach } else { 0 } + pad);
    let wx1 = (x1 + if dx < 0.0 { reach } else { 0 } + pad).min(w - 1);
    let wy0 = y0.saturating_sub(if dy > 0.0 { reach } else { 0 } + pad);
    let wy1 = (y1 + if dy < 0.0 { reach } else { 0 } + pad).min(h - 1);
    let (ww, wh) = (wx1 - wx0 + 1, wy1 - wy0 + 1);
    let mut ind = vec![0.0f32; ww * wh];
    let mut contact = vec![0.0f32; ww * wh];
    for qy in y0..=y1 {
        for qx in x0..=x1 {
            let hq = height[qy * w + qx];
            if hq <= 0.5 {
                continue;
            }
            if hq > 3.0 {
                contact[(qy - wy0) * ww + qx - wx0] = 1.0;
            }
            for &(t, ox, oy) in offs.iter() {
                if t >= hq {
                    break;
                }
                let (px, py) = (qx as i64 - ox, qy as i64 - oy);
                if px < wx0 as i64 || py < wy0 as i64 || px > wx1 as i64 || py > wy1 as i64 {
                    break;
                }
                let (px, py) = (px as usize, py as usize);
                if height[py * w + px] + t < hq {
                    ind[(py - wy0) * ww + px - wx0] = 1.0;
                }
            }
        }
    }
    box_blur_zero(&mut ind, ww, wh, soft);
    box_blur_zero(&mut ind, ww, wh, soft);
    box_blur_zero(&mut contact, ww, wh, cr);
    for y in 0..wh {
        for x in 0..ww {
            let q = y * ww + x;
            let p = (y + wy0) * w + x + wx0;
            let mut f = 1.0 - strength * ind[q];
            if height[p] < 1.0 {
                f *= 1.0 - 0.3 * contact[q];
            }
            if f < 1.0 {
                for c in rgb[p].iter_mut() {
                    *c *= f;
                }
            }
        }
    }
}

/// Box blur of radius r with zeros beyond the borders, by running sums.
fn box_blur_zero(buf: &mut [f32], w: usize, h: usize, r: usize) {
    if r == 0 || w == 0 || h == 0 {
        return;
    }
    let norm = 1.0 / (2 * r + 1) as f32;
    let mut pre = vec![0.0f32; w.max(h) + 1];
    for row in buf.chunks_exact_mut(w) {
        for (i, &v) in row.iter().enumerate() {
            pre[i + 1] = pre[i] + v;
        }
        for (x, o) in row.iter_mut().enumerate() {
            *o = (pre[(x + r + 1).min(w)] - pre[x.saturating_sub(r)]) * norm;
        }
    }
    let src = buf.to_vec();
    let mut acc = vec![0.0f32; w];
    for y in 0..r.min(h) {
        for (a, &v) in acc.iter_mut().zip(&src[y * w..(y + 1) * w]) {
            *a += v;
        }
    }
    for y in 0..h {
        if y + r < h {
            for (a, &v) in acc.iter_mut().zip(&src[(y + r) * w..(y + r + 1) * w]) {
                *a += v;
            }
        }
        if y > r {
            let o = (y - r - 1) * w;
            for (a, &v) in acc.iter_mut().zip(&src[o..o + w]) {
                *a -= v;
            }
        }
        for (o, &a) in buf[y * w..(y + 1) * w].iter_mut().zip(&acc) {
            *o = a * norm;
        }
    }
}

/// Lighting falloff, white balance and the lamp's colour, lens blur, sensor noise, 8-bit
/// quantisation and, on a share of frames, a JPEG round trip. The gains are smooth and per
/// channel, so they are applied with the noise, after the blur.
fn finish(
    rng: &mut Rng,
    w: usize,
    h: usize,
    size: f32,
    exposure: f32,
    tint: V3,
    mut rgb: Vec<[f32; 3]>,
) -> RgbImage {
    let ga = rng.range(0.0, 0.5);
    let gang = rng.range(0.0, std::f32::consts::TAU);
    let (gx, gy) = (gang.cos(), gang.sin());
    let vig = rng.range(0.0, 0.35);
    let (hx, hy, hr, hs) = (
        rng.range(0.0, w as f32),
        rng.range(0.0, h as f32),
        rng.range(0.2, 0.6) * w as f32,
        if rng.chance(0.3) {
            rng.range(0.04, 0.18)
        } else {
            0.0
        },
    );
    let wb = rng.range(-0.07, 0.07);
    let k = [
        exposure * (1.0 + wb) * tint[0],
        exposure * tint[1],
        exposure * (1.0 - wb) * tint[2],
    ];
    let (cx, cy) = (w as f32 * 0.5, h as f32 * 0.5);
    let rmax2 = cx * cx + cy * cy;
    let mut gain = Field::new(w, h, |x, y| {
        let (fx, fy) = (x - cx, y - cy);
        let grad = 1.0 + ga * (fx * gx + fy * gy) / w as f32;
        let v = 1.0 - vig * (fx * fx + fy * fy) / rmax2;
        let (ex, ey) = (x - hx, y - hy);
        let hot = if hs > 0.0 {
            hs * (-(ex * ex + ey * ey) / (hr * hr)).exp()
        } else {
            0.0
        };
        [grad * v + hot]
    });
    let b = rng.range(0.04, 0.33) * size.clamp(0.4, 1.0).max(0.6);
    let passes = if rng.chance(0.25) { 2 } else { 1 };
    for _ in 0..passes {
        blur3(&mut rgb, w, h, b);
    }
    let sigma = rng.range(0.5, 6.0) / 255.0;
    let nseed = rng.next_u64() as u32;
    let mut out: Vec<u8> = Vec::with_capacity(w * h * 3);
    let mut grow = vec![[0.0f32; 1]; w];
    for y in 0..h {
        gain.row_into(y, &mut grow);
        for (x, (&[g], c)) in grow.iter().zip(&rgb[y * w..(y + 1) * w]).enumerate() {
            let v = [c[0] * g * k[0], c[1] * g * k[1], c[2] * g * k[2]];
            // One hash per pixel: a shared luminance draw (two bytes summed, near enough
            // normal for sensor noise) and three 5-bit chroma draws from the other bits.
            let hc = noise::hash(x as i32, y as i32, nseed);
            let lum = (((hc & 0xff) + ((hc >> 8) & 0xff)) as f32 - 255.0) * (1.0 / 104.0);
            let amp = sigma * (0.5 + 0.7 * ((v[0] + v[1] + v[2]) * (1.0 / 3.0)).max(0.0).sqrt());
            for (ch, &vc) in v.iter().enumerate() {
                let chroma = ((hc >> (16 + ch * 5)) & 31) as f32 * (1.0 / 31.0) - 0.5;
                let n = amp * (0.8 * lum + 1.2 * chroma);
                // `as u8` saturates, so this clamps too.
                out.push(((vc + n) * 255.0 + 0.5) as u8);
            }
        }
    }
    let mut out = RgbImage::from_raw(w as u32, h as u32, out).unwrap_or_default();
    if rng.chance(0.3) {
        jpeg::degrade(&mut out, 25 + rng.below(66) as u8);
    }
    out
}

/// A 3-tap blur [b, 1 - 2b, b] along rows and then columns, in place.
fn blur3(rgb: &mut [[f32; 3]], w: usize, h: usize, b: f32) {
    let m = 1.0 - 2.0 * b;
    for row in rgb.chunks_exact_mut(w) {
        let mut prev = row[0];
        for x in 0..w {
            let c = row[x];
            let next = row[(x + 1).min(w - 1)];
            for ch in 0..3 {
                row[x][ch] = b * (prev[ch] + next[ch]) + m * c[ch];
            }
            prev = c;
        }
    }
    let mut prev: Vec<[f32; 3]> = rgb[..w].to_vec();
    let mut cur = vec![[0.0f32; 3]; w];
    for y in 0..h {
        cur.copy_from_slice(&rgb[y * w..(y + 1) * w]);
        let down = (y + 1).min(h - 1) * w;
        for x in 0..w {
            let d = rgb[down + x];
            for ch in 0..3 {
                rgb[y * w + x][ch] = b * (prev[x][ch] + d[ch]) + m * cur[x][ch];
            }
        }
        std::mem::swap(&mut prev, &mut cur);
    }
}

/// The sensor's 16-bit reading: the table through the same camera less each part's
/// height, Gaussian noise growing with distance, a slow wobble, and invalid (0) pixels in
/// the projector's shadow beside raised edges, at edges, at glints, in a few blobs and
/// sometimes in a band at the left.
fn depth_image(
    rng: &mut Rng,
    cam: &Cam,
    w: usize,
    h: usize,
    size: f32,
    height: &[f32],
    spec: &[f32],
) -> Vec<u16> {
    let sigma = rng.range(0.6, 1.8) * (cam.dist / 500.0).powi(2);
    let dseed = rng.next_u64() as u32;
    let band_k = rng.range(0.04, 0.12) / cam.k;
    let blobs: Vec<(f32, f32, f32)> = (0..rng.below(4))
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
    let mut wobble = Field::new(w, h, |x, y| {
        [(noise::fbm(x * 0.02, y * 0.02, dseed ^ 9, 2) - 0.5) * 1.6]
    });
    let mut out = vec![0u16; w * h];
    let mut wrow = vec![[0.0f32; 1]; w];
    for y in 0..h {
        wobble.row_into(y, &mut wrow);
        for (x, &[wb]) in wrow.iter().enumerate() {
            let p = y * w + x;
            let d = cam.plane(x as f32, y as f32) - height[p]
                + sigma * noise::gauss(x as i32, y as i32, dseed)
                + wb;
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
            let edge = jump.abs() > 4.0 || (y + 1 < h && (height[p + w] - height[p]).abs() > 4.0);
            if edge && noise::hash01(x as i32, y as i32, dseed ^ 0x33) < 0.45 {
                out[p] = 0;
            }
        }
    }
    for y in 0..h {
        let ragged = if left > 0.0 {
            left + noise::value(y as f32 * 0.2, 0.5, dseed ^ 0x99) * 4.0 * size
        } else {
            0.0
        };
        for x in 0..w {
            let p = y * w + x;
            if (spec[p] > 0.45 && noise::hash01(x as i32, y as i32, dseed ^ 0x77) < 0.85)
                || (x as f32) < ragged
            {
                out[p] = 0;
            }
        }
    }
    for &(bx, by, br) in &blobs {
        let (y0, y1) = (
            (by - br).max(0.0) as usize,
            ((by + br).ceil() as usize).min(h),
        );
        let (x0, x1) = (
            (bx - br).max(0.0) as usize,
            ((bx + br).ceil() as usize).min(w),
        );
        for y in y0..y1 {
            for x in x0..x1 {
                let (ex, ey) = (x as f32 - bx, y as f32 - by);
                if ex * ex + ey * ey < br * br {
                    out[y * w + x] = 0;
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_maps_pixels_and_table_points_both_ways() {
        let cam = Cam {
            cx: 127.5,
            cy: 95.5,
            k: 2.0,
            gx: 0.0004,
            gy: -0.0003,
            dist: 500.0,
        };
        for (px, py) in [(0.0, 0.0), (255.0, 191.0), (100.0, 30.0)] {
            let (x, y, _) = cam.table(px, py);
            let (qx, qy) = cam.pixel(x, y);
            assert!(
                (qx - px).abs() < 1e-2 && (qy - py).abs() < 1e-2,
                "{px} {py}"
            );
        }
        assert!((cam.plane(127.5, 95.5) - 500.0).abs() < 1e-3);
        let mut b = vec![0.0f32; 9 * 7];
        b[3 * 9 + 4] = 25.0;
        box_blur_zero(&mut b, 9, 7, 2);
        assert!((b[3 * 9 + 4] - 1.0).abs() < 1e-5 && (b[9 + 2] - 1.0).abs() < 1e-5);
        assert!((b.iter().sum::<f32>() - 25.0).abs() < 1e-3 && b[0] == 0.0);
        let mut n = 0;
        for_quad(
            &[(1.0, 1.0), (5.0, 1.0), (5.0, 4.0), (1.0, 4.0)],
            Some((100, 100)),
            |_, _| n += 1,
        );
        assert_eq!(n, 5 * 4);
    }
}
