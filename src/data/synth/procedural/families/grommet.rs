//! The grommet family: grommets, O-rings, round and square caps, rubber feet and knobs.
//! A builder draws its shape from the kind's random stream; the kind's materials and
//! decoration are `finish`'s business.

use super::super::geo::{Band, Feat, Flat, Geo, Op, Prim, Slot, TeethStyle};
use super::super::{built, int, range, Built, PLASTIC, RUBBERY};
use crate::domain::Rng;

pub(in super::super) fn grommet(rng: &mut Rng) -> Built {
    let pick = rng.below(20);
    let band = |r0: f32, r1: f32, h0: f32, h1: f32, bump: f32| Band {
        r0,
        r1,
        h0,
        h1,
        bump,
        slot: Slot::Main,
        shade: 1.0,
    };
    let (style, f, stuff) = match pick {
        0..=4 => {
            let ro = range(rng, 8.0, 22.0);
            let ri = ro * range(rng, 0.3, 0.55);
            let h = range(rng, 3.0, 7.0);
            let w_out = (ro - ri) * range(rng, 0.25, 0.4);
            let w_in = (ro - ri) * range(rng, 0.2, 0.35);
            let mut f = Flat::new(vec![Prim::circle(0.0, 0.0, ro)], h * 0.5);
            f.cuts = vec![Prim::circle(0.0, 0.0, ri)];
            f.radial = vec![
                band(ri, ri + w_in, h * 0.6, h * 0.6, h * 0.35),
                band(ri + w_in, ro - w_out, h * 0.45, h * 0.45, -h * 0.1),
                band(ro - w_out, ro + 0.5, h * 0.5, h * 0.3, h * 0.4),
            ];
            ("grommet", f, RUBBERY)
        }
        5..=7 => {
            let ro = range(rng, 8.0, 30.0);
            let c = range(rng, 1.0, 3.5).min(ro * 0.25);
            let mut f = Flat::new(vec![Prim::circle(0.0, 0.0, ro)], c);
            f.cuts = vec![Prim::circle(0.0, 0.0, ro - 2.0 * c)];
            f.radial = vec![band(ro - 2.0 * c, ro + 0.3, 0.3 * c, 0.3 * c, 1.7 * c)];
            ("O-ring", f, RUBBERY)
        }
        8..=11 => {
            let r = range(rng, 8.0, 25.0);
            let h = range(rng, 4.0, 15.0);
            let dome = h * range(rng, 0.0, 0.25);
            let mut f = Flat::new(vec![Prim::circle(0.0, 0.0, r)], h);
            f.radial = vec![
                band(0.0, r * 0.85, h + dome, h, 0.0),
                band(r * 0.85, r + 0.5, h, h * 0.45, h * 0.1),
            ];
            if rng.chance(0.4) {
                f.feats.push(Feat::new(
                    Prim::ring(0.0, 0.0, r * 0.5, r * 0.55),
                    Op::Paint,
                    Slot::Dark,
                ));
            }
            ("round cap", f, PLASTIC)
        }
        12..=13 => {
            let a = range(rng, 7.5, 22.5);
            let t = range(rng, 3.0, 8.0);
            let mut f = Flat::new(
                vec![Prim::rbox(0.0, 0.0, 0.0, a, a, range(rng, 1.0, 4.0))],
                t,
            );
            if rng.chance(0.5) {
                f.feats.push(Feat::new(
                    Prim::rbox(0.0, 0.0, 0.0, a * 0.75, a * 0.75, 1.0),
                    Op::Raise(range(rng, 0.6, 1.5)),
                    Slot::Main,
                ));
            } else {
                for k in -1..=1 {
                    f.feats.push(
                        Feat::new(
                            Prim::rbox(k as f32 * a * 0.45, 0.0, 0.0, 0.4, a * 0.7, 0.0),
                            Op::Recess(0.5),
                            Slot::Main,
                        )
                        .shade(0.8),
                    );
                }
            }
            ("square cap", f, PLASTIC)
        }
        14..=16 => {
            let r = range(rng, 7.5, 20.0);
            let h = range(rng, 3.0, r * 0.6);
            let mut f = Flat::new(vec![Prim::circle(0.0, 0.0, r)], 1.0);
            f.feats.push(Feat::new(
                Prim::circle(0.0, 0.0, r * 0.97),
                Op::Dome(h),
                Slot::Main,
            ));
            f.feats.push(Feat::new(
                Prim::circle(0.0, 0.0, r * 0.28),
                Op::Recess(0.0),
                Slot::Dark,
            ));
            f.feats.push(Feat::new(
                Prim::circle(0.0, 0.0, r * 0.12),
                Op::Paint,
                Slot::Bright,
            ));
            ("rubber foot", f, RUBBERY)
        }
        _ => {
            let r = range(rng, 10.0, 30.0);
            let t = range(rng, 8.0, 20.0);
            let (z, root) = if rng.chance(0.5) {
                (int(rng, 4, 8), r * range(rng, 0.6, 0.78))
            } else {
                (int(rng, 16, 30), r * 0.92)
            };
            let mut f = Flat::new(vec![Prim::teeth(z, root, r, TeethStyle::Lobed, 0.0)], t);
            if rng.chance(0.5) {
                f.feats.push(Feat::new(
                    Prim::circle(0.0, 0.0, root * 0.7),
                    Op::Dome(t * 0.15),
                    Slot::Main,
                ));
            }
            f.feats.push(Feat::new(
                Prim::circle(0.0, 0.0, root * range(rng, 0.2, 0.35)),
                Op::Paint,
                if rng.chance(0.5) {
                    Slot::Bright
                } else {
                    Slot::Second
                },
            ));
            ("knob", f, PLASTIC)
        }
    };
    built(
        style,
        Geo::Flat(f),
        stuff,
        matches!(style, "round cap" | "square cap"),
    )
}
