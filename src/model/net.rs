//! The Siamese one-shot network (paper Fig. 2-3, the code's `vgg_net`): one set of weights,
//! run as a plain *needle* pass that makes the needle vector, and as a *haystack* pass whose
//! filter outputs are multiplied by that vector (the selector gates) and decoded to a belief
//! map at input resolution. Also He init and input normalisation, each in one place.
//!
//! Layout (widths from the [`Preset`]; `x` NCHW):
//! - stacks 1-6: 3x3 SAME convs + leaky ReLU; in the haystack pass the stack's last output
//!   is gated (before pooling); 2x2 SAME max pool. Dropout (training only) after stacks 3-8
//!   as the paper (the code: 4-8): after pool3/pool4/pool5, before pool6 on stack 6 (the
//!   decoder reads that dropped output, as the code's `drop6`), after conv7_1's activation,
//!   and in stack 8 after the activation of the second-to-last vector conv (the code's
//!   `drop8_1`). The decoder's skips take pool3/pool4 before their dropout.
//! - stack 7: `conv0` VALID with a kernel of pool6's size → 1x1, `conv1` 1x1; stack 8:
//!   `vector_convs` 1x1 convs of width V; leaky ReLU after each but the last; then L2
//!   normalisation and the [`GateNorm`] scale.
//! - decoder (linear, as the code): decv2 4x4/2 from stack 6's output, plus pool4; decv3
//!   4x4/2, plus pool3; decv4 16x16/8 to 2 channels at input size; channel 1 is the belief
//!   map.
//!   Transposed convs follow TF SAME output sizes: an odd skip size is met by cropping as TF
//!   does, so any input size works.
//! - the similarity gate (`Preset::similarity`, off in the paper's configuration): the needle
//!   pass also centre-pools its output of stack N into a prototype, appended to the needle
//!   vector; the haystack pass multiplies its stack-N output by the positive cosine
//!   similarity to it, position by position (and, at stack 4, the pool3 skip as well).
//!   [`OneShotNet::segment_with_cosine`] also returns that cosine map, raw, for the
//!   similarity loss (`losses::similarity_loss`). With `Preset::similarity_output` the
//!   gated pass's final belief map is also multiplied by that positive cosine, upsampled
//!   (see [`OneShotNet::segment`]).

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

use super::layers::{fan_in_of, init_vars, Conv};
use super::losses::min_max_normalize;
use super::ops::{self, l2_normalize};
use super::preset::{Channels, GateNorm, ModelConfig, BELIEF_CHANNEL, OUTPUT_CHANNELS};
use super::{invalid, ModelError};
use crate::domain::Rng;

/// The code's mean pixel (R, G, B, depth on 0..255), subtracted from the input.
pub const MEAN_PIXEL: [f32; 4] = [120.428_17, 121.605_78, 118.147_62, 172.405_24];
/// Inputs are divided by this after the mean is subtracted. The code feeds raw ±120
/// values; with (correct) He init that makes first-layer activations ~60× larger than unit
/// scale, and the leaky-ReLU stacks carry that scale to the output. 64 brings the 0..255
/// range to about ±2, near unit variance for natural images, without a per-image statistic.
pub const INPUT_SCALE: f32 = 64.0;

/// What the gates do in one encoder pass.
enum Gates {
    /// Needle pass: no gates.
    Off,
    /// Haystack pass: per stack, a `[B or 1, width]` slice of the needle vector; with the
    /// similarity gate, the needle's `[B or 1, C]` prototype at the similarity stack.
    Slices(Vec<Tensor>, Option<Tensor>),
    /// All filters on, at the scale of a real gate element (Task 2's ungated map).
    Uniform(f64),
}

struct Encoded {
    /// The similarity stack's output before its pool, kept by the needle pass for the
    /// prototype.
    sim_in: Option<Tensor>,
    /// The haystack pass's raw cosine map at the similarity stack, for the similarity loss.
    cosine: Option<Tensor>,
    pool3: Tensor,
    pool4: Tensor,
    stack6: Tensor,
    pool6: Tensor,
}

/// The one-shot network. Build with [`OneShotNet::new`], then fill its variables with
/// [`init_weights`] or load a checkpoint (`weights::load_safetensors`).
#[derive(Debug, Clone)]
pub struct OneShotNet {
    cfg: ModelConfig,
    stacks: Vec<Vec<Conv>>,
    head: Vec<Conv>,
    vector: Vec<Conv>,
    decv2: Conv,
    decv3: Conv,
    decv4: Conv,
    /// (offset, width) of each stack's gate slice in the needle vector.
    slices: Vec<(usize, usize)>,
}

fn rb<'a>(rng: &'a mut Option<&mut Rng>) -> Option<&'a mut Rng> {
    rng.as_deref_mut()
}

impl OneShotNet {
    /// Creates all variables through `vb` (checkpoint keys = `vb.pp()` names: see the
    /// module docs of `model`), as zeros; fill them with [`init_weights`] or a checkpoint.
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self, ModelError> {
        let p = &cfg.preset;
        p.validate()?;
        let mut cin = cfg.channels.in_channels();
        let mut stacks = Vec::new();
        for (k, widths) in p.stacks.iter().enumerate() {
            let svb = vb.pp(format!("stack{}", k + 1));
            let mut convs = Vec::new();
            for (i, &cout) in widths.iter().enumerate() {
                convs.push(Conv::new(
                    &svb.pp(format!("conv{i}")),
                    (cout, cin, 3, 3),
                    cout,
                )?);
                cin = cout;
            }
            stacks.push(convs);
        }
        let c6 = cin;
        let (kh, kw) = p.head_kernel();
        let s7 = vb.pp("stack7");
        let head = vec![
            Conv::new(&s7.pp("conv0"), (p.head[0], c6, kh, kw), p.head[0])?,
            Conv::new(&s7.pp("conv1"), (p.head[1], p.head[0], 1, 1), p.head[1])?,
        ];
        let v = p.gate_len();
        let s8 = vb.pp("stack8");
        let mut vector = Vec::new();
        let mut cin = p.head[1];
        for i in 0..p.vector_convs {
            vector.push(Conv::new(&s8.pp(format!("conv{i}")), (v, cin, 1, 1), v)?);
            cin = v;
        }
        let dec = vb.pp("decoder");
        let [d0, d1] = p.decoder;
        let decv2 = Conv::new(&dec.pp("decv2"), (c6, d0, 4, 4), d0)?;
        let decv3 = Conv::new(&dec.pp("decv3"), (d0, d1, 4, 4), d1)?;
        let decv4 = Conv::new(
            &dec.pp("decv4"),
            (d1, OUTPUT_CHANNELS, 16, 16),
            OUTPUT_CHANNELS,
        )?;
        let mut slices = Vec::new();
        let mut off = 0;
        for w in p.slice_widths() {
            slices.push((off, w));
            off += w;
        }
        Ok(OneShotNet {
            cfg: cfg.clone(),
            stacks,
            head,
            vector,
            decv2,
            decv3,
            decv4,
            slices,
        })
    }

    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    fn check_input(&self, x: &Tensor) -> Result<usize, ModelError> {
        let p = &self.cfg.preset;
        let want = (
            self.cfg.channels.in_channels(),
            p.input_height,
            p.input_width,
        );
        match x.dims() {
            &[b, c, h, w] if (c, h, w) == want && b > 0 => Ok(b),
            d => invalid(format!(
                "input is {d:?}, expected [B, {}, {}, {}] for preset {}",
                want.0, want.1, want.2, p.name
            )),
        }
    }

