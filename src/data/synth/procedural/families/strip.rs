//! The strip family: thin strips: cable ties, perforated straps, link bars, pieces of toothed belt.
//! A builder draws its shape from the kind's random stream; the kind's materials and
//! decoration are `finish`'s business.

use std::f32::consts::PI;

use super::super::geo::{Arc, Feat, Flat, Geo, Op, Prim, Slot, Tex};
use super::super::material::Stuff;
use super::super::{aabb, built, countersinks, range, Built, ANY, METALLIC, RUBBERY};
use crate::domain::Rng;

pub(in super::super) fn strip(rng: &mut Rng) -> Built {
    let pick = rng.below(20);
    let (style, mut f, stuff) = match pick {
        0..=8 => {
            let l = range(rng, 60.0, 118.0);
            let hw = range(rng, 1.2, 2.6);
            let t = range(rng, 0.9, 1.4);
            let hh = range(rng, 2.2, 3.5);
            let hvh = hw * range(rng, 1.5, 2.0);
            let taper = range(rng, 8.0, 15.0);
            let u0 = -l * 0.5;
            let u1 = l * 0.5;
            let outer = vec![
                Prim::rbox(u0 + hh, 0.0, 0.0, hh, hvh, 0.5),
                Prim::rbox(
                    (u0 + 2.0 * hh + u1 - taper) * 0.5,
                    0.0,
                    0.0,
                    (u1 - taper - u0 - 2.0 * hh) * 0.5,
                    hw,
                    0.0,
                ),
                Prim::rbox(u1 - taper * 0.5, 0.0, 0.0, taper * 0.5, hw * 0.6, hw * 0.5),
            ];
            let mut f = Flat::new(outer, t);
            f.feats.push(Feat::new(
                Prim::rbox(u0 + hh, 0.0, 0.0, hh, hvh, 0.5),
                Op::Raise(range(rng, 2.0, 3.5)),
                Slot::Main,
            ));
            f.feats.push(Feat::new(
                Prim::rbox(u0 + hh, 0.0, 0.0, hh * 0.5, hw * 0.9, 0.0),
                Op::Recess(1.5),
                Slot::Dark,
            ));
            f.tex = Tex::Serrate {
                pitch: range(rng, 0.8, 1.2),
                from: u0 + 2.0 * hh,
                to: u1 - taper,
            };
            ("cable tie", f, &[(Stuff::Plastic, 1)][..])
        }
        9..=12 => {
            let hw = range(rng, 5.0, 10.0);
            let l = range(rng, 50.0, 118.0);
            let mut f = Flat::new(
                vec![Prim::rbox(0.0, 0.0, 0.0, l * 0.5, hw, range(rng, 0.3, hw))],
                range(rng, 0.6, 1.2),
            );
            let p = hw * range(rng, 2.2, 3.5);
            let n = ((l - 2.0 * hw) / p).floor().max(1.0) as usize;
            let start = -(n as f32 - 1.0) * p * 0.5;
            let r = hw * range(rng, 0.3, 0.45);
            let oval = rng.chance(0.5);
            f.cuts = (0..n)
                .map(|k| {
                    let x = start + k as f32 * p;
                    if oval && k % 2 == 1 {
                        Prim::capsule((x - r, 0.0), (x + r, 0.0), r * 0.6)
                    } else {
                        Prim::circle(x, 0.0, r)
                    }
                })
                .collect();
            ("perforated strap", f, METALLIC)
        }
        13..=16 => {
            let r = range(rng, 4.0, 12.0);
            let l = range(rng, 12.0, 58.0 - r);
            let mut f = Flat::new(
                vec![Prim::capsule((-l, 0.0), (l, 0.0), r)],
                range(rng, 2.0, 6.0),
            );
            let hr = r * range(rng, 0.4, 0.6);
            let mut cuts = vec![Prim::circle(-l, 0.0, hr), Prim::circle(l, 0.0, hr)];
            if rng.chance(0.35) {
                cuts.push(Prim::circle(0.0, 0.0, hr));
            }
            countersinks(&mut f, &cuts, rng);
            f.cuts = cuts;
            ("link bar", f, ANY)
        }
        _ => {
            let l = range(rng, 40.0, 118.0);
            let hw = range(rng, 3.0, 8.0);
            let mut f = Flat::new(
                vec![Prim::rbox(0.0, 0.0, 0.0, l * 0.5, hw, 0.3)],
                range(rng, 1.5, 3.0),
            );
            f.tex = Tex::Serrate {
                pitch: range(rng, 2.0, 5.0),
                from: -l,
                to: l,
            };
            ("toothed belt", f, RUBBERY)
        }
    };
    let straight = aabb(&f.outer);
    if matches!(style, "cable tie" | "toothed belt") && rng.chance(0.6) {
        let hl = straight[2].max(-straight[0]);
        let r = range(rng, hl * 0.9, hl * 4.0).max(30.0);
        let th = (hl / r).min(PI * 0.5);
        f.arc = Some(Arc {
            r,
            off: r * (1.0 - th.cos()) * 0.5,
        });
    }
    built(style, Geo::Flat(f), stuff, style != "cable tie")
}
