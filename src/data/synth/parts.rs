//! The 13 RoboCup@Work parts as seen from above: each part is an analytic shape in its own
//! frame (millimetres, `u` along the part's long axis, `v` across it) that answers, for a
//! point, the signed distance to its outline and the surface there (albedo, normal, height,
//! specular strength). Knows geometry and materials; knows nothing of pixels or scenes.

use super::noise;
use crate::domain::Rng;

pub(super) const AXIS: usize = 0;
pub(super) const BEARING: usize = 1;
pub(super) const BEARING_BOX: usize = 2;
pub(super) const F20_20_B: usize = 4;
pub(super) const F20_20_G: usize = 5;
pub(super) const M20: usize = 6;
pub(super) const M20_100: usize = 7;
pub(super) const M30: usize = 8;
pub(super) const MOTOR: usize = 9;
pub(super) const R20: usize = 10;
pub(super) const S40_40_B: usize = 11;
pub(super) const S40_40_G: usize = 12;
pub(super) const CLASS_COUNT: usize = 13;

pub(super) type V3 = [f32; 3];
pub(super) const UP: V3 = [0.0, 0.0, 1.0];
const SQRT3: f32 = 1.732_050_8;

/// The surface of a part at one point, in the part's frame.
#[derive(Debug, Clone, Copy)]
pub(super) struct Hit {
    /// Signed distance to the outline in mm, negative inside.
    pub sd: f32,
    pub albedo: V3,
    /// Unit normal in (u, v, up).
    pub n: V3,
    /// Specular strength, 0 for matte.
    pub spec: f32,
    /// Height above the part's resting plane in mm.
    pub height: f32,
}

#[derive(Debug, Clone, Copy)]
enum Seal {
    Shield,
    Rubber,
    Open { balls: f32, phase: f32 },
}

#[derive(Debug, Clone, Copy)]
enum Kind {
    Profile {
        hl: f32,
        hw: f32,
        slot: f32,
        lines: bool,
    },
    NutTop {
        r_in: f32,
        hole: f32,
        thick: f32,
    },
    NutSide {
        r_c: f32,
        ht: f32,
    },
    Bolt {
        hl: f32,
        r: f32,
        head: f32,
        r_c: f32,
        thread_from: f32,
    },
    Axis {
        hl: f32,
        r: f32,
        sh_c: f32,
        sh_hl: f32,
        r_sh: f32,
    },
    BearingTop {
        ro: f32,
        ri: f32,
        w: f32,
        seal: Seal,
    },
    BearingSide {
        ro: f32,
        hw: f32,
    },
    BoxTop {
        hl: f32,
        hw: f32,
        bore: f32,
        holes_u: f32,
        hole_r: f32,
        h: f32,
    },
    BoxSide {
        hl: f32,
        hw: f32,
        h: f32,
    },
    MotorSide {
        hl: f32,
        r: f32,
        body: f32,
        gear: f32,
        shaft: f32,
        flange_hw: f32,
        sticker: f32,
    },
    MotorTop {
        flange_up: bool,
        r: f32,
        flange_hw: f32,
        h: f32,
    },
    RoundSide {
        hl: f32,
        r: f32,
    },
    RoundTop {
        r: f32,
        hole: f32,
        h: f32,
    },
    Ring {
        ro: f32,
        ri: f32,
        h: f32,
    },
}

/// One part instance: its shape, pose-independent size and material.
#[derive(Debug, Clone)]
pub(super) struct Part {
    pub class: usize,
    kind: Kind,
    /// Half extents of a box around the outline, in mm (u, v).
    pub half: [f32; 2],
    /// Main, secondary and tertiary albedo (body, inserts, labels).
    col: V3,
    col2: V3,
    col3: V3,
    spec: f32,
    pub shininess: i32,
    /// Amplitude of brushed-metal streaks along `u`.
    streak: f32,
    /// Strength of the mirrored-environment bands on polished cylinders.
    env: f32,
    tex: u32,
}

pub(super) fn mul(c: V3, f: f32) -> V3 {
    [c[0] * f, c[1] * f, c[2] * f]
}

/// A normal tilted from straight up toward the unit direction (du, dv) by `amount` (0..1).
pub(super) fn tilt(du: f32, dv: f32, amount: f32) -> V3 {
    let s = amount.clamp(0.0, 1.0) * 0.9;
    [du * s, dv * s, (1.0 - s * s).sqrt()]
}

/// Normal of a cylinder whose axis lies along the other coordinate, at cross position x.
pub(super) fn cyl(x: f32, r: f32) -> (f32, f32) {
    let s = (x / r.max(1e-3)).clamp(-0.97, 0.97);
    (s, (1.0 - s * s).sqrt())
}

pub(super) fn cyl_h(x: f32, r: f32) -> f32 {
    r + (r * r - x * x).max(0.0).sqrt()
}

pub(super) fn sd_box(u: f32, v: f32, hu: f32, hv: f32) -> f32 {
    let qx = u.abs() - hu;
    let qy = v.abs() - hv;
    let ox = qx.max(0.0);
    let oy = qy.max(0.0);
    (ox * ox + oy * oy).sqrt() + qx.max(qy).min(0.0)
}