    fn encode(
        &self,
        x: &Tensor,
        gates: &Gates,
        mut rng: Option<&mut Rng>,
    ) -> Result<Encoded, ModelError> {
        let p = &self.cfg.preset;
        let (drop, alpha) = (p.dropout, p.leaky_alpha);
        let mut x = x.clone();
        let (mut pool3, mut pool4, mut stack6, mut sim_in) = (None, None, None, None);
        let mut cos_map = None;
        for (k, convs) in self.stacks.iter().enumerate() {
            for c in convs {
                x = ops::conv3x3_lrelu(&x, &c.w, &c.b, alpha)?;
            }
            if p.similarity.is_some() && k + 1 == p.similarity_stack {
                match gates {
                    Gates::Off => sim_in = Some(x.clone()),
                    Gates::Slices(_, Some(proto)) => {
                        // One map gates everything the decoder reads: the deep path from
                        // here on and, at stack 4 (pool3's size), the pool3 skip, which
                        // an earlier stack's map reaches through the pool.
                        let cos = cosine(&x, proto)?;
                        let sim = cos.relu()?;
                        x = x.broadcast_mul(&sim)?;
                        if let Some(p3) = pool3.take() {
                            pool3 = Some(Tensor::broadcast_mul(&p3, &sim)?);
                        }
                        cos_map = Some(cos);
                    }
                    _ => {}
                }
            }
            if k == 5 {
                // Stack 6's gated output feeds the decoder too, so it is kept whole.
                x = match gates {
                    Gates::Slices(g, _) => ops::gate(&x, &g[k])?,
                    _ => uniform_gate(x, gates)?,
                };
                if let Some(r) = rb(&mut rng) {
                    x = ops::dropout(&x, drop, r)?;
                }
                stack6 = Some(x.clone());
                x = ops::max_pool2x2(&x)?;
            } else {
                x = match gates {
                    // The gate and the pool in one pass: the gated map is never stored.
                    Gates::Slices(g, _) => ops::gate_max_pool2x2(&x, &g[k])?,
                    _ => ops::max_pool2x2(&uniform_gate(x, gates)?)?,
                };
            }
            match k {
                2 => pool3 = Some(x.clone()),
                3 => pool4 = Some(x.clone()),
                _ => {}
            }
            if (2..=4).contains(&k) {
                if let Some(r) = rb(&mut rng) {
                    x = ops::dropout(&x, drop, r)?;
                }
            }
        }
        let missing = || ModelError::Invalid("encoder has fewer than 6 stacks".into());
        Ok(Encoded {
            sim_in,
            cosine: cos_map,
            pool3: pool3.ok_or_else(missing)?,
            pool4: pool4.ok_or_else(missing)?,
            stack6: stack6.ok_or_else(missing)?,
            pool6: x,
        })
    }

    /// The encoder's plain (ungated, eval-mode) output after each stack's pool, with the
    /// input pixels per cell of each: x `[B, C, H, W]` → `[(B, C_k, H_k, W_k), stride]` for
    /// stacks 1-6. What the compare path's "step 0" pools (the paper's features, compared
    /// over candidates, before any comparison training).
    pub fn encoder_features(&self, x: &Tensor) -> Result<Vec<(Tensor, usize)>, ModelError> {
        self.check_input(x)?;
        let alpha = self.cfg.preset.leaky_alpha;
        let mut h = x.clone();
        let mut out = Vec::with_capacity(self.stacks.len());
        for (k, convs) in self.stacks.iter().enumerate() {
            for c in convs {
                h = ops::conv3x3_lrelu(&h, &c.w, &c.b, alpha)?;
            }
            h = ops::max_pool2x2(&h)?;
            out.push((h.clone(), 2usize << k));
        }
        Ok(out)
    }

    /// Needle pass, no gates: x `[B, C, H, W]` (normalised input, see [`input_tensor`]) →
    /// needle vector `[B, V]`, L2-normalised then scaled per [`GateNorm`]. `rng` Some =
    /// training (dropout on), None = eval.
    pub fn needle_vector(&self, x: &Tensor, rng: Option<&mut Rng>) -> Result<Tensor, ModelError> {
        let b = self.check_input(x)?;
        let p = &self.cfg.preset;
        let alpha = p.leaky_alpha;
        let mut rng = rng;
        let enc = self.encode(x, &Gates::Off, rb(&mut rng))?;
        let proto = match (p.similarity, &enc.sim_in) {
            (Some(d), Some(f)) => Some(centre_pool(f, d)?),
            _ => None,
        };
        let mut h = enc.pool6;
        for c in &self.head {
            h = ops::leaky_relu(&ops::conv(&h, &c.w, &c.b, 0)?, alpha)?;
        }
        if let Some(r) = rb(&mut rng) {
            h = ops::dropout(&h, p.dropout, r)?;
        }
        let n = self.vector.len();
        for (i, c) in self.vector.iter().enumerate() {
            h = ops::conv(&h, &c.w, &c.b, 0)?;
            if i + 1 < n {
                h = ops::leaky_relu(&h, alpha)?;
            }
            if i + 2 == n {
                if let Some(r) = rb(&mut rng) {
                    h = ops::dropout(&h, p.dropout, r)?;
                }
            }
        }
        let v = self.scale_vector(&h.reshape((b, p.gate_len()))?)?;
        Ok(match proto {
            // Unit RMS like the gates, so Task 4's angle weighs both parts by their widths.
            Some(q) => {
                let w = q.dim(1)? as f64;
                Tensor::cat(&[v, l2_normalize(&q)?.affine(w.sqrt(), 0.0)?], 1)?
            }
            None => v,
        })
    }

    fn scale_vector(&self, v: &Tensor) -> candle_core::Result<Tensor> {
        let len = self.cfg.preset.gate_len();
        match self.cfg.preset.gate_norm {
            GateNorm::Code => l2_normalize(v)?.affine(len as f64, 0.0),
            GateNorm::UnitRms => l2_normalize(v)?.affine((len as f64).sqrt(), 0.0),
            GateNorm::PerStack => {
                let parts = self
                    .slices
                    .iter()
                    .map(|&(off, w)| {
                        l2_normalize(&v.narrow(1, off, w)?)?.affine((w as f64).sqrt(), 0.0)
                    })
                    .collect::<candle_core::Result<Vec<_>>>()?;
                Tensor::cat(&parts, 1)
            }
        }
    }

    /// The gate element that means "filter fully on" at this preset's scale: the RMS of a
    /// real needle vector's elements (√V for [`GateNorm::Code`], 1 otherwise). The code
    /// used 1/√V here, 4544× below its real gates.
    pub fn ungated_value(&self) -> f64 {
        match self.cfg.preset.gate_norm {
            GateNorm::Code => (self.cfg.preset.gate_len() as f64).sqrt(),
            GateNorm::UnitRms | GateNorm::PerStack => 1.0,
        }
    }

