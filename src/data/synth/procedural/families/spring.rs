//! The spring family: compression and extension springs on their side.
//! A builder draws its shape from the kind's random stream; the kind's materials and
//! decoration are `finish`'s business.

use super::super::geo::{Geo, Spring};
use super::super::material::Stuff;
use super::super::{built, range, Built};
use crate::domain::Rng;

pub(in super::super) fn spring(rng: &mut Rng) -> Built {
    let rm = range(rng, 3.5, 12.0);
    let rw = range(rng, 0.6, (rm * 0.25).min(2.2));
    let hooks = rng.chance(0.3);
    let (style, pitch, hl, closed) = if hooks {
        (
            "extension spring",
            2.0 * rw * 1.02,
            range(rng, 8.0, (58.0 - 2.0 * rm).max(9.0)),
            0.0,
        )
    } else {
        let hl = range(rng, 8.0, 50.0);
        let closed = if rng.chance(0.7) {
            (2.0 * rw * range(rng, 1.0, 2.5)).min(hl * 0.3)
        } else {
            0.0
        };
        (
            "compression spring",
            2.0 * rw * range(rng, 1.5, 3.8),
            hl,
            closed,
        )
    };
    built(
        style,
        Geo::Spring(Spring {
            hl,
            rm,
            rw,
            pitch,
            closed,
            hooks,
        }),
        &[(Stuff::Metal, 7), (Stuff::Paint, 3)],
        false,
    )
}
