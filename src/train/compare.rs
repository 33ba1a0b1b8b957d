//! Training the compare method (`model::compare`) on one-shot episodes: a needle of one
//! kind and a haystack that holds it (or, now and then, does not). One iteration = a batch
//! of episodes; the losses are the centre head's focal loss and offset loss on the
//! haystacks and on the needles' windows (class-agnostic objectness: every part is a
//! centre), and the matching loss over the candidates (the needle's kind against the
//! haystack's other parts and every other haystack's parts of other kinds, and against
//! "absent"). During training the candidates are the true parts, jittered by a pixel or
//! so, because the centre head is still learning where parts are; at inference they are
//! its peaks.
//!
//! Where episodes come from is an [`EpisodeSource`]: a labelled set (a dataset folder or
//! the station's frames, [`LabelledSource`]) or the procedural stream. Deterministic for
//! a seed: every random choice comes from the run's saved [`Rng`] and the source's
//! position, so a resumed run continues exactly.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

use super::adam::NamedVars;
use super::methods::{Step, TrainStep};
use super::{TrainConfig, TrainError, TrainSet};
use crate::domain::{ClassId, Rng};
use crate::model::compare::{
    self, centre_targets, cosine, focal_loss, match_loss, offset_loss, window, window_origin,
    CompareNet, Disc,
};
use crate::model::preset::ModelConfig;
use crate::model::weighting::LossStats;
use crate::model::weights;

pub use super::episodes::{
    Episode, EpisodeSource, Needle, Part, ABSENT_SHARE, NEEDLES_PER_HAYSTACK,
};

/// Episodes drawn from a labelled set: a haystack with the kind (or, for
/// [`ABSENT_SHARE`] of them, without it) and a needle cut from another image that shows
/// the kind, preferring single-part images (the paper's needles). Images that show a
/// held-out class are left out entirely, as the paper's sampler does.
pub struct LabelledSource<'a> {
    set: &'a TrainSet,
    usable: Vec<usize>,
    with: BTreeMap<ClassId, Vec<usize>>,
    single: BTreeMap<ClassId, Vec<usize>>,
    classes: Vec<ClassId>,
}

impl<'a> LabelledSource<'a> {
    /// `skip[i]` true leaves image i out (the evaluation's fifth); `holdout` classes never
    /// appear.
    pub fn new(set: &'a TrainSet, skip: &[bool], holdout: &[ClassId]) -> Result<Self, TrainError> {
        let mut usable = Vec::new();
        let mut with: BTreeMap<ClassId, Vec<usize>> = BTreeMap::new();
        let mut single: BTreeMap<ClassId, Vec<usize>> = BTreeMap::new();
        for (i, s) in set.samples.iter().enumerate() {
            if skip.get(i).copied().unwrap_or(false)
                || s.circles.is_empty()
                || s.circles.iter().any(|c| holdout.contains(&c.class))
            {
                continue;
            }
            usable.push(i);
            let mut kinds: Vec<ClassId> = s.circles.iter().map(|c| c.class).collect();
            kinds.sort();
            kinds.dedup();
            for k in &kinds {
                with.entry(*k).or_default().push(i);
            }
            if s.circles.len() == 1 {
                single.entry(s.circles[0].class).or_default().push(i);
            }
        }
        // A kind needs two images: one to be the haystack, another for the needle.
        let classes: Vec<ClassId> = with
            .iter()
            .filter(|(_, v)| v.len() >= 2)
            .map(|(k, _)| *k)
            .collect();
        if classes.is_empty() {
            return Err(TrainError::Data(
                "no training episodes: every kind needs at least two labelled images (one \
                 for the needle, one for the haystack)"
                    .into(),
            ));
        }
        Ok(Self {
            set,
            usable,
            with,
            single,
            classes,
        })
    }
}