pub(super) fn sd_rbox(u: f32, v: f32, hu: f32, hv: f32, r: f32) -> f32 {
    let r = r.min(hu).min(hv);
    sd_box(u, v, hu - r, hv - r) - r
}

/// Hexagon with inradius `r`, flats facing ±v.
pub(super) fn sd_hex(u: f32, v: f32, r: f32) -> f32 {
    const K: [f32; 3] = [-0.866_025_4, 0.5, 0.577_350_26];
    let (mut x, mut y) = (u.abs(), v.abs());
    let d = 2.0 * (K[0] * x + K[1] * y).min(0.0);
    x -= d * K[0];
    y -= d * K[1];
    x -= x.clamp(-K[2] * r, K[2] * r);
    y -= r;
    (x * x + y * y).sqrt() * y.signum()
}

fn jitter(rng: &mut Rng, x: f32, rel: f32) -> f32 {
    x * (1.0 + rng.range(-rel, rel))
}

/// A grey with a small warm or cool cast.
fn grey(rng: &mut Rng, lo: f32, hi: f32, cast: f32) -> V3 {
    let g = rng.range(lo, hi);
    let t = rng.range(-cast, cast);
    [g * (1.0 + t), g, g * (1.0 - t)]
}

fn black_anodised(rng: &mut Rng) -> V3 {
    let g = rng.range(0.045, 0.12);
    let b = rng.range(0.0, 0.015);
    [g, g + b * 0.3, g + b]
}

fn silver(rng: &mut Rng) -> V3 {
    grey(rng, 0.42, 0.62, 0.035)
}

fn steel(rng: &mut Rng) -> V3 {
    grey(rng, 0.38, 0.6, 0.05)
}

