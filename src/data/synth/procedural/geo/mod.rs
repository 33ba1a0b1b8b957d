//! The geometry of procedural parts, in the part's own frame (millimetres, `u` along the long
//! axis, `v` across, up out of the table): 2D outlines built from a few primitives, and three
//! ways to turn an outline into a surface: a flat part (a plate with bevelled edges, raised,
//! recessed and printed features, an optional radial profile, a bend or an arc), a turned
//! part lying on its side (segments of cylinders, cones and hexagons), and a helical spring.
//! Answers, for a point, the signed distance to the outline and the surface there; knows
//! nothing of materials' colours, pixels or scenes.

use std::f32::consts::{PI, TAU};

use super::super::noise;
use super::super::parts::{sd_box, sd_rbox, UP, V3};

/// Which of the part's materials a point shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Slot {
    Main,
    Second,
    Deco,
    /// Printing on labels and boards.
    Ink,
    /// The main material in shadowed recesses and bores.
    Dark,
    /// Bare polished metal: pins, pads, plating.
    Bright,
}

/// The surface at one point of a part.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Surf {
    /// Signed distance to the outline in mm, negative inside.
    pub sd: f32,
    pub slot: Slot,
    /// Multiplies the slot's albedo (grooves, threads, printed detail).
    pub shade: f32,
    /// Multiplies the slot's specular strength.
    pub spec_k: f32,
    /// Unit normal in (u, v, up).
    pub n: V3,
    /// Height above the table in mm.
    pub height: f32,
    /// Cross position (-1..1) on a curved polished surface, for mirrored bands.
    pub cyl: Option<f32>,
}

