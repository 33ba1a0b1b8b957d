//! Presets: the network's layer table and training hyperparameters as data (serde), stored
//! with every checkpoint so that a model is rebuilt exactly as it was trained.
//!
//! `paper` is the authors' code's exact layer table (reference/original-code.md §2);
//! `cpu` and `tiny` are the same table with every width scaled by a multiplier and a smaller
//! input, so a preset other than `paper` is a choice of (multiplier, resolution).

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use super::{invalid, ModelError};

/// The code's encoder table: conv output widths of the six gated stacks.
const PAPER_STACKS: [&[usize]; 6] = [
    &[64, 64],
    &[128, 128],
    &[256, 256, 256, 256],
    &[512, 512, 512, 1024],
    &[1024, 1024, 1024, 1024],
    &[2048, 2048],
];
const PAPER_HEAD: [usize; 2] = [4096, 4096];
const PAPER_DECODER: [usize; 2] = [1024, 256];
const PAPER_VECTOR_CONVS: usize = 3;

/// The provisional `cpu` preset, in ONE place: width multiplier and input size. The lead
/// picks the final values by measurement (training time for 4000 iterations on 2 cores and
/// how well it learns); 1/8 at 128x96 is what the reference reproduction used.
pub const CPU_WIDTH: f64 = 1.0 / 8.0;
pub const CPU_INPUT: (usize, usize) = (128, 96);
/// Adam learning rate of the scaled-down presets (the reference reproduction's).
pub const CPU_LR: f64 = 3e-4;

/// The `tiny` preset, for tests: six stacks still, head kernel 1x1 (pool6 is 1x1 at 64x48).
pub const TINY_WIDTH: f64 = 1.0 / 32.0;
pub const TINY_INPUT: (usize, usize) = (64, 48);

/// How the needle vector is scaled after L2 normalisation, which sets the gates' magnitude.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GateNorm {
    /// ‖v‖ = V, as the code: elements ≈ √V (≈67 at full width), and the scale compounds
    /// over the six gated stacks (method-notes: the output then ignores the needle).
    Code,
    /// ‖v‖ = √V: elements of unit RMS.
    UnitRms,
    /// Each stack's slice normalised on its own to unit RMS (‖slice‖ = √width).
    PerStack,
}

impl FromStr for GateNorm {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Self, ModelError> {
        match s.to_ascii_lowercase().replace('-', "_").as_str() {
            "code" => Ok(GateNorm::Code),
            "unit_rms" => Ok(GateNorm::UnitRms),
            "per_stack" => Ok(GateNorm::PerStack),
            _ => invalid(format!(
                "unknown gate norm '{s}', expected code, unit_rms or per_stack"
            )),
        }
    }
}

impl fmt::Display for GateNorm {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            GateNorm::Code => "code",
            GateNorm::UnitRms => "unit_rms",
            GateNorm::PerStack => "per_stack",
        })
    }
}

/// Input channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Channels {
    Rgb,
    Rgbd,
}

impl Channels {
    pub fn in_channels(self) -> usize {
        match self {
            Channels::Rgb => 3,
            Channels::Rgbd => 4,
        }
    }
}

impl FromStr for Channels {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Self, ModelError> {
        match s.to_ascii_lowercase().as_str() {
            "rgb" => Ok(Channels::Rgb),
            "rgbd" => Ok(Channels::Rgbd),
            _ => invalid(format!("unknown channels '{s}', expected rgb or rgbd")),
        }
    }
}

impl fmt::Display for Channels {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Channels::Rgb => "rgb",
            Channels::Rgbd => "rgbd",
        })
    }
}

/// Everything needed to build a network: the preset and the input channels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    pub preset: Preset,
    pub channels: Channels,
}

