//! The frozen backbone's forward pass on needle's channels-last CPU kernels
//! ([`crate::model::kernels::avx2`]): the path every CPU with AVX2 + FMA takes (others run
//! the same code on the kernels' scalar path; `NEEDLE_KERNELS=candle` makes
//! [`FastBackbone::available`] false so that callers take candle's pass instead).
//!
//! Built once from a [`FoldedBackbone`] (every weight packed for its kernel), then
//! [`FastBackbone::forward`]: crops `[b][h][w][3]` (NHWC, RGB in [-1, 1]) in, the three
//! stage outputs out, NHWC.
//!
//! How a block runs (the memory traffic is the cost to beat, not the arithmetic): expand →
//! depthwise → project are fused over bands of output rows. The expanded ("hidden", up to 6x
//! wider) rows go to a small ring of zero-padded rows per thread, the depthwise output of a
//! band to a buffer beside it, and the project writes the block's output with its bias and
//! the residual add fused: the hidden tensor never leaves L2. The stem is fused into block 0
//! the same way (its output rows are block 0's ring rows). Threads: with at least as many
//! crops as threads, each thread takes whole crops through all blocks (no hand-off until the
//! end); the crops left over (a batch of 1, or the odd one) are split by rows within each
//! block instead, one hand-off per block. Everything runs on candle's CPU pool, inline when
//! the caller already runs on it.
//!
//! Owns no IO and no training; the folded weights come from [`super::weights`] or
//! [`FoldedBackbone::random`].

use std::sync::Mutex;

use super::arch::{self, same_pad, BlockSpec, FoldedBackbone, FoldedConv, STAGE_OUTPUTS};
use crate::model::kernels::avx2::{depthwise::Depthwise, pointwise::Pointwise, stem::Stem, Isa};
use crate::model::kernels::{self, SyncPtr};
use crate::model::{invalid, ModelError};

/// Pixels of output per band: enough rows for the project's product to fill its tiles.
const BAND_PIXELS: usize = 64;

/// One stage output, channels last: `data[((b·h + y)·w + x)·c + ch]`.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureMap {
    pub batch: usize,
    pub h: usize,
    pub w: usize,
    pub c: usize,
    pub data: Vec<f32>,
}

struct Block {
    spec: BlockSpec,
    expand: Option<Pointwise>,
    dw: Depthwise,
    project: Pointwise,
}

/// The packed backbone.
pub struct FastBackbone {
    isa: Isa,
    stem: Stem,
    blocks: Vec<Block>,
    /// Per-task buffers, reused across calls.
    scratch: Mutex<Vec<Scratch>>,
}

/// One task's buffers: the ring of hidden rows, the depthwise band, the stem's patches and
/// the zero row that stands for the padding above and below the map.
#[derive(Default)]
struct Scratch {
    ring: Vec<f32>,
    dw: Vec<f32>,
    col: Vec<f32>,
    zero: Vec<f32>,
}

/// The geometry of one block on one input size.
#[derive(Debug, Clone, Copy)]
struct Geo {
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
    /// Padding before (top, left).
    pt: usize,
    pl: usize,
    /// Pixels of a ring row: the padded width the depthwise reads (and room for the
    /// interior when the padding after is clipped).
    slot_w: usize,
    /// Ring rows.
    cap: usize,
    /// Output rows per band.
    band: usize,
    cin: usize,
    hid: usize,
    cout: usize,
}

impl Geo {
    fn new(spec: &BlockSpec, dw: &Depthwise, h: usize, w: usize) -> Self {
        let (k, s) = (spec.kernel, spec.stride);
        let (ho, pt, _) = same_pad(h, k, s);
        let (wo, pl, _) = same_pad(w, k, s);
        let band = BAND_PIXELS.div_ceil(wo).clamp(1, ho);
        let cap = ((band - 1) * s + k).min(h.max(1));
        Geo {
            h,
            w,
            ho,
            wo,
            pt,
            pl,
            slot_w: dw.padded_width(wo).max(pl + w),
            cap,
            band,
            cin: spec.input,
            hid: spec.hidden,
            cout: spec.out,
        }
    }

    fn out_len(&self) -> usize {
        self.ho * self.wo * self.cout
    }
}

fn conv_shape_ok(c: &FoldedConv, out: usize, inp: usize, k: usize, s: usize, dw: bool) -> bool {
    c.out_ch == out
        && c.in_ch == inp
        && c.kernel == k
        && c.stride == s
        && c.depthwise == dw
        && c.weight.len() == out * inp * k * k
        && c.bias.len() == out
}