impl Surf {
    fn flat(sd: f32, height: f32) -> Surf {
        Surf {
            sd,
            slot: Slot::Main,
            shade: 1.0,
            spec_k: 1.0,
            n: UP,
            height,
            cyl: None,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum TeethStyle {
    /// Involute-like trapezoid teeth.
    Spur,
    /// Narrow rounded teeth with round roller seats between them.
    Sprocket,
    /// Saw teeth.
    Ratchet,
    /// Smooth lobes (star knobs, knurled rims).
    Lobed,
}

/// A 2D shape with a signed distance (negative inside).
#[derive(Debug, Clone, Copy)]
pub(crate) enum Prim {
    Box {
        cu: f32,
        cv: f32,
        c: f32,
        s: f32,
        hu: f32,
        hv: f32,
        r: f32,
    },
    Circle {
        cu: f32,
        cv: f32,
        r: f32,
    },
    Ring {
        cu: f32,
        cv: f32,
        ri: f32,
        ro: f32,
    },
    /// Regular polygon with inradius `r`, corners rounded by `cr`, cut by a circle of radius
    /// `clip` when that is positive (a nut's chamfer).
    Ngon {
        cu: f32,
        cv: f32,
        n: f32,
        r: f32,
        cr: f32,
        phase: f32,
        clip: f32,
    },
    Capsule {
        au: f32,
        av: f32,
        bu: f32,
        bv: f32,
        r: f32,
    },
    Teeth {
        cu: f32,
        cv: f32,
        z: f32,
        r_root: f32,
        r_tip: f32,
        style: TeethStyle,
        phase: f32,
    },
}

impl Prim {
    pub fn rbox(cu: f32, cv: f32, angle: f32, hu: f32, hv: f32, r: f32) -> Prim {
        Prim::Box {
            cu,
            cv,
            c: angle.cos(),
            s: angle.sin(),
            hu,
            hv,
            r: r.min(hu).min(hv).max(0.0),
        }
    }

    pub fn circle(cu: f32, cv: f32, r: f32) -> Prim {
        Prim::Circle { cu, cv, r }
    }

    pub fn ring(cu: f32, cv: f32, ri: f32, ro: f32) -> Prim {
        Prim::Ring { cu, cv, ri, ro }
    }

    pub fn ngon(n: u32, r: f32, cr: f32, phase: f32, clip: f32) -> Prim {
        Prim::Ngon {
            cu: 0.0,
            cv: 0.0,
            n: n.max(3) as f32,
            r,
            cr: cr.min(r * 0.5),
            phase,
            clip,
        }
    }

    pub fn capsule(a: (f32, f32), b: (f32, f32), r: f32) -> Prim {
        Prim::Capsule {
            au: a.0,
            av: a.1,
            bu: b.0,
            bv: b.1,
            r,
        }
    }

    pub fn teeth(z: u32, r_root: f32, r_tip: f32, style: TeethStyle, phase: f32) -> Prim {
        Prim::Teeth {
            cu: 0.0,
            cv: 0.0,
            z: z.max(3) as f32,
            r_root,
            r_tip: r_tip.max(r_root + 0.2),
            style,
            phase,
        }
    }

    pub fn sd(&self, u: f32, v: f32) -> f32 {
        match *self {
            Prim::Box {
                cu,
                cv,
                c,
                s,
                hu,
                hv,
                r,
            } => {
                let (x, y) = (u - cu, v - cv);
                sd_rbox(x * c + y * s, -x * s + y * c, hu, hv, r)
            }
            Prim::Circle { cu, cv, r } => len(u - cu, v - cv) - r,
            Prim::Ring { cu, cv, ri, ro } => {
                let rho = len(u - cu, v - cv);
                (rho - ro).max(ri - rho)
            }
            Prim::Ngon {
                cu,
                cv,
                n,
                r,
                cr,
                phase,
                clip,
            } => {
                let (x, y) = (u - cu, v - cv);
                let d = sd_ngon(x, y, n, r - cr, phase) - cr;
                if clip > 0.0 {
                    d.max(len(x, y) - clip)
                } else {
                    d
                }
            }
            Prim::Capsule { au, av, bu, bv, r } => {
                let (pu, pv) = (u - au, v - av);
                let (du, dv) = (bu - au, bv - av);
                let t = ((pu * du + pv * dv) / (du * du + dv * dv).max(1e-6)).clamp(0.0, 1.0);
                len(pu - du * t, pv - dv * t) - r
            }
            Prim::Teeth {
                cu,
                cv,
                z,
                r_root,
                r_tip,
                style,
                phase,
            } => sd_teeth(u - cu, v - cv, z, r_root, r_tip, style, phase),
        }
    }

    /// A circle (centre u, centre v, radius) around the whole shape.
    pub fn bound(&self) -> (f32, f32, f32) {
        match *self {
            Prim::Box { cu, cv, hu, hv, .. } => (cu, cv, hu.hypot(hv)),
            Prim::Circle { cu, cv, r } => (cu, cv, r),
            Prim::Ring { cu, cv, ro, .. } => (cu, cv, ro),
            Prim::Ngon {
                cu, cv, n, r, clip, ..
            } => {
                let rc = r / (PI / n).cos();
                (cu, cv, if clip > 0.0 { rc.min(clip) } else { rc })
            }
            Prim::Capsule { au, av, bu, bv, r } => (
                (au + bu) * 0.5,
                (av + bv) * 0.5,
                (bu - au).hypot(bv - av) * 0.5 + r,
            ),
            Prim::Teeth { cu, cv, r_tip, .. } => (cu, cv, r_tip),
        }
    }

    /// An axis-aligned box (u0, v0, u1, v1) around the shape.
    pub fn aabb(&self) -> [f32; 4] {
        match *self {
            Prim::Box {
                cu,
                cv,
                c,
                s,
                hu,
                hv,
                ..
            } => {
                let eu = (hu * c).abs() + (hv * s).abs();
                let ev = (hu * s).abs() + (hv * c).abs();
                [cu - eu, cv - ev, cu + eu, cv + ev]
            }
            Prim::Capsule { au, av, bu, bv, r } => [
                au.min(bu) - r,
                av.min(bv) - r,
                au.max(bu) + r,
                av.max(bv) + r,
            ],
            _ => {
                let (cu, cv, r) = self.bound();
                [cu - r, cv - r, cu + r, cv + r]
            }
        }
    }

    pub fn shifted(mut self, du: f32, dv: f32) -> Prim {
        match &mut self {
            Prim::Box { cu, cv, .. }
            | Prim::Circle { cu, cv, .. }
            | Prim::Ring { cu, cv, .. }
            | Prim::Ngon { cu, cv, .. }
            | Prim::Teeth { cu, cv, .. } => {
                *cu += du;
                *cv += dv;
            }
            Prim::Capsule { au, av, bu, bv, .. } => {
                *au += du;
                *bu += du;
                *av += dv;
                *bv += dv;
            }
        }
        self
    }

    /// The point in the shape's own frame: centred, and for a box unrotated too.
    fn local(&self, u: f32, v: f32) -> (f32, f32) {
        match *self {
            Prim::Box { cu, cv, c, s, .. } => {
                let (x, y) = (u - cu, v - cv);
                (x * c + y * s, -x * s + y * c)
            }
            _ => {
                let (cu, cv, _) = self.bound();
                (u - cu, v - cv)
            }
        }
    }

    /// Half extents in the shape's own frame.
    fn half(&self) -> (f32, f32) {
        match *self {
            Prim::Box { hu, hv, .. } => (hu, hv),
            _ => {
                let r = self.bound().2;
                (r, r)
            }
        }
    }

    /// Rotates a normal from the shape's own frame into the part's.
    fn to_part(self, n: V3) -> V3 {
        match self {
            Prim::Box { c, s, .. } => [n[0] * c - n[1] * s, n[0] * s + n[1] * c, n[2]],
            _ => n,
        }
    }
}

/// Regular polygon with inradius `r`, one face normal at angle `phase`.
fn sd_ngon(u: f32, v: f32, n: f32, r: f32, phase: f32) -> f32 {
    let sector = TAU / n;
    let a = v.atan2(u) - phase;
    let ang = (a / sector).round() * sector + phase;
    let (s, c) = ang.sin_cos();
    let x = u * c + v * s;
    let y = -u * s + v * c;
    let half = r * (PI / n).tan();
    let (dx, dy) = (x - r, y.abs() - half);
    if dx > 0.0 && dy > 0.0 {
        len(dx, dy)
    } else {
        dx
    }
}

fn sd_teeth(u: f32, v: f32, z: f32, r_root: f32, r_tip: f32, style: TeethStyle, phase: f32) -> f32 {
    let rho = len(u, v);
    // Most of a gear is well inside its root circle or well outside its tips.
    if rho < r_root - 0.5 || rho > r_tip + 1.0 {
        return if rho < r_root {
            rho - r_root
        } else {
            rho - r_tip
        };
    }
    let period = TAU / z;
    let a = v.atan2(u) - phase;
    match style {
        TeethStyle::Spur | TeethStyle::Sprocket => {
            let da = a - (a / period).round() * period;
            let xt = rho * da.abs();
            let t = ((rho - r_root) / (r_tip - r_root)).clamp(0.0, 1.0);
            let root_half = 0.5 * period * r_root * 0.5;
            let w = if style == TeethStyle::Spur {
                root_half * (1.0 - 0.55 * t)
            } else {
                root_half * 0.8 * (1.0 - t * t).max(0.0).sqrt().max(0.2)
            };
            (xt - w).max(rho - r_tip).min(rho - r_root)
        }
        TeethStyle::Ratchet => {
            let f = a / period - noise::floor_i(a / period) as f32;
            (rho - (r_root + (r_tip - r_root) * f)) * 0.45
        }
        TeethStyle::Lobed => {
            let f = a / period;
            let r = r_root + (r_tip - r_root) * (0.5 + 0.5 * (TAU * f).cos());
            (rho - r) * 0.8
        }
    }
}

/// Direction in which `f` grows at (u, v), normalised; (0, 0) where it is flat.
fn gradient(f: impl Fn(f32, f32) -> f32, u: f32, v: f32) -> (f32, f32) {
    const E: f32 = 0.25;
    let gu = f(u + E, v) - f(u - E, v);
    let gv = f(u, v + E) - f(u, v - E);
    let n = len(gu, gv);
    if n < 1e-6 {
        (0.0, 0.0)
    } else {
        (gu / n, gv / n)
    }
}

/// The length of (a, b): `hypot` without its overflow care, which these sizes never need.
#[inline]
fn len(a: f32, b: f32) -> f32 {
    (a * a + b * b).sqrt()
}

/// `parts::tilt` for a gradient of any length: a numerical gradient vanishes on ridges
/// and at centres, where the surface faces up.
fn tilt(du: f32, dv: f32, amount: f32) -> V3 {
    let l = du.hypot(dv);
    if l < 1e-4 {
        return UP;
    }
    super::super::parts::tilt(du / l, dv / l, amount)
}

fn normalize(n: V3) -> V3 {
    let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt().max(1e-6);
    [n[0] / l, n[1] / l, n[2] / l]
}

/// Whether a point of a printed text area is ink: rows of blocky glyphs with word gaps, a
/// pure function of the position and a seed, so that a label reads the same every time.
pub(crate) fn text_ink(x: f32, y: f32, row_h: f32, seed: u32) -> bool {
    let ry = y / row_h;
    let row = noise::floor_i(ry);
    let fy = ry - row as f32;
    if !(0.2..0.8).contains(&fy) {
        return false;
    }
    let cx = x / (row_h * 0.55);
    let col = noise::floor_i(cx);
    let fx = cx - col as f32;
    if fx > 0.78 || noise::hash(col, row, seed).is_multiple_of(6) {
        return false;
    }
    let gx = (fx / 0.78 * 3.0) as i32;
    let gy = ((fy - 0.2) / 0.6 * 5.0) as i32;
    noise::hash(col * 3 + gx, row * 5 + gy, seed ^ 0x51) & 3 != 0
}

/// A ring of the radial height profile of a turned part seen from above.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Band {
    pub r0: f32,
    pub r1: f32,
    pub h0: f32,
    pub h1: f32,
    /// Extra height at the middle of the band (positive: a rounded lip; negative: a groove).
    pub bump: f32,
    pub slot: Slot,
    pub shade: f32,
}

#[derive(Debug, Clone, Copy)]
pub(crate) enum Op {
    /// Printed or coloured, no relief.
    Paint,
    /// Stands `dh` above the part's top face.
    Raise(f32),
    /// Sunk `dh` below the top face.
    Recess(f32),
    /// A spherical cap `dh` high over a circle.
    Dome(f32),
    /// A half cylinder `dh` high along a box's long axis (hinge knuckles, wires).
    Cyl(f32),
    /// A label: the slot's colour with rows of ink text of this row height.
    Label(f32),
    /// IC pins: a row of bright pins with this pitch along both long sides of a box.
    Pins(f32),
    /// A grid of bright dots (header pins) with this pitch and radius.
    Dots(f32, f32),
    /// Only a printed outline of this width.
    Outline(f32),
    /// Thread lines around a bore.
    Thread,
}

#[derive(Debug, Clone, Copy)]
pub(crate) struct Feat {
    pub prim: Prim,
    pub op: Op,
    pub slot: Slot,
    pub shade: f32,
    pub seed: u32,
    bound: (f32, f32, f32),
}

impl Feat {
    pub fn new(prim: Prim, op: Op, slot: Slot) -> Feat {
        let (u, v, r) = prim.bound();
        Feat {
            prim,
            op,
            slot,
            shade: 1.0,
            seed: 0,
            bound: (u, v, r + 0.5),
        }
    }

    pub fn shade(mut self, s: f32) -> Feat {
        self.shade = s;
        self
    }

    pub fn seed(mut self, s: u32) -> Feat {
        self.seed = s;
        self
    }

    pub fn shifted(self, du: f32, dv: f32) -> Feat {
        Feat::new(self.prim.shifted(du, dv), self.op, self.slot)
            .shade(self.shade)
            .seed(self.seed)
    }

    /// Height this feature adds above the top face.
    pub fn lift(&self) -> f32 {
        match self.op {
            Op::Raise(d) | Op::Dome(d) | Op::Cyl(d) => d,
            Op::Pins(_) => 0.3,
            // Dots (solder blobs) sit 0.5 above whatever they land on, a chip included.
            Op::Dots(..) => 0.5,
            _ => 0.0,
        }
    }

    fn apply(&self, u: f32, v: f32, s: &mut Surf, t: f32) {
        let (bu, bv, br) = self.bound;
        let (du, dv) = (u - bu, v - bv);
        if du * du + dv * dv > br * br {
            return;
        }
        let d = self.prim.sd(u, v);
        if d >= 0.0 {
            return;
        }
        match self.op {
            Op::Paint => {
                s.slot = self.slot;
                s.shade = self.shade;
            }
            Op::Raise(dh) => {
                s.slot = self.slot;
                s.shade = self.shade;
                s.height = t + dh;
                s.n = UP;
                s.cyl = None;
                let edge = (dh * 0.5).clamp(0.2, 0.7);
                if d > -edge {
                    let g = gradient(|a, b| self.prim.sd(a, b), u, v);
                    s.n = tilt(g.0, g.1, 0.5 + 0.4 * (1.0 + d / edge));
                }
            }
            Op::Recess(dh) => {
                s.slot = self.slot;
                s.shade = self.shade;
                s.height = (t - dh).max(0.2);
                s.n = UP;
                s.spec_k *= 0.6;
                if d > -0.8 {
                    let g = gradient(|a, b| self.prim.sd(a, b), u, v);
                    s.n = tilt(-g.0, -g.1, 0.6);
                    s.shade *= 0.75;
                }
            }
            Op::Dome(dh) => {
                let (x, y) = self.prim.local(u, v);
                let r = self.prim.half().0.max(0.1);
                let q = (1.0 - (x * x + y * y) / (r * r)).max(0.0);
                let z = q.sqrt().max(0.05);
                s.slot = self.slot;
                s.shade = self.shade;
                s.height = t + dh * z;
                let k = dh / (r * r * z);
                s.n = normalize([x * k, y * k, 1.0]);
                s.cyl = Some((x / r).clamp(-1.0, 1.0));
            }
            Op::Cyl(dh) => {
                let (_, y) = self.prim.local(u, v);
                let hv = self.prim.half().1.max(0.1);
                let x = (y / hv).clamp(-0.97, 0.97);
                let z = (1.0 - x * x).sqrt();
                s.slot = self.slot;
                s.shade = self.shade;
                s.height = t + dh * z;
                s.n = self.prim.to_part([0.0, x, z]);
                s.cyl = Some(x);
            }
            Op::Label(row) => {
                let (x, y) = self.prim.local(u, v);
                let (hu, hv) = self.prim.half();
                let m = row * 0.4;
                let ink = x.abs() < hu - m
                    && y.abs() < hv - m
                    && text_ink(x + hu, y + hv - m, row, self.seed);
                s.slot = if ink { Slot::Ink } else { self.slot };
                s.shade = self.shade;
                s.spec_k *= 0.5;
            }
            Op::Pins(pitch) => {
                let (x, y) = self.prim.local(u, v);
                let (hu, hv) = self.prim.half();
                let f = ((x + hu) / pitch).fract();
                if y.abs() > hv * 0.55 && (0.3..0.7).contains(&f) && x.abs() < hu - pitch * 0.3 {
                    s.slot = Slot::Bright;
                    s.shade = 1.0;
                    s.height = t + 0.3;
                    s.n = UP;
                }
            }
            Op::Dots(pitch, r) => {
                let (x, y) = self.prim.local(u, v);
                let fx = ((x / pitch).fract() + 1.0).fract() - 0.5;
                let fy = ((y / pitch).fract() + 1.0).fract() - 0.5;
                if len(fx * pitch, fy * pitch) < r {
                    s.slot = Slot::Bright;
                    s.shade = 1.0;
                    s.height += 0.5;
                }
            }
            Op::Outline(w) => {
                if d > -w {
                    s.slot = self.slot;
                    s.shade = self.shade;
                }
            }
            Op::Thread => {
                let (x, y) = self.prim.local(u, v);
                let rho = len(x, y);
                s.shade *= 0.5 + 0.25 * (rho * TAU / 0.9).sin();
                s.slot = Slot::Dark;
            }
        }
    }
}

/// Texture over a flat part's main face.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Tex {
    None,
    /// Cross ridges with this pitch from `u` = from to to (a cable tie's ratchet teeth).
    Serrate {
        pitch: f32,
        from: f32,
        to: f32,
    },
    /// Circuit traces on a grid of this cell size, with vias.
    Traces {
        cell: f32,
        seed: u32,
    },
    /// Cast or moulded mottling of this amplitude.
    Grain {
        amp: f32,
        seed: u32,
    },
}

/// A part region beyond `u0` bent up out of the table by an angle (cos `c`, sin `s`).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Bend {
    pub u0: f32,
    pub c: f32,
    pub s: f32,
}