    fn gates(&self, gate: Option<&Tensor>, b: usize) -> Result<Gates, ModelError> {
        let Some(g) = gate else {
            return Ok(Gates::Uniform(self.ungated_value()));
        };
        let v = self.cfg.preset.vector_len();
        match g.dims() {
            &[gb, gv] if gv == v && (gb == b || gb == 1) => {}
            d => return invalid(format!("gate is {d:?}, expected [{b} or 1, {v}]")),
        }
        let slices = self
            .slices
            .iter()
            .map(|&(off, w)| g.narrow(1, off, w)?.contiguous())
            .collect::<candle_core::Result<Vec<_>>>()?;
        let p = &self.cfg.preset;
        let proto = match p.prototype_len() {
            0 => None,
            w => Some(g.narrow(1, p.gate_len(), w)?.contiguous()?),
        };
        Ok(Gates::Slices(slices, proto))
    }

    /// Raw (pre-min-max) belief logits of the gated pass: x `[B, C, H, W]`, gate `[B, V]`
    /// (or `[1, V]`, shared) or None for all filters on → `[B, 1, H, W]`. Without the
    /// similarity output mask, which only makes sense on the normalised map.
    pub fn segment_raw(
        &self,
        x: &Tensor,
        gate: Option<&Tensor>,
        rng: Option<&mut Rng>,
    ) -> Result<Tensor, ModelError> {
        Ok(self.decode(x, gate, rng)?.0)
    }

    /// [`Self::segment`] plus the similarity gate's raw cosine map `[B, 1, h, w]` at its
    /// stack's resolution (cells of [`Preset::similarity_cell`] input pixels; before the
    /// positive part is taken), the similarity loss's input. None without a similarity
    /// gate or without a gate (the ungated pass has no prototype).
    ///
    /// [`Preset::similarity_cell`]: super::preset::Preset::similarity_cell
    pub fn segment_with_cosine(
        &self,
        x: &Tensor,
        gate: Option<&Tensor>,
        rng: Option<&mut Rng>,
    ) -> Result<(Tensor, Option<Tensor>), ModelError> {
        let (raw, cos) = self.decode(x, gate, rng)?;
        Ok((self.belief(&raw, cos.as_ref())?, cos))
    }

    /// The belief map from decv4's belief logits and the pass's cosine map (Some only in a
    /// gated pass with the similarity gate).
    fn belief(&self, raw: &Tensor, cos: Option<&Tensor>) -> Result<Tensor, ModelError> {
        // The head has no sigmoid: decv4 is linear, and the per-image min-max is what makes
        // the map a [0, 1) probability-like score for every consumer (soft IoU, the pickup
        // centroid, the engine's threshold). So the similarity output mask goes after it:
        // a product of two values in [0, 1] stays in [0, 1], so soft IoU's intersection stays
        // within its union and the loss in [0, 1]. Before it, the min-max would undo the
        // mask: a masked zero among negative logits is not the minimum and would come out
        // mid-range. No renormalisation after: a map whose best cell the prototype matches
        // poorly is meant to stay low.
        let map = min_max_normalize(raw)?;
        let p = &self.cfg.preset;
        match cos {
            Some(c) if p.similarity_output => {
                let (_, _, h, w) = map.dims4()?;
                let mask = upsample_nearest(&c.relu()?, p.similarity_cell(), h, w)?;
                Ok((map * mask)?)
            }
            _ => Ok(map),
        }
    }

    fn decode(
        &self,
        x: &Tensor,
        gate: Option<&Tensor>,
        rng: Option<&mut Rng>,
    ) -> Result<(Tensor, Option<Tensor>), ModelError> {
        let b = self.check_input(x)?;
        let gates = self.gates(gate, b)?;
        let enc = self.encode(x, &gates, rng)?;
        let p = &self.cfg.preset;
        let sizes = p.stack_sizes();
        let d = transposed_same(&enc.stack6, &self.decv2, 2, sizes[4])?;
        let d = (d + &enc.pool4)?;
        let d = transposed_same(&d, &self.decv3, 2, sizes[3])?;
        let d = (d + &enc.pool3)?;
        let d = transposed_same(&d, &self.decv4, 8, sizes[0])?;
        Ok((d.narrow(1, BELIEF_CHANNEL, 1)?, enc.cosine))
    }

    /// Gated pass: x `[B, C, H, W]`, gate `[B, V]` (or `[1, V]`) or None for "all filters
    /// on" (Task 2's ungated map) → belief map `[B, 1, H, W]`, per image min-max normalised
    /// to [0, 1] (a constant map gives zeros, not NaN). With `Preset::similarity_output`
    /// and a gate, then times the positive cosine map, each cell spread over its
    /// [`Preset::similarity_cell`]² input pixels. Stacks 7-8 are not run.
    ///
    /// [`Preset::similarity_cell`]: super::preset::Preset::similarity_cell
    pub fn segment(
        &self,
        x: &Tensor,
        gate: Option<&Tensor>,
        rng: Option<&mut Rng>,
    ) -> Result<Tensor, ModelError> {
        Ok(self.segment_with_cosine(x, gate, rng)?.0)
    }
}

/// The gate of a pass without a needle: none (the needle pass) or one value for every filter.
fn uniform_gate(x: Tensor, gates: &Gates) -> candle_core::Result<Tensor> {
    match gates {
        Gates::Uniform(s) if *s != 1.0 => x.affine(*s, 0.0),
        _ => Ok(x),
    }
}

/// Nearest-neighbour upsampling of t `[B, C, h, w]` by k, cropped to `[B, C, H, W]`: the
/// SAME pools pad at the bottom and right, so cell (i, j) covers input rows i·k.. and
/// columns j·k.., and ⌈H/k⌉·k ≥ H overshoots only there.
fn upsample_nearest(t: &Tensor, k: usize, h: usize, w: usize) -> candle_core::Result<Tensor> {
    let (b, c, th, tw) = t.dims4()?;
    t.reshape((b, c, th, 1, tw, 1))?
        .broadcast_as((b, c, th, k, tw, k))?
        .reshape((b, c, th * k, tw * k))?
        .narrow(2, 0, h)?
        .narrow(3, 0, w)
}

/// The cosine similarity of x `[B, C, H, W]` to a prototype `[B or 1, C]` at every position,
/// `[B, 1, H, W]`, in [-1, 1]; its positive part is the similarity gate's map.
fn cosine(x: &Tensor, proto: &Tensor) -> candle_core::Result<Tensor> {
    // x carries the batch, so a shared `[1, C]` prototype broadcasts in the product.
    let q = l2_normalize(proto)?.reshape((proto.dim(0)?, x.dim(1)?, 1, 1))?;
    let n = (x.sqr()?.sum_keepdim(1)? + 1e-12)?.sqrt()?;
    let dot = x.broadcast_mul(&q)?.sum_keepdim(1)?;
    dot.broadcast_div(&n)
}