/// A layer table plus the hyperparameters that go with it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Preset {
    pub name: String,
    pub input_width: usize,
    pub input_height: usize,
    /// Conv output widths of each of the 6 gated stacks; a stack's gate slice is as wide as
    /// its last conv.
    pub stacks: Vec<Vec<usize>>,
    /// `[conp7_0, conv7_1]` widths; conp7_0 is VALID with a kernel of pool6's size.
    pub head: Vec<usize>,
    /// Number of 1x1 convs of width V (the vector length) in stack 8.
    pub vector_convs: usize,
    /// decv2 and decv3 output widths (= the widths of pool4 and pool3 they are added to).
    pub decoder: [usize; 2],
    /// Dropout probability (the paper's 15 %).
    pub dropout: f32,
    pub leaky_alpha: f64,
    pub gate_norm: GateNorm,
    /// The similarity gate (`needle train --similarity-gate`), off in the paper's
    /// configuration: Some(d) pools the needle's features at [`Self::similarity_stack`]
    /// into a prototype with a centred Gaussian of diameter d × the needle's height (the
    /// part's size in a cropped needle), appends it to the needle vector, and multiplies the
    /// haystack's output of that stack (and so everything the decoder reads) by the positive
    /// cosine similarity to it. See `net.rs`.
    #[serde(default)]
    pub similarity: Option<f32>,
    /// The stack (1 to 4) the similarity gate works at: its output, before the pool.
    #[serde(default = "default_similarity_stack")]
    pub similarity_stack: usize,
    /// `needle train --similarity-loss W` (needs [`Self::similarity`]): Task 1's gated
    /// haystack pass also returns its raw cosine map, and W × `losses::similarity_loss`
    /// of it against the Task 1 mask joins the total loss. Training only: inference is
    /// the same with or without it.
    #[serde(default)]
    pub similarity_loss: Option<f32>,
    /// `needle train --similarity-output` (needs [`Self::similarity`]): every pass that has
    /// the needle's prototype (Tasks 1 and 3, inference) multiplies its final belief map by
    /// the gate's positive cosine map, upsampled; the ungated pass (Task 2) does not. Kept
    /// in the model so inference and `needle eval` apply it as training did. See `net.rs`.
    #[serde(default)]
    pub similarity_output: bool,
    /// Adam learning rate.
    pub lr: f64,
    pub batch: usize,
    /// The compare method's layer table (`needle train --method compare`): when set, the
    /// model is the compare method's network (`compare.rs`) and the paper-only fields above (`stacks`,
    /// `head`, `vector_convs`, `decoder`, `gate_norm`, `similarity*`, `dropout`) are empty
    /// and unused; `input_width`, `input_height`, `leaky_alpha`, `lr` and `batch` apply to
    /// both methods. Absent in every model trained before it existed: those are `paper`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub compare: Option<CompareTable>,
    /// The match method (`needle train --method match`): when set (with [`Self::compare`]
    /// for its candidate head), every candidate is described by the frozen pretrained
    /// backbone (`model::backbone`) over its upscaled crop. Absent in every model trained
    /// before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub matcher: Option<MatchTable>,
}

/// The match score's temperature and half-way cosine until an adapter learns them: set from
/// the mean stage cosines of the bundled head's candidates on 60 episodes of *training*
/// kinds (p00000-p03699, seed 4242): the needle's own kind at a median of 0.59, the others at
/// 0.44; half-way between is 0.52. No evaluation set was used.
pub const MATCH_TAU: f32 = 15.0;
pub const MATCH_COS_HALF: f32 = 0.52;

/// How the match method cuts and describes candidates (`infer/matching.rs`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MatchTable {
    /// Side S of the square crop each candidate is upscaled to, pixels (a multiple of 32).
    pub crop: usize,
    /// At most this many candidates per frame are described (best objectness first).
    pub candidates: usize,
    /// The crop's square is the candidate's disc plus this share on each side.
    pub margin: f32,
    /// A candidate matches when σ(τ·(cos − m)) is above the threshold: the temperature τ
    /// and the cosine m at which the score is one half, until an adapter learns them.
    pub tau: f32,
    pub cos_half: f32,
}

/// Which one-shot method a model implements.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// The paper's Siamese network: the needle vector gates the haystack's filters.
    Paper,
    /// Class-agnostic candidates from an objectness map, each compared with the needle by
    /// the cosine of pooled embeddings: the decision is made by similarity alone.
    Compare,
    /// The compare method's candidates, each described by a frozen ImageNet backbone over
    /// its upscaled crop (EfficientNet-Lite0's pooled stages 2, 4 and 6).
    Match,
}

