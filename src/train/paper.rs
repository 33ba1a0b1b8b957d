//! The paper's method in training (Schnieders et al., AAMAS 2019): one iteration = a batch
//! of needle/haystack pairs from labelled frames, the passes that the active tasks need
//! (Task 1 needle in haystack, Task 2 all parts, Task 3 the needle in its own image,
//! Task 4 the needle vectors' spread), their weighted total (the auxiliary network, the
//! code's variance weighting, or equal weights). The loop around it is `run.rs`'s.

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

use super::adam::NamedVars;
use super::methods::{Step, TrainStep};
use super::sampler::{Pair, PairSampler};
use super::{TrainConfig, TrainError, TrainSet};
use crate::domain::geometry::target_mask;
use crate::domain::{ClassId, Rng};
use crate::model::losses::{self, TaskSet};
use crate::model::net::{init_weights, OneShotNet};
use crate::model::preset::ModelConfig;
use crate::model::weighting::{self, AuxNet, LossStats, Weighting};
use crate::model::weights;

/// The network and the paper's auxiliary weighting net. They live in two VarMaps: a model
/// file holds the network alone (inference needs nothing else), a training checkpoint
/// holds both (an exact resume needs the auxnet too).
pub struct Built {
    pub varmap: VarMap,
    pub net: OneShotNet,
    pub aux_varmap: VarMap,
    pub aux: AuxNet,
}

pub fn build(cfg: &ModelConfig, device: &Device) -> Result<Built, crate::model::ModelError> {
    let varmap = VarMap::new();
    let net = OneShotNet::new(cfg, VarBuilder::from_varmap(&varmap, DType::F32, device))?;
    let aux_varmap = VarMap::new();
    let aux = AuxNet::new(VarBuilder::from_varmap(&aux_varmap, DType::F32, device))?;
    Ok(Built {
        varmap,
        net,
        aux_varmap,
        aux,
    })
}

impl Built {
    /// Every variable of both nets by checkpoint name (the auxnet's start with `aux.`).
    pub fn named_vars(&self) -> std::collections::BTreeMap<String, candle_core::Var> {
        let mut out = std::collections::BTreeMap::new();
        for vm in [&self.varmap, &self.aux_varmap] {
            let data = vm.data().lock().unwrap_or_else(|p| p.into_inner());
            out.extend(data.iter().map(|(k, v)| (k.clone(), v.clone())));
        }
        out
    }

    /// Both nets' weights in one safetensors buffer.
    pub fn checkpoint_bytes(&self) -> Result<Vec<u8>, crate::model::ModelError> {
        let vars = self.named_vars();
        safetensors::serialize(
            vars.iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())),
            None,
        )
        .map_err(|e| crate::model::ModelError::Invalid(format!("cannot encode weights: {e}")))
    }

    /// Restores both nets from [`Built::checkpoint_bytes`], through the strict loader of
    /// each (every variable present, same shapes, finite).
    pub fn load_checkpoint_bytes(&self, bytes: &[u8]) -> Result<(), crate::model::ModelError> {
        let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| {
            crate::model::ModelError::Invalid(format!("not a safetensors file: {e}"))
        })?;
        let (mut aux, mut net) = (Vec::new(), Vec::new());
        for (name, view) in st.tensors() {
            if name.starts_with("aux.") {
                aux.push((name, view));
            } else {
                net.push((name, view));
            }
        }
        let enc = |v: Vec<(String, safetensors::tensor::TensorView<'_>)>| {
            safetensors::serialize(v, None).map_err(|e| {
                crate::model::ModelError::Invalid(format!("cannot re-encode weights: {e}"))
            })
        };
        let (net, aux) = (enc(net)?, enc(aux)?);
        weights::load_safetensors(&self.varmap, &net)?;
        weights::load_safetensors(&self.aux_varmap, &aux)
    }
}

/// The paper's training step on a labelled set: pairs drawn by the [`PairSampler`] from the
/// training side of the split (held-out classes never shown).
pub struct PaperTrainer<'a> {
    built: Built,
    set: &'a TrainSet,
    sampler: PairSampler,
    tasks: TaskSet,
    weighting: Weighting,
    switch_pairs: bool,
    batch: usize,
    device: Device,
}