/// A strip following an arc of radius `r` in the table plane; `off` centres it.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Arc {
    pub r: f32,
    pub off: f32,
}

/// A flat part: an outline extruded to thickness `t`.
#[derive(Debug, Clone)]
pub(crate) struct Flat {
    /// Union of these...
    pub outer: Vec<Prim>,
    /// ...minus these (holes, slots).
    pub cuts: Vec<Prim>,
    pub t: f32,
    pub bevel: f32,
    /// A radial height profile from the centre; empty for a flat top at `t`.
    pub radial: Vec<Band>,
    /// Applied in order: later features win.
    pub feats: Vec<Feat>,
    pub tex: Tex,
    pub bend: Option<Bend>,
    pub arc: Option<Arc>,
}

impl Flat {
    pub fn new(outer: Vec<Prim>, t: f32) -> Flat {
        Flat {
            outer,
            cuts: Vec::new(),
            t,
            bevel: (t * 0.3).clamp(0.35, 1.5),
            radial: Vec::new(),
            feats: Vec::new(),
            tex: Tex::None,
            bend: None,
            arc: None,
        }
    }

    /// Flat coordinates of a point: the arc unrolled and the bend unfolded; with the
    /// height the bend adds.
    fn unwarp(&self, u: f32, v: f32) -> (f32, f32, f32) {
        if let Some(a) = self.arc {
            let y = v + a.off;
            let s = a.r * u.atan2(a.r - y);
            let n = a.r - len(u, a.r - y);
            return (s, n, 0.0);
        }
        if let Some(b) = self.bend {
            if u > b.u0 {
                let uf = b.u0 + (u - b.u0) / b.c;
                return (uf, v, (uf - b.u0) * b.s);
            }
        }
        (u, v, 0.0)
    }