impl FromStr for Method {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Self, ModelError> {
        match s {
            "paper" => Ok(Method::Paper),
            "compare" => Ok(Method::Compare),
            "match" => Ok(Method::Match),
            _ => invalid(format!(
                "unknown method '{s}', expected match, compare or paper"
            )),
        }
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Method::Paper => "paper",
            Method::Compare => "compare",
            Method::Match => "match",
        })
    }
}

/// The compare network's layers (see `compare.rs`): an encoder of 5 stages of 3x3 convs
/// (a 2x2 max pool before each stage but the first, so stage k works at stride 2^(k-1)),
/// a decoder back up to stride 8, 4 and 2 with skips from stages 4, 3 and 2, a centre head
/// at stride 2, and an embedding MLP over features pooled in each candidate's disc.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CompareTable {
    /// Conv output widths of each of the 5 encoder stages.
    pub encoder: Vec<Vec<usize>>,
    /// Decoder widths at stride 8, 4 and 2.
    pub decoder: [usize; 3],
    /// Hidden width of the embedding MLP.
    pub embed_hidden: usize,
    /// Embedding length D (L2-normalised).
    pub embed_dim: usize,
    /// Side of the square window, in network pixels, that a needle is seen through: the
    /// needle's part at the haystack's scale with its surroundings, never resized.
    pub needle_size: usize,
    /// The input is folded into this many pixels per side (space to depth) before the
    /// first stage: 2 runs every stage at half the resolution, at a quarter of the cost,
    /// with the first conv still seeing every pixel.
    #[serde(default = "one")]
    pub space_to_depth: usize,
}

fn one() -> usize {
    1
}

impl CompareTable {
    /// The widths of the feature levels the embedding pools, in [`CompareTable::level_strides`]
    /// order (the decoder's three levels, finest first, then encoder stage 5).
    pub fn level_widths(&self) -> [usize; 4] {
        let last = |s: &Vec<usize>| s.last().copied().unwrap_or(0);
        [
            self.decoder[2],
            self.decoder[1],
            self.decoder[0],
            last(&self.encoder[4]),
        ]
    }

    /// The parameter count of a compare table (what [`CompareNet::new`] creates).
    pub fn parameter_count(&self, channels: Channels) -> usize {
        let t = self;
        let layer = |k: usize, cin: usize, cout: usize| k * cin * cout + cout;
        let mut n = 0;
        let mut cin = channels.in_channels() * t.space_to_depth * t.space_to_depth;
        let mut outs = Vec::new();
        for stage in &t.encoder {
            for &c in stage {
                n += layer(9, cin, c);
                cin = c;
            }
            outs.push(cin);
        }
        let mut d = cin;
        for (i, skip) in [3usize, 2, 1].into_iter().enumerate() {
            n += layer(1, d + outs[skip], t.decoder[i]);
            n += layer(9, t.decoder[i], t.decoder[i]);
            d = t.decoder[i];
        }
        n += layer(1, d, 3);
        let pooled: usize = t.level_widths().iter().sum();
        n += layer(1, pooled, t.embed_hidden) + layer(1, t.embed_hidden, t.embed_dim);
        n + 2
    }

    /// Input sizes must be multiples of this.
    pub fn stride(&self) -> usize {
        16 * self.space_to_depth
    }

    /// Network pixels per cell of the centre head.
    pub fn centre_stride(&self) -> usize {
        2 * self.space_to_depth
    }

    /// Network pixels per cell of each pooled level, finest first (decoder at the
    /// centre head's, stage 3's and stage 4's resolution, then encoder stage 5).
    pub fn level_strides(&self) -> [usize; 4] {
        [2, 4, 8, 16].map(|s| s * self.space_to_depth)
    }
}

/// The similarity gate's default stack (1-based): stack 4 works at pool3's size, so one map
/// gates both the deep path and the pool3 skip. A stack before it gates the skip by itself.
pub const SIMILARITY_STACK: usize = 4;

fn default_similarity_stack() -> usize {
    SIMILARITY_STACK
}

/// Output channels of decv4: the code has 2, only channel 1 is the belief map.
pub const OUTPUT_CHANNELS: usize = 2;
/// The belief map's channel in decv4's output.
pub const BELIEF_CHANNEL: usize = 1;

