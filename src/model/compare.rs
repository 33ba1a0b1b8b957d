//! The compare method: a one-shot decision made by comparing the needle with candidate
//! parts, never by letting the needle modulate the haystack's features.
//!
//! One fully convolutional network, run on the haystack and on the needle alike:
//! - an encoder of 5 stages of 3x3 convs + leaky ReLU (a 2x2 max pool before every stage
//!   but the first: stage k works at stride 2^(k−1));
//! - a decoder back up to strides 8, 4 and 2 (nearest upsampling, concatenation with the
//!   encoder's stage 4, 3 and 2 output, a 1x1 then a 3x3 conv);
//! - a **centre head** at the decoder's finest level (stride 2, or 4 with space to depth): a logit that the cell holds a part's pickup point (any
//!   part: class-agnostic objectness) and the point's offset within the cell;
//! - an **embedding**: the features of the three decoder levels and of encoder stage 5,
//!   each averaged over a candidate's disc, concatenated and mapped by a two-layer MLP to
//!   D values, L2-normalised.
//!
//! With `space_to_depth` f > 1 the input is first folded into f² times the channels at
//! 1/f of the resolution, so every stride above is multiplied by f.
//!
//! Candidates are the peaks of the centre map (`domain::peaks`); the needle's embedding is
//! its own part's, pooled the same way in a window around it; a candidate matches when
//! its cosine to the needle beats a learned margin, and the learned temperature sharpens
//! the softmax over the candidates during training. After the comparison nothing sees the
//! haystack's appearance but the class-agnostic centre head, so the needle cannot be
//! ignored: two needles that embed differently rank the same candidates differently.
//!
//! Shapes: x `[B, C, H, W]` with H and W multiples of [`CompareTable::stride`]; centre
//! logits `[B, 1, H/s, W/s]`, offsets `[B, 2, H/s, W/s]` (in cells, −0.5..0.5 around the
//! cell's centre), s the centre stride; embeddings `[N, D]`. Variable names (checkpoint keys): `enc{1..5}.conv{i}`,
//! `dec{1..3}.lateral` (1x1) and `dec{1..3}.conv` (3x3), `head` (1x1, 3 outputs),
//! `embed.fc0`, `embed.fc1` (linear, `[out, in]`), `match.log_tau`, `match.margin`
//! (`[1]` each).
//!
//! Pure: tensors in, tensors out (plus the losses' targets built from plain numbers).

use candle_core::{DType, Tensor};
use candle_nn::{Init, VarBuilder, VarMap};

use super::layers::{fan_in_of, init_vars, Conv, Linear};
use super::ops;
use super::preset::{CompareTable, ModelConfig};
use super::{invalid, ModelError};

/// The centre head's bias at init: sigmoid(−2.19) = 0.1, the focal loss's usual prior,
/// so the first iterations are not swamped by the background's loss.
const HEAT_PRIOR: f32 = -2.19;
/// Initial temperature (e^log_tau) and match margin (cosine).
const TAU_INIT: f32 = 10.0;
const MARGIN_INIT: f32 = 0.5;
/// The temperature is kept in [1, 100].
const LOG_TAU_MAX: f64 = 4.605_170_2;

/// What one pass gives: the centre head and the feature levels the embedding pools.
#[derive(Debug, Clone)]
pub struct Features {
    /// Centre logits `[B, 1, H/s, W/s]`, s = [`CompareTable::centre_stride`].
    pub centre: Tensor,
    /// Pickup-point offsets within each centre cell `[B, 2, H/s, W/s]` (x, y; in cells).
    pub offset: Tensor,
    /// `[B, C_l, H/s_l, W/s_l]` for s_l in [`CompareTable::level_strides`].
    pub levels: Vec<Tensor>,
    /// The input's (height, width).
    pub size: (usize, usize),
}

/// A disc to pool over: which image of the batch, its centre in input pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Disc {
    pub image: usize,
    pub x: f32,
    pub y: f32,
}

/// The compare network. Build with [`CompareNet::new`], then fill its variables with
/// [`init_weights`] or load a checkpoint.
#[derive(Debug, Clone)]
pub struct CompareNet {
    cfg: ModelConfig,
    table: CompareTable,
    enc: Vec<Vec<Conv>>,
    lateral: Vec<Conv>,
    dec: Vec<Conv>,
    head: Conv,
    fc0: Linear,
    fc1: Linear,
    log_tau: Tensor,
    margin: Tensor,
}

/// Space to depth: x `[B, C, H, W]` → `[B, C·f², H/f, W/f]`, each f×f block of pixels
/// becoming f² channels (channel-major, then rows, then columns of the block).
pub fn space_to_depth(x: &Tensor, f: usize) -> candle_core::Result<Tensor> {
    if f == 1 {
        return Ok(x.clone());
    }
    let (b, c, h, w) = x.dims4()?;
    x.reshape((b, c, h / f, f, w / f, f))?
        .permute((0, 1, 3, 5, 2, 4))?
        .contiguous()?
        .reshape((b, c * f * f, h / f, w / f))
}