/// The needle's prototype: x `[B, C, H, W]` averaged with a centred Gaussian whose σ is half
/// of `diameter` × H (the part's circle in a needle cropped around it) → `[B, C]`.
fn centre_pool(x: &Tensor, diameter: f32) -> candle_core::Result<Tensor> {
    let (_, c, h, w) = x.dims4()?;
    let sigma = (diameter * h as f32 / 2.0).max(0.5);
    let (cy, cx) = (h as f32 / 2.0, w as f32 / 2.0);
    let mut wts = Vec::with_capacity(h * w);
    for i in 0..h {
        for j in 0..w {
            let (dy, dx) = (i as f32 + 0.5 - cy, j as f32 + 0.5 - cx);
            wts.push((-(dy * dy + dx * dx) / (2.0 * sigma * sigma)).exp());
        }
    }
    let total: f32 = wts.iter().sum();
    wts.iter_mut().for_each(|v| *v /= total);
    let k = Tensor::from_vec(wts, (1, 1, h, w), x.device())?.to_dtype(x.dtype())?;
    x.broadcast_mul(&k)?.sum((2, 3))?.reshape(((), c))
}

/// A TF-SAME transposed conv with kernel k = 2·stride to a given (H, W): candle's padding
/// (k − s)/2 gives s·in, and a smaller target (an odd skip) is cropped where TF would.
fn transposed_same(
    x: &Tensor,
    c: &Conv,
    stride: usize,
    (oh, ow): (usize, usize),
) -> Result<Tensor, ModelError> {
    let (_, _, ih, iw) = x.dims4()?;
    let (_, _, k, _) = c.w.dims4()?;
    let pad = (k - stride) / 2;
    let mut y = ops::conv_transpose(x, &c.w, &c.b, stride, pad)?;
    for (dim, i, o) in [(2, ih, oh), (3, iw, ow)] {
        if o > stride * i || o + stride <= stride * i {
            return invalid(format!(
                "decoder: {i} → {o} is not a stride-{stride} SAME transposed conv"
            ));
        }
        if o != stride * i {
            let total = (i - 1) * stride + k - o;
            y = y.narrow(dim, total / 2 - pad, o)?;
        }
    }
    Ok(y)
}

/// Pairs of standard normals by Box-Muller, both outputs used.
fn normals(rng: &mut Rng, n: usize, sigma: f32) -> Vec<f32> {
    let mut out = Vec::with_capacity(n + 1);
    while out.len() < n {
        let u1 = rng.f64().max(1e-300);
        let u2 = rng.f64();
        let r = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
        out.push((r * c) as f32 * sigma);
        out.push((r * s) as f32 * sigma);
    }
    out.truncate(n);
    out
}

/// He initialisation done right: weights ~ N(0, σ²) with σ = √(2/fan_in), biases 0, drawn
/// from `Rng::new(seed)` in sorted variable-name order, so init is reproducible.
///
/// fan_in: a conv `[Cout, Cin, kh, kw]` → kh·kw·Cin (the code forgot the kernel area); a
/// linear `[out, in]` → in; the decoder's transposed convs `[Cin, Cout, k, k]` (names under
/// `decoder.`) use k = 2·stride, so each output pixel sums Cin·(k/stride)² = 4·Cin inputs.
pub fn init_weights(varmap: &VarMap, seed: u64) -> Result<(), ModelError> {
    init_vars(varmap, seed, |name, dims, rng| {
        let n = dims.iter().product();
        if name.ends_with(".bias") {
            return Ok(vec![0.0; n]);
        }
        let fan = match dims {
            [cin, _, _, _] if name.starts_with("decoder.") => 4 * cin,
            _ => fan_in_of(name, dims)?,
        };
        Ok(normals(rng, n, (2.0 / fan as f64).sqrt() as f32))
    })
}