    fn outline_flat(&self, u: f32, v: f32) -> f32 {
        let mut d = f32::MAX;
        for p in &self.outer {
            d = d.min(p.sd(u, v));
        }
        for p in &self.cuts {
            d = d.max(-p.sd(u, v));
        }
        d
    }

    pub fn outline(&self, u: f32, v: f32) -> f32 {
        let (fu, fv, _) = self.unwarp(u, v);
        self.outline_flat(fu, fv)
    }

    pub fn eval(&self, u: f32, v: f32, aa: f32) -> Option<Surf> {
        let (fu, fv, lift) = self.unwarp(u, v);
        let sd = self.outline_flat(fu, fv);
        if sd > aa {
            return None;
        }
        let mut s = Surf::flat(sd, self.t);
        if !self.radial.is_empty() {
            self.profile(fu, fv, &mut s);
        }
        if sd > -self.bevel {
            let g = gradient(|a, b| self.outline_flat(a, b), fu, fv);
            let k = ((sd + self.bevel) / self.bevel).clamp(0.0, 1.0);
            s.n = tilt(g.0, g.1, 0.35 + 0.5 * k);
            s.height = (s.height - k * self.bevel * 0.5).max(0.1);
        }
        for f in &self.feats {
            f.apply(fu, fv, &mut s, self.t);
        }
        match self.tex {
            Tex::None => {}
            Tex::Serrate { pitch, from, to } => {
                if (from..to).contains(&fu) && s.slot == Slot::Main {
                    let c = (fu * TAU / pitch).cos();
                    s.shade *= 0.8 + 0.2 * c;
                    s.n = normalize([s.n[0] + 0.3 * (fu * TAU / pitch).sin(), s.n[1], s.n[2]]);
                }
            }
            Tex::Traces { cell, seed } => {
                if s.slot == Slot::Main && s.height > self.t - 0.05 {
                    traces(fu, fv, cell, seed, &mut s);
                }
            }
            Tex::Grain { amp, seed } => {
                s.shade *= 1.0 + amp * 2.0 * (noise::value(fu * 0.9, fv * 0.9, seed) - 0.5);
            }
        }
        if let Some(b) = self.bend {
            if lift > 0.0 {
                let n = s.n;
                s.n = [n[0] * b.c - n[2] * b.s, n[1], n[0] * b.s + n[2] * b.c];
                s.height += lift;
            }
        }
        Some(s)
    }