impl<'a> PaperTrainer<'a> {
    pub fn new(
        cfg: &TrainConfig,
        mcfg: &ModelConfig,
        set: Option<&'a TrainSet>,
        device: &Device,
    ) -> Result<Self, TrainError> {
        let set = set.ok_or_else(|| {
            TrainError::Config(
                "the paper's method trains on labelled frames, not on a synth: stream".into(),
            )
        })?;
        let holdout = set.class_ids(&cfg.holdout)?;
        let mut per_sample = set.sample_classes();
        for (i, skip) in set
            .split_skip(&holdout, cfg.split_seed)
            .into_iter()
            .enumerate()
        {
            if skip {
                per_sample[i].classes.clear();
            }
        }
        Ok(Self {
            built: build(mcfg, device)?,
            set,
            sampler: PairSampler::new(&per_sample, &holdout)?,
            tasks: cfg.tasks,
            weighting: cfg.weighting,
            switch_pairs: cfg.switch_pairs,
            batch: cfg.batch,
            device: device.clone(),
        })
    }
}

impl TrainStep for PaperTrainer<'_> {
    fn vars(&self) -> NamedVars {
        self.built.named_vars()
    }

    fn init(&mut self, seed: u64, init: Option<&[u8]>) -> Result<(), TrainError> {
        init_weights(&self.built.varmap, seed)?;
        init_weights(&self.built.aux_varmap, seed ^ 0xA0C5)?;
        if let Some(bytes) = init {
            weights::load_safetensors(&self.built.varmap, bytes)?;
        }
        Ok(())
    }

    fn checkpoint_weights(&self) -> Result<Vec<u8>, TrainError> {
        Ok(self.built.checkpoint_bytes()?)
    }

    fn load_checkpoint(&mut self, bytes: &[u8]) -> Result<(), TrainError> {
        Ok(self.built.load_checkpoint_bytes(bytes)?)
    }

    fn model_weights(&self) -> Result<Vec<u8>, TrainError> {
        Ok(weights::to_safetensors(&self.built.varmap)?)
    }

    fn parameters(&self) -> usize {
        weights::parameter_count(&self.built.varmap)
    }

    fn started(&self) -> (usize, Vec<String>) {
        let classes = self
            .sampler
            .classes()
            .iter()
            .filter_map(|c| self.set.classes.name(*c).map(str::to_string))
            .collect();
        (self.sampler.pair_count(), classes)
    }

    fn classes(&self) -> Vec<String> {
        self.set.classes.names().to_vec()
    }

    fn step(&mut self, rng: &mut Rng, stats: &LossStats) -> Result<Step, TrainError> {
        let pairs = if self.switch_pairs {
            self.sampler.switch_batch(rng, self.batch)
        } else {
            self.sampler.batch(rng, self.batch)
        };
        step(
            &self.built,
            self.set,
            &pairs,
            self.tasks,
            &self.weighting,
            stats,
            rng,
            &self.device,
        )
    }

    fn model(&self, device: &Device) -> crate::infer::Model {
        crate::infer::Model::unsaved(Box::new(self.built.net.clone()), device)
    }

    fn rng_salt(&self) -> u64 {
        0x7EA1
    }
}

/// Targets for a batch: [B,1,H,W] masks drawn from circles in network pixels.
fn masks(
    pairs: &[Pair],
    set: &TrainSet,
    pick: impl Fn(&Pair) -> (usize, Option<ClassId>),
    needle_role: bool,
    w: usize,
    h: usize,
    device: &Device,
) -> Result<Tensor, TrainError> {
    let mut data = Vec::with_capacity(pairs.len() * w * h);
    for p in pairs {
        let (idx, class) = pick(p);
        let sample = if needle_role {
            set.samples[idx].as_needle()
        } else {
            &set.samples[idx]
        };
        let m = target_mask(&sample.circles, w, h, |c| class.is_none_or(|k| k == c));
        data.extend_from_slice(&m.data);
    }
    Ok(Tensor::from_vec(data, (pairs.len(), 1, h, w), device)?)
}