impl CompareNet {
    /// Creates all variables through `vb` as zeros; fill them with [`init_weights`] or a
    /// checkpoint.
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self, ModelError> {
        cfg.preset.validate()?;
        let Some(t) = cfg.preset.compare.clone() else {
            return invalid(format!(
                "preset {} is not a compare-method preset",
                cfg.preset.name
            ));
        };
        let mut cin = cfg.channels.in_channels() * t.space_to_depth * t.space_to_depth;
        let mut enc = Vec::new();
        let mut outs = Vec::new();
        for (k, stage) in t.encoder.iter().enumerate() {
            let svb = vb.pp(format!("enc{}", k + 1));
            let mut convs = Vec::new();
            for (i, &c) in stage.iter().enumerate() {
                convs.push(Conv::new(&svb.pp(format!("conv{i}")), (c, cin, 3, 3), c)?);
                cin = c;
            }
            enc.push(convs);
            outs.push(cin);
        }
        let (mut lateral, mut dec) = (Vec::new(), Vec::new());
        let mut d = cin;
        for (i, skip) in [3usize, 2, 1].into_iter().enumerate() {
            let dvb = vb.pp(format!("dec{}", i + 1));
            let w = t.decoder[i];
            lateral.push(Conv::new(&dvb.pp("lateral"), (w, d + outs[skip], 1, 1), w)?);
            dec.push(Conv::new(&dvb.pp("conv"), (w, w, 3, 3), w)?);
            d = w;
        }
        let head = Conv::new(&vb.pp("head"), (3, d, 1, 1), 3)?;
        let pooled: usize = t.level_widths().iter().sum();
        let evb = vb.pp("embed");
        let fc0 = Linear::new(&evb.pp("fc0"), t.embed_hidden, pooled)?;
        let fc1 = Linear::new(&evb.pp("fc1"), t.embed_dim, t.embed_hidden)?;
        let mvb = vb.pp("match");
        let log_tau = mvb.get_with_hints(1, "log_tau", Init::Const(0.0))?;
        let margin = mvb.get_with_hints(1, "margin", Init::Const(0.0))?;
        Ok(CompareNet {
            cfg: cfg.clone(),
            table: t,
            enc,
            lateral,
            dec,
            head,
            fc0,
            fc1,
            log_tau,
            margin,
        })
    }

    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    pub fn table(&self) -> &CompareTable {
        &self.table
    }

    /// The label circle's radius in network pixels: the disc a candidate is pooled over.
    pub fn radius(&self) -> f32 {
        self.cfg.preset.circle_radius()
    }

    /// One pass over x `[B, C, H, W]` (H, W multiples of the table's stride; the haystack at the
    /// preset's input size, a needle window at `needle_size`).
    pub fn forward(&self, x: &Tensor) -> Result<Features, ModelError> {
        let (_, c, h, w) = x.dims4()?;
        let stride = self.table.stride();
        if c != self.cfg.channels.in_channels()
            || h < stride
            || w < stride
            || h % stride != 0
            || w % stride != 0
        {
            return invalid(format!(
                "input is {:?}, expected [B, {}, H, W] with H and W multiples of {stride}",
                x.dims(),
                self.cfg.channels.in_channels()
            ));
        }
        let alpha = self.cfg.preset.leaky_alpha;
        let mut outs: Vec<Tensor> = Vec::with_capacity(5);
        let mut hcur = space_to_depth(x, self.table.space_to_depth)?;
        for (k, convs) in self.enc.iter().enumerate() {
            if k > 0 {
                hcur = ops::max_pool2x2(&hcur)?;
            }
            for cv in convs {
                hcur = ops::conv3x3_lrelu(&hcur, &cv.w, &cv.b, alpha)?;
            }
            outs.push(hcur.clone());
        }
        let mut d = hcur;
        let mut dec_outs = Vec::with_capacity(3);
        for (i, skip) in [3usize, 2, 1].into_iter().enumerate() {
            let s = &outs[skip];
            let (_, _, sh, sw) = s.dims4()?;
            let up = d.upsample_nearest2d(sh, sw)?;
            let cat = Tensor::cat(&[&up, s], 1)?;
            let l = &self.lateral[i];
            let lat = ops::leaky_relu(&ops::conv(&cat, &l.w, &l.b, 0)?, alpha)?;
            let cv = &self.dec[i];
            d = ops::conv3x3_lrelu(&lat, &cv.w, &cv.b, alpha)?;
            dec_outs.push(d.clone());
        }
        let head = ops::conv(&d, &self.head.w, &self.head.b, 0)?;
        let centre = head.narrow(1, 0, 1)?;
        // Offsets are bounded to the cell: tanh/2.
        let offset = (head.narrow(1, 1, 2)?.tanh()? * 0.5)?;
        Ok(Features {
            centre,
            offset,
            levels: vec![
                dec_outs[2].clone(),
                dec_outs[1].clone(),
                dec_outs[0].clone(),
                outs[4].clone(),
            ],
            size: (h, w),
        })
    }