    fn profile(&self, u: f32, v: f32, s: &mut Surf) {
        let rho = len(u, v).max(1e-3);
        for b in &self.radial {
            if rho >= b.r0 && rho < b.r1 {
                let w = (b.r1 - b.r0).max(1e-3);
                let x = (rho - b.r0) / w;
                let (sn, cs) = (PI * x).sin_cos();
                s.height = (b.h0 + (b.h1 - b.h0) * x + b.bump * sn).max(0.1);
                let dh = ((b.h1 - b.h0) + b.bump * PI * cs) / w;
                s.n = normalize([-dh * u / rho, -dh * v / rho, 1.0]);
                s.slot = b.slot;
                s.shade = b.shade;
                if b.bump.abs() > 0.3 {
                    s.cyl = Some((x * 2.0 - 1.0).clamp(-1.0, 1.0));
                }
                return;
            }
        }
    }
}

fn traces(u: f32, v: f32, cell: f32, seed: u32, s: &mut Surf) {
    let (cu, cv) = (u / cell, v / cell);
    let (i, j) = (noise::floor_i(cu), noise::floor_i(cv));
    let (fx, fy) = ((cu - i as f32 - 0.5) * cell, (cv - j as f32 - 0.5) * cell);
    let h = noise::hash(i, j, seed);
    let w = 0.16;
    let via = h & 15 == 0;
    if via && len(fx, fy) < 0.45 {
        s.slot = if len(fx, fy) < 0.2 {
            Slot::Dark
        } else {
            Slot::Bright
        };
        return;
    }
    let horiz = h & 16 != 0 && fy.abs() < w;
    let vert = h & 32 != 0 && fx.abs() < w;
    if horiz || vert {
        s.shade *= 1.3;
    }
}

