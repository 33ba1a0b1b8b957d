//! The shaft family: turned parts on their side: stepped shafts, tubes, bolts, screws, pins, standoffs, threaded rods and pieces of wire.
//! A builder draws its shape from the kind's random stream; the kind's materials and
//! decoration are `finish`'s business.

use super::super::geo::{Finish, Geo, Lathe, Mark, MarkOp, Seg, Slot};
use super::super::material::Stuff;
use super::super::{built, int, range, Built, ANY, METALLIC, PLASTIC};
use crate::domain::Rng;

fn seg(u0: f32, u1: f32, r0: f32, r1: f32, finish: Finish) -> Seg {
    Seg {
        u0,
        u1,
        r0,
        r1,
        finish,
        slot: Slot::Main,
    }
}

/// Lays segments (length, radius at start, radius at end, finish) end to end, centred.
fn lay(parts: &[(f32, f32, f32, Finish)]) -> Vec<Seg> {
    let total: f32 = parts.iter().map(|p| p.0).sum();
    let mut u = -total * 0.5;
    parts
        .iter()
        .map(|&(l, r0, r1, f)| {
            let s = seg(u, u + l, r0, r1, f);
            u += l;
            s
        })
        .collect()
}

pub(in super::super) fn shaft(rng: &mut Rng) -> Built {
    let pick = rng.below(40);
    let mut marks = Vec::new();
    let mut face = true;
    let (style, segs, stuff, second) = match pick {
        0..=9 => {
            let total = range(rng, 40.0, 118.0);
            let n = int(rng, 2, 5) as usize;
            let rmax = range(rng, 3.5, 12.0);
            let big = rng.below(n);
            let mut w: Vec<f32> = (0..n).map(|_| rng.range(0.5, 1.5)).collect();
            let sw: f32 = w.iter().sum();
            w.iter_mut().for_each(|x| *x *= total / sw);
            let mut parts = Vec::new();
            let ch = range(rng, 0.5, 1.2);
            for (i, &l) in w.iter().enumerate() {
                let r = if i == big {
                    rmax
                } else {
                    rmax * range(rng, 0.5, 0.92)
                };
                let thread = (i == 0 || i == n - 1) && i != big && rng.chance(0.3);
                let fin = if thread {
                    Finish::Thread(range(rng, 1.0, 2.0))
                } else {
                    Finish::Plain
                };
                if i == 0 {
                    parts.push((ch, r - ch, r, Finish::Plain));
                    parts.push((l - ch, r, r, fin));
                } else if i == n - 1 {
                    parts.push((l - ch, r, r, fin));
                    parts.push((ch, r, r - ch, Finish::Plain));
                } else {
                    parts.push((l, r, r, fin));
                }
            }
            let segs = lay(&parts);
            let bs = segs
                .iter()
                .max_by(|a, b| (a.r0 * (a.u1 - a.u0)).total_cmp(&(b.r0 * (b.u1 - b.u0))))
                .copied();
            if let Some(b) = bs {
                if rng.chance(0.35) && b.u1 - b.u0 > 12.0 {
                    let k = (b.u1 - b.u0) * range(rng, 0.25, 0.4);
                    let m = (b.u0 + b.u1) * 0.5;
                    marks.push(Mark {
                        u0: m - k,
                        u1: m + k,
                        op: MarkOp::Keyway(b.r0 * 0.28),
                        slot: Slot::Dark,
                    });
                }
            }
            for _ in 0..int(rng, 0, 2) {
                let s = segs[rng.below(segs.len())];
                if s.u1 - s.u0 > 6.0 {
                    let at = s.u1 - range(rng, 2.0, 4.0);
                    marks.push(Mark {
                        u0: at - 0.5,
                        u1: at + 0.5,
                        op: MarkOp::Groove,
                        slot: Slot::Main,
                    });
                }
            }
            ("stepped shaft", segs, METALLIC, Stuff::Metal)
        }
        10..=13 => {
            let r = range(rng, 4.0, 14.0);
            let l = range(rng, 20.0, 110.0);
            let ch = range(rng, 0.4, 1.0);
            (
                "tube",
                lay(&[
                    (ch, r - ch, r, Finish::Plain),
                    (l, r, r, Finish::Plain),
                    (ch, r, r - ch, Finish::Plain),
                ]),
                ANY,
                Stuff::Metal,
            )
        }
        14..=19 => {
            let d = range(rng, 4.0, 16.0);
            let head = d * range(rng, 0.6, 0.7);
            let rc = d * 0.95;
            let len = range(rng, (2.0 * d).max(10.0), 112.0 - head);
            let thread = len * range(rng, 0.3, 1.0);
            let fin = if rng.chance(0.5) {
                Finish::HexCorner
            } else {
                Finish::HexFlat
            };
            let p = range(rng, 0.1, 0.16) * d;
            face = false;
            (
                "hex bolt",
                lay(&[
                    (head, rc, rc, fin),
                    (len - thread, d * 0.5, d * 0.5, Finish::Plain),
                    (thread - 0.8, d * 0.5, d * 0.5, Finish::Thread(p)),
                    (0.8, d * 0.5, d * 0.5 - 0.6, Finish::Plain),
                ]),
                METALLIC,
                Stuff::Metal,
            )
        }
        20..=23 => {
            let d = range(rng, 3.0, 12.0);
            let len = range(rng, (2.5 * d).max(12.0), 100.0);
            let p = range(rng, 0.1, 0.16) * d;
            let (name, head): (&'static str, Vec<(f32, f32, f32, Finish)>) = match rng.below(3) {
                0 => (
                    "socket screw",
                    vec![(d, d * 0.8, d * 0.8, Finish::Knurl(range(rng, 0.8, 1.4)))],
                ),
                1 => (
                    "countersunk screw",
                    vec![(d * 0.5, d, d * 0.5, Finish::Plain)],
                ),
                _ => (
                    "pan head screw",
                    vec![
                        (d * 0.2, d * 0.6, d * 0.9, Finish::Plain),
                        (d * 0.35, d * 0.9, d * 0.9, Finish::Plain),
                    ],
                ),
            };
            let mut parts = head;
            parts.push((len, d * 0.5, d * 0.5, Finish::Thread(p)));
            parts.push((0.6, d * 0.5, d * 0.5 - 0.5, Finish::Plain));
            face = false;
            (name, lay(&parts), METALLIC, Stuff::Metal)
        }
        24..=27 => {
            let r = range(rng, 2.0, 6.0);
            let l = range(rng, 14.0, 60.0);
            let ch = r * 0.25;
            face = false;
            (
                "dowel pin",
                lay(&[
                    (ch, r * 0.7, r, Finish::Plain),
                    (l, r, r, Finish::Plain),
                    (ch, r, r * 0.7, Finish::Plain),
                ]),
                METALLIC,
                Stuff::Metal,
            )
        }
        28..=29 => {
            let r = range(rng, 2.5, 7.0);
            let l = range(rng, 15.0, 70.0);
            let segs = lay(&[
                (r * 0.8, r * 1.5, r * 1.5, Finish::Plain),
                (l, r, r, Finish::Plain),
                (r * 0.3, r, r * 0.75, Finish::Plain),
            ]);
            let end = segs[1].u1 - r * 1.6;
            marks.push(Mark {
                u0: end - r * 0.45,
                u1: end + r * 0.45,
                op: MarkOp::Hole(r * 0.45),
                slot: Slot::Dark,
            });
            face = false;
            ("clevis pin", segs, METALLIC, Stuff::Metal)
        }
        30..=33 => {
            let rc = range(rng, 3.0, 6.5);
            let l = range(rng, 14.0, 45.0);
            let fin = if rng.chance(0.5) {
                Finish::HexCorner
            } else {
                Finish::HexFlat
            };
            let mut parts = vec![(l, rc, rc, fin)];
            if rng.chance(0.6) {
                let rs = rc * range(rng, 0.45, 0.6);
                parts.push((range(rng, 5.0, 10.0), rs, rs, Finish::Thread(rs * 0.3)));
            }
            face = false;
            ("standoff", lay(&parts), ANY, Stuff::Metal)
        }
        34..=36 => {
            let r = range(rng, 2.0, 8.0);
            let l = range(rng, 30.0, 118.0);
            let p = r * range(rng, 0.25, 0.35);
            face = false;
            (
                "threaded rod",
                lay(&[
                    (0.8, r - 0.6, r, Finish::Plain),
                    (l, r, r, Finish::Thread(p)),
                    (0.8, r, r - 0.6, Finish::Plain),
                ]),
                METALLIC,
                Stuff::Metal,
            )
        }
        _ => {
            let r = range(rng, 1.2, 3.0);
            let l = range(rng, 30.0, 98.0);
            let e1 = range(rng, 4.0, 10.0);
            let e2 = if rng.chance(0.7) {
                range(rng, 4.0, 10.0)
            } else {
                0.0
            };
            let core = r * range(rng, 0.4, 0.6);
            let mut parts = vec![(e1, core, core, Finish::Plain), (l, r, r, Finish::Plain)];
            if e2 > 0.0 {
                parts.push((e2, core, core, Finish::Plain));
            }
            let mut segs = lay(&parts);
            segs[0].slot = Slot::Second;
            if e2 > 0.0 {
                segs[2].slot = Slot::Second;
            }
            ("wire", segs, PLASTIC, Stuff::Metal)
        }
    };
    let rest = segs.iter().map(|s| s.r0.max(s.r1)).fold(0.0f32, f32::max);
    let mut b = built(
        style,
        Geo::Lathe(Lathe {
            segs,
            rest,
            marks,
            seed: 0,
        }),
        stuff,
        face,
    );
    b.second = second;
    b
}