impl Preset {
    /// The code's exact table at 256x192: 322,577,090 parameters with RGB-D. GPU only.
    /// Gates use [`GateNorm::UnitRms`], not the code's ×V (see method-notes); the layer
    /// table itself is unchanged.
    pub fn paper() -> Self {
        Preset {
            name: "paper".into(),
            input_width: 256,
            input_height: 192,
            stacks: PAPER_STACKS.iter().map(|s| s.to_vec()).collect(),
            head: PAPER_HEAD.to_vec(),
            vector_convs: PAPER_VECTOR_CONVS,
            decoder: PAPER_DECODER,
            dropout: 0.15,
            leaky_alpha: 0.02,
            gate_norm: GateNorm::UnitRms,
            similarity: None,
            similarity_stack: SIMILARITY_STACK,
            similarity_loss: None,
            similarity_output: false,
            lr: 1e-5,
            batch: 6,
            compare: None,
            matcher: None,
        }
    }

    /// The method this table builds.
    pub fn method(&self) -> Method {
        if self.matcher.is_some() {
            Method::Match
        } else if self.compare.is_some() {
            Method::Compare
        } else {
            Method::Paper
        }
    }

    /// A compare-method preset: `table` at `input`, the paper-only fields empty.
    fn compare_with(
        name: &str,
        (input_width, input_height): (usize, usize),
        table: CompareTable,
        lr: f64,
        batch: usize,
    ) -> Self {
        Preset {
            name: name.into(),
            input_width,
            input_height,
            stacks: Vec::new(),
            head: Vec::new(),
            vector_convs: 0,
            decoder: [0, 0],
            dropout: 0.0,
            leaky_alpha: 0.02,
            gate_norm: GateNorm::UnitRms,
            similarity: None,
            similarity_stack: SIMILARITY_STACK,
            similarity_loss: None,
            similarity_output: false,
            lr,
            batch,
            compare: Some(table),
            matcher: None,
        }
    }

    /// The match method (`match`): the compare preset's candidate head at 256x192, and
    /// crops of 128x128 for the backbone, 12 candidates a frame.
    pub fn match_cpu() -> Self {
        let mut p = Self::compare_cpu();
        p.name = "match".into();
        p.matcher = Some(MatchTable {
            crop: 128,
            candidates: 12,
            margin: 0.15,
            tau: MATCH_TAU,
            cos_half: MATCH_COS_HALF,
        });
        p
    }

    /// The match method for tests (`match-tiny`): the compare-tiny head, 32x32 crops, 4
    /// candidates.
    pub fn match_tiny() -> Self {
        let mut p = Self::compare_tiny();
        p.name = "match-tiny".into();
        p.matcher = Some(MatchTable {
            crop: 32,
            candidates: 4,
            margin: 0.15,
            tau: MATCH_TAU,
            cos_half: MATCH_COS_HALF,
        });
        p
    }

    /// The compare method at CPU size (`compare`): 256x192 so that the smallest parts are
    /// still 6-8 px across, the centre head at stride 2 (128x96).
    pub fn compare_cpu() -> Self {
        Self::compare_with(
            "compare",
            (256, 192),
            CompareTable {
                encoder: vec![
                    vec![16],
                    vec![32, 32],
                    vec![64, 64],
                    vec![96, 96],
                    vec![128, 128],
                ],
                decoder: [96, 64, 32],
                embed_hidden: 128,
                embed_dim: 64,
                needle_size: 128,
                space_to_depth: 2,
            },
            1e-3,
            8,
        )
    }

    /// The compare method for tests (`compare-tiny`): 64x48, a handful of filters.
    pub fn compare_tiny() -> Self {
        Self::compare_with(
            "compare-tiny",
            (64, 48),
            CompareTable {
                encoder: vec![vec![4], vec![6], vec![8], vec![12], vec![16]],
                decoder: [12, 8, 6],
                embed_hidden: 16,
                embed_dim: 8,
                needle_size: 32,
                space_to_depth: 1,
            },
            1e-3,
            2,
        )
    }