impl Part {
    /// A new instance of `class` (clamped into the 13), drawing its size, side and
    /// material from `rng`.
    pub(super) fn new(class: usize, rng: &mut Rng) -> Part {
        let class = class.min(CLASS_COUNT - 1);
        let tex = rng.next_u64() as u32;
        let mut p = Part {
            class,
            kind: Kind::Ring {
                ro: 1.0,
                ri: 0.5,
                h: 1.0,
            },
            half: [1.0, 1.0],
            col: [0.5; 3],
            col2: [0.5; 3],
            col3: [0.5; 3],
            spec: 0.4,
            shininess: 16,
            streak: 0.0,
            env: 0.0,
            tex,
        };
        match class {
            F20_20_B | F20_20_G | S40_40_B | S40_40_G => {
                let small = matches!(class, F20_20_B | F20_20_G);
                let black = matches!(class, F20_20_B | S40_40_B);
                let hw = if small { 10.0 } else { 20.0 };
                let hl = jitter(rng, 50.0, 0.03);
                let slot = if small {
                    rng.range(4.2, 5.2)
                } else {
                    rng.range(7.5, 9.0)
                };
                p.kind = Kind::Profile {
                    hl,
                    hw,
                    slot,
                    lines: !small && rng.chance(0.6),
                };
                p.half = [hl, hw];
                if black {
                    p.col = black_anodised(rng);
                    p.spec = rng.range(0.25, 0.45);
                    p.shininess = 10;
                    p.streak = 0.06;
                } else {
                    p.col = silver(rng);
                    p.spec = rng.range(0.35, 0.6);
                    p.shininess = 14;
                    p.streak = 0.1;
                }
            }
            M20 | M30 => {
                let (af, hole, thick) = if class == M20 {
                    (30.0, 8.8, 16.0)
                } else {
                    (46.0, 13.3, 24.0)
                };
                let r_in = jitter(rng, af * 0.5, 0.02);
                let r_c = r_in * 2.0 / SQRT3;
                if rng.chance(0.18) {
                    let ht = thick * 0.5;
                    p.kind = Kind::NutSide { r_c, ht };
                    p.half = [r_c, ht];
                } else {
                    p.kind = Kind::NutTop { r_in, hole, thick };
                    p.half = [r_c, r_c];
                }
                p.col = if rng.chance(0.15) {
                    grey(rng, 0.1, 0.2, 0.02)
                } else {
                    // Zinc plating, sometimes with the yellow chromate tint.
                    let mut c = steel(rng);
                    if rng.chance(0.25) {
                        c = [c[0] * 1.08, c[1] * 1.03, c[2] * 0.85];
                    }
                    c
                };
                p.spec = rng.range(0.4, 0.8);
                p.shininess = 22;
            }
            M20_100 => {
                let r_in = jitter(rng, 15.0, 0.02);
                let head = 12.5;
                let shank = jitter(rng, 100.0, 0.01);
                let hl = (head + shank) * 0.5;
                let r_c = r_in * 2.0 / SQRT3;
                let thread_from = if rng.chance(0.5) { 0.0 } else { shank - 52.0 };
                p.kind = Kind::Bolt {
                    hl,
                    r: 10.0,
                    head,
                    r_c,
                    thread_from,
                };
                p.half = [hl, r_c];
                p.col = if rng.chance(0.2) {
                    grey(rng, 0.12, 0.22, 0.02)
                } else {
                    steel(rng)
                };
                p.spec = rng.range(0.4, 0.8);
                p.shininess = 24;
                p.env = 0.3;
            }
            AXIS => {
                let hl = jitter(rng, 95.0, 0.02);
                let r = 7.0;
                let r_sh = 10.0;
                let sh_hl = rng.range(10.0, 15.0);
                let side = if rng.chance(0.5) { 1.0 } else { -1.0 };
                let sh_c = side * (hl - sh_hl - rng.range(18.0, 30.0));
                p.kind = Kind::Axis {
                    hl,
                    r,
                    sh_c,
                    sh_hl,
                    r_sh,
                };
                p.half = [hl, r_sh];
                p.col = grey(rng, 0.52, 0.72, 0.03);
                p.spec = rng.range(0.7, 1.0);
                p.shininess = 40;
                p.streak = 0.05;
                p.env = 0.55;
            }
            BEARING => {
                let ro = jitter(rng, 21.0, 0.02);
                let ri = 10.0;
                let w = 12.0;
                if rng.chance(0.2) {
                    p.kind = Kind::BearingSide { ro, hw: w * 0.5 };
                    p.half = [ro, w * 0.5];
                } else {
                    let seal = match rng.below(3) {
                        0 => Seal::Shield,
                        1 => Seal::Rubber,
                        _ => Seal::Open {
                            balls: if rng.chance(0.5) { 8.0 } else { 9.0 },
                            phase: rng.range(0.0, std::f32::consts::TAU),
                        },
                    };
                    p.kind = Kind::BearingTop { ro, ri, w, seal };
                    p.half = [ro, ro];
                    p.col2 = match seal {
                        Seal::Shield => grey(rng, 0.35, 0.55, 0.02),
                        Seal::Rubber => {
                            if rng.chance(0.6) {
                                grey(rng, 0.04, 0.09, 0.0)
                            } else {
                                [rng.range(0.35, 0.5), rng.range(0.08, 0.14), 0.07]
                            }
                        }
                        Seal::Open { .. } => {
                            if rng.chance(0.5) {
                                [0.55, 0.42, 0.2]
                            } else {
                                grey(rng, 0.25, 0.4, 0.0)
                            }
                        }
                    };
                }
                p.col = grey(rng, 0.48, 0.68, 0.03);
                p.spec = rng.range(0.6, 0.9);
                p.shininess = 30;
                p.env = 0.3;
            }
            BEARING_BOX => {
                let hl = jitter(rng, 30.0, 0.03);
                let hw = jitter(rng, 20.0, 0.03);
                let h = 30.0;
                if rng.chance(0.25) {
                    p.kind = Kind::BoxSide {
                        hl,
                        hw: h * 0.5,
                        h: hw * 2.0,
                    };
                    p.half = [hl, h * 0.5];
                } else {
                    p.kind = Kind::BoxTop {
                        hl,
                        hw,
                        bore: 12.5,
                        holes_u: hl - 7.5,
                        hole_r: 3.3,
                        h,
                    };
                    p.half = [hl, hw];
                }
                p.col = if rng.chance(0.35) {
                    black_anodised(rng)
                } else {
                    grey(rng, 0.45, 0.64, 0.03)
                };
                p.col2 = grey(rng, 0.5, 0.7, 0.02);
                p.spec = rng.range(0.3, 0.55);
                p.shininess = 14;
                p.streak = 0.08;
            }
            MOTOR => {
                let r = jitter(rng, 18.5, 0.03);
                let flange_hw = r + 2.5;
                p.col = if rng.chance(0.7) {
                    grey(rng, 0.04, 0.1, 0.0)
                } else {
                    // Dark blue-grey or graphite painted cans.
                    let g = rng.range(0.1, 0.2);
                    [g * 0.8, g * 0.9, g * 1.2]
                };
                p.col2 = silver(rng);
                p.col3 = if rng.chance(0.5) {
                    grey(rng, 0.75, 0.9, 0.02)
                } else {
                    [
                        rng.range(0.6, 0.8),
                        rng.range(0.5, 0.7),
                        rng.range(0.1, 0.3),
                    ]
                };
                if rng.chance(0.22) {
                    p.kind = Kind::MotorTop {
                        flange_up: rng.chance(0.5),
                        r,
                        flange_hw,
                        h: 80.0,
                    };
                    p.half = [flange_hw, flange_hw];
                } else {
                    let body = jitter(rng, 48.0, 0.05);
                    let gear = jitter(rng, 22.0, 0.1);
                    let shaft = rng.range(12.0, 18.0);
                    let hl = (5.0 + body + gear + 3.0 + shaft) * 0.5;
                    let sticker = if rng.chance(0.45) {
                        rng.range(12.0, 22.0)
                    } else {
                        0.0
                    };
                    p.kind = Kind::MotorSide {
                        hl,
                        r,
                        body,
                        gear,
                        shaft,
                        flange_hw,
                        sticker,
                    };
                    p.half = [hl + 4.0, flange_hw];
                }
                p.spec = rng.range(0.35, 0.6);
                p.shininess = 20;
                p.env = 0.25;
            }
            R20 => {
                let r = jitter(rng, 15.0, 0.03);
                if rng.chance(0.45) {
                    let hl = jitter(rng, 15.0, 0.05);
                    p.kind = Kind::RoundSide { hl, r };
                    p.half = [hl, r];
                } else {
                    p.kind = Kind::RoundTop {
                        r,
                        hole: 6.0,
                        h: 30.0,
                    };
                    p.half = [r, r];
                }
                p.col = grey(rng, 0.26, 0.5, 0.03);
                p.spec = rng.range(0.15, 0.35);
                p.shininess = 12;
                p.env = 0.15;
            }
            _ => {
                // DISTANCE_TUBE: a thin aluminium ring whose top stands barely above the
                // table, so depth shows almost nothing of it.
                let ro = jitter(rng, 12.5, 0.03);
                p.kind = Kind::Ring {
                    ro,
                    ri: ro - rng.range(3.0, 4.2),
                    h: rng.range(1.2, 2.8),
                };
                p.half = [ro, ro];
                p.col = grey(rng, 0.4, 0.62, 0.03);
                p.spec = rng.range(0.3, 0.55);
                p.shininess = 16;
            }
        }
        p
    }

