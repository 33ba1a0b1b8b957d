//! Flat parts: an outline extruded to a thickness, with bevelled edges, raised, recessed
//! and printed features, a texture, an optional radial profile, a bend or an arc.

use std::f32::consts::{PI, TAU};

use super::{gradient, len, normalize, text_ink, tilt, Prim, Slot, Surf};
use crate::data::synth::noise;
use crate::data::synth::parts::UP;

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
