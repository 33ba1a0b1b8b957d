//! Turned parts lying on their side: segments of cylinders, cones and hexagons along the
//! axis, with their finishes and marks.

use std::f32::consts::TAU;

use super::{len, normalize, text_ink, tilt, Slot, Surf};
use crate::data::synth::parts::{sd_box, UP};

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