    /// The body material: main albedo, specular strength, shininess, brushed streaks and
    /// mirrored bands, so that other parts can be drawn in this part's colour.
    pub(super) fn material(&self) -> (V3, f32, i32, f32, f32) {
        (self.col, self.spec, self.shininess, self.streak, self.env)
    }

    /// The highest point of the part above its resting plane, in mm.
    #[cfg(test)]
    pub(super) fn top(&self) -> f32 {
        match self.kind {
            Kind::Profile { hw, .. } => 2.0 * hw,
            Kind::NutTop { thick, .. } => thick,
            Kind::NutSide { r_c, .. } => r_c * SQRT3,
            Kind::Bolt { r_c, .. } => r_c * SQRT3,
            Kind::Axis { r_sh, .. } => 2.0 * r_sh,
            Kind::BearingTop { w, .. } => w,
            Kind::BearingSide { ro, .. } => 2.0 * ro,
            Kind::BoxTop { h, .. } | Kind::BoxSide { h, .. } => h,
            Kind::MotorSide { r, flange_hw, .. } => r + flange_hw,
            Kind::MotorTop { h, .. } => h + 15.0,
            Kind::RoundSide { r, .. } => 2.0 * r,
            Kind::RoundTop { h, .. } | Kind::Ring { h, .. } => h,
        }
    }

    /// Signed distance (mm) from (u, v) to the outline; holes count as outside.
    pub(super) fn outline(&self, u: f32, v: f32) -> f32 {
        match self.kind {
            Kind::Profile { hl, hw, .. } => sd_rbox(u, v, hl, hw, 0.8),
            Kind::NutTop { r_in, hole, .. } => sd_hex(u, v, r_in).max(hole - u.hypot(v)),
            Kind::NutSide { r_c, ht } => sd_rbox(u, v, r_c, ht, 0.6),
            Kind::Bolt {
                hl, r, head, r_c, ..
            } => {
                let hh = head * 0.5;
                let sh = (2.0 * hl - head) * 0.5;
                sd_rbox(u + hl - hh, v, hh, r_c, 0.8).min(sd_rbox(u - hl + sh, v, sh, r, 1.2))
            }
            Kind::Axis {
                hl,
                r,
                sh_c,
                sh_hl,
                r_sh,
            } => sd_rbox(u, v, hl, r, 0.7).min(sd_rbox(u - sh_c, v, sh_hl, r_sh, 0.7)),
            Kind::BearingTop { ro, ri, .. } => {
                let rho = u.hypot(v);
                (rho - ro).max(ri - rho)
            }
            Kind::BearingSide { ro, hw } => sd_rbox(u, v, ro, hw, 0.8),
            Kind::BoxTop {
                hl,
                hw,
                bore,
                holes_u,
                hole_r,
                ..
            } => sd_rbox(u, v, hl, hw, 3.0)
                .max(bore * 0.45 - u.hypot(v))
                .max(hole_r - (u.abs() - holes_u).hypot(v)),
            Kind::BoxSide { hl, hw, .. } => sd_rbox(u, v, hl, hw, 2.0),
            Kind::MotorSide {
                hl,
                r,
                flange_hw,
                shaft,
                ..
            } => {
                let u0 = -hl;
                let u_flange = hl - shaft - 3.0;
                let cap = sd_rbox(u - (u0 + 2.5), v, 2.5, r * 0.85, 1.0);
                let can = sd_rbox(
                    u - (u0 + 5.0 + u_flange) * 0.5 - 0.0,
                    v,
                    (u_flange - u0 - 5.0) * 0.5,
                    r,
                    1.5,
                );
                let plate = sd_rbox(u - (u_flange + 1.5), v, 1.5, flange_hw, 0.5);
                let sh = sd_rbox(u - (hl - shaft * 0.5), v, shaft * 0.5, 3.0, 0.5);
                let tabs = sd_box(u - (u0 - 2.0), v.abs() - r * 0.45, 2.0, 1.3);
                cap.min(can).min(plate).min(sh).min(tabs)
            }
            Kind::MotorTop { flange_hw, .. } => sd_rbox(u, v, flange_hw, flange_hw, 3.0),
            Kind::RoundSide { hl, r } => sd_rbox(u, v, hl, r, 1.0),
            Kind::RoundTop { r, hole, .. } => {
                let rho = u.hypot(v);
                (rho - r).max(hole - rho)
            }
            Kind::Ring { ro, ri, .. } => {
                let rho = u.hypot(v);
                (rho - ro).max(ri - rho)
            }
        }
    }