impl LabelledSource<'_> {
    /// A needle of kind `k` from an image other than `hay`, preferring single-part images
    /// (the paper's needles).
    fn needle(&self, rng: &mut Rng, k: ClassId, hay: usize) -> Option<Needle> {
        let singles: Vec<usize> = self
            .single
            .get(&k)
            .map(|v| v.iter().copied().filter(|&i| i != hay).collect())
            .unwrap_or_default();
        let idx = if singles.is_empty() {
            let others: Vec<usize> = self
                .with
                .get(&k)?
                .iter()
                .copied()
                .filter(|&i| i != hay)
                .collect();
            *rng.choose(&others)?
        } else {
            singles[rng.below(singles.len())]
        };
        let n = &self.set.samples[idx];
        let mine: Vec<_> = n.circles.iter().filter(|c| c.class == k).collect();
        let at = mine[rng.below(mine.len())];
        Some(Needle {
            image: n.input.clone(),
            at: (at.x, at.y),
            parts: n.circles.iter().map(|c| (c.x, c.y)).collect(),
            kind: k.0,
        })
    }
}

impl EpisodeSource for LabelledSource<'_> {
    fn next(&mut self, rng: &mut Rng) -> Result<Episode, TrainError> {
        let k = self.classes[rng.below(self.classes.len())];
        let holders = &self.with[&k];
        let without: Vec<usize>;
        let hay = if rng.chance(ABSENT_SHARE) && self.usable.len() > holders.len() {
            without = self
                .usable
                .iter()
                .copied()
                .filter(|i| !holders.contains(i))
                .collect();
            without[rng.below(without.len())]
        } else {
            // Prefer a haystack with other parts in it: that is where the choice is.
            let multi: Vec<usize> = holders
                .iter()
                .copied()
                .filter(|&i| self.set.samples[i].circles.len() > 1)
                .collect();
            let from = if multi.is_empty() { holders } else { &multi };
            from[rng.below(from.len())]
        };
        let h = &self.set.samples[hay];
        let mut needles: Vec<Needle> = self.needle(rng, k, hay).into_iter().collect();
        // Then other kinds the haystack holds, while there are any with a needle.
        let mut others: Vec<ClassId> = h
            .circles
            .iter()
            .map(|c| c.class)
            .filter(|c| *c != k && self.classes.contains(c))
            .collect();
        others.sort();
        others.dedup();
        rng.shuffle(&mut others);
        for c in others {
            if needles.len() >= NEEDLES_PER_HAYSTACK {
                break;
            }
            needles.extend(self.needle(rng, c, hay));
        }
        if needles.is_empty() {
            return Err(TrainError::Data(format!(
                "no needle for the haystack {} (every kind needs two images)",
                h.id
            )));
        }
        Ok(Episode {
            haystack: h.input.clone(),
            hay_parts: h
                .circles
                .iter()
                .map(|c| Part {
                    x: c.x,
                    y: c.y,
                    kind: c.class.0,
                })
                .collect(),
            needles,
        })
    }

    fn kinds(&self) -> Vec<String> {
        self.classes
            .iter()
            .filter_map(|c| self.set.classes.name(*c).map(str::to_string))
            .collect()
    }

    fn pairs(&self) -> usize {
        self.classes
            .iter()
            .map(|k| self.with[k].len() * self.usable.len())
            .sum()
    }
}

/// The network and its variables.
pub fn build(cfg: &ModelConfig, device: &Device) -> Result<(VarMap, CompareNet), TrainError> {
    let varmap = VarMap::new();
    let net = CompareNet::new(cfg, VarBuilder::from_varmap(&varmap, DType::F32, device))?;
    Ok((varmap, net))
}

/// What one iteration measured.
#[derive(Debug, Clone)]
pub struct StepLosses {
    pub total: Tensor,
    pub matching: f32,
    pub centre_haystack: f32,
    pub centre_needle: f32,
    pub offset: f32,
    /// Share of episodes with a positive whose best candidate (by cosine, among its own
    /// haystack's parts) is of the needle's kind.
    pub top1: f32,
    /// Mean pickup-point error at the true centre cells, network pixels.
    pub pickup_px: f32,
}