    /// The compare method at GPU width (`compare-paper`), for a machine with CUDA.
    pub fn compare_paper() -> Self {
        Self::compare_with(
            "compare-paper",
            (256, 192),
            CompareTable {
                encoder: vec![
                    vec![64, 64],
                    vec![128, 128],
                    vec![256, 256],
                    vec![512, 512],
                    vec![512, 512],
                ],
                decoder: [256, 128, 64],
                embed_hidden: 512,
                embed_dim: 256,
                needle_size: 128,
                space_to_depth: 1,
            },
            3e-4,
            8,
        )
    }

    /// The preset for a method and a size name: `--method compare --preset cpu` is
    /// `compare`, `--method paper --preset tiny` is `tiny`; a full name (`compare-tiny`)
    /// is taken as it is when its method agrees. `None` for an unknown name or a name of
    /// the other method.
    pub fn for_method(method: Method, name: &str) -> Option<Self> {
        let p = match (method, name) {
            (Method::Compare, "cpu") => Self::compare_cpu(),
            (Method::Compare, "tiny") => Self::compare_tiny(),
            (Method::Compare, "paper") => Self::compare_paper(),
            (Method::Match, "cpu") => Self::match_cpu(),
            (Method::Match, "tiny") => Self::match_tiny(),
            _ => Self::by_name(name)?,
        };
        (p.method() == method).then_some(p)
    }

    /// The CPU default (provisional: see [`CPU_WIDTH`], [`CPU_INPUT`]).
    pub fn cpu() -> Self {
        let mut p = Self::scaled("cpu", CPU_WIDTH, CPU_INPUT.0, CPU_INPUT.1);
        p.lr = CPU_LR;
        p
    }

    /// For tests: width 1/32 at 64x48; a training step takes a fraction of a second.
    pub fn tiny() -> Self {
        let mut p = Self::scaled("tiny", TINY_WIDTH, TINY_INPUT.0, TINY_INPUT.1);
        p.lr = CPU_LR;
        p
    }