    /// Embeddings `[N, D]` (L2-normalised rows) of the discs of radius `radius` (input
    /// pixels) in the images of `f`.
    pub fn embed(&self, f: &Features, discs: &[Disc], radius: f32) -> Result<Tensor, ModelError> {
        if discs.is_empty() {
            return invalid("no discs to embed");
        }
        let mut pooled = Vec::with_capacity(f.levels.len());
        for (lvl, &s) in f.levels.iter().zip(self.table.level_strides().iter()) {
            let (b, c, lh, lw) = lvl.dims4()?;
            if let Some(d) = discs.iter().find(|d| d.image >= b) {
                return invalid(format!("disc of image {} in a batch of {b}", d.image));
            }
            let wts = disc_weights(discs, radius, b, lh, lw, s);
            let wt = Tensor::from_vec(wts, (discs.len(), b * lh * lw), lvl.device())?
                .to_dtype(lvl.dtype())?;
            let flat = lvl.permute((0, 2, 3, 1))?.reshape((b * lh * lw, c))?;
            pooled.push(wt.matmul(&flat)?);
        }
        let p = Tensor::cat(&pooled, 1)?;
        let alpha = self.cfg.preset.leaky_alpha;
        let hdn = ops::leaky_relu(&self.fc0.forward(&p)?, alpha)?;
        let z = self.fc1.forward(&hdn)?;
        Ok(ops::l2_normalize(&z)?)
    }

    /// The softmax temperature e^log_tau, kept in [1, 100]: a scalar tensor.
    pub fn tau(&self) -> Result<Tensor, ModelError> {
        Ok(self.log_tau.clamp(0.0, LOG_TAU_MAX)?.exp()?.reshape(())?)
    }

    /// The cosine a candidate must beat to match: a scalar tensor.
    pub fn margin(&self) -> Result<Tensor, ModelError> {
        Ok(self.margin.reshape(())?)
    }
}

/// A part the centre head found: its pickup point in input pixels and the head's belief.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Candidate {
    pub x: f32,
    pub y: f32,
    /// Sigmoid of the centre logit at the peak, 0..1.
    pub objectness: f32,
}

/// A centre-map cell is a candidate when its belief is above this.
pub const CANDIDATE_THRESHOLD: f32 = 0.3;
/// At most this many candidates per image.
pub const MAX_CANDIDATES: usize = 64;

impl CompareNet {
    /// The candidates of image `image` of `f`, best first: the peaks of the centre map
    /// above `threshold`, each moved by its predicted offset, in input pixels.
    pub fn candidates(
        &self,
        f: &Features,
        image: usize,
        threshold: f32,
    ) -> Result<Vec<Candidate>, ModelError> {
        let prob = candle_nn::ops::sigmoid(&f.centre.get(image)?.get(0)?)?;
        let (h, w) = prob.dims2()?;
        let map = crate::domain::geometry::Map {
            width: w,
            height: h,
            data: prob.flatten_all()?.to_vec1::<f32>()?,
        };
        let off = f.offset.get(image)?.flatten_all()?.to_vec1::<f32>()?;
        let cs = self.table.centre_stride() as f32;
        let params = crate::domain::peaks::PeakParams {
            threshold,
            // Closer than a third of a label circle, two peaks are one part.
            min_distance: (self.radius() / 3.0 / cs).max(1.0),
            max_peaks: MAX_CANDIDATES,
        };
        Ok(crate::domain::peaks::find_peaks(&map, &params)
            .into_iter()
            .map(|p| {
                let k = p.row * w + p.col;
                let (cx, cy) = p.centre();
                Candidate {
                    x: (cx + off[k]) * cs,
                    y: (cy + off[h * w + k]) * cs,
                    objectness: p.score,
                }
            })
            .collect())
    }

    /// The needle's own part in a needle window (image `image` of `f`): the most confident
    /// candidate within a quarter window of `hint` (where the operator put the part), or
    /// `hint` itself when the head sees none there.
    pub fn needle_part(
        &self,
        f: &Features,
        image: usize,
        hint: (f32, f32),
    ) -> Result<(f32, f32), ModelError> {
        let reach = f.size.0.min(f.size.1) as f32 / 4.0;
        let found = self
            .candidates(f, image, 0.1)?
            .into_iter()
            .filter(|c| (c.x - hint.0).hypot(c.y - hint.1) <= reach)
            .max_by(|a, b| a.objectness.total_cmp(&b.objectness));
        Ok(found.map(|c| (c.x, c.y)).unwrap_or(hint))
    }
}

/// Coverage weights `[N, B·lh·lw]` (row-major) of discs on a grid of `s`-pixel cells: each
/// row holds the share of every cell inside that disc (sampled 4x4 per cell, or per
/// pixel for cells smaller than 4), normalised to sum 1; a disc that covers no cell
/// centre sample (off the image) takes its nearest cell.
pub fn disc_weights(
    discs: &[Disc],
    radius: f32,
    b: usize,
    lh: usize,
    lw: usize,
    s: usize,
) -> Vec<f32> {
    let per = lh * lw;
    let mut out = vec![0f32; discs.len() * b * per];
    let k = s.clamp(1, 4);
    let r2 = radius.max(0.5).powi(2);
    let sf = s as f32;
    for (n, d) in discs.iter().enumerate() {
        let row = &mut out[n * b * per..(n + 1) * b * per];
        let cells = &mut row[d.image * per..(d.image + 1) * per];
        let reach = radius / sf + 1.0;
        let c0 = ((d.x / sf - reach).floor().max(0.0)) as usize;
        let c1 = ((d.x / sf + reach).ceil().max(0.0) as usize).min(lw);
        let r0 = ((d.y / sf - reach).floor().max(0.0)) as usize;
        let r1 = ((d.y / sf + reach).ceil().max(0.0) as usize).min(lh);
        let mut total = 0f32;
        for r in r0..r1 {
            for c in c0..c1 {
                let mut hit = 0usize;
                for a in 0..k {
                    for bb in 0..k {
                        let px = (c as f32 + (bb as f32 + 0.5) / k as f32) * sf;
                        let py = (r as f32 + (a as f32 + 0.5) / k as f32) * sf;
                        if (px - d.x).powi(2) + (py - d.y).powi(2) <= r2 {
                            hit += 1;
                        }
                    }
                }
                let v = hit as f32 / (k * k) as f32;
                cells[r * lw + c] = v;
                total += v;
            }
        }
        if total > 0.0 {
            cells.iter_mut().for_each(|v| *v /= total);
        } else {
            let c = ((d.x / sf).floor().max(0.0) as usize).min(lw - 1);
            let r = ((d.y / sf).floor().max(0.0) as usize).min(lh - 1);
            cells[r * lw + c] = 1.0;
        }
    }
    out
}