/// How far (network pixels, each axis, uniform) the needle's window is moved off its part,
/// as a share of the window: the operator's box is never exactly centred.
const WINDOW_JITTER: f32 = 0.125;
/// Sigma of the candidates' jitter in training (network pixels).
const CANDIDATE_JITTER: f32 = 1.0;

/// The centre Gaussian's sigma for a label radius: a quarter of it.
pub fn centre_sigma(radius: f32) -> f32 {
    radius / 4.0
}

fn dims_hw(t: &Tensor) -> Result<(usize, usize), TrainError> {
    let (_, _, h, w) = t.dims4()?;
    Ok((h, w))
}

/// The losses of one batch of episodes (a forward pass of the haystacks and one of the
/// needles' windows). `rng` draws the window and candidate jitter.
pub fn step(net: &CompareNet, eps: &[Episode], rng: &mut Rng) -> Result<StepLosses, TrainError> {
    if eps.is_empty() {
        return Err(TrainError::Data("an empty batch of episodes".into()));
    }
    let dev = eps[0].haystack.device().clone();
    let radius = net.radius();
    let size = net.table().needle_size;
    let sigma = centre_sigma(radius);

    let hays: Vec<&Tensor> = eps.iter().map(|e| &e.haystack).collect();
    let hay = Tensor::cat(&hays, 0)?;
    let (hh, hw) = dims_hw(&hay)?;
    // One row per needle: its window, its part in the window, its haystack and kind.
    let mut windows = Vec::new();
    let mut needle_at = Vec::new();
    let mut needle_pts = Vec::new();
    let mut row_hay = Vec::new();
    let mut row_kind = Vec::new();
    for (i, e) in eps.iter().enumerate() {
        if e.needles.is_empty() {
            return Err(TrainError::Data("an episode without a needle".into()));
        }
        for n in &e.needles {
            let j = WINDOW_JITTER * size as f32;
            let cx = n.at.0 + rng.range(-j, j);
            let cy = n.at.1 + rng.range(-j, j);
            windows.push(window(&n.image, cx, cy, size)?);
            let (ox, oy) = window_origin(cx, cy, size);
            needle_at.push((n.at.0 - ox, n.at.1 - oy));
            needle_pts.push(
                n.parts
                    .iter()
                    .map(|&(x, y)| (x - ox, y - oy))
                    .collect::<Vec<_>>(),
            );
            row_hay.push(i);
            row_kind.push(n.kind);
        }
    }
    let rows = windows.len();
    let wins = Tensor::cat(&windows, 0)?;
    let fh = net.forward(&hay)?;
    let fnd = net.forward(&wins)?;

    let centre_losses = |f: &compare::Features,
                         pts: &[Vec<(f32, f32)>],
                         (h, w): (usize, usize)|
     -> Result<(Tensor, Tensor, f32), TrainError> {
        let cs = net.table().centre_stride();
        let (gh, gw) = (h / cs, w / cs);
        let (heat, off, mask) = centre_targets(pts, gh, gw, cs, sigma);
        let n = pts.len();
        let heat = Tensor::from_vec(heat, (n, 1, gh, gw), &dev)?;
        let off = Tensor::from_vec(off, (n, 2, gh, gw), &dev)?;
        let mask = Tensor::from_vec(mask, (n, 1, gh, gw), &dev)?;
        let focal = focal_loss(&f.centre, &heat)?;
        let o = offset_loss(&f.offset, &off, &mask)?;
        let o_px = o.to_scalar::<f32>()? * cs as f32;
        Ok((focal, o, o_px))
    };
    let hay_pts: Vec<Vec<(f32, f32)>> = eps
        .iter()
        .map(|e| e.hay_parts.iter().map(|p| (p.x, p.y)).collect())
        .collect();
    let (focal_h, off_h, pickup_px) = centre_losses(&fh, &hay_pts, (hh, hw))?;
    let (focal_n, off_n, _) = centre_losses(&fnd, &needle_pts, (size, size))?;

    // Candidates: every part of every haystack.
    let mut discs = Vec::new();
    let mut owner = Vec::new();
    let mut kind = Vec::new();
    for (i, e) in eps.iter().enumerate() {
        for p in &e.hay_parts {
            discs.push(Disc {
                image: i,
                x: p.x + CANDIDATE_JITTER * rng.normal(),
                y: p.y + CANDIDATE_JITTER * rng.normal(),
            });
            owner.push(i);
            kind.push(p.kind);
        }
    }
    let queries: Vec<Disc> = needle_at
        .iter()
        .enumerate()
        .map(|(i, &(x, y))| Disc { image: i, x, y })
        .collect();
    let q = net.embed(&fnd, &queries, radius)?;
    let (matching, top1) = if discs.is_empty() {
        (Tensor::zeros((), DType::F32, &dev)?, 0.0)
    } else {
        let c = net.embed(&fh, &discs, radius)?;
        let cos = cosine(&q, &c)?;
        let n = discs.len();
        let mut include = vec![0f32; rows * n];
        let mut positive = vec![0f32; rows * n];
        for r in 0..rows {
            for k in 0..n {
                let own = owner[k] == row_hay[r];
                let same = kind[k] == row_kind[r];
                // Another haystack's part of the same kind is neither right nor wrong
                // for this needle: it is left out of the row.
                include[r * n + k] = (own || !same) as u8 as f32;
                positive[r * n + k] = (own && same) as u8 as f32;
            }
        }
        let l = match_loss(&cos, &include, &positive, &net.tau()?, &net.margin()?)?;
        let cv = cos.to_vec2::<f32>()?;
        let (mut hit, mut asked) = (0usize, 0usize);
        for r in 0..rows {
            let own: Vec<usize> = (0..n).filter(|&k| owner[k] == row_hay[r]).collect();
            if !own.iter().any(|&k| positive[r * n + k] > 0.0) {
                continue;
            }
            asked += 1;
            let best = own
                .iter()
                .copied()
                .max_by(|&a, &bb| cv[r][a].total_cmp(&cv[r][bb]));
            if best.is_some_and(|k| positive[r * n + k] > 0.0) {
                hit += 1;
            }
        }
        (
            l,
            if asked > 0 {
                hit as f32 / asked as f32
            } else {
                0.0
            },
        )
    };
    let offset = (&off_h + &off_n)?;
    let total = (((&matching + &focal_h)? + &focal_n)? + &offset)?;
    Ok(StepLosses {
        matching: matching.to_scalar::<f32>()?,
        centre_haystack: focal_h.to_scalar::<f32>()?,
        centre_needle: focal_n.to_scalar::<f32>()?,
        offset: offset.to_scalar::<f32>()?,
        total,
        top1,
        pickup_px,
    })
}