/// One segment of a turned part lying on its side.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Seg {
    pub u0: f32,
    pub u1: f32,
    /// Radius at `u0` and at `u1` (a cone where they differ).
    pub r0: f32,
    pub r1: f32,
    pub finish: Finish,
    pub slot: Slot,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Finish {
    Plain,
    Thread(f32),
    Knurl(f32),
    /// A hexagon (radius = circumradius) with a corner up.
    HexCorner,
    /// A hexagon with a flat face up.
    HexFlat,
}

#[derive(Debug, Clone, Copy)]
pub(crate) enum MarkOp {
    /// A coloured band all round.
    Band,
    /// A turned groove.
    Groove,
    /// A keyway of this half width on top.
    Keyway(f32),
    /// A cross hole of this radius seen from above.
    Hole(f32),
    /// A printed label band.
    Label,
}

#[derive(Debug, Clone, Copy)]
pub(crate) struct Mark {
    pub u0: f32,
    pub u1: f32,
    pub op: MarkOp,
    pub slot: Slot,
}

/// A turned part (shaft, bolt, pin, tube) lying on its side, axis along `u`.
#[derive(Debug, Clone)]
pub(crate) struct Lathe {
    /// Ordered along `u`, touching.
    pub segs: Vec<Seg>,
    /// Height of the axis above the table: the largest radius, which it rests on.
    pub rest: f32,
    pub marks: Vec<Mark>,
    pub seed: u32,
}

impl Seg {
    fn radius(&self, u: f32) -> f32 {
        let t = ((u - self.u0) / (self.u1 - self.u0).max(1e-4)).clamp(0.0, 1.0);
        self.r0 + (self.r1 - self.r0) * t
    }

    fn half_v(&self, u: f32) -> f32 {
        let r = self.radius(u);
        if self.finish == Finish::HexCorner {
            r * 0.866
        } else {
            r
        }
    }
}

impl Lathe {
    pub fn hl(&self) -> f32 {
        let a = self.segs.first().map(|s| s.u0).unwrap_or(0.0);
        let b = self.segs.last().map(|s| s.u1).unwrap_or(0.0);
        (-a).max(b)
    }

    pub fn outline(&self, u: f32, v: f32) -> f32 {
        let mut d = f32::MAX;
        for s in &self.segs {
            let c = (s.u0 + s.u1) * 0.5;
            let hh = (s.u1 - s.u0) * 0.5;
            d = d.min(sd_box(u - c, v, hh, s.half_v(u.clamp(s.u0, s.u1))));
        }
        d
    }