impl FastBackbone {
    /// Whether the fast path should be used here: the CPU has AVX2 and FMA and
    /// `NEEDLE_KERNELS=candle` is not set. (Where it is false, [`Self::new`] still works, on
    /// the scalar kernels.)
    pub fn available() -> bool {
        Isa::detect() == Isa::Avx2
    }

    /// Packs `f` for the kernels this CPU runs best ([`Isa::detect`]).
    pub fn new(f: &FoldedBackbone) -> Result<Self, ModelError> {
        Self::with_isa(f, Isa::detect())
    }

    /// Packs `f` for `isa` (`Avx2` falls back to `Scalar` where the CPU lacks it).
    pub fn with_isa(f: &FoldedBackbone, isa: Isa) -> Result<Self, ModelError> {
        let specs = arch::blocks();
        let s = &f.stem;
        if f.blocks.len() != specs.len()
            || !conv_shape_ok(s, arch::STEM_OUT, 3, 3, 2, false)
            || !s.relu6
        {
            return invalid("fast backbone: the stem or the block count is not Lite0's");
        }
        let bad =
            |i: usize| ModelError::Invalid(format!("fast backbone: block {i} is not Lite0's"));
        let e = |m: String| ModelError::Invalid(format!("fast backbone: {m}"));
        let stem = Stem::new(&s.weight, &s.bias, 3, s.out_ch, 3, 2, true, isa).map_err(e)?;
        let mut blocks = Vec::with_capacity(specs.len());
        for (i, (b, spec)) in f.blocks.iter().zip(&specs).enumerate() {
            if b.spec != *spec {
                return Err(bad(i));
            }
            // Block 0 takes the stem's rows into its ring instead of an expansion.
            let expand = match (&b.expand, i) {
                (None, 0) if spec.hidden == spec.input => None,
                (Some(c), i) if i > 0 => {
                    if !conv_shape_ok(c, spec.hidden, spec.input, 1, 1, false) || !c.relu6 {
                        return Err(bad(i));
                    }
                    Some(
                        Pointwise::new(&c.weight, &c.bias, spec.input, spec.hidden, true, isa)
                            .map_err(e)?,
                    )
                }
                _ => return Err(bad(i)),
            };
            let (d, p) = (&b.depthwise, &b.project);
            if !conv_shape_ok(d, spec.hidden, 1, spec.kernel, spec.stride, true)
                || !d.relu6
                || !conv_shape_ok(p, spec.out, spec.hidden, 1, 1, false)
                || p.relu6
            {
                return Err(bad(i));
            }
            blocks.push(Block {
                spec: *spec,
                expand,
                dw: Depthwise::new(
                    &d.weight,
                    &d.bias,
                    spec.hidden,
                    spec.kernel,
                    spec.stride,
                    true,
                    isa,
                )
                .map_err(e)?,
                project: Pointwise::new(&p.weight, &p.bias, spec.hidden, spec.out, false, isa)
                    .map_err(e)?,
            });
        }
        blocks.truncate(STAGE_OUTPUTS[2] + 1);
        Ok(Self {
            isa: isa.or_supported(),
            stem,
            blocks,
            scratch: Mutex::new(Vec::new()),
        })
    }

    /// The kernels this backbone runs on.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Multiply-accumulates of one crop of `height` x `width` (to state GFLOP/s).
    pub fn macs(&self, height: usize, width: usize) -> u64 {
        arch::macs(height, width)
    }