/// The compare method's training step: batches of episodes from a labelled set (the
/// training side of the split, held-out classes never shown) or from the rendered stream
/// the configuration names.
pub struct CompareTrainer<'a> {
    varmap: VarMap,
    net: CompareNet,
    source: Box<dyn EpisodeSource + 'a>,
    batch: usize,
}

impl<'a> CompareTrainer<'a> {
    pub fn new(
        cfg: &TrainConfig,
        mcfg: &ModelConfig,
        set: Option<&'a TrainSet>,
        device: &Device,
    ) -> Result<Self, TrainError> {
        if cfg.preset.compare.is_none() {
            return Err(TrainError::Config(format!(
                "preset {} is not a compare-method preset",
                cfg.preset.name
            )));
        }
        let source: Box<dyn EpisodeSource + 'a> = match (set, &cfg.stream) {
            (_, Some(stream)) => {
                let spec = crate::infer::InputSpec::of_preset(&cfg.preset, cfg.channels);
                let ecfg = stream.episode_config(&spec, &cfg.holdout)?;
                Box::new(super::stream::StreamSource::new(
                    ecfg,
                    stream.seed,
                    1,
                    spec,
                    device,
                ))
            }
            (Some(set), None) => {
                let holdout = set.class_ids(&cfg.holdout)?;
                let skip = set.split_skip(&holdout, cfg.split_seed);
                Box::new(LabelledSource::new(set, &skip, &holdout)?)
            }
            (None, None) => return Err(TrainError::Data("no training data was given".into())),
        };
        let (varmap, net) = build(mcfg, device)?;
        Ok(Self {
            varmap,
            net,
            source,
            batch: cfg.batch,
        })
    }
}