#[allow(clippy::too_many_arguments)]
fn step(
    built: &Built,
    set: &TrainSet,
    pairs: &[Pair],
    tasks: TaskSet,
    weighting: &Weighting,
    stats: &LossStats,
    rng: &mut Rng,
    device: &Device,
) -> Result<Step, TrainError> {
    let (w, h) = (
        built.net.config().preset.input_width,
        built.net.config().preset.input_height,
    );
    let needles: Vec<&Tensor> = pairs
        .iter()
        .map(|p| &set.samples[p.needle].as_needle().input)
        .collect();
    let needles = Tensor::cat(&needles, 0)?;
    let haystacks: Vec<&Tensor> = pairs
        .iter()
        .map(|p| &set.samples[p.haystack].input)
        .collect();
    let haystacks = Tensor::cat(&haystacks, 0)?;
    let vector = built.net.needle_vector(&needles, Some(rng))?;

    let mut losses: [Option<Tensor>; 4] = [None, None, None, None];
    let mut pickup_px = f32::NAN;
    let mut similarity = None;
    if tasks.t1 {
        let preset = &built.net.config().preset;
        let (pred, cosine) = built
            .net
            .segment_with_cosine(&haystacks, Some(&vector), Some(rng))?;
        let target = masks(
            pairs,
            set,
            |p| (p.haystack, Some(p.class)),
            false,
            w,
            h,
            device,
        )?;
        if let (Some(weight), Some(cos)) = (preset.similarity_loss, cosine) {
            let l = losses::similarity_loss(&cos, &target, preset.similarity_cell())?;
            similarity = Some((l, weight));
        }
        losses[0] = Some(losses::soft_iou_loss(&pred, &target)?);
        pickup_px = mean_pickup_error(&pred, pairs, set)?;
    }
    if tasks.t2 {
        let pred = built.net.segment(&haystacks, None, Some(rng))?;
        let target = masks(pairs, set, |p| (p.haystack, None), false, w, h, device)?;
        losses[1] = Some(losses::soft_iou_loss(&pred, &target)?);
    }
    if tasks.t3 {
        let pred = built.net.segment(&needles, Some(&vector), Some(rng))?;
        let target = masks(
            pairs,
            set,
            |p| (p.needle, Some(p.class)),
            true,
            w,
            h,
            device,
        )?;
        losses[2] = Some(losses::soft_iou_loss(&pred, &target)?);
    }
    if tasks.t4 {
        let classes: Vec<u32> = pairs.iter().map(|p| p.class.0).collect();
        losses[3] = Some(losses::vector_spread_loss(&vector, &classes)?);
    }
    let values: [Option<f32>; 4] =
        [0, 1, 2, 3].map(|k| losses[k].as_ref().and_then(|t| t.to_scalar::<f32>().ok()));
    let aux = matches!(weighting, Weighting::Aux).then_some(&built.aux);
    let (mut total_tensor, weights) = weighting::combine(weighting, &losses, aux, stats)?;
    // Added after the weighting so that the paper's four-task weighting (and the auxnet's
    // inputs) stay as they were without it.
    let similarity = match similarity {
        Some((l, weight)) => {
            total_tensor = (total_tensor + l.affine(weight as f64, 0.0)?)?;
            Some(l.to_scalar::<f32>()?)
        }
        None => None,
    };
    Ok(Step {
        total: total_tensor,
        losses: values,
        weights,
        similarity,
        pickup_px,
    })
}

/// Mean distance from the map's centroid to the nearest pickup point of the needle's class
/// in each haystack (network pixels): the logged pickup distance.
fn mean_pickup_error(pred: &Tensor, pairs: &[Pair], set: &TrainSet) -> Result<f32, TrainError> {
    let pts = losses::pickup_points(&pred.detach())?.to_vec2::<f32>()?;
    let mut sum = 0.0;
    for (p, xy) in pairs.iter().zip(pts) {
        let d = set.samples[p.haystack]
            .circles
            .iter()
            .filter(|c| c.class == p.class)
            .map(|c| ((c.x - xy[0]).powi(2) + (c.y - xy[1]).powi(2)).sqrt())
            .fold(f32::INFINITY, f32::min);
        sum += d;
    }
    Ok(sum / pairs.len().max(1) as f32)
}