    /// The backbone on `batch` crops of `height` x `width`, `crops`
    /// `[batch][height][width][3]` (RGB mapped to [-1, 1]): the outputs of stage 2, 4 and 6,
    /// `[batch][⌈height/8⌉][⌈width/8⌉][40]`, `[batch][⌈·/16⌉][⌈·/16⌉][112]`,
    /// `[batch][⌈·/32⌉][⌈·/32⌉][320]`.
    pub fn forward(
        &self,
        crops: &[f32],
        batch: usize,
        height: usize,
        width: usize,
    ) -> Result<[FeatureMap; 3], ModelError> {
        if batch == 0 || height == 0 || width == 0 || crops.len() != batch * height * width * 3 {
            return invalid(format!(
                "fast backbone: {} floats are not {batch} crops of {height}x{width}x3 (none empty)",
                crops.len()
            ));
        }
        // Each block's geometry, in order.
        let mut geos = Vec::with_capacity(self.blocks.len());
        let (mut h, mut w) = self.stem.out_size(height, width);
        for b in &self.blocks {
            let g = Geo::new(&b.spec, &b.dw, h, w);
            (h, w) = (g.ho, g.wo);
            geos.push(g);
        }
        // Block outputs: the stage outputs into their own maps, the others alternately into
        // two buffers (a block's input is never its output buffer).
        let act_len = geos
            .iter()
            .enumerate()
            .filter(|(i, _)| !STAGE_OUTPUTS.contains(i))
            .map(|(_, g)| g.out_len())
            .max()
            .unwrap_or(0);
        let mut act = [vec![0f32; batch * act_len], vec![0f32; batch * act_len]];
        let mut maps: Vec<FeatureMap> = STAGE_OUTPUTS
            .iter()
            .map(|&i| {
                let g = &geos[i];
                FeatureMap {
                    batch,
                    h: g.ho,
                    w: g.wo,
                    c: g.cout,
                    data: vec![0f32; batch * g.out_len()],
                }
            })
            .collect();
        let act_ptr = [SyncPtr(act[0].as_mut_ptr()), SyncPtr(act[1].as_mut_ptr())];
        let map_ptr: Vec<SyncPtr> = maps
            .iter_mut()
            .map(|m| SyncPtr(m.data.as_mut_ptr()))
            .collect();
        // Block i's output buffer and its per-crop stride.
        let out_buf = |i: usize| -> (SyncPtr, usize) {
            match STAGE_OUTPUTS.iter().position(|&s| s == i) {
                Some(j) => (map_ptr[j], geos[i].out_len()),
                None => (act_ptr[i % 2], act_len),
            }
        };
        let plan = Plan {
            geos: &geos,
            image: crops.as_ptr(),
            image_len: height * width * 3,
            height,
            width,
            out_buf: &out_buf,
        };
        let threads = kernels::threads().max(1);
        let whole = if threads == 1 {
            batch
        } else {
            batch / threads * threads
        };
        // Whole crops, one task each, through every block.
        kernels::par_for(whole, |b| {
            let mut sc = self.take_scratch();
            #[allow(clippy::needless_range_loop)]
            for i in 0..self.blocks.len() {
                // SAFETY: task b writes only crop b's slice of each block's output buffer and
                // reads crop b's slice of its input, written by this same task before.
                unsafe { self.block_rows(i, &plan, b, 0..geos[i].ho, &mut sc) };
            }
            self.put_scratch(sc);
        });
        // The crops left over: each block split by rows, all tasks joined before the next.
        let rest = batch - whole;
        if rest > 0 {
            for (i, g) in geos.iter().enumerate() {
                let groups = (2 * threads)
                    .div_ceil(rest)
                    .clamp(1, g.ho.div_ceil(2).max(1));
                let per = g.ho.div_ceil(groups);
                kernels::par_for(rest * groups, |t| {
                    let (b, gi) = (whole + t / groups, t % groups);
                    let rows = (gi * per).min(g.ho)..((gi + 1) * per).min(g.ho);
                    if rows.is_empty() {
                        return;
                    }
                    let mut sc = self.take_scratch();
                    // SAFETY: the tasks of one block write disjoint row ranges of their crops'
                    // outputs and read the previous block's output, complete (joined).
                    unsafe { self.block_rows(i, &plan, b, rows, &mut sc) };
                    self.put_scratch(sc);
                });
            }
        }
        drop(act);
        maps.try_into()
            .map_err(|_| ModelError::Invalid("fast backbone: stage outputs missing".into()))
    }

    fn take_scratch(&self) -> Scratch {
        self.scratch
            .lock()
            .ok()
            .and_then(|mut v| v.pop())
            .unwrap_or_default()
    }

    fn put_scratch(&self, s: Scratch) {
        if let Ok(mut v) = self.scratch.lock() {
            v.push(s);
        }
    }