    pub fn eval(&self, u: f32, v: f32, aa: f32) -> Option<Surf> {
        let sd = self.outline(u, v);
        if sd > aa {
            return None;
        }
        let k = self
            .segs
            .iter()
            .position(|s| u < s.u1)
            .unwrap_or(self.segs.len().saturating_sub(1));
        let seg = self.segs.get(k)?;
        let r = seg.radius(u).max(0.2);
        let av = v.abs();
        let sv = if v < 0.0 { -1.0 } else { 1.0 };
        let mut s = Surf::flat(sd, self.rest);
        s.slot = seg.slot;
        match seg.finish {
            Finish::HexCorner => {
                s.height = self.rest + r - av * 0.577;
                s.n = [0.0, sv * 0.5, 0.866];
            }
            Finish::HexFlat => {
                if av < r * 0.5 {
                    s.height = self.rest + r * 0.866;
                } else {
                    s.height = self.rest + (r - av).max(0.0) * 1.732;
                    s.n = [0.0, sv * 0.866, 0.5];
                }
                if (av - r * 0.5).abs() < 0.35 {
                    s.shade = 0.85;
                }
            }
            _ => {
                let x = (v / r).clamp(-0.97, 0.97);
                let z = (1.0 - x * x).sqrt();
                let slope = (seg.r1 - seg.r0) / (seg.u1 - seg.u0).max(1e-4);
                s.height = self.rest + r * z;
                s.n = normalize([-slope * z, x, z]);
                s.cyl = Some(x);
                match seg.finish {
                    Finish::Thread(p) => {
                        let ph = (u + v * 0.15) * TAU / p;
                        let c = ph.cos();
                        s.shade = 0.7 + 0.3 * (0.5 + 0.5 * c);
                        s.n = normalize([s.n[0] + 0.4 * ph.sin(), s.n[1], s.n[2]]);
                    }
                    Finish::Knurl(p) => {
                        let a = ((u + v) * TAU / p).cos();
                        let b = ((u - v) * TAU / p).cos();
                        s.shade = 0.78 + 0.22 * a * b;
                    }
                    _ => {}
                }
            }
        }
        // Shoulders and end faces catch the light at a steep angle.
        let prev = if k > 0 { self.segs[k - 1].r1 } else { 0.0 };
        let next = self.segs.get(k + 1).map(|s| s.r0).unwrap_or(0.0);
        if u - seg.u0 < 0.5 && prev < r - 0.3 {
            s.n = normalize([-0.55, s.n[1] * 0.8, s.n[2] * 0.8]);
        } else if seg.u1 - u < 0.5 && next < r - 0.3 {
            s.n = normalize([0.55, s.n[1] * 0.8, s.n[2] * 0.8]);
        }
        for m in &self.marks {
            if u < m.u0 || u > m.u1 {
                continue;
            }
            match m.op {
                MarkOp::Band => {
                    s.slot = m.slot;
                }
                MarkOp::Groove => {
                    s.shade *= 0.5;
                    s.height -= 0.5;
                    s.n = tilt(if u < (m.u0 + m.u1) * 0.5 { 1.0 } else { -1.0 }, 0.0, 0.5);
                }
                MarkOp::Keyway(hw) => {
                    if av < hw {
                        s.slot = Slot::Dark;
                        s.shade = 0.5;
                        s.height -= 1.5;
                        s.n = UP;
                        s.cyl = None;
                    }
                }
                MarkOp::Hole(rh) => {
                    let c = (m.u0 + m.u1) * 0.5;
                    if len(u - c, v) < rh {
                        s.slot = Slot::Dark;
                        s.shade = 0.25;
                        s.height -= r;
                        s.cyl = None;
                    }
                }
                MarkOp::Label => {
                    s.slot = if av < r * 0.8 && text_ink(u - m.u0, v + r, r * 0.45, self.seed) {
                        Slot::Ink
                    } else {
                        m.slot
                    };
                    s.spec_k *= 0.5;
                }
            }
        }
        Some(s)
    }
}

/// A helical spring lying on its side, axis along `u`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Spring {
    /// Half length of the coil body.
    pub hl: f32,
    /// Coil radius to the wire's centre, and the wire's radius.
    pub rm: f32,
    pub rw: f32,
    pub pitch: f32,
    /// Length of the closed (touching) coils at each end.
    pub closed: f32,
    /// Loops at both ends (an extension spring).
    pub hooks: bool,
}

impl Spring {
    pub fn half(&self) -> [f32; 2] {
        let hook = if self.hooks {
            2.0 * self.rm + self.rw
        } else {
            0.0
        };
        [self.hl + hook, self.rm + self.rw]
    }

    /// Turn coordinate (1 per coil) at `u`, and the local pitch.
    fn turns(&self, u: f32) -> (f32, f32) {
        let tight = 2.0 * self.rw * 1.02;
        let x = u + self.hl;
        let body = 2.0 * self.hl - 2.0 * self.closed;
        if x < self.closed {
            (x / tight, tight)
        } else if x < self.closed + body {
            (
                self.closed / tight + (x - self.closed) / self.pitch,
                self.pitch,
            )
        } else {
            (
                self.closed / tight + body / self.pitch + (x - self.closed - body) / tight,
                tight,
            )
        }
    }

    /// Distance across the wire to the nearest top (front) and bottom (back) strand.
    fn strands(&self, u: f32, v: f32) -> (f32, f32, f32, f32) {
        let c = (v / self.rm).clamp(-1.0, 1.0);
        let phi = c.acos();
        let sin = phi.sin().max(0.02);
        let (tau, p) = self.turns(u);
        let wrap = |x: f32| x - (x + 0.5).floor();
        let k = (p / (TAU * self.rm * sin)).min(5.0);
        let norm = (1.0 + k * k).sqrt();
        let top = wrap(tau - phi / TAU) * p / norm;
        let bot = wrap(tau + phi / TAU) * p / norm;
        (top, bot, phi, k)
    }

    pub fn outline(&self, u: f32, v: f32) -> f32 {
        let [_, hv] = self.half();
        let av = v.abs();
        let body = sd_box(u, v, self.hl, hv);
        let hooks = if self.hooks {
            let c = self.hl + self.rm;
            let d = len(u.abs() - c, v);
            (d - self.rm).abs() - self.rw
        } else {
            f32::MAX
        };
        if body > 0.0 {
            return body.min(hooks);
        }
        if av > self.rm {
            // The sides: the wire turning round.
            return body.max(av - self.rm - self.rw).min(hooks);
        }
        let (top, bot, _, _) = self.strands(u, v);
        let wire = top.abs().min(bot.abs()) - self.rw;
        wire.max(body).min(hooks)
    }