    /// The surface at (u, v), or `None` when the point is more than `aa` mm outside (one
    /// pixel, so that edges can be anti-aliased).
    pub(super) fn eval(&self, u: f32, v: f32, aa: f32) -> Option<Hit> {
        let sd = self.outline(u, v);
        if sd > aa {
            return None;
        }
        let mut hit = Hit {
            sd,
            albedo: self.col,
            n: UP,
            spec: self.spec,
            height: 1.0,
        };
        let sv = if v < 0.0 { -1.0 } else { 1.0 };
        let su = if u < 0.0 { -1.0 } else { 1.0 };
        let mut cyl_x: Option<f32> = None;
        match self.kind {
            Kind::Profile {
                hl,
                hw,
                slot,
                lines,
            } => {
                let h = 2.0 * hw;
                hit.height = h;
                let av = v.abs();
                let half_slot = slot * 0.5;
                let edge = hw - av;
                let end = hl - u.abs();
                if av < half_slot {
                    let wall = half_slot - av;
                    hit.height = h - slot * 0.7;
                    hit.spec *= 0.15;
                    // The slot floor is the profile's lit core, darker than the face but
                    // not black; its walls catch little light.
                    if wall < 0.8 {
                        hit.n = tilt(0.0, -sv, 0.9);
                        hit.albedo = mul(self.col, 0.45);
                    } else {
                        hit.albedo = mul(self.col, 0.55);
                    }
                } else if av < half_slot + 0.9 {
                    hit.n = tilt(0.0, -sv, 0.55);
                } else if edge < 1.3 {
                    hit.n = tilt(0.0, sv, (1.3 - edge) / 1.3);
                    hit.height = h - (1.3 - edge) * 0.6;
                } else if lines && ((av - hw * 0.62).abs() < 0.5) {
                    hit.albedo = mul(self.col, 0.6);
                    hit.n = tilt(0.0, sv, 0.4);
                }
                if end < 0.9 && av >= half_slot {
                    hit.n = tilt(su, 0.0, 0.65);
                }
            }
            Kind::NutTop { r_in, hole, thick } => {
                let rho = u.hypot(v).max(1e-3);
                let (nu, nv) = (u / rho, v / rho);
                hit.height = thick;
                let c0 = r_in * 0.96;
                if rho > c0 {
                    let a = ((rho - c0) / (r_in * 0.2)).clamp(0.0, 1.0);
                    hit.n = tilt(nu, nv, 0.5 + 0.4 * a);
                    hit.height = thick - a * 2.5;
                    hit.albedo = mul(self.col, 0.9);
                } else if rho < hole + 1.7 {
                    let a = 1.0 - (rho - hole) / 1.7;
                    hit.n = tilt(-nu, -nv, 0.65);
                    hit.albedo = mul(self.col, 0.8 - 0.3 * a);
                    hit.height = thick - a * 1.5;
                } else {
                    let turn = 1.0 + 0.05 * (rho * 5.0).sin();
                    hit.albedo = mul(self.col, turn);
                }
            }
            Kind::NutSide { r_c, ht } => {
                let au = u.abs();
                let r_in = r_c * SQRT3 * 0.5;
                if au < r_c * 0.5 {
                    hit.height = 2.0 * r_in;
                } else {
                    hit.n = [su * 0.866, 0.0, 0.5];
                    hit.height = r_in + (r_c - au) * SQRT3;
                }
                if (au - r_c * 0.5).abs() < 0.4 {
                    hit.albedo = mul(self.col, 0.8);
                }
                if ht - v.abs() < 1.3 {
                    hit.n = tilt(hit.n[0], sv, 0.55);
                }
            }
            Kind::Bolt {
                hl,
                r,
                head,
                r_c,
                thread_from,
            } => {
                let u0 = -hl;
                if u < u0 + head {
                    let av = v.abs();
                    let r_in = r_c * SQRT3 * 0.5;
                    if av < r_c * 0.5 {
                        hit.height = 2.0 * r_in;
                    } else {
                        hit.n = [0.0, sv * 0.866, 0.5];
                        hit.height = r_in + (r_c - av) * SQRT3;
                    }
                    if (av - r_c * 0.5).abs() < 0.4 {
                        hit.albedo = mul(self.col, 0.8);
                    }
                    if u - u0 < 1.5 {
                        hit.n = tilt(-1.0, hit.n[1], 0.6);
                    } else if u0 + head - u < 1.0 {
                        hit.n = tilt(1.0, hit.n[1], 0.5);
                    }
                } else {
                    let (s, z) = cyl(v, r);
                    hit.n = [0.0, s, z];
                    hit.height = cyl_h(v, r) + 4.0;
                    cyl_x = Some(s);
                    let along = u - u0 - head;
                    if along > thread_from {
                        let t = (u / 2.5).fract().abs();
                        let c = (t * std::f32::consts::TAU).cos();
                        hit.albedo = mul(self.col, 0.72 + 0.28 * (0.5 + 0.5 * c));
                        hit.n = [0.35 * c, hit.n[1] * 0.9, hit.n[2]];
                    }
                    if hl - u < 1.5 {
                        hit.n = tilt(1.0, s, 0.6);
                    }
                }
            }
            Kind::Axis {
                hl,
                r,
                sh_c,
                sh_hl,
                r_sh,
            } => {
                let on_sh = (u - sh_c).abs() < sh_hl;
                let rr = if on_sh { r_sh } else { r };
                let (s, z) = cyl(v, rr);
                hit.n = [0.0, s, z];
                hit.height = cyl_h(v, rr) + (r_sh - rr);
                cyl_x = Some(s);
                let end = hl - u.abs();
                if end < 0.9 {
                    hit.n = tilt(su, s, 0.7);
                } else if (end - 6.0).abs() < 0.6 {
                    // circlip groove near each end
                    hit.albedo = mul(self.col, 0.5);
                }
                let step = (u - sh_c).abs() - sh_hl;
                if on_sh && step > -0.8 {
                    hit.n = tilt((u - sh_c).signum(), s, 0.6);
                }
            }
            Kind::BearingTop { ro, ri, w, seal } => {
                let rho = u.hypot(v).max(1e-3);
                let (nu, nv) = (u / rho, v / rho);
                let ring_w = (ro - ri) * 0.23;
                hit.height = w;
                if rho > ro - ring_w {
                    if rho > ro - 0.8 {
                        hit.n = tilt(nu, nv, 0.6);
                    } else if rho < ro - ring_w + 0.5 {
                        hit.n = tilt(-nu, -nv, 0.4);
                        hit.albedo = mul(self.col, 0.75);
                    }
                } else if rho < ri + ring_w {
                    if rho < ri + 0.8 {
                        hit.n = tilt(-nu, -nv, 0.6);
                    } else if rho > ri + ring_w - 0.5 {
                        hit.n = tilt(nu, nv, 0.4);
                        hit.albedo = mul(self.col, 0.75);
                    }
                } else {
                    let mid = (ri + ro) * 0.5;
                    match seal {
                        Seal::Shield => {
                            hit.albedo = self.col2;
                            hit.spec *= 0.5;
                            hit.height = w - 0.5;
                            if (rho - mid).abs() < 0.6 {
                                hit.n = tilt(nu, nv, 0.35);
                            }
                        }
                        Seal::Rubber => {
                            hit.albedo = self.col2;
                            hit.spec = 0.12;
                            hit.height = w - 0.6;
                            let t = (rho - mid) / (ro - ri);
                            hit.n = tilt(nu, nv, t * 1.5);
                        }
                        Seal::Open { balls, phase } => {
                            let step = std::f32::consts::TAU / balls;
                            let ang = v.atan2(u) - phase;
                            let k = (ang / step).round();
                            let a = phase + k * step;
                            let (bx, by) = (mid * a.cos(), mid * a.sin());
                            let rb = (ro - ri - 2.0 * ring_w) * 0.5 * 0.95;
                            let (dx, dy) = (u - bx, v - by);
                            let d2 = dx * dx + dy * dy;
                            if d2 < rb * rb {
                                let z = (1.0 - d2 / (rb * rb)).sqrt();
                                hit.n = [dx / rb, dy / rb, z];
                                hit.albedo = mul(self.col, 1.05);
                                hit.spec = 1.0;
                                hit.height = w * 0.5 + rb * z;
                            } else {
                                hit.albedo = mul(self.col2, 0.6);
                                hit.spec *= 0.3;
                                hit.height = w * 0.35;
                            }
                        }
                    }
                }
            }
            Kind::BearingSide { ro, hw } => {
                let (s, z) = cyl(u, ro);
                hit.n = [s, 0.0, z];
                hit.height = cyl_h(u, ro);
                if hw - v.abs() < 1.0 {
                    hit.n = tilt(s, sv, 0.6);
                    hit.albedo = mul(self.col, 0.85);
                } else if (v.abs() - hw * 0.35).abs() < 0.3 {
                    hit.albedo = mul(self.col, 0.85);
                }
            }
            Kind::BoxTop {
                hl,
                hw,
                bore,
                holes_u,
                hole_r,
                h,
            } => {
                let rho = u.hypot(v).max(1e-3);
                let (nu, nv) = (u / rho, v / rho);
                hit.height = h;
                let body = sd_rbox(u, v, hl, hw, 3.0);
                let dh = (u.abs() - holes_u).hypot(v);
                if rho < bore {
                    // the pressed-in bearing
                    hit.height = h - 1.0;
                    hit.spec = 0.8;
                    if rho > bore * 0.8 || rho < bore * 0.6 {
                        hit.albedo = self.col2;
                        if rho < bore * 0.45 + 0.8 {
                            hit.n = tilt(-nu, -nv, 0.6);
                        }
                    } else {
                        hit.albedo = [0.06, 0.06, 0.065];
                        hit.spec = 0.1;
                    }
                } else if rho < bore + 1.3 {
                    hit.n = tilt(-nu, -nv, 0.7);
                    hit.albedo = mul(self.col, 0.7);
                } else if dh < hole_r + 1.3 {
                    let (hu, hv) = ((u.abs() - holes_u) * su / dh.max(1e-3), v / dh.max(1e-3));
                    hit.n = tilt(-hu, -hv, 0.7);
                    hit.albedo = mul(self.col, 0.6);
                } else if body > -1.6 {
                    let (du, dv) = if hl - u.abs() < hw - v.abs() {
                        (su, 0.0)
                    } else {
                        (0.0, sv)
                    };
                    hit.n = tilt(du, dv, 0.6);
                    hit.height = h - 0.8;
                }
            }
            Kind::BoxSide { hl, hw, h } => {
                hit.height = h;
                let body = sd_rbox(u, v, hl, hw, 2.0);
                if body > -1.6 {
                    let (du, dv) = if hl - u.abs() < hw - v.abs() {
                        (su, 0.0)
                    } else {
                        (0.0, sv)
                    };
                    hit.n = tilt(du, dv, 0.6);
                } else if (v - hw * 0.25).abs() < 0.5 {
                    hit.albedo = mul(self.col, 0.55);
                }
            }
            Kind::MotorSide {
                hl,
                r,
                body,
                gear,
                shaft,
                flange_hw,
                sticker,
            } => {
                let u0 = -hl;
                let u_body = u0 + 5.0;
                let u_gear = u_body + body;
                let u_flange = hl - shaft - 3.0;
                let _ = gear;
                if u < u0 {
                    // terminals
                    hit.albedo = [0.78, 0.55, 0.3];
                    hit.spec = 0.8;
                    hit.height = r * 1.5;
                } else if u < u_body {
                    let (s, z) = cyl(v, r * 0.85);
                    hit.n = [0.0, s, z];
                    hit.albedo = mul(self.col, 1.6);
                    hit.spec *= 0.4;
                    hit.height = r * 0.15 + cyl_h(v, r * 0.85);
                } else if u < u_gear {
                    let (s, z) = cyl(v, r);
                    hit.n = [0.0, s, z];
                    hit.height = cyl_h(v, r);
                    let mid = (u_body + u_gear) * 0.5;
                    if sticker > 0.0 && (u - mid).abs() < sticker * 0.5 {
                        hit.albedo = self.col3;
                        hit.spec = 0.1;
                    } else if u - u_body < 1.2 || u_gear - u < 1.2 {
                        hit.albedo = mul(self.col, 0.6);
                    }
                    cyl_x = Some(s);
                } else if u < u_flange {
                    let (s, z) = cyl(v, r * 0.96);
                    hit.n = [0.0, s, z];
                    hit.albedo = self.col2;
                    hit.spec = 0.7;
                    hit.height = r * 0.04 + cyl_h(v, r * 0.96);
                    cyl_x = Some(s);
                } else if u < u_flange + 3.0 {
                    hit.albedo = mul(self.col2, 0.9);
                    hit.height = r + flange_hw;
                    if v.abs() > r {
                        hit.n = tilt(0.0, sv, 0.3);
                    }
                } else {
                    let (s, z) = cyl(v, 3.0);
                    hit.n = [0.0, s, z];
                    hit.albedo = grey3(0.8);
                    hit.spec = 1.0;
                    hit.height = r + 3.0 * z;
                    cyl_x = Some(s);
                }
            }
            Kind::MotorTop {
                flange_up,
                r,
                flange_hw,
                h,
            } => {
                let rho = u.hypot(v).max(1e-3);
                let (nu, nv) = (u / rho, v / rho);
                let plate = sd_rbox(u, v, flange_hw, flange_hw, 3.0);
                let screw = (u.abs() - flange_hw * 0.72).hypot(v.abs() - flange_hw * 0.72);
                if flange_up {
                    hit.albedo = self.col2;
                    hit.height = h;
                    if rho < 3.0 {
                        hit.albedo = grey3(0.85);
                        hit.spec = 1.0;
                        let z = (1.0 - (rho / 3.0).powi(2)).max(0.0).sqrt();
                        hit.n = [nu * (1.0 - z), nv * (1.0 - z), z.max(0.3)];
                        hit.height = h + 15.0;
                    } else if rho < 7.0 {
                        hit.albedo = mul(self.col2, 1.1);
                        hit.height = h + 2.0;
                        if rho > 6.2 {
                            hit.n = tilt(nu, nv, 0.6);
                        }
                    } else if screw < 1.7 {
                        hit.albedo = [0.05, 0.05, 0.05];
                        hit.spec = 0.1;
                    } else if plate > -1.0 {
                        hit.n = tilt(nu, nv, 0.5);
                    }
                } else if rho < r {
                    hit.albedo = self.col;
                    hit.height = h;
                    if rho > r - 1.5 {
                        hit.n = tilt(nu, nv, 0.7);
                    } else if rho < r * 0.85 {
                        hit.albedo = mul(self.col, 1.6);
                        hit.spec *= 0.4;
                        let tab = (v.abs() - r * 0.45).abs() < 1.3 && u.abs() < 2.0;
                        if tab {
                            hit.albedo = [0.78, 0.55, 0.3];
                            hit.spec = 0.8;
                            hit.height = h + 4.0;
                        }
                    }
                } else {
                    hit.albedo = self.col2;
                    hit.height = 3.0;
                    if plate > -1.0 {
                        hit.n = tilt(nu, nv, 0.5);
                    } else if screw < 1.7 {
                        hit.albedo = [0.05, 0.05, 0.05];
                    }
                }
            }
            Kind::RoundSide { hl, r } => {
                let (s, z) = cyl(v, r);
                hit.n = [0.0, s, z];
                hit.height = cyl_h(v, r);
                cyl_x = Some(s);
                if hl - u.abs() < 1.2 {
                    hit.n = tilt(su, s, 0.6);
                }
                hit.albedo = mul(self.col, 1.0 + 0.05 * (u * 4.0).sin());
            }
            Kind::RoundTop { r, hole, h } => {
                let rho = u.hypot(v).max(1e-3);
                let (nu, nv) = (u / rho, v / rho);
                hit.height = h;
                if rho > r - 1.2 {
                    hit.n = tilt(nu, nv, 0.6);
                } else if rho < hole + 1.0 {
                    hit.n = tilt(-nu, -nv, 0.6);
                    hit.albedo = mul(self.col, 0.7);
                } else {
                    hit.albedo = mul(self.col, 1.0 + 0.06 * (rho * 6.0).sin());
                }
            }
            Kind::Ring { ro, ri, h } => {
                let rho = u.hypot(v).max(1e-3);
                let (nu, nv) = (u / rho, v / rho);
                hit.height = h;
                if rho > ro - 0.8 {
                    hit.n = tilt(nu, nv, 0.6);
                } else if rho < ri + 0.8 {
                    hit.n = tilt(-nu, -nv, 0.6);
                } else {
                    hit.albedo = mul(self.col, 1.0 + 0.05 * (rho * 7.0).sin());
                }
            }
        }
        if self.streak > 0.0 {
            let s = noise::value(u * 0.08, v * 2.5, self.tex) - 0.5;
            hit.albedo = mul(hit.albedo, 1.0 + self.streak * 2.0 * s);
        }
        if let (Some(s), true) = (cyl_x, self.env > 0.0) {
            // A polished cylinder mirrors the room: bright and dark bands across it.
            let band = 0.5 + 0.5 * (s * 3.2 + (self.tex % 7) as f32).cos();
            hit.albedo = mul(hit.albedo, 1.0 - self.env * 0.5 + self.env * band * 0.8);
        }
        Some(hit)
    }
}

