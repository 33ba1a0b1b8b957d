//! The geometry of procedural parts, in the part's own frame (millimetres, `u` along the long
//! axis, `v` across, up out of the table): 2D outlines built from a few primitives, and three
//! ways to turn an outline into a surface: a flat part (a plate with bevelled edges, raised,
//! recessed and printed features, an optional radial profile, a bend or an arc), a turned
//! part lying on its side (segments of cylinders, cones and hexagons), and a helical spring.
//! Answers, for a point, the signed distance to the outline and the surface there; knows
//! nothing of materials' colours, pixels or scenes.
//!
//! Here: the primitives of an outline and what the three share; each way in its module
//! (`flat`, `lathe`, `spring`).

mod flat;
mod lathe;
mod spring;

use std::f32::consts::{PI, TAU};

use super::super::noise;
use super::super::parts::{sd_rbox, UP, V3};

pub(crate) use flat::{Arc, Band, Bend, Feat, Flat, Op, Tex};
pub(crate) use lathe::{Finish, Lathe, Mark, MarkOp, Seg};
pub(crate) use spring::Spring;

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