    pub fn eval(&self, u: f32, v: f32, aa: f32) -> Option<Surf> {
        let sd = self.outline(u, v);
        if sd > aa {
            return None;
        }
        let axis = self.rm + self.rw;
        let mut s = Surf::flat(sd, axis);
        if u.abs() > self.hl {
            // A hook loop, lying roughly flat.
            s.height = self.rw * 2.0;
            s.cyl = Some(0.0);
            return Some(s);
        }
        if v.abs() > self.rm {
            let x = ((v.abs() - self.rm) / self.rw).clamp(0.0, 0.97) * v.signum();
            s.height = axis + (1.0 - x * x).max(0.0).sqrt() * self.rw * 0.5;
            s.n = normalize([0.0, 0.6 + 0.4 * x.abs(), 0.4]);
            s.n[1] *= v.signum();
            s.cyl = Some(x);
            return Some(s);
        }
        let (top, bot, phi, k) = self.strands(u, v);
        let (d, front) = if top.abs() <= self.rw || top.abs() <= bot.abs() {
            (top, true)
        } else {
            (bot, false)
        };
        let t = (d / self.rw).clamp(-0.97, 0.97);
        let z = (1.0 - t * t).sqrt();
        let sp = phi.sin();
        let coil = if front {
            [0.0, phi.cos(), sp]
        } else {
            [0.0, phi.cos(), -sp]
        };
        // Across the strand: along u, leaning with the strand's slope.
        let (au, av) = (1.0 / (1.0 + k * k).sqrt(), -k / (1.0 + k * k).sqrt());
        let n = [
            coil[0] * z + au * t,
            coil[1] * z + av * t,
            coil[2].abs() * z + 0.35,
        ];
        s.n = normalize(n);
        s.cyl = Some(t);
        if front {
            s.height = axis + self.rm * sp + self.rw * z;
        } else {
            s.height = (axis - self.rm * sp + self.rw * z).max(0.2);
            s.shade = 0.55;
        }
        Some(s)
    }
}

/// The three ways a procedural part is built.
#[derive(Debug, Clone)]
pub(crate) enum Geo {
    Flat(Flat),
    Lathe(Lathe),
    Spring(Spring),
}

impl Geo {
    pub fn outline(&self, u: f32, v: f32) -> f32 {
        match self {
            Geo::Flat(f) => f.outline(u, v),
            Geo::Lathe(l) => l.outline(u, v),
            Geo::Spring(s) => s.outline(u, v),
        }
    }

    pub fn eval(&self, u: f32, v: f32, aa: f32) -> Option<Surf> {
        let mut s = match self {
            Geo::Flat(f) => f.eval(u, v, aa),
            Geo::Lathe(l) => l.eval(u, v, aa),
            Geo::Spring(s) => s.eval(u, v, aa),
        }?;
        // What the camera sees from above faces it: a normal that a shoulder or a bevel
        // tipped past the horizontal is brought back just above it.
        if s.n[2] < 0.05 {
            s.n[2] = 0.05;
            s.n = normalize(s.n);
        }
        Some(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn primitives_have_sane_distances() {
        let b = Prim::rbox(1.0, 2.0, 0.3, 5.0, 2.0, 0.5);
        assert!(b.sd(1.0, 2.0) < -1.5);
        assert!(b.sd(20.0, 2.0) > 10.0);
        let h = Prim::ngon(6, 10.0, 0.0, 0.0, 0.0);
        assert!((h.sd(10.0, 0.0)).abs() < 1e-3);
        assert!((h.sd(0.0, 0.0) + 10.0).abs() < 1e-3);
        let g = Prim::teeth(20, 20.0, 23.0, TeethStyle::Spur, 0.0);
        assert!(g.sd(0.0, 0.0) < -19.0);
        assert!(g.sd(22.0, 0.0) < 0.0, "a tooth at angle 0");
        let gap = TAU / 40.0;
        assert!(
            g.sd(22.0 * gap.cos(), 22.0 * gap.sin()) > 0.0,
            "a gap between"
        );
        let c = Prim::capsule((0.0, 0.0), (10.0, 0.0), 2.0);
        assert!((c.sd(5.0, 2.0)).abs() < 1e-4);
        for p in [b, h, g, c] {
            let [u0, v0, u1, v1] = p.aabb();
            for (u, v) in [
                (u0 - 0.5, v0),
                (u1 + 0.5, v1),
                (u0, v0 - 0.5),
                (u1, v1 + 0.5),
            ] {
                assert!(p.sd(u, v) > 0.0, "{p:?} at {u} {v}");
            }
        }
        assert!(
            text_ink(3.0, 1.0, 2.0, 1)
                || text_ink(1.0, 1.0, 2.0, 1)
                || (0..40).any(|i| text_ink(i as f32 * 0.3, 1.0, 2.0, 1))
        );
    }
}