impl TrainStep for CompareTrainer<'_> {
    fn vars(&self) -> NamedVars {
        self.varmap
            .data()
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    }

    fn init(&mut self, seed: u64, init: Option<&[u8]>) -> Result<(), TrainError> {
        compare::init_weights(&self.varmap, seed)?;
        if let Some(bytes) = init {
            weights::load_safetensors(&self.varmap, bytes)?;
        }
        Ok(())
    }

    fn checkpoint_weights(&self) -> Result<Vec<u8>, TrainError> {
        Ok(weights::to_safetensors(&self.varmap)?)
    }

    fn load_checkpoint(&mut self, bytes: &[u8]) -> Result<(), TrainError> {
        Ok(weights::load_safetensors(&self.varmap, bytes)?)
    }

    fn model_weights(&self) -> Result<Vec<u8>, TrainError> {
        self.checkpoint_weights()
    }

    fn parameters(&self) -> usize {
        weights::parameter_count(&self.varmap)
    }

    fn skip_to(&mut self, iteration: u64) {
        self.source.skip_to(iteration * self.batch as u64);
    }

    fn started(&self) -> (usize, Vec<String>) {
        (self.source.pairs(), self.source.kinds())
    }

    fn classes(&self) -> Vec<String> {
        self.source.kinds()
    }

    fn step(&mut self, rng: &mut Rng, _stats: &LossStats) -> Result<Step, TrainError> {
        let eps = (0..self.batch)
            .map(|_| self.source.next(rng))
            .collect::<Result<Vec<_>, _>>()?;
        let s = step(&self.net, &eps, rng)?;
        Ok(Step {
            total: s.total,
            losses: [
                Some(s.matching),
                Some(s.centre_haystack),
                Some(s.centre_needle),
                Some(s.offset),
            ],
            weights: [1.0; 4],
            similarity: None,
            pickup_px: s.pickup_px,
        })
    }

    fn model(&self, device: &Device) -> crate::infer::Model {
        // A match run trains this head for the match network, which is what its evaluation
        // must judge.
        if self.net.config().preset.matcher.is_some() {
            match crate::infer::matching::MatchNet::from_head(self.net.clone(), device) {
                Ok(m) => return crate::infer::Model::unsaved(Box::new(m), device),
                Err(e) => tracing::warn!("evaluating the bare candidate head: {e}"),
            }
        }
        crate::infer::Model::unsaved(Box::new(self.net.clone()), device)
    }

    fn rng_salt(&self) -> u64 {
        0xC0A1
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::{Circle, ClassTable};
    use crate::model::preset::{Channels, Preset};
    use crate::train::Sample;

    fn square_image(squares: &[(usize, usize, f32)]) -> Tensor {
        // 64x48, dark background, bright or mid squares of 8 px.
        let (w, h) = (64, 48);
        let mut v = vec![-1.0f32; 3 * w * h];
        for &(cx, cy, val) in squares {
            for ch in 0..3 {
                for y in cy - 4..cy + 4 {
                    for x in cx - 4..cx + 4 {
                        v[ch * w * h + y * w + x] = val * (1.0 + ch as f32 * 0.1);
                    }
                }
            }
        }
        Tensor::from_vec(v, (1, 3, h, w), &Device::Cpu).unwrap()
    }

    fn sample(id: &str, squares: &[(usize, usize, f32, u32)]) -> Sample {
        let sq: Vec<_> = squares.iter().map(|&(x, y, v, _)| (x, y, v)).collect();
        Sample {
            id: id.into(),
            input: square_image(&sq),
            circles: squares
                .iter()
                .map(|&(x, y, _, k)| Circle {
                    class: ClassId(k),
                    x: x as f32,
                    y: y as f32,
                    radius: 3.75,
                })
                .collect(),
            needle: None,
        }
    }

    fn set() -> TrainSet {
        TrainSet {
            classes: ClassTable::new(vec!["bright".into(), "mid".into(), "held".into()]),
            samples: vec![
                sample("n0", &[(20, 20, 2.0, 0)]),
                sample("n1", &[(40, 24, 0.5, 1)]),
                sample("h0", &[(12, 12, 2.0, 0), (44, 30, 0.5, 1)]),
                sample("h1", &[(48, 12, 2.0, 0), (16, 32, 0.5, 1)]),
                sample("x", &[(30, 30, 1.0, 2), (10, 10, 2.0, 0)]),
            ],
        }
    }

    #[test]
    fn labelled_episodes_follow_the_rules() {
        let set = set();
        let mut src = LabelledSource::new(&set, &[false; 5], &[ClassId(2)]).unwrap();
        assert_eq!(src.kinds(), vec!["bright".to_string(), "mid".to_string()]);
        let mut rng = Rng::new(3);
        let mut absent = 0;
        for _ in 0..400 {
            let e = src.next(&mut rng).unwrap();
            // The held-out class never shows, in either image.
            assert!(e.hay_parts.iter().all(|p| p.kind != 2));
            let first = &e.needles[0];
            let has = e.hay_parts.iter().any(|p| p.kind == first.kind);
            absent += !has as usize;
            // Each needle's part is of its kind and lies in its image; the needles after
            // the first are of other kinds the haystack holds.
            for n in &e.needles {
                assert!(n.parts.contains(&n.at));
            }
            for n in &e.needles[1..] {
                assert_ne!(n.kind, first.kind);
                assert!(e.hay_parts.iter().any(|p| p.kind == n.kind));
            }
            assert!(e.needles.len() <= NEEDLES_PER_HAYSTACK);
        }
        // About ABSENT_SHARE of the episodes lack the kind (400 draws: 40 ± 18).
        assert!((15..=70).contains(&absent), "{absent}");
        // Skipping images removes them; too little data is a clear error.
        let none = LabelledSource::new(&set, &[true, true, true, true, false], &[]);
        assert!(none.is_err());
    }

    #[test]
    fn a_few_steps_lower_the_loss_on_tiny_episodes() {
        let set = set();
        let mut src = LabelledSource::new(&set, &[false; 5], &[ClassId(2)]).unwrap();
        let cfg = ModelConfig {
            preset: Preset::compare_tiny(),
            channels: Channels::Rgb,
        };
        let (vm, net) = build(&cfg, &Device::Cpu).unwrap();
        compare::init_weights(&vm, 5).unwrap();
        let vars = crate::train::adam::NamedVars::from_iter(
            vm.data()
                .lock()
                .unwrap()
                .iter()
                .map(|(k, v)| (k.clone(), v.clone())),
        );
        let mut adam = crate::train::adam::Adam::new(crate::train::adam::AdamParams::with_lr(3e-3));
        let mut rng = Rng::new(9);
        let mut first = None;
        let mut last = 0.0;
        for _ in 0..40 {
            let eps: Vec<Episode> = (0..4).map(|_| src.next(&mut rng).unwrap()).collect();
            let s = step(&net, &eps, &mut rng).unwrap();
            let t = s.total.to_scalar::<f32>().unwrap();
            assert!(t.is_finite());
            first.get_or_insert(t);
            last = t;
            let g = s.total.backward().unwrap();
            adam.step(&vars, &g).unwrap();
        }
        let first = first.unwrap();
        assert!(last < first * 0.8, "{first} → {last}");
    }
}