fn grey3(g: f32) -> V3 {
    [g, g, g]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_class_has_an_outline_inside_its_box_and_a_solid_interior() {
        let mut rng = Rng::new(3);
        for class in 0..CLASS_COUNT {
            for _ in 0..20 {
                let p = Part::new(class, &mut rng);
                let [hu, hv] = p.half;
                // Nothing outside the box is inside the outline.
                for &(u, v) in &[
                    (hu + 0.6, 0.0),
                    (0.0, hv + 0.6),
                    (-hu - 0.6, hv),
                    (hu, -hv - 0.6),
                ] {
                    assert!(p.outline(u, v) > 0.0, "class {class} {u} {v}");
                }
                // Some grid point is inside, and its surface is sane.
                let mut inside = 0;
                for i in -10..=10 {
                    for j in -10..=10 {
                        let (u, v) = (hu * i as f32 / 10.0, hv * j as f32 / 10.0);
                        if let Some(h) = p.eval(u, v, 0.5) {
                            if h.sd < 0.0 {
                                inside += 1;
                                assert!(h.height > 0.0 && h.height <= p.top() + 0.01, "{class}");
                                let n2: f32 = h.n.iter().map(|x| x * x).sum();
                                assert!((n2 - 1.0).abs() < 0.3 && h.n[2] > 0.0, "{class}");
                                assert!(h.albedo.iter().all(|c| (0.0..=1.5).contains(c)));
                            }
                        }
                    }
                }
                assert!(inside > 20, "class {class} has {inside} inside points");
            }
        }
    }
}