    /// Output rows `rows` of block `i` for crop `b`: its hidden rows into the ring (from
    /// the stem for block 0), the depthwise band, the project with the residual.
    ///
    /// # Safety
    /// Crop b's input of block i (the image, or block i−1's output) is complete and not
    /// written during the call; nothing else writes rows `rows` of crop b's output.
    unsafe fn block_rows(
        &self,
        i: usize,
        plan: &Plan,
        b: usize,
        rows: std::ops::Range<usize>,
        sc: &mut Scratch,
    ) {
        let blk = &self.blocks[i];
        let g = plan.geos[i];
        let (k, s) = (blk.spec.kernel, blk.spec.stride);
        let wp = blk.dw.padded_width(g.wo);
        let slot = g.slot_w * g.hid;
        grow(&mut sc.ring, g.cap * slot);
        grow(&mut sc.dw, g.band * g.wo * g.hid);
        grow(&mut sc.zero, slot);
        sc.zero[..slot].fill(0.0);
        // The padding columns of every ring row are zero (the interior is always written).
        for r in 0..g.cap {
            let row = &mut sc.ring[r * slot..(r + 1) * slot];
            row[..g.pl * g.hid].fill(0.0);
            row[(g.pl + g.w) * g.hid..].fill(0.0);
        }
        let src: *const f32 = if i == 0 {
            // SAFETY: crop b of the image, batch·image_len floats checked by forward.
            unsafe { plan.image.add(b * plan.image_len) }
        } else {
            let (p, stride) = (plan.out_buf)(i - 1);
            // SAFETY: crop b's slice of the previous block's output.
            unsafe { p.get().add(b * stride) }
        };
        let (op, ostride) = (plan.out_buf)(i);
        // SAFETY: crop b's slice of this block's output.
        let dst = unsafe { op.get().add(b * ostride) };
        let ring = sc.ring.as_mut_ptr();
        let ring_row = |iy: usize| -> *mut f32 {
            // SAFETY: slot (iy mod cap) of the ring, cap·slot floats.
            unsafe { ring.add((iy % g.cap) * slot) }
        };
        let mut have = 0usize;
        let mut first = true;
        let mut oy0 = rows.start;
        while oy0 < rows.end {
            let oy1 = (oy0 + g.band).min(rows.end);
            let lo = (oy0 * s).saturating_sub(g.pt);
            let hi = ((oy1 - 1) * s + k - g.pt).min(g.h);
            if first {
                have = lo;
                first = false;
            }
            let from = have.max(lo);
            if from < hi {
                // SAFETY: rows from..hi of the hidden map go to ring slots no row in lo..hi
                // shares (hi − lo ≤ cap); their inputs are crop b's rows (or the image's).
                unsafe {
                    self.produce(
                        i,
                        plan,
                        &g,
                        src,
                        from..hi,
                        &ring_row,
                        sc.col_for(i, &g, hi - from),
                    )
                };
                have = hi;
            }
            // The depthwise band.
            let zero = sc.zero.as_ptr();
            let dwp = sc.dw.as_mut_ptr();
            let mut rp = [std::ptr::null::<f32>(); 5];
            for oy in oy0..oy1 {
                let mut rv: Vec<*const f32>;
                let rows_k: &[*const f32] = if k <= 5 {
                    for (ky, r) in rp[..k].iter_mut().enumerate() {
                        let iy = (oy * s + ky).wrapping_sub(g.pt);
                        *r = if iy < g.h { ring_row(iy) } else { zero };
                    }
                    &rp[..k]
                } else {
                    rv = Vec::with_capacity(k);
                    for ky in 0..k {
                        let iy = (oy * s + ky).wrapping_sub(g.pt);
                        rv.push(if iy < g.h { ring_row(iy) } else { zero });
                    }
                    &rv
                };
                debug_assert!(wp <= g.slot_w);
                // SAFETY: each row holds slot_w ≥ padded_width(wo) pixels of hid floats (the
                // ring rows of lo..hi were produced above, the zero row is all zeros); the
                // output row is inside the band buffer.
                unsafe {
                    blk.dw
                        .row_raw(rows_k, g.wo, dwp.add((oy - oy0) * g.wo * g.hid))
                };
            }
            // The project, the residual added in its store.
            let m = (oy1 - oy0) * g.wo;
            let dwc = sc.dw.as_ptr();
            let (hid, cout, cin) = (g.hid, g.cout, g.cin);
            let base = oy0 * g.wo;
            // SAFETY: pixel j of the band reads hid floats of the band buffer and (residual
            // blocks, where h = ho, w = wo and cin = cout) cin floats of crop b's input at the
            // same pixel, and writes cout floats of rows oy0..oy1 of crop b's output.
            unsafe {
                blk.project.run_mapped(
                    m,
                    |j| dwc.add(j * hid),
                    |j| dst.add((base + j) * cout),
                    blk.spec.residual.then_some(|j| src.add((base + j) * cin)),
                )
            };
            oy0 = oy1;
        }
    }