/// Input normalisation, in one place: rgb u8 HWC (`h·w·3`) and optional depth f32 (HW,
/// already stretched to 0..255) → `[1, C, H, W]`: (x − [`MEAN_PIXEL`]) / [`INPUT_SCALE`].
/// RGB-D needs depth; RGB ignores it.
pub fn input_tensor(
    rgb: &[u8],
    depth: Option<&[f32]>,
    width: usize,
    height: usize,
    channels: Channels,
    device: &Device,
) -> Result<Tensor, ModelError> {
    let n = width * height;
    if n == 0 || rgb.len() != 3 * n {
        return invalid(format!(
            "rgb has {} bytes, expected {width}x{height}x3 = {}",
            rgb.len(),
            3 * n
        ));
    }
    let c = channels.in_channels();
    let mut out = vec![0f32; c * n];
    for (i, px) in rgb.chunks_exact(3).enumerate() {
        for ch in 0..3 {
            out[ch * n + i] = (px[ch] as f32 - MEAN_PIXEL[ch]) / INPUT_SCALE;
        }
    }
    if channels == Channels::Rgbd {
        let Some(d) = depth else {
            return invalid("rgbd input needs a depth channel");
        };
        if d.len() != n {
            return invalid(format!("depth has {} values, expected {n}", d.len()));
        }
        if d.iter().any(|v| !v.is_finite()) {
            return invalid("depth contains NaN or Inf");
        }
        for (o, &v) in out[3 * n..].iter_mut().zip(d) {
            *o = (v - MEAN_PIXEL[3]) / INPUT_SCALE;
        }
    }
    Ok(Tensor::from_vec(out, (1, c, height, width), device)?.to_dtype(DType::F32)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::losses::soft_iou_loss;
    use crate::model::preset::Preset;
    use crate::model::test_util::{uniform, vec_f64};
    use crate::model::weights::parameter_count;

    fn build(preset: Preset, channels: Channels, seed: u64) -> (VarMap, OneShotNet) {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let cfg = ModelConfig { preset, channels };
        let net = OneShotNet::new(&cfg, vb).unwrap();
        init_weights(&vm, seed).unwrap();
        (vm, net)
    }

    fn input(p: &Preset, c: Channels, b: usize, seed: u64) -> Tensor {
        uniform(
            &[b, c.in_channels(), p.input_height, p.input_width],
            -2.0,
            2.0,
            seed,
            DType::F32,
        )
    }

    #[test]
    fn paper_preset_builds_with_the_codes_parameter_count() {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let cfg = ModelConfig {
            preset: Preset::paper(),
            channels: Channels::Rgbd,
        };
        OneShotNet::new(&cfg, vb).unwrap();
        assert_eq!(parameter_count(&vm), 322_577_090);
        assert_eq!(cfg.preset.parameter_count(Channels::Rgbd), 322_577_090);
        let d = vm.data().lock().unwrap();
        assert_eq!(d["stack7.conv0.weight"].dims(), &[4096, 2048, 3, 4]);
        assert_eq!(d["decoder.decv4.weight"].dims(), &[256, 2, 16, 16]);
        assert_eq!(d["stack8.conv2.weight"].dims(), &[4544, 4544, 1, 1]);
    }

    #[test]
    fn every_preset_counts_what_it_builds_and_forward_shapes_hold() {
        for (preset, batches) in [(Preset::tiny(), [1, 6]), (Preset::cpu(), [1, 6])] {
            for ch in [Channels::Rgb, Channels::Rgbd] {
                let (vm, net) = build(preset.clone(), ch, 1);
                assert_eq!(
                    parameter_count(&vm),
                    preset.parameter_count(ch),
                    "{}",
                    preset.name
                );
                for b in batches {
                    let x = input(&preset, ch, b, 2);
                    let v = net.needle_vector(&x, None).unwrap();
                    assert_eq!(v.dims(), &[b, preset.vector_len()]);
                    let y = net.segment(&x, Some(&v), None).unwrap();
                    assert_eq!(y.dims(), &[b, 1, preset.input_height, preset.input_width]);
                    let u = net.segment(&x, None, None).unwrap();
                    assert_eq!(u.dims(), y.dims());
                    let yv = vec_f64(&y);
                    assert!(yv.iter().all(|v| (0.0..=1.0).contains(v)));
                }
            }
        }
        // The cpu count is the 5.06 M of original-code.md §7 at 1/8 (its head at 128x96 is
        // 2x2 instead of 3x4, hence fewer).
        let n = Preset::cpu().parameter_count(Channels::Rgbd);
        assert!((3_000_000..5_100_000).contains(&n), "{n}");
    }

    #[test]
    fn cosine_and_centre_pool_match_hand_values() {
        let d = Device::Cpu;
        // x: 2 channels at 1x3; positions (1,0), (1,1), (-1,0).
        let x = Tensor::from_vec(vec![1f32, 1., -1., 0., 1., 0.], (1, 2, 1, 3), &d).unwrap();
        let q = Tensor::from_vec(vec![2f32, 0.], (1, 2), &d).unwrap();
        let m = vec_f64(&cosine(&x, &q).unwrap());
        let r = std::f64::consts::FRAC_1_SQRT_2;
        for (got, want) in m.iter().zip([1.0, r, -1.0]) {
            assert!((got - want).abs() < 1e-6, "{m:?}");
        }
        // A shared prototype broadcasts over the batch.
        let x2 = Tensor::cat(&[&x, &x], 0).unwrap();
        assert_eq!(cosine(&x2, &q).unwrap().dims(), &[2, 1, 1, 3]);
        // The centre pool is a weighted mean (constant in, constant out) that favours the
        // centre: a bump at the centre outweighs the same bump in a corner.
        let c = Tensor::full(3f32, (1, 4, 6, 8), &d).unwrap();
        let pooled = vec_f64(&centre_pool(&c, 0.3).unwrap());
        assert!(pooled.iter().all(|v| (v - 3.0).abs() < 1e-5), "{pooled:?}");
        let bump = |i: usize, j: usize| {
            let mut v = vec![0f32; 48];
            v[i * 8 + j] = 1.0;
            Tensor::from_vec(v, (1, 1, 6, 8), &d).unwrap()
        };
        let mid = vec_f64(&centre_pool(&bump(3, 4), 0.3).unwrap())[0];
        let corner = vec_f64(&centre_pool(&bump(0, 0), 0.3).unwrap())[0];
        assert!(mid > 20.0 * corner, "{mid} {corner}");
    }

    #[test]
    fn the_similarity_gate_makes_the_map_follow_the_prototype() {
        // Stack 4 (the default, width 32 at tiny) and stack 2 (width 4).
        for (stack, pw) in [(4, 32), (2, 4)] {
            let mut p = Preset::tiny();
            p.similarity = Some(1.0 / 3.0);
            p.similarity_stack = stack;
            assert!(p.validate().is_ok());
            let (_, net) = build(p.clone(), Channels::Rgb, 5);
            // The stack's width joins the gates in the needle vector.
            let v_len = 142 + pw;
            assert_eq!(p.vector_len(), v_len);
            let x = input(&p, Channels::Rgb, 2, 6);
            let v = net
                .needle_vector(&input(&p, Channels::Rgb, 2, 7), None)
                .unwrap();
            assert_eq!(v.dims(), &[2, v_len]);
            // The prototype part has unit RMS, like the gates.
            for row in vec_f64(&v).chunks(v_len) {
                let n: f64 = row[142..].iter().map(|e| e * e).sum();
                assert!((n - pw as f64).abs() < 1e-3, "{n}");
            }
            let with = |f: &dyn Fn(usize) -> f64| {
                let mut g = vec_f64(&v);
                for row in g.chunks_mut(v_len) {
                    row[142..]
                        .iter_mut()
                        .enumerate()
                        .for_each(|(i, e)| *e = f(i));
                }
                Tensor::from_vec(
                    g.iter().map(|&e| e as f32).collect(),
                    (2, v_len),
                    &Device::Cpu,
                )
                .unwrap()
            };
            let maxdiff = |a: &[f64], b: &[f64]| {
                a.iter()
                    .zip(b)
                    .map(|(u, w)| (u - w).abs())
                    .fold(0.0, f64::max)
            };
            let open = vec_f64(&net.segment_raw(&x, Some(&v), None).unwrap());
            // Same gates, another prototype: another map.
            let other = with(&|i| if i % 2 == 0 { 1.0 } else { -1.0 });
            let moved = vec_f64(&net.segment_raw(&x, Some(&other), None).unwrap());
            let diff = maxdiff(&open, &moved);
            assert!(
                diff > 1e-3,
                "stack {stack}: the prototype must move the map: {diff}"
            );
            // A prototype no haystack position resembles (negative where the leaky-ReLU
            // features are positive) closes the gate: every haystack gives the same map.
            let closed = with(&|_| -1.0);
            let a = vec_f64(&net.segment_raw(&x, Some(&closed), None).unwrap());
            let x2 = input(&p, Channels::Rgb, 2, 99);
            let b = vec_f64(&net.segment_raw(&x2, Some(&closed), None).unwrap());
            let gap = maxdiff(&a, &b);
            assert!(
                gap < 1e-2,
                "stack {stack}: a closed gate lets the haystack through: {gap}"
            );
            // The ungated pass (Task 2, the baseline) has no similarity gate.
            let u = net.segment_raw(&x, None, None).unwrap();
            assert_eq!(u.dims(), &[2, 1, p.input_height, p.input_width]);
        }
        let mut p = Preset::tiny();
        p.similarity = Some(0.5);
        p.similarity_stack = 5;
        assert!(p.validate().is_err());
        p.similarity_stack = 4;
        p.similarity = Some(0.0);
        assert!(p.validate().is_err());
    }

    /// The similarity loss reaches the encoder through the haystack pass (the needle
    /// vector is detached here), and Adam steps on it lower it.
    #[test]
    fn the_similarity_loss_trains_the_haystack_encoder() {
        use crate::model::losses::similarity_loss;
        use candle_nn::{AdamW, Optimizer, ParamsAdamW};
        let mut p = Preset::tiny();
        p.similarity = Some(1.0 / 3.0);
        p.similarity_loss = Some(1.0);
        p.validate().unwrap();
        let (vm, net) = build(p.clone(), Channels::Rgb, 21);
        let needle = input(&p, Channels::Rgb, 2, 22);
        let hay = input(&p, Channels::Rgb, 2, 23);
        let (h, w) = (p.input_height, p.input_width);
        // Discs large enough to cover whole 8x8 cells at stack 4.
        let mut t = vec![0f32; 2 * h * w];
        for (i, e) in t.iter_mut().enumerate() {
            let (y, x) = ((i / w) % h, i % w);
            let cx = if i < h * w { 20.0 } else { 44.0 };
            if (x as f32 - cx).powi(2) + (y as f32 - 24.0).powi(2) < 144.0 {
                *e = 1.0;
            }
        }
        let target = Tensor::from_vec(t, (2, 1, h, w), &Device::Cpu).unwrap();
        let cell = p.similarity_cell();
        assert_eq!(cell, 8);
        let loss = |rng: Option<&mut Rng>| {
            let v = net.needle_vector(&needle, None).unwrap().detach();
            let (map, cos) = net.segment_with_cosine(&hay, Some(&v), rng).unwrap();
            assert_eq!(map.dims(), &[2, 1, h, w]);
            let cos = cos.expect("the gated pass returns its cosine map");
            assert_eq!(cos.dims(), &[2, 1, h / cell, w / cell]);
            similarity_loss(&cos, &target, cell).unwrap()
        };
        // The map is the one `segment` gives; the ungated pass has no cosine map.
        let v = net.needle_vector(&needle, None).unwrap();
        let (map, _) = net.segment_with_cosine(&hay, Some(&v), None).unwrap();
        assert_eq!(
            vec_f64(&map),
            vec_f64(&net.segment(&hay, Some(&v), None).unwrap())
        );
        assert!(net
            .segment_with_cosine(&hay, None, None)
            .unwrap()
            .1
            .is_none());

        let grads = loss(None).backward().unwrap();
        let data = vm.data().lock().unwrap();
        for n in ["stack1.conv0.weight", "stack4.conv3.weight"] {
            let g = grads
                .get(data[n].as_tensor())
                .map(vec_f64)
                .unwrap_or_default();
            assert!(g.iter().any(|v| v.abs() > 0.0), "no gradient reaches {n}");
        }
        // Nothing after the gate's stack is in the loss.
        assert!(grads.get(data["stack5.conv0.weight"].as_tensor()).is_none());
        drop(data);

        let mut opt = AdamW::new(
            vm.all_vars(),
            ParamsAdamW {
                lr: 1e-3,
                weight_decay: 0.0,
                ..Default::default()
            },
        )
        .unwrap();
        let before = loss(None).to_scalar::<f32>().unwrap();
        let mut rng = Rng::new(2);
        for _ in 0..40 {
            opt.backward_step(&loss(Some(&mut rng))).unwrap();
        }
        let after = loss(None).to_scalar::<f32>().unwrap();
        assert!(after < before - 0.1, "{before} → {after}");
    }

    /// Two nets with the same weights at the similarity gate's `stack`, without and with
    /// the similarity output mask, at an input size its cells do not divide (50x37), a
    /// haystack batch and a needle vector for it.
    fn similarity_output_pair(stack: usize) -> (Preset, OneShotNet, OneShotNet, Tensor, Tensor) {
        let mut p = Preset::tiny();
        (p.input_width, p.input_height) = (50, 37);
        p.similarity = Some(1.0 / 3.0);
        p.similarity_stack = stack;
        let (_, plain) = build(p.clone(), Channels::Rgb, 31);
        p.similarity_output = true;
        let (_, masked) = build(p.clone(), Channels::Rgb, 31);
        let x = input(&p, Channels::Rgb, 2, 32);
        let v = plain
            .needle_vector(&input(&p, Channels::Rgb, 2, 33), None)
            .unwrap();
        (p, plain, masked, x, v)
    }

    /// `--similarity-output`: the gated map is exactly the plain one times the positive
    /// cosine spread over its cells (cropped where they overhang the map).
    #[test]
    fn the_similarity_output_multiplies_the_gated_map_by_the_upsampled_cosine() {
        let (mut negative, mut positive) = (false, false);
        for stack in [4, 2, 1] {
            let (p, plain, masked, x, v) = similarity_output_pair(stack);
            let (h, w, k) = (p.input_height, p.input_width, p.similarity_cell());
            // Another prototype of mixed signs, so that some cells' cosines are negative.
            let g = p.gate_len();
            let mut mixed = vec_f64(&v);
            for (i, e) in mixed.iter_mut().enumerate() {
                if i % v.dim(1).unwrap() >= g {
                    *e = if i % 3 == 0 { 1.0 } else { -1.0 };
                }
            }
            let mixed = Tensor::from_vec(
                mixed.iter().map(|&e| e as f32).collect(),
                v.dims(),
                &Device::Cpu,
            )
            .unwrap();
            for gate in [&v, &mixed] {
                let (old, cos) = plain.segment_with_cosine(&x, Some(gate), None).unwrap();
                let (old, cos) = (vec_f64(&old), vec_f64(&cos.unwrap()));
                let (ch, cw) = (h.div_ceil(k), w.div_ceil(k));
                assert_eq!(cos.len(), 2 * ch * cw);
                let want: Vec<f64> = (0..2 * h * w)
                    .map(|i| {
                        let (b, y, xx) = (i / (h * w), (i / w) % h, i % w);
                        let c = cos[b * ch * cw + (y / k) * cw + xx / k];
                        negative |= c < 0.0;
                        positive |= c > 0.0 && c < 0.999;
                        old[i] * c.max(0.0)
                    })
                    .collect();
                let got = vec_f64(&masked.segment(&x, Some(gate), None).unwrap());
                assert_eq!(got.len(), want.len());
                for (a, b) in got.iter().zip(&want) {
                    assert!((a - b).abs() <= 1e-6, "stack {stack}: {a} vs {b}");
                }
                assert!(got.iter().all(|e| (0.0..=1.0).contains(e)));
                assert_ne!(got, old, "stack {stack}: the mask must change the map");
                // Task 1's map (with the cosine map) is the same masked map.
                let (t1, _) = masked.segment_with_cosine(&x, Some(gate), None).unwrap();
                assert_eq!(vec_f64(&t1), got);
            }
            // The raw logits are the decoder's, unmasked.
            assert_eq!(
                vec_f64(&masked.segment_raw(&x, Some(&v), None).unwrap()),
                vec_f64(&plain.segment_raw(&x, Some(&v), None).unwrap())
            );
        }
        assert!(negative && positive, "the cosines must exercise the relu");
    }

    /// The ungated pass (Task 2, the needle-agnostic baseline) has no prototype, so the
    /// similarity output leaves it as it was.
    #[test]
    fn the_similarity_output_leaves_the_ungated_map_alone() {
        for stack in [4, 1] {
            let (_, plain, masked, x, _) = similarity_output_pair(stack);
            let (u, cos) = masked.segment_with_cosine(&x, None, None).unwrap();
            assert!(cos.is_none());
            assert_eq!(
                vec_f64(&u),
                vec_f64(&plain.segment(&x, None, None).unwrap())
            );
            assert_eq!(
                vec_f64(&masked.segment(&x, None, None).unwrap()),
                vec_f64(&u)
            );
        }
    }

    #[test]
    fn needle_vector_is_scaled_per_gate_norm() {
        for (norm, want) in [
            (GateNorm::Code, 142.0f64),
            (GateNorm::UnitRms, 142f64.sqrt()),
            (GateNorm::PerStack, 142f64.sqrt()),
        ] {
            let mut p = Preset::tiny();
            p.gate_norm = norm;
            let (_, net) = build(p.clone(), Channels::Rgb, 3);
            let v = net
                .needle_vector(&input(&p, Channels::Rgb, 2, 4), None)
                .unwrap();
            let vv = vec_f64(&v);
            for row in vv.chunks(142) {
                let n = row.iter().map(|x| x * x).sum::<f64>().sqrt();
                assert!((n - want).abs() < 1e-3 * want, "{norm:?} {n}");
                if norm == GateNorm::PerStack {
                    let s6: f64 = row[78..].iter().map(|x| x * x).sum();
                    assert!((s6 - 64.0).abs() < 1e-3, "{s6}");
                }
            }
        }
    }

    #[test]
    fn a_zero_gate_silences_its_filter_and_ones_equal_ungated() {
        let p = Preset::tiny();
        let (mut vm, net) = build(p.clone(), Channels::Rgb, 5);
        let x = input(&p, Channels::Rgb, 2, 6);
        let v = net
            .needle_vector(&input(&p, Channels::Rgb, 2, 7), None)
            .unwrap();
        // Zero the gate of filter 3 of stack 6 (its slice starts at 78).
        let mut g = vec_f64(&v);
        for row in g.chunks_mut(142) {
            row[78 + 3] = 0.0;
        }
        let g0 = Tensor::from_vec(
            g.iter().map(|&x| x as f32).collect(),
            (2, 142),
            &Device::Cpu,
        )
        .unwrap();
        let before = vec_f64(&net.segment_raw(&x, Some(&g0), None).unwrap());
        let before_open = vec_f64(&net.segment_raw(&x, Some(&v), None).unwrap());
        // Perturb that filter's weights and bias (stack 6's last conv, output channel 3).
        let (w, bias) = {
            let d = vm.data().lock().unwrap();
            (
                d["stack6.conv1.weight"].as_tensor().clone(),
                d["stack6.conv1.bias"].as_tensor().clone(),
            )
        };
        let mut wv = vec_f64(&w);
        let per = wv.len() / 64;
        for e in &mut wv[3 * per..4 * per] {
            *e += 0.5;
        }
        let mut bv = vec_f64(&bias);
        bv[3] = 3.0;
        vm.set_one(
            "stack6.conv1.weight",
            Tensor::from_vec(
                wv.iter().map(|&x| x as f32).collect(),
                w.dims(),
                &Device::Cpu,
            )
            .unwrap(),
        )
        .unwrap();
        vm.set_one(
            "stack6.conv1.bias",
            Tensor::from_vec(bv.iter().map(|&x| x as f32).collect(), 64, &Device::Cpu).unwrap(),
        )
        .unwrap();
        let after = vec_f64(&net.segment_raw(&x, Some(&g0), None).unwrap());
        let after_open = vec_f64(&net.segment_raw(&x, Some(&v), None).unwrap());
        let diff = |a: &[f64], b: &[f64]| {
            a.iter()
                .zip(b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f64::max)
        };
        assert!(
            diff(&before, &after) < 1e-5,
            "gated-off filter still contributes"
        );
        assert!(
            diff(&before_open, &after_open) > 1e-3,
            "an open filter must contribute"
        );

        // A whole zero slice at stack 3 cuts the haystack off: stacks 4-6 and both skips
        // then see only biases, so two different haystacks give the same map.
        let mut g = vec_f64(&v);
        for row in g.chunks_mut(142) {
            row[6..14].iter_mut().for_each(|e| *e = 0.0);
        }
        let gz = Tensor::from_vec(
            g.iter().map(|&x| x as f32).collect(),
            (2, 142),
            &Device::Cpu,
        )
        .unwrap();
        let a = vec_f64(&net.segment_raw(&x, Some(&gz), None).unwrap());
        let b = vec_f64(
            &net.segment_raw(&input(&p, Channels::Rgb, 2, 99), Some(&gz), None)
                .unwrap(),
        );
        assert!(diff(&a, &b) < 1e-6);
        let a = vec_f64(&net.segment_raw(&x, Some(&v), None).unwrap());
        let b = vec_f64(
            &net.segment_raw(&input(&p, Channels::Rgb, 2, 99), Some(&v), None)
                .unwrap(),
        );
        assert!(diff(&a, &b) > 1e-3);

        // UnitRms: "all filters on" is a gate of ones.
        let ones = Tensor::ones((1, 142), DType::F32, &Device::Cpu).unwrap();
        let a = vec_f64(&net.segment_raw(&x, Some(&ones), None).unwrap());
        let b = vec_f64(&net.segment_raw(&x, None, None).unwrap());
        assert!(diff(&a, &b) < 1e-6);
        // The needle pass has no gate: its vector depends on the needle image alone.
        let v1 = vec_f64(&net.needle_vector(&x, None).unwrap());
        let v2 = vec_f64(&net.needle_vector(&x, None).unwrap());
        assert_eq!(v1, v2);
    }

    #[test]
    fn bad_shapes_are_errors_not_panics() {
        let p = Preset::tiny();
        let (_, net) = build(p.clone(), Channels::Rgb, 1);
        let x = input(&p, Channels::Rgbd, 1, 1);
        assert!(net.needle_vector(&x, None).is_err());
        let x = input(&p, Channels::Rgb, 2, 1);
        let g = Tensor::ones((2, 141), DType::F32, &Device::Cpu).unwrap();
        let e = net.segment(&x, Some(&g), None).unwrap_err().to_string();
        assert!(e.contains("gate"), "{e}");
        let g = Tensor::ones((3, 142), DType::F32, &Device::Cpu).unwrap();
        assert!(net.segment(&x, Some(&g), None).is_err());
        let mut bad = Preset::tiny();
        bad.head = vec![4];
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        assert!(OneShotNet::new(
            &ModelConfig {
                preset: bad,
                channels: Channels::Rgb
            },
            vb
        )
        .is_err());
    }

    #[test]
    fn odd_sizes_decode_to_input_size() {
        for (w, h) in [(100, 75), (72, 40), (33, 17)] {
            let p = Preset::scaled("odd", 1.0 / 32.0, w, h);
            let (_, net) = build(p.clone(), Channels::Rgb, 1);
            let x = input(&p, Channels::Rgb, 1, 1);
            let v = net.needle_vector(&x, None).unwrap();
            assert_eq!(
                net.segment(&x, Some(&v), None).unwrap().dims(),
                &[1, 1, h, w]
            );
        }
    }

    #[test]
    fn init_is_reproducible_and_he_scaled() {
        let p = Preset::tiny();
        let (a, _) = build(p.clone(), Channels::Rgbd, 42);
        let (b, _) = build(p.clone(), Channels::Rgbd, 42);
        let (c, _) = build(p, Channels::Rgbd, 43);
        let get = |vm: &VarMap, n: &str| vec_f64(vm.data().lock().unwrap()[n].as_tensor());
        for n in [
            "stack1.conv0.weight",
            "decoder.decv4.weight",
            "stack8.conv2.weight",
        ] {
            assert_eq!(get(&a, n), get(&b, n));
            assert_ne!(get(&a, n), get(&c, n));
        }
        assert!(get(&a, "stack3.conv1.bias").iter().all(|&x| x == 0.0));
        let vm = VarMap::new();
        let cfg = ModelConfig {
            preset: Preset::cpu(),
            channels: Channels::Rgbd,
        };
        OneShotNet::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
        init_weights(&vm, 7).unwrap();
        let sd = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
        // stack4.conv3: [128, 64, 3, 3], fan_in 576.
        let s = sd(&get(&vm, "stack4.conv3.weight"));
        assert!((s / (2.0f64 / 576.0).sqrt() - 1.0).abs() < 0.03, "{s}");
        // decv2: [256, 128, 4, 4], fan 4·256.
        let s = sd(&get(&vm, "decoder.decv2.weight"));
        assert!((s / (2.0f64 / 1024.0).sqrt() - 1.0).abs() < 0.03, "{s}");
    }

    #[test]
    fn input_tensor_normalises_in_chw_order() {
        let rgb = [10u8, 20, 30, 200, 210, 220];
        let depth = [100.0f32, 255.0];
        let t = input_tensor(&rgb, Some(&depth), 2, 1, Channels::Rgbd, &Device::Cpu).unwrap();
        assert_eq!(t.dims(), &[1, 4, 1, 2]);
        let v = vec_f64(&t);
        let want = [
            (10.0 - 120.428_17) / 64.0,
            (200.0 - 120.428_17) / 64.0,
            (20.0 - 121.605_78) / 64.0,
            (210.0 - 121.605_78) / 64.0,
            (30.0 - 118.147_62) / 64.0,
            (220.0 - 118.147_62) / 64.0,
            (100.0 - 172.405_24) / 64.0,
            (255.0 - 172.405_24) / 64.0,
        ];
        for (a, b) in v.iter().zip(want) {
            assert!((a - b).abs() < 1e-5);
        }
        let t = input_tensor(&rgb, None, 2, 1, Channels::Rgb, &Device::Cpu).unwrap();
        assert_eq!(t.dims(), &[1, 3, 1, 2]);
        assert!(input_tensor(&rgb, None, 2, 1, Channels::Rgbd, &Device::Cpu).is_err());
        assert!(input_tensor(&rgb[..5], None, 2, 1, Channels::Rgb, &Device::Cpu).is_err());
    }

    #[test]
    fn dropout_only_in_training_and_reproducible() {
        let p = Preset::tiny();
        let (_, net) = build(p.clone(), Channels::Rgb, 1);
        let x = input(&p, Channels::Rgb, 2, 3);
        let e1 = vec_f64(&net.needle_vector(&x, None).unwrap());
        let e2 = vec_f64(&net.needle_vector(&x, None).unwrap());
        assert_eq!(e1, e2);
        let t1 = vec_f64(&net.needle_vector(&x, Some(&mut Rng::new(5))).unwrap());
        let t2 = vec_f64(&net.needle_vector(&x, Some(&mut Rng::new(5))).unwrap());
        assert_eq!(t1, t2);
        assert_ne!(t1, e1);
    }

    /// A few dozen Adam steps on one fixed pair reduce the Task-1 soft IoU loss.
    #[test]
    fn tiny_learns_task1_on_a_fixed_pair() {
        use candle_nn::{AdamW, Optimizer, ParamsAdamW};
        let p = Preset::tiny();
        let (vm, net) = build(p.clone(), Channels::Rgb, 11);
        let needle = input(&p, Channels::Rgb, 2, 12);
        let hay = input(&p, Channels::Rgb, 2, 13);
        let (h, w) = (p.input_height, p.input_width);
        let mut t = vec![0f32; 2 * h * w];
        for (i, e) in t.iter_mut().enumerate() {
            let (y, x) = ((i / w) % h, i % w);
            let cx = if i < h * w { 20.0 } else { 44.0 };
            if (x as f32 - cx).powi(2) + (y as f32 - 24.0).powi(2) < 64.0 {
                *e = 1.0;
            }
        }
        let target = Tensor::from_vec(t, (2, 1, h, w), &Device::Cpu).unwrap();
        let mut opt = AdamW::new(
            vm.all_vars(),
            ParamsAdamW {
                lr: 3e-3,
                weight_decay: 0.0,
                ..Default::default()
            },
        )
        .unwrap();
        let mut rng = Rng::new(1);
        let mut losses = vec![];
        for _ in 0..40 {
            let v = net.needle_vector(&needle, Some(&mut rng)).unwrap();
            let y = net.segment(&hay, Some(&v), Some(&mut rng)).unwrap();
            let loss = soft_iou_loss(&y, &target).unwrap();
            losses.push(loss.to_scalar::<f32>().unwrap());
            opt.backward_step(&loss).unwrap();
        }
        // (How long a step takes is the benchmarks' business, not a unit test's.)
        let first = losses[..3].iter().sum::<f32>() / 3.0;
        let last = losses[losses.len() - 3..].iter().sum::<f32>() / 3.0;
        assert!(last < first - 0.02, "{losses:?}");
    }

    /// Forward + backward of one full training step (needle pass, gated haystack, gated
    /// needle, ungated haystack; batch 6). `cargo test --release --lib step_times -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn step_times() {
        let cases = [
            Preset::tiny(),
            Preset::scaled("1/8 128x96", 1.0 / 8.0, 128, 96),
            Preset::scaled("1/16 128x96", 1.0 / 16.0, 128, 96),
            Preset::scaled("1/8 256x192", 1.0 / 8.0, 256, 192),
        ];
        for p in cases {
            let (vm, net) = build(p.clone(), Channels::Rgbd, 1);
            let needle = input(&p, Channels::Rgbd, 6, 2);
            let hay = input(&p, Channels::Rgbd, 6, 3);
            let target = uniform(
                &[6, 1, p.input_height, p.input_width],
                0.0,
                1.0,
                4,
                DType::F32,
            )
            .ge(0.8)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap();
            let mut rng = Rng::new(1);
            let vars = vm.all_vars();
            let mut times = vec![];
            for _ in 0..3 {
                let t0 = std::time::Instant::now();
                let v = net.needle_vector(&needle, Some(&mut rng)).unwrap();
                let l1 = soft_iou_loss(
                    &net.segment(&hay, Some(&v), Some(&mut rng)).unwrap(),
                    &target,
                )
                .unwrap();
                let l3 = soft_iou_loss(
                    &net.segment(&needle, Some(&v), Some(&mut rng)).unwrap(),
                    &target,
                )
                .unwrap();
                let l2 = soft_iou_loss(&net.segment(&hay, None, Some(&mut rng)).unwrap(), &target)
                    .unwrap();
                let fwd = t0.elapsed().as_secs_f64();
                let g = (l1 + l2 + l3).unwrap().backward().unwrap();
                assert!(g.get(vars[0].as_tensor()).is_some());
                times.push((fwd, t0.elapsed().as_secs_f64()));
            }
            let (f, t) = times[1..]
                .iter()
                .fold((0.0, 0.0), |a, b| (a.0 + b.0 / 2.0, a.1 + b.1 / 2.0));
            println!(
                "{:>12}: {:>9} params, forward {:.3} s, forward+backward {:.3} s per step",
                p.name,
                p.parameter_count(Channels::Rgbd),
                f,
                t
            );
        }
    }
}
