//! The 3x3 convolution's shapes and its split into vectors and work chunks, shared by the
//! direct AVX-512 kernel ([`super::direct`]) and the AMX kernel ([`super::amx`]), so that
//! neither imports the other's internals (the direct kernel hands wide layers to AMX).

use super::threads;

/// Whether the CPU has AVX-512F (checked once by std's cached detection).
pub fn avx512_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Floats of input+output rows one work chunk should touch (≈1 MiB, half a core's L2).
const CHUNK_FLOATS: usize = 1 << 18;

/// One vector position: offset of its first pixel in the padded plane (`pin`, row y at
/// y·wp + x) and in the unpadded output plane (`pout`), and its lane mask.
#[derive(Clone, Copy, Default)]
pub(crate) struct Pos {
    pub(crate) pin: usize,
    pub(crate) pout: usize,
    pub(crate) mask: u16,
}

/// The vector positions of rows `rows` of an h x w image (padded row stride wp).
pub(crate) fn positions(w: usize, wp: usize, rows: std::ops::Range<usize>) -> Vec<Pos> {
    let nxv = w.div_ceil(16);
    let mut v = Vec::with_capacity(rows.len() * nxv);
    for y in rows {
        for xv in 0..nxv {
            let x0 = xv * 16;
            let lanes = (w - x0).min(16);
            v.push(Pos {
                pin: y * wp + x0,
                pout: y * w + x0,
                mask: if lanes == 16 {
                    u16::MAX
                } else {
                    (1u16 << lanes) - 1
                },
            });
        }
    }
    v
}

/// Work chunks: (image, row range), rows sized to `CHUNK_FLOATS`, and at least 4 per thread.
pub(crate) fn chunks(b: usize, h: usize, per_row: usize) -> Vec<(usize, std::ops::Range<usize>)> {
    let mut rows = (CHUNK_FLOATS / per_row.max(1)).clamp(1, h.max(1));
    let want = 4 * threads();
    while rows > 1 && b * h.div_ceil(rows) < want {
        rows = rows.div_ceil(2);
    }
    let mut v = Vec::new();
    for bi in 0..b {
        let mut y = 0;
        while y < h {
            let e = (y + rows).min(h);
            v.push((bi, y..e));
            y = e;
        }
    }
    v
}

/// Shapes of one direct convolution: `b` images, `ci` → `co` channels, h x w.
#[derive(Clone, Copy)]
pub(crate) struct Dims {
    pub(crate) b: usize,
    pub(crate) ci: usize,
    pub(crate) co: usize,
    pub(crate) h: usize,
    pub(crate) w: usize,
}

impl Dims {
    pub(crate) fn wp(&self) -> usize {
        self.w + 2
    }
    pub(crate) fn plane_in(&self) -> usize {
        (self.h + 2) * self.wp()
    }
}