    /// Hidden rows `rows` of block i into the ring: block 0 from the stem's patches of the
    /// image, the others by the expansion of crop b's input rows.
    ///
    /// # Safety
    /// As [`Self::block_rows`]; `ring_row(iy)` is the ring slot of row iy; `col` holds the
    /// stem's patches of `rows` (block 0).
    #[allow(clippy::too_many_arguments)]
    unsafe fn produce(
        &self,
        i: usize,
        plan: &Plan,
        g: &Geo,
        src: *const f32,
        rows: std::ops::Range<usize>,
        ring_row: &impl Fn(usize) -> *mut f32,
        col: &mut [f32],
    ) {
        let (w, hid, pl, cin) = (g.w, g.hid, g.pl, g.cin);
        let r0 = rows.start;
        let out = |j: usize| {
            // SAFETY: pixel j of rows r0.. is column pl + j mod w of its ring row, inside
            // slot_w ≥ pl + w pixels.
            unsafe { ring_row(r0 + j / w).add((pl + j % w) * hid) }
        };
        let m = rows.len() * w;
        match &self.blocks[i].expand {
            Some(e) => {
                // SAFETY: the input rows r0.. of crop b are contiguous, m·cin floats.
                unsafe {
                    e.run_mapped(
                        m,
                        |j| src.add((r0 * w + j) * cin),
                        out,
                        None::<fn(usize) -> *const f32>,
                    )
                }
            }
            None => {
                // SAFETY: the image is plan.height x plan.width RGB pixels at src.
                let img = unsafe { std::slice::from_raw_parts(src, plan.image_len) };
                self.stem.gather(img, plan.height, plan.width, rows, col);
                let kk = self.stem.patch_len();
                let cp = col.as_ptr();
                // SAFETY: m patches of kk floats in col.
                unsafe {
                    self.stem.product().run_mapped(
                        m,
                        |j| cp.add(j * kk),
                        out,
                        None::<fn(usize) -> *const f32>,
                    )
                }
            }
        }
    }
}

impl Scratch {
    /// The stem's patch buffer for `rows` hidden rows of block i (empty for the others).
    fn col_for(&mut self, i: usize, g: &Geo, rows: usize) -> &mut [f32] {
        if i != 0 {
            return &mut self.col[..0];
        }
        let n = rows * g.w * 27;
        grow(&mut self.col, n);
        &mut self.col[..n]
    }
}

/// What the tasks of one forward share.
struct Plan<'a> {
    geos: &'a [Geo],
    image: *const f32,
    image_len: usize,
    height: usize,
    width: usize,
    out_buf: &'a (dyn Fn(usize) -> (SyncPtr, usize) + Sync),
}

// SAFETY: the image pointer is only read, and the forward call outlives every task.
unsafe impl Sync for Plan<'_> {}

fn grow(v: &mut Vec<f32>, n: usize) {
    if v.len() < n {
        v.resize(n, 0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::Rng;
    use crate::model::backbone::reference;
    use crate::model::kernels::avx2::avx2_fma_detected;

    fn crops(seed: u64, n: usize) -> Vec<f32> {
        let mut r = Rng::new(seed);
        (0..n).map(|_| r.range(-1.0, 1.0)).collect()
    }

    fn rel_err(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        let d = a
            .iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        d / b.iter().map(|y| y.abs()).fold(1f32, f32::max)
    }

    /// The whole pass against the plain loops, on random weights: batches that take the
    /// whole-crop path, the row-split path and both, sizes that are not multiples of 32.
    #[test]
    fn fast_backbone_matches_plain_loops() {
        let f = FoldedBackbone::random(7);
        let mut isas = vec![Isa::Scalar];
        if avx2_fma_detected() {
            isas.insert(0, Isa::Avx2);
        } else {
            eprintln!("NOTE: no AVX2+FMA here: the fast backbone is tested on its scalar path");
        }
        for &(batch, h, w) in &[(1, 64, 64), (3, 37, 37), (2, 32, 32), (1, 20, 45)] {
            let x = crops((batch * 1000 + h * 10 + w) as u64, batch * h * w * 3);
            let want = reference::backbone(&f, &x, batch, h, w);
            for &isa in &isas {
                let fb = FastBackbone::with_isa(&f, isa).unwrap();
                assert_eq!(fb.isa(), isa);
                let got = fb.forward(&x, batch, h, w).unwrap();
                for (j, (m, (r, (rh, rw, c)))) in got.iter().zip(&want).enumerate() {
                    assert_eq!(
                        (m.batch, m.h, m.w, m.c),
                        (batch, *rh, *rw, *c),
                        "stage {j} shape"
                    );
                    let e = rel_err(&m.data, r);
                    assert!(
                        e <= 1e-4,
                        "{isa:?} batch {batch} {h}x{w} stage {j}: error {e}"
                    );
                }
            }
        }
    }

    #[test]
    fn bad_input_is_an_error() {
        let fb = FastBackbone::new(&FoldedBackbone::random(1)).unwrap();
        assert!(fb.forward(&[0.0; 10], 1, 2, 2).is_err());
        assert!(fb.forward(&[], 0, 8, 8).is_err());
        let mut f = FoldedBackbone::random(1);
        f.blocks[3].project.bias.pop();
        assert!(FastBackbone::new(&f).is_err());
    }
}
