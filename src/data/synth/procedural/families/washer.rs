//! The washer family: flat, fender, split and toothed washers, circlips, sealing washers, spacer rings.
//! A builder draws its shape from the kind's random stream; the kind's materials and
//! decoration are `finish`'s business.

use super::super::geo::{Feat, Flat, Geo, Op, Prim, Slot, TeethStyle};
use super::super::material::Stuff;
use super::super::{built, int, range, Built, ANY, METALLIC};
use crate::domain::Rng;

pub(in super::super) fn washer(rng: &mut Rng) -> Built {
    let pick = rng.below(8);
    let (style, f, stuff) = match pick {
        0 | 1 => {
            let ro = range(rng, 7.5, 25.0);
            let mut f = Flat::new(vec![Prim::circle(0.0, 0.0, ro)], range(rng, 0.8, 3.0));
            f.cuts = vec![Prim::circle(0.0, 0.0, ro * range(rng, 0.35, 0.65))];
            ("flat washer", f, METALLIC)
        }
        2 => {
            let ro = range(rng, 12.0, 30.0);
            let mut f = Flat::new(vec![Prim::circle(0.0, 0.0, ro)], range(rng, 1.0, 2.5));
            f.cuts = vec![Prim::circle(0.0, 0.0, ro * range(rng, 0.15, 0.3))];
            ("fender washer", f, METALLIC)
        }
        3 => {
            let ro = range(rng, 7.5, 16.0);
            let w = range(rng, 1.8, (ro * 0.35).min(5.0));
            let mut f = Flat::new(vec![Prim::circle(0.0, 0.0, ro)], w * range(rng, 0.7, 1.0));
            let a = range(rng, -0.5, 0.5);
            f.cuts = vec![
                Prim::circle(0.0, 0.0, ro - w),
                Prim::rbox(ro - w * 0.5, 0.0, a, w, range(rng, 0.5, 1.2), 0.0),
            ];
            ("split lock washer", f, METALLIC)
        }
        4 => {
            let ro = range(rng, 8.0, 20.0);
            let ri = ro * range(rng, 0.4, 0.6);
            let z = int(rng, 8, 14);
            let mut f = Flat::new(vec![], range(rng, 0.6, 1.2));
            if rng.chance(0.5) {
                f.outer = vec![Prim::teeth(
                    z,
                    ri + (ro - ri) * 0.45,
                    ro,
                    TeethStyle::Spur,
                    0.0,
                )];
                f.cuts = vec![Prim::circle(0.0, 0.0, ri)];
            } else {
                f.outer = vec![Prim::circle(0.0, 0.0, ro)];
                f.cuts = vec![Prim::teeth(
                    z,
                    ri,
                    ri + (ro - ri) * 0.5,
                    TeethStyle::Spur,
                    0.0,
                )];
            }
            ("toothed lock washer", f, METALLIC)
        }
        5 => {
            let ro = range(rng, 8.0, 25.0);
            let w = range(rng, 1.5, (ro * 0.2).min(4.0));
            let ri = ro - w;
            let gap = range(rng, 0.35, 0.7);
            let hv = ro * (gap * 0.5).sin();
            let lug = w * range(rng, 1.0, 1.4);
            let rl = ri - lug * 0.2;
            // Lugs start just past the gap, so that the gap's cut leaves them whole.
            let a = ((hv + lug + 0.4) / rl).clamp(0.0, 0.95).asin();
            let mut outer = vec![Prim::ring(0.0, 0.0, ri, ro)];
            let mut cuts = vec![Prim::rbox(ri + w * 0.5, 0.0, 0.0, w, hv, 0.0)];
            for s in [-1.0, 1.0] {
                let (lu, lv) = (rl * a.cos(), s * rl * a.sin());
                outer.push(Prim::circle(lu, lv, lug));
                cuts.push(Prim::circle(lu, lv, lug * 0.42));
            }
            let mut f = Flat::new(outer, range(rng, 0.8, 1.8));
            f.cuts = cuts;
            ("circlip", f, METALLIC)
        }
        6 => {
            let ro = range(rng, 8.0, 18.0);
            let ri = ro * range(rng, 0.45, 0.6);
            let mut f = Flat::new(vec![Prim::circle(0.0, 0.0, ro)], range(rng, 1.0, 2.0));
            f.cuts = vec![Prim::circle(0.0, 0.0, ri)];
            f.feats.push(Feat::new(
                Prim::ring(0.0, 0.0, ri, ri + (ro - ri) * range(rng, 0.35, 0.55)),
                Op::Raise(range(rng, 0.6, 1.2)),
                Slot::Second,
            ));
            let mut b = built("sealing washer", Geo::Flat(f), METALLIC, false);
            b.second = Stuff::Rubber;
            return b;
        }
        _ => {
            let ro = range(rng, 7.5, 20.0);
            let mut f = Flat::new(vec![Prim::circle(0.0, 0.0, ro)], range(rng, 3.0, 12.0));
            f.cuts = vec![Prim::circle(0.0, 0.0, ro * range(rng, 0.4, 0.78))];
            ("spacer ring", f, ANY)
        }
    };
    built(style, Geo::Flat(f), stuff, false)
}