/// Cosine similarities `[P, N]` of L2-normalised rows.
pub fn cosine(a: &Tensor, b: &Tensor) -> Result<Tensor, ModelError> {
    Ok(a.matmul(&b.t()?)?)
}

/// A square window of side `size` of x `[1, C, H, W]` centred on (cx, cy) in x's pixels,
/// zero outside the image (zero is the mean pixel after normalisation): how a needle is
/// shown to the network, at the haystack's scale and never resized.
pub fn window(x: &Tensor, cx: f32, cy: f32, size: usize) -> Result<Tensor, ModelError> {
    let (b, c, h, w) = x.dims4()?;
    if b != 1 || size == 0 {
        return invalid("window: one image and a positive size");
    }
    let x0 = (cx - size as f32 / 2.0).round() as isize;
    let y0 = (cy - size as f32 / 2.0).round() as isize;
    // The overlap of [x0, x0 + size) with [0, w), and likewise for rows.
    let ox0 = x0.max(0).min(w as isize) as usize;
    let ox1 = (x0 + size as isize).max(0).min(w as isize) as usize;
    let oy0 = y0.max(0).min(h as isize) as usize;
    let oy1 = (y0 + size as isize).max(0).min(h as isize) as usize;
    if ox1 <= ox0 || oy1 <= oy0 {
        return Ok(Tensor::zeros((1, c, size, size), x.dtype(), x.device())?);
    }
    let part = x.narrow(2, oy0, oy1 - oy0)?.narrow(3, ox0, ox1 - ox0)?;
    let (left, top) = ((ox0 as isize - x0) as usize, (oy0 as isize - y0) as usize);
    let (right, bottom) = (size - left - (ox1 - ox0), size - top - (oy1 - oy0));
    Ok(part
        .pad_with_zeros(2, top, bottom)?
        .pad_with_zeros(3, left, right)?)
}

/// The window's origin in the source image's pixels for [`window`]'s arguments, so that a
/// point found in the window maps back.
pub fn window_origin(cx: f32, cy: f32, size: usize) -> (f32, f32) {
    (
        (cx - size as f32 / 2.0).round(),
        (cy - size as f32 / 2.0).round(),
    )
}

/// Fills a compare net's variables reproducibly from `Rng::new(seed)` in sorted name
/// order: He-normal weights (fan-in = kh·kw·Cin for convs, in for linears), zero biases,
/// the centre head's bias at the focal prior, the temperature and margin at their starts.
pub fn init_weights(varmap: &VarMap, seed: u64) -> Result<(), ModelError> {
    init_vars(varmap, seed, |name, dims, rng| {
        let n = dims.iter().product();
        Ok(match name {
            "match.log_tau" => vec![TAU_INIT.ln(); n],
            "match.margin" => vec![MARGIN_INIT; n],
            "head.bias" => (0..n)
                .map(|i| if i == 0 { HEAT_PRIOR } else { 0.0 })
                .collect(),
            _ if name.ends_with(".bias") => vec![0.0; n],
            _ => {
                let sigma = (2.0 / fan_in_of(name, dims)? as f64).sqrt() as f32;
                (0..n).map(|_| rng.normal() * sigma).collect()
            }
        })
    })
}

/// The centre head's targets for a batch: per image the pickup points (input pixels) of
/// every part in it. Returns (heat `[B·h·w]`: a Gaussian of σ `sigma` input pixels around
/// each point, exactly 1 in the point's own cell, the maximum where two overlap;
/// offsets `[B·2·h·w]` (x plane then y plane per image) and their mask `[B·h·w]`, set at
/// each point's cell) on the grid of `stride`-pixel cells of an `h × w` map.
pub fn centre_targets(
    points: &[Vec<(f32, f32)>],
    h: usize,
    w: usize,
    stride: usize,
    sigma: f32,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let b = points.len();
    let per = h * w;
    let s = stride as f32;
    let mut heat = vec![0f32; b * per];
    let mut off = vec![0f32; b * 2 * per];
    let mut mask = vec![0f32; b * per];
    let two_s2 = 2.0 * sigma.max(0.1).powi(2);
    let reach = (3.0 * sigma / s).ceil() as isize + 1;
    for (i, pts) in points.iter().enumerate() {
        for &(x, y) in pts {
            if !(x.is_finite() && y.is_finite()) {
                continue;
            }
            let (cx, cy) = (x / s, y / s);
            let col = cx.floor() as isize;
            let row = cy.floor() as isize;
            if col < 0 || row < 0 || col >= w as isize || row >= h as isize {
                continue;
            }
            for r in (row - reach).max(0)..(row + reach + 1).min(h as isize) {
                for c in (col - reach).max(0)..(col + reach + 1).min(w as isize) {
                    let dx = (c as f32 + 0.5) * s - x;
                    let dy = (r as f32 + 0.5) * s - y;
                    let v = if (r, c) == (row, col) {
                        1.0
                    } else {
                        // Just below 1, so a neighbour of a peak is never a second peak.
                        (-(dx * dx + dy * dy) / two_s2).exp().min(0.99)
                    };
                    let k = i * per + r as usize * w + c as usize;
                    heat[k] = heat[k].max(v);
                }
            }
            let k = row as usize * w + col as usize;
            mask[i * per + k] = 1.0;
            off[i * 2 * per + k] = cx - (col as f32 + 0.5);
            off[i * 2 * per + per + k] = cy - (row as f32 + 0.5);
        }
    }
    (heat, off, mask)
}