    pub fn names() -> &'static [&'static str] {
        &[
            "paper",
            "cpu",
            "tiny",
            "compare",
            "compare-tiny",
            "compare-paper",
            "match",
            "match-tiny",
        ]
    }

    pub fn by_name(name: &str) -> Option<Self> {
        match name {
            "paper" => Some(Self::paper()),
            "cpu" => Some(Self::cpu()),
            "tiny" => Some(Self::tiny()),
            "compare" => Some(Self::compare_cpu()),
            "compare-tiny" => Some(Self::compare_tiny()),
            "compare-paper" => Some(Self::compare_paper()),
            "match" => Some(Self::match_cpu()),
            "match-tiny" => Some(Self::match_tiny()),
            _ => None,
        }
    }

    /// The paper's table with every width × `width_multiplier` (rounded, at least 1) at the
    /// given input size. Other hyperparameters are the paper's (lr 1e-5 included: the named
    /// scaled presets set their own).
    pub fn scaled(
        name: &str,
        width_multiplier: f64,
        input_width: usize,
        input_height: usize,
    ) -> Self {
        let m = |c: usize| ((c as f64 * width_multiplier).round() as usize).max(1);
        let paper = Self::paper();
        Preset {
            name: name.into(),
            input_width,
            input_height,
            stacks: paper
                .stacks
                .iter()
                .map(|s| s.iter().map(|&c| m(c)).collect())
                .collect(),
            head: paper.head.iter().map(|&c| m(c)).collect(),
            decoder: [m(paper.decoder[0]), m(paper.decoder[1])],
            ..paper
        }
    }

    /// The needle vector's length V: the gates ([`Self::gate_len`]) and, with the
    /// similarity gate, the stack-4 prototype after them.
    pub fn vector_len(&self) -> usize {
        self.gate_len() + self.prototype_len()
    }

    /// The gate part of the needle vector: the sum of the stacks' gate slice widths (what
    /// stack 8 outputs).
    pub fn gate_len(&self) -> usize {
        self.slice_widths().iter().sum()
    }

    /// Width of the similarity gate's prototype (stack 4's output width), 0 when it is off.
    pub fn prototype_len(&self) -> usize {
        match self.similarity {
            Some(_) => self
                .slice_widths()
                .get(self.similarity_stack.wrapping_sub(1))
                .copied()
                .unwrap_or(0),
            None => 0,
        }
    }

    /// Input pixels per side of one cell of the similarity gate's cosine map: the stacks
    /// before it each halve the resolution.
    pub fn similarity_cell(&self) -> usize {
        1 << self.similarity_stack.saturating_sub(1).min(16)
    }

    /// Gate slice width of every stack (its last conv's width).
    pub fn slice_widths(&self) -> Vec<usize> {
        self.stacks
            .iter()
            .map(|s| s.last().copied().unwrap_or(0))
            .collect()
    }

    /// Label circle radius at this input width: 15 px at 256 wide, scaled.
    pub fn circle_radius(&self) -> f32 {
        15.0 * self.input_width as f32 / 256.0
    }

    /// (H, W) each stack works at; entry 6 is pool6's output (the head's kernel). TF SAME
    /// pooling rounds up.
    pub fn stack_sizes(&self) -> Vec<(usize, usize)> {
        let mut hw = (self.input_height, self.input_width);
        let mut out = vec![hw];
        for _ in 0..self.stacks.len() {
            hw = (hw.0.div_ceil(2), hw.1.div_ceil(2));
            out.push(hw);
        }
        out
    }

    /// The head's kernel (kh, kw) = pool6's output size.
    pub fn head_kernel(&self) -> (usize, usize) {
        self.stack_sizes()[self.stacks.len()]
    }

    /// Parameter count computed from the table (k_h·k_w·Cin·Cout + Cout per layer).
    pub fn parameter_count(&self, channels: Channels) -> usize {
        if let Some(t) = &self.compare {
            return t.parameter_count(channels);
        }
        let layer = |k: usize, cin: usize, cout: usize| k * cin * cout + cout;
        let mut n = 0;
        let mut cin = channels.in_channels();
        for stack in &self.stacks {
            for &cout in stack {
                n += layer(9, cin, cout);
                cin = cout;
            }
        }
        let c6 = cin;
        let (kh, kw) = self.head_kernel();
        for (i, &cout) in self.head.iter().enumerate() {
            n += layer(if i == 0 { kh * kw } else { 1 }, cin, cout);
            cin = cout;
        }
        let v = self.gate_len();
        for _ in 0..self.vector_convs {
            n += layer(1, cin, v);
            cin = v;
        }
        n += layer(16, c6, self.decoder[0]);
        n += layer(16, self.decoder[0], self.decoder[1]);
        n += layer(256, self.decoder[1], OUTPUT_CHANNELS);
        n
    }

    /// Checks that the table can be built: 6 non-empty stacks, positive widths, a 2-entry
    /// head, decoder widths equal to the skips they are added to, sane hyperparameters.
    pub fn validate(&self) -> Result<(), ModelError> {
        let p = &self.name;
        if let Some(m) = &self.matcher {
            if self.compare.is_none() {
                return invalid(format!(
                    "preset {p}: the match method needs a compare table for its candidate head"
                ));
            }
            if m.crop < 32 || m.crop % 32 != 0 || m.crop > 512 {
                return invalid(format!(
                    "preset {p}: the match crop must be a multiple of 32 from 32 to 512, not {}",
                    m.crop
                ));
            }
            if m.candidates == 0 || m.candidates > 64 {
                return invalid(format!("preset {p}: match candidates must be 1 to 64"));
            }
            if !(m.margin >= 0.0 && m.margin <= 1.0 && m.tau > 0.0 && m.cos_half.is_finite()) {
                return invalid(format!(
                    "preset {p}: match margin, tau or cos_half out of range"
                ));
            }
        }
        if let Some(t) = &self.compare {
            return self.validate_compare(t);
        }
        if self.stacks.len() != 6 {
            return invalid(format!(
                "preset {p}: {} stacks, expected 6",
                self.stacks.len()
            ));
        }
        if let Some(i) = self
            .stacks
            .iter()
            .position(|s| s.is_empty() || s.contains(&0))
        {
            return invalid(format!(
                "preset {p}: stack {} is empty or has a zero width",
                i + 1
            ));
        }
        if self.head.len() != 2 || self.head.contains(&0) {
            return invalid(format!("preset {p}: head must be two positive widths"));
        }
        if self.vector_convs == 0 {
            return invalid(format!("preset {p}: vector_convs must be at least 1"));
        }
        let w = self.slice_widths();
        if self.decoder != [w[3], w[2]] {
            return invalid(format!(
                "preset {p}: decoder widths {:?} must equal the pool4 and pool3 widths [{}, {}]",
                self.decoder, w[3], w[2]
            ));
        }
        if let Some(d) = self.similarity {
            if d.is_nan() || d <= 0.0 || d > 1.0 {
                return invalid(format!(
                    "preset {p}: similarity prototype diameter {d} must be in (0, 1]"
                ));
            }
            if !(1..=4).contains(&self.similarity_stack) {
                return invalid(format!(
                    "preset {p}: similarity stack {} must be 1 to 4 (the decoder's skips \
                     start after stack 4)",
                    self.similarity_stack
                ));
            }
        }
        if let Some(w) = self.similarity_loss {
            if self.similarity.is_none() {
                return invalid(format!(
                    "preset {p}: the similarity loss needs the similarity gate"
                ));
            }
            if !(w.is_finite() && w > 0.0) {
                return invalid(format!(
                    "preset {p}: similarity loss weight {w} must be a positive number"
                ));
            }
        }
        if self.similarity_output && self.similarity.is_none() {
            return invalid(format!(
                "preset {p}: the similarity output mask needs the similarity gate"
            ));
        }
        if self.input_width < 1 || self.input_height < 1 {
            return invalid(format!("preset {p}: empty input size"));
        }
        if self.input_width > 4096 || self.input_height > 4096 {
            return invalid(format!("preset {p}: input larger than 4096 px"));
        }
        let (kh, kw) = self.head_kernel();
        if kh == 0 || kw == 0 {
            return invalid(format!("preset {p}: head kernel is empty"));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return invalid(format!(
                "preset {p}: dropout {} not in [0, 1)",
                self.dropout
            ));
        }
        if !(0.0..1.0).contains(&self.leaky_alpha) {
            return invalid(format!(
                "preset {p}: leaky_alpha {} not in [0, 1)",
                self.leaky_alpha
            ));
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return invalid(format!(
                "preset {p}: learning rate {} must be positive",
                self.lr
            ));
        }
        if self.batch == 0 {
            return invalid(format!("preset {p}: batch must be at least 1"));
        }
        Ok(())
    }

    fn validate_compare(&self, t: &CompareTable) -> Result<(), ModelError> {
        let p = &self.name;
        if t.encoder.len() != 5 || t.encoder.iter().any(|s| s.is_empty() || s.contains(&0)) {
            return invalid(format!(
                "preset {p}: the compare encoder needs 5 stages of positive widths"
            ));
        }
        if !(1..=4).contains(&t.space_to_depth) {
            return invalid(format!("preset {p}: space_to_depth must be 1 to 4"));
        }
        if t.decoder.contains(&0) || t.embed_dim == 0 || t.embed_hidden == 0 {
            return invalid(format!("preset {p}: zero decoder or embedding width"));
        }
        let stride = t.stride();
        for (what, v) in [
            ("input width", self.input_width),
            ("input height", self.input_height),
            ("needle size", t.needle_size),
        ] {
            if v < stride || v % stride != 0 || v > 4096 {
                return invalid(format!(
                    "preset {p}: {what} {v} must be a multiple of {stride} up to 4096"
                ));
            }
        }
        if !(0.0..1.0).contains(&self.leaky_alpha) {
            return invalid(format!(
                "preset {p}: leaky_alpha {} not in [0, 1)",
                self.leaky_alpha
            ));
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) || self.batch == 0 {
            return invalid(format!(
                "preset {p}: learning rate must be positive and batch at least 1"
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_table_has_the_codes_parameter_count() {
        let p = Preset::paper();
        p.validate().unwrap();
        assert_eq!(p.vector_len(), 4544);
        assert_eq!(p.head_kernel(), (3, 4));
        assert_eq!(p.parameter_count(Channels::Rgbd), 322_577_090);
        // RGB drops conv1_1's fourth input channel: 9·64 weights.
        assert_eq!(p.parameter_count(Channels::Rgb), 322_577_090 - 9 * 64);
        assert_eq!(p.circle_radius(), 15.0);
    }

    #[test]
    fn scaled_presets_follow_the_multiplier() {
        let c = Preset::cpu();
        c.validate().unwrap();
        assert_eq!(c.slice_widths(), vec![8, 16, 32, 128, 128, 256]);
        assert_eq!(c.vector_len(), 568);
        assert_eq!(c.head_kernel(), (2, 2));
        assert_eq!(c.stack_sizes()[5], (3, 4));
        assert_eq!(c.circle_radius(), 7.5);
        assert_eq!(c.lr, 3e-4);
        let t = Preset::tiny();
        t.validate().unwrap();
        assert_eq!(t.stacks.len(), 6);
        assert_eq!(t.head_kernel(), (1, 1));
        assert_eq!(t.vector_len(), 2 + 4 + 8 + 32 + 32 + 64);
        for n in Preset::names() {
            assert_eq!(&Preset::by_name(n).unwrap().name, n);
        }
        assert!(Preset::by_name("huge").is_none());
        let m = Preset::scaled("x", 1e-4, 256, 192);
        assert!(m.stacks.iter().flatten().all(|&c| c == 1));
        m.validate().unwrap();
    }

    #[test]
    fn bad_presets_are_rejected_with_a_reason() {
        let mut p = Preset::tiny();
        p.stacks.pop();
        assert!(p.validate().unwrap_err().to_string().contains("5 stacks"));
        let mut p = Preset::tiny();
        p.decoder[0] += 1;
        assert!(p.validate().unwrap_err().to_string().contains("decoder"));
        let mut p = Preset::tiny();
        p.dropout = 1.0;
        assert!(p.validate().is_err());
        let mut p = Preset::tiny();
        p.stacks[2] = vec![];
        assert!(p.validate().is_err());
        let mut p = Preset::tiny();
        p.similarity_loss = Some(1.0);
        assert!(p
            .validate()
            .unwrap_err()
            .to_string()
            .contains("similarity gate"));
        p.similarity = Some(0.5);
        p.validate().unwrap();
        p.similarity_loss = Some(0.0);
        assert!(p.validate().unwrap_err().to_string().contains("positive"));
        let mut p = Preset::tiny();
        p.similarity_output = true;
        assert!(p
            .validate()
            .unwrap_err()
            .to_string()
            .contains("output mask needs the similarity gate"));
        p.similarity = Some(0.5);
        p.validate().unwrap();
    }

    #[test]
    fn presets_and_channels_round_trip_through_json() {
        let cfg = ModelConfig {
            preset: Preset::cpu(),
            channels: Channels::Rgb,
        };
        let s = serde_json::to_string(&cfg).unwrap();
        assert!(s.contains("\"unit_rms\"") && s.contains("\"rgb\""));
        assert_eq!(serde_json::from_str::<ModelConfig>(&s).unwrap(), cfg);
        // A model file from before the similarity loss and output mask still reads,
        // without them.
        let mut old: serde_json::Value = serde_json::from_str(&s).unwrap();
        let o = old["preset"].as_object_mut().unwrap();
        o.remove("similarity_loss").unwrap();
        o.remove("similarity_output").unwrap();
        let old: ModelConfig = serde_json::from_value(old).unwrap();
        assert_eq!(old.preset.similarity_loss, None);
        assert!(!old.preset.similarity_output);
        assert_eq!("RGBD".parse::<Channels>().unwrap(), Channels::Rgbd);
        assert!("rgba".parse::<Channels>().is_err());
        assert_eq!(Channels::Rgbd.to_string(), "rgbd");
        for g in [GateNorm::Code, GateNorm::UnitRms, GateNorm::PerStack] {
            assert_eq!(g.to_string().parse::<GateNorm>().unwrap(), g);
        }
        assert_eq!("unit-rms".parse::<GateNorm>().unwrap(), GateNorm::UnitRms);
        assert!("l2".parse::<GateNorm>().is_err());
    }
}