/// log(1 + e^x), stable for large |x|.
fn softplus(x: &Tensor) -> candle_core::Result<Tensor> {
    let e = x.abs()?.neg()?.exp()?;
    x.relu()? + (e + 1.0)?.log()?
}

/// The centre head's focal loss (CornerNet/CenterNet's penalty-reduced form): logits and
/// target `[B, 1, h, w]`, target 1 at the points' cells and a Gaussian elsewhere.
/// L = −Σ [t=1]·(1−p)²·log p + [t<1]·(1−t)⁴·p²·log(1−p), divided by the number of points
/// (at least 1). A scalar.
pub fn focal_loss(logits: &Tensor, target: &Tensor) -> Result<Tensor, ModelError> {
    if logits.dims() != target.dims() {
        return invalid(format!(
            "focal loss: logits {:?}, target {:?}",
            logits.dims(),
            target.dims()
        ));
    }
    let p = candle_nn::ops::sigmoid(logits)?;
    let log_p = softplus(&logits.neg()?)?.neg()?;
    let log_1p = softplus(logits)?.neg()?;
    let pos = target.ge(1.0)?.to_dtype(logits.dtype())?;
    let neg = pos.affine(-1.0, 1.0)?;
    let one_m_p = p.affine(-1.0, 1.0)?;
    let pos_term = (one_m_p.sqr()? * log_p)?.mul(&pos)?;
    let wneg = target.affine(-1.0, 1.0)?.sqr()?.sqr()?;
    let neg_term = (p.sqr()? * log_1p)?.mul(&wneg)?.mul(&neg)?;
    let n = pos
        .sum_all()?
        .to_dtype(DType::F64)?
        .to_scalar::<f64>()?
        .max(1.0);
    Ok(((pos_term + neg_term)?.sum_all()?.neg()? / n)?)
}

/// Mean absolute offset error at the masked cells: offset, target `[B, 2, h, w]`, mask
/// `[B, 1, h, w]`; divided by the number of masked cells (at least 1). A scalar.
pub fn offset_loss(offset: &Tensor, target: &Tensor, mask: &Tensor) -> Result<Tensor, ModelError> {
    if offset.dims() != target.dims() {
        return invalid("offset loss: shapes differ");
    }
    let n = mask
        .sum_all()?
        .to_dtype(DType::F64)?
        .to_scalar::<f64>()?
        .max(1.0);
    let e = (offset - target)?.abs()?.broadcast_mul(mask)?;
    Ok((e.sum_all()? / n)?)
}

/// The matching loss over a batch of episodes: `cos` `[B, N]` is each needle's cosine to
/// N candidates; `include` and `positive` (`B·N`, row-major, 0/1) say which candidates
/// take part in a row's softmax and which of those are the needle's kind. Each row also
/// has a "none of them" option whose logit is the margin: with τ the temperature,
/// z = τ·[cos, margin], and the row's loss is
/// logsumexp(z over the included and none) − logsumexp(z over the positives, or over
/// none when the row has no positive): the probability of picking the needle's kind, or
/// of saying it is absent. Mean over rows. A scalar.
pub fn match_loss(
    cos: &Tensor,
    include: &[f32],
    positive: &[f32],
    tau: &Tensor,
    margin: &Tensor,
) -> Result<Tensor, ModelError> {
    let (b, n) = cos.dims2()?;
    if include.len() != b * n || positive.len() != b * n {
        return invalid(format!(
            "match loss: {} include / {} positive flags for {b}x{n} cosines",
            include.len(),
            positive.len()
        ));
    }
    let dev = cos.device();
    let mut inc = Vec::with_capacity(b * (n + 1));
    let mut pos = Vec::with_capacity(b * (n + 1));
    for r in 0..b {
        let row = r * n..(r + 1) * n;
        let any = include[row.clone()]
            .iter()
            .zip(&positive[row.clone()])
            .any(|(i, p)| *i > 0.0 && *p > 0.0);
        for k in row {
            inc.push(include[k]);
            pos.push(if include[k] > 0.0 { positive[k] } else { 0.0 });
        }
        inc.push(1.0);
        pos.push(if any { 0.0 } else { 1.0 });
    }
    let big = 1e4;
    let to_bias = |m: Vec<f32>| -> candle_core::Result<Tensor> {
        Tensor::from_vec(m, (b, n + 1), dev)?
            .to_dtype(cos.dtype())?
            .affine(big, -big)
    };
    let none = margin.broadcast_as((b, 1))?;
    let z = Tensor::cat(&[cos, &none.to_dtype(cos.dtype())?], 1)?.broadcast_mul(tau)?;
    let lse = |t: &Tensor| -> candle_core::Result<Tensor> {
        let m = t.max_keepdim(1)?.detach();
        (t.broadcast_sub(&m)?.exp()?.sum_keepdim(1)?.log()? + m)?.squeeze(1)
    };
    let all = lse(&(&z + to_bias(inc)?)?)?;
    let good = lse(&(&z + to_bias(pos)?)?)?;
    Ok((all - good)?.mean_all()?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::preset::Channels;
    use crate::model::preset::Preset;
    use crate::model::test_util::{grad_check, uniform, vec_f64};
    use candle_core::{Device, Var};

    fn build(seed: u64) -> (VarMap, CompareNet) {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let cfg = ModelConfig {
            preset: Preset::compare_tiny(),
            channels: Channels::Rgb,
        };
        let net = CompareNet::new(&cfg, vb).unwrap();
        init_weights(&vm, seed).unwrap();
        (vm, net)
    }

    #[test]
    fn shapes_and_parameter_count() {
        let (vm, net) = build(1);
        let p = Preset::compare_tiny();
        assert_eq!(
            crate::model::weights::parameter_count(&vm),
            p.parameter_count(Channels::Rgb)
        );
        let x = uniform(&[2, 3, 48, 64], -2.0, 2.0, 3, DType::F32);
        let f = net.forward(&x).unwrap();
        assert_eq!(f.centre.dims(), &[2, 1, 24, 32]);
        assert_eq!(f.offset.dims(), &[2, 2, 24, 32]);
        let t = p.compare.as_ref().unwrap();
        let widths = t.level_widths();
        for (l, (s, c)) in f.levels.iter().zip(t.level_strides().iter().zip(widths)) {
            assert_eq!(l.dims(), &[2, c, 48 / s, 64 / s]);
        }
        // A needle window of another size goes through the same weights.
        let n = uniform(&[1, 3, 32, 32], -2.0, 2.0, 4, DType::F32);
        let fn_ = net.forward(&n).unwrap();
        assert_eq!(fn_.centre.dims(), &[1, 1, 16, 16]);
        let discs = [
            Disc {
                image: 0,
                x: 10.0,
                y: 10.0,
            },
            Disc {
                image: 1,
                x: 40.0,
                y: 30.0,
            },
            Disc {
                image: 1,
                x: 63.0,
                y: 47.0,
            },
        ];
        let e = net.embed(&f, &discs, 3.75).unwrap();
        assert_eq!(e.dims(), &[3, t.embed_dim]);
        for row in e.to_vec2::<f32>().unwrap() {
            let norm: f32 = row.iter().map(|v| v * v).sum::<f32>().sqrt();
            assert!((norm - 1.0).abs() < 1e-4, "{norm}");
        }
        // Bad inputs are errors, not panics.
        assert!(net
            .forward(&uniform(&[1, 3, 40, 64], 0.0, 1.0, 1, DType::F32))
            .is_err());
        assert!(net
            .forward(&uniform(&[1, 4, 48, 64], 0.0, 1.0, 1, DType::F32))
            .is_err());
        assert!(net
            .embed(
                &f,
                &[Disc {
                    image: 2,
                    x: 1.0,
                    y: 1.0
                }],
                3.0
            )
            .is_err());
        assert!(net.embed(&f, &[], 3.0).is_err());
        let tau = net.tau().unwrap().to_scalar::<f32>().unwrap();
        assert!((tau - 10.0).abs() < 1e-4);
        assert_eq!(net.margin().unwrap().to_scalar::<f32>().unwrap(), 0.5);
    }

    #[test]
    fn the_embedding_depends_on_the_disc_only_through_what_it_covers() {
        let (_, net) = build(2);
        let x = uniform(&[1, 3, 48, 64], -2.0, 2.0, 5, DType::F32);
        let f = net.forward(&x).unwrap();
        let d = |x, y| Disc { image: 0, x, y };
        let e = net
            .embed(&f, &[d(20.0, 20.0), d(20.0, 20.0), d(50.0, 30.0)], 4.0)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert_eq!(e[0], e[1]);
        assert_ne!(e[0], e[2]);
        // The same disc in image 1 of a batch of two equal images embeds the same.
        let x2 = Tensor::cat(&[&x, &x], 0).unwrap();
        let f2 = net.forward(&x2).unwrap();
        let e2 = net
            .embed(
                &f2,
                &[Disc {
                    image: 1,
                    x: 20.0,
                    y: 20.0,
                }],
                4.0,
            )
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        for (a, b) in e2[0].iter().zip(&e[0]) {
            assert!((a - b).abs() < 1e-5);
        }
    }

    #[test]
    fn disc_weights_cover_the_disc_and_sum_to_one() {
        // One disc of radius 4 at (8, 8) on a 4x4 grid of 4-px cells.
        let w = disc_weights(
            &[Disc {
                image: 0,
                x: 8.0,
                y: 8.0,
            }],
            4.0,
            1,
            4,
            4,
            4,
        );
        assert_eq!(w.len(), 16);
        assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        // Symmetric about (8, 8): cells (1,1), (1,2), (2,1), (2,2) equal and largest.
        let at = |r: usize, c: usize| w[r * 4 + c];
        assert_eq!(at(1, 1), at(2, 2));
        assert_eq!(at(1, 2), at(2, 1));
        assert!(at(1, 1) > 0.2 && at(0, 0) == 0.0 && at(3, 3) == 0.0);
        // In a batch of 2, image 1's disc leaves image 0's cells at zero.
        let w2 = disc_weights(
            &[Disc {
                image: 1,
                x: 8.0,
                y: 8.0,
            }],
            4.0,
            2,
            4,
            4,
            4,
        );
        assert!(w2[..16].iter().all(|&v| v == 0.0));
        assert_eq!(&w2[16..], &w[..]);
        // Off the image: the nearest cell.
        let off = disc_weights(
            &[Disc {
                image: 0,
                x: -50.0,
                y: 100.0,
            }],
            2.0,
            1,
            4,
            4,
            4,
        );
        assert_eq!(off[3 * 4], 1.0);
    }

    #[test]
    fn window_crops_and_pads_with_zeros() {
        let data: Vec<f32> = (0..2 * 4 * 6).map(|v| v as f32 + 1.0).collect();
        let x = Tensor::from_vec(data, (1, 2, 4, 6), &Device::Cpu).unwrap();
        // A 4x4 window centred on (1, 1): origin (-1, -1), one row/col of zeros.
        let w = window(&x, 1.0, 1.0, 4).unwrap();
        assert_eq!(window_origin(1.0, 1.0, 4), (-1.0, -1.0));
        let c0 = w.get(0).unwrap().get(0).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(c0[0], vec![0.0, 0.0, 0.0, 0.0]);
        assert_eq!(c0[1], vec![0.0, 1.0, 2.0, 3.0]);
        assert_eq!(c0[3], vec![0.0, 13.0, 14.0, 15.0]);
        let c1 = w.get(0).unwrap().get(1).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(c1[1][1], 25.0);
        // Wholly outside: all zeros.
        let far = window(&x, 100.0, 100.0, 4).unwrap();
        assert_eq!(
            far.abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap(),
            0.0
        );
    }

    #[test]
    fn centre_targets_by_hand() {
        // One point at (5, 3) px on a 4x4 map of 2-px cells: cell (col 2, row 1).
        let (heat, off, mask) = centre_targets(&[vec![(5.0, 3.0)]], 4, 4, 2, 1.0);
        assert_eq!(heat[4 + 2], 1.0);
        assert_eq!(mask.iter().sum::<f32>(), 1.0);
        assert_eq!(mask[4 + 2], 1.0);
        // Offset: 5/2 − 2.5 = 0, 3/2 − 1.5 = 0.
        assert_eq!(off[4 + 2], 0.0);
        assert_eq!(off[16 + 4 + 2], 0.0);
        // The neighbour at (col 3, row 1): centre (7, 3), d² = 4, σ = 1 → e^-2.
        assert!((heat[4 + 3] - (-2.0f32).exp()).abs() < 1e-6);
        let (_, off2, _) = centre_targets(&[vec![(4.2, 3.9)]], 4, 4, 2, 1.0);
        assert!((off2[4 + 2] - (2.1 - 2.5)).abs() < 1e-6);
        assert!((off2[16 + 4 + 2] - (1.95 - 1.5)).abs() < 1e-6);
        // Points off the map are ignored.
        let (h, _, m) = centre_targets(&[vec![(-1.0, 3.0), (100.0, 1.0)]], 4, 4, 2, 1.0);
        assert!(h.iter().all(|&v| v == 0.0) && m.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn focal_loss_by_hand() {
        // Two cells: a point (t = 1, logit 0 → p = 0.5) and background t = 0.5, logit 0.
        let logits = Tensor::new(&[[[[0.0f64, 0.0]]]], &Device::Cpu).unwrap();
        let target = Tensor::new(&[[[[1.0f64, 0.5]]]], &Device::Cpu).unwrap();
        let l = focal_loss(&logits, &target)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        let ln2 = std::f64::consts::LN_2;
        // pos: (0.5)²·ln 2 ; neg: (0.5)⁴·(0.5)²·ln 2 ; one point.
        let want = 0.25 * ln2 + 0.0625 * 0.25 * ln2;
        assert!((l - want).abs() < 1e-12, "{l} vs {want}");
        // Its gradient agrees with finite differences.
        let x = Var::from_tensor(&Tensor::new(&[[[[0.3f64, -1.2, 2.0]]]], &Device::Cpu).unwrap())
            .unwrap();
        let t = Tensor::new(&[[[[1.0f64, 0.2, 0.7]]]], &Device::Cpu).unwrap();
        let err = grad_check(x.as_tensor(), |x| focal_loss(x, &t).unwrap(), 1e-6);
        assert!(err < 1e-6, "{err}");
        // Large logits stay finite.
        let big = Tensor::new(&[[[[80.0f64, -80.0]]]], &Device::Cpu).unwrap();
        let v = focal_loss(&big, &target)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        assert!(v.is_finite());
    }

    #[test]
    fn offset_loss_by_hand() {
        let o = Tensor::new(&[[[[0.1f64, 0.3]], [[0.0, -0.2]]]], &Device::Cpu).unwrap();
        let t = Tensor::new(&[[[[0.0f64, 0.0]], [[0.4, 0.0]]]], &Device::Cpu).unwrap();
        let m = Tensor::new(&[[[[1.0f64, 0.0]]]], &Device::Cpu).unwrap();
        let l = offset_loss(&o, &t, &m).unwrap().to_scalar::<f64>().unwrap();
        // Only cell 0: |0.1| + |0 − 0.4| over one cell.
        assert!((l - 0.5).abs() < 1e-12);
    }

    #[test]
    fn match_loss_by_hand() {
        let dev = Device::Cpu;
        // Row 0: candidates cos 0.9 (positive), 0.1, 0.3; row 1: no positive (absent).
        let cos = Tensor::new(&[[0.9f64, 0.1, 0.3], [0.2, 0.6, 0.0]], &dev).unwrap();
        let include = [1.0, 1.0, 1.0, 1.0, 1.0, 0.0];
        let positive = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let tau = Tensor::new(2.0f64, &dev).unwrap();
        let margin = Tensor::new(0.5f64, &dev).unwrap();
        let l = match_loss(&cos, &include, &positive, &tau, &margin)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        let lse = |v: &[f64]| v.iter().map(|x| x.exp()).sum::<f64>().ln();
        let r0 = lse(&[1.8, 0.2, 0.6, 1.0]) - 1.8;
        // Row 1: the third candidate is excluded; the target is "none" (2·0.5).
        let r1 = lse(&[0.4, 1.2, 1.0]) - 1.0;
        let want = (r0 + r1) / 2.0;
        assert!((l - want).abs() < 1e-12, "{l} vs {want}");
        // Two positives: −log of their summed probability.
        let l2 = match_loss(
            &cos.narrow(0, 0, 1).unwrap(),
            &[1.0, 1.0, 1.0],
            &[1.0, 0.0, 1.0],
            &tau,
            &margin,
        )
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
        let want2 = lse(&[1.8, 0.2, 0.6, 1.0]) - lse(&[1.8, 0.6]);
        assert!((l2 - want2).abs() < 1e-12);
        // Gradient flows to the cosines, the temperature and the margin.
        let c = Var::from_tensor(&cos).unwrap();
        let tv = Var::from_tensor(&tau).unwrap();
        let mv = Var::from_tensor(&margin).unwrap();
        let loss = match_loss(
            c.as_tensor(),
            &include,
            &positive,
            tv.as_tensor(),
            mv.as_tensor(),
        )
        .unwrap();
        let g = loss.backward().unwrap();
        let gc = vec_f64(g.get(c.as_tensor()).unwrap());
        // The positive's cosine is pushed up, the others down; the excluded gets nothing.
        assert!(gc[0] < 0.0 && gc[1] > 0.0 && gc[2] > 0.0);
        assert_eq!(gc[5], 0.0);
        assert!(g.get(tv.as_tensor()).is_some() && g.get(mv.as_tensor()).is_some());
        let err = grad_check(
            c.as_tensor(),
            |x| match_loss(x, &include, &positive, &tau, &margin).unwrap(),
            1e-6,
        );
        assert!(err < 1e-6, "{err}");
        // Bad flag lengths are an error.
        assert!(match_loss(&cos, &[1.0], &positive, &tau, &margin).is_err());
    }

    #[test]
    fn training_steps_separate_two_kinds() {
        // A smoke test of the whole path: two "kinds" (bright and dark squares) in one
        // haystack; a few Adam steps on the match loss make the bright needle prefer the
        // bright candidate.
        let (vm, net) = build(7);
        let dev = Device::Cpu;
        let mut hay = vec![-1.0f32; 3 * 48 * 64];
        for ch in 0..3 {
            for y in 16..24 {
                for x in 8..16 {
                    hay[ch * 48 * 64 + y * 64 + x] = 2.0;
                }
                for x in 40..48 {
                    hay[ch * 48 * 64 + y * 64 + x] = -2.0;
                }
            }
        }
        let hay = Tensor::from_vec(hay, (1, 3, 48, 64), &dev).unwrap();
        let needle = window(&hay, 12.0, 20.0, 32).unwrap();
        let discs = [
            Disc {
                image: 0,
                x: 12.0,
                y: 20.0,
            },
            Disc {
                image: 0,
                x: 44.0,
                y: 20.0,
            },
        ];
        let vars = vm.all_vars();
        let mut opt = candle_nn::AdamW::new(
            vars,
            candle_nn::ParamsAdamW {
                lr: 3e-3,
                weight_decay: 0.0,
                ..Default::default()
            },
        )
        .unwrap();
        use candle_nn::Optimizer;
        let loss_at = |net: &CompareNet| {
            let fh = net.forward(&hay).unwrap();
            let fnd = net.forward(&needle).unwrap();
            let c = net.embed(&fh, &discs, 4.0).unwrap();
            let q = net
                .embed(
                    &fnd,
                    &[Disc {
                        image: 0,
                        x: 16.0,
                        y: 16.0,
                    }],
                    4.0,
                )
                .unwrap();
            let cos = cosine(&q, &c).unwrap();
            match_loss(
                &cos,
                &[1.0, 1.0],
                &[1.0, 0.0],
                &net.tau().unwrap(),
                &net.margin().unwrap(),
            )
            .unwrap()
        };
        let first = loss_at(&net).to_scalar::<f32>().unwrap();
        for _ in 0..30 {
            let l = loss_at(&net);
            opt.backward_step(&l).unwrap();
        }
        let last = loss_at(&net).to_scalar::<f32>().unwrap();
        assert!(last < first * 0.5, "{first} → {last}");
    }
}
