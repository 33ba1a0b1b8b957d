//! The training loop: one iteration = a batch of needle/haystack pairs, the passes that the
//! active tasks need, the weighted total loss, one Adam step. Deterministic for a seed: all
//! randomness (init, sampling, dropout) comes from one saved [`Rng`], so a run resumed from
//! a checkpoint reaches the same weights as one that never stopped.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use candle_core::{Device, Tensor};
use candle_nn::VarMap;

use super::adam::{Adam, AdamParams, NamedVars};
use super::checkpoint::{self, CheckpointMeta};
use super::sampler::{Pair, PairSampler};
use super::{TrainConfig, TrainError, TrainEvent, TrainSet};
use crate::domain::geometry::target_mask;
use crate::domain::{ClassId, Rng};
use crate::model::losses::{self, TaskSet};
use crate::model::net::init_weights;
use crate::model::preset::ModelConfig;
use crate::model::weighting::{self, LossStats, Weighting};
use crate::model::weights;
use crate::modelfile::{build, Built};

/// What a finished (or stopped) run leaves behind.
pub struct TrainOutcome {
    pub iterations_done: u64,
    /// True when the stop flag ended the run before its last iteration.
    pub stopped: bool,
    pub seconds: f64,
    pub varmap: VarMap,
    pub last_losses: [Option<f32>; 4],
    /// The sidecar of the last checkpoint written.
    pub checkpoint: PathBuf,
    pub classes: Vec<String>,
}

/// A periodic evaluation during training (`needle train --eval-every N`): called with the
/// iteration and the network as it stands (an unsaved `infer::Model`, eval mode); its JSON
/// result becomes a [`TrainEvent::Eval`]. Both methods' loops call it.
pub struct EvalHook<'a> {
    pub every: u64,
    #[allow(clippy::type_complexity)]
    pub run: &'a mut dyn FnMut(u64, &crate::infer::Model) -> Result<serde_json::Value, TrainError>,
}

#[allow(clippy::too_many_arguments)]
pub fn train(
    cfg: &TrainConfig,
    set: &TrainSet,
    run_dir: &Path,
    resume: bool,
    stop: &AtomicBool,
    device: &Device,
    mut eval: Option<EvalHook<'_>>,
    on_event: &mut dyn FnMut(TrainEvent),
) -> Result<TrainOutcome, TrainError> {
    cfg.validate()?;
    let tasks: TaskSet = cfg.tasks;
    let weighting: Weighting = cfg.weighting;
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
    let sampler = PairSampler::new(&per_sample, &holdout)?;
    let mcfg = ModelConfig {
        preset: cfg.preset.clone(),
        channels: cfg.channels,
    };
    let built = build(&mcfg, device)?;
    let vars: NamedVars = built.named_vars();
    let params = AdamParams::with_lr(cfg.lr);

    let mut rng = Rng::derive(cfg.seed, 0x7EA1);
    let mut stats = LossStats::new();
    let mut adam = Adam::new(params);
    let mut start = 0u64;
    let mut seconds_before = 0.0f64;
    let mut last_losses = [None; 4];
    if resume {
        let (found, _skipped) = checkpoint::latest(run_dir)?;
        let l = found.ok_or_else(|| {
            TrainError::Checkpoint(format!(
                "no usable checkpoint in {} to resume from",
                run_dir.display()
            ))
        })?;
        if l.meta.config.preset != cfg.preset || l.meta.config.channels != cfg.channels {
            return Err(TrainError::Checkpoint(
                "the checkpoint was made with another preset or channels".into(),
            ));
        }
        built.load_checkpoint_bytes(&l.weights)?;
        let moments = candle_core::safetensors::load_buffer(&l.adam, device)?;
        adam = Adam::restore(params, l.meta.adam_step, moments, &vars, device)?;
        rng = l.meta.rng.clone();
        stats = l.meta.loss_stats.clone();
        start = l.meta.iteration;
        seconds_before = l.meta.seconds;
        last_losses = l.meta.last_losses;
    } else {
        init_weights(&built.varmap, cfg.seed)?;
        init_weights(&built.aux_varmap, cfg.seed ^ 0xA0C5)?;
    }

    let class_names: Vec<String> = set.classes.names().to_vec();
    on_event(TrainEvent::Started {
        preset: cfg.preset.name.clone(),
        iterations: cfg.iterations,
        start_iteration: start,
        pairs: sampler.pair_count(),
        classes: sampler
            .classes()
            .iter()
            .filter_map(|c| set.classes.name(*c).map(str::to_string))
            .collect(),
        parameters: weights::parameter_count(&built.varmap),
    });

    let save = |iteration: u64,
                rng: &Rng,
                stats: &LossStats,
                adam: &Adam,
                last: [Option<f32>; 4],
                seconds: f64|
     -> Result<PathBuf, TrainError> {
        let w = built.checkpoint_bytes()?;
        let a = safetensors::serialize(adam.state_tensors(), None)
            .map_err(|e| TrainError::Checkpoint(format!("cannot encode optimizer state: {e}")))?;
        let meta = CheckpointMeta {
            iteration,
            config: cfg.clone(),
            classes: class_names.clone(),
            rng: rng.clone(),
            loss_stats: stats.clone(),
            adam_step: adam.step,
            weights_file: String::new(),
            weights_sha256: String::new(),
            adam_file: String::new(),
            adam_sha256: String::new(),
            last_losses: last,
            seconds,
        };
        let side = checkpoint::save(run_dir, meta, &w, &a)?;
        checkpoint::prune(run_dir, cfg.keep_checkpoints);
        Ok(side)
    };

    let t0 = Instant::now();
    let mut rate = 0.0f32;
    let mut last_side = None;
    let mut it = start;
    while it < cfg.iterations {
        if stop.load(Ordering::Relaxed) {
            let secs = seconds_before + t0.elapsed().as_secs_f64();
            let side = save(it, &rng, &stats, &adam, last_losses, secs)?;
            on_event(TrainEvent::Stopped { iteration: it });
            return Ok(TrainOutcome {
                iterations_done: it,
                stopped: true,
                seconds: secs,
                varmap: built.varmap,
                last_losses,
                checkpoint: side,
                classes: class_names,
            });
        }
        let step_start = Instant::now();
        let pairs = if cfg.switch_pairs {
            sampler.switch_batch(&mut rng, cfg.batch)
        } else {
            sampler.batch(&mut rng, cfg.batch)
        };
        let step = step(
            &built, set, &pairs, tasks, &weighting, &stats, &mut rng, device,
        )?;
        if !step.total.is_finite() {
            return Err(TrainError::NotFinite(it + 1));
        }
        let grads = step.total_tensor.backward()?;
        adam.step(&vars, &grads)?;
        stats.update(step.losses);
        last_losses = step.losses;
        it += 1;

        let dt = step_start.elapsed().as_secs_f32().max(1e-6);
        rate = if rate == 0.0 {
            1.0 / dt
        } else {
            0.9 * rate + 0.1 / dt
        };
        on_event(TrainEvent::Iteration {
            iteration: it,
            total: cfg.iterations,
            losses: step.losses,
            weights: step.weights,
            total_loss: step.total,
            similarity_loss: step.similarity,
            pickup_px: step.pickup_px,
            iterations_per_second: rate,
            eta_seconds: (cfg.iterations - it) as f32 / rate.max(1e-6),
        });
        if let Some(hook) = eval.as_mut() {
            if hook.every > 0 && (it.is_multiple_of(hook.every) || it == cfg.iterations) {
                let model = crate::infer::Model::unsaved(&built.net, device);
                let metrics = (hook.run)(it, &model)?;
                on_event(TrainEvent::Eval {
                    iteration: it,
                    metrics,
                });
            }
        }
        if it.is_multiple_of(cfg.checkpoint_every) || it == cfg.iterations {
            let secs = seconds_before + t0.elapsed().as_secs_f64();
            let side = save(it, &rng, &stats, &adam, last_losses, secs)?;
            on_event(TrainEvent::Checkpoint {
                iteration: it,
                file: side.display().to_string(),
            });
            last_side = Some(side);
        }
    }
    let seconds = seconds_before + t0.elapsed().as_secs_f64();
    let checkpoint = match last_side {
        Some(s) => s,
        // Resumed at the end already: the newest checkpoint is the result.
        None => save(it, &rng, &stats, &adam, last_losses, seconds)?,
    };
    on_event(TrainEvent::Finished {
        iterations: it,
        seconds,
        file: checkpoint.display().to_string(),
    });
    Ok(TrainOutcome {
        iterations_done: it,
        stopped: false,
        seconds,
        varmap: built.varmap,
        last_losses,
        checkpoint,
        classes: class_names,
    })
}

struct Step {
    total_tensor: Tensor,
    total: f32,
    losses: [Option<f32>; 4],
    weights: [f32; 4],
    /// The similarity loss before its weight; None when it is off.
    similarity: Option<f32>,
    pickup_px: f32,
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
    let total = total_tensor.to_scalar::<f32>()?;
    Ok(Step {
        total_tensor,
        total,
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ops::{with_backend, Backend};
    use crate::model::preset::{Channels, Preset};

    fn curve(backend: Backend) -> Vec<[Option<f32>; 4]> {
        with_backend(backend, || {
            let dev = Device::Cpu;
            let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("datasets/fixture");
            let set = TrainSet::from_dataset(&fixture, &Preset::tiny(), Channels::Rgb, None, &dev)
                .unwrap();
            let mut cfg = TrainConfig::new(Preset::tiny(), Channels::Rgb);
            cfg.iterations = 12;
            cfg.checkpoint_every = 1000;
            cfg.lr = 1e-3;
            let dir = tempfile::tempdir().unwrap();
            let stop = AtomicBool::new(false);
            let mut losses = Vec::new();
            train(&cfg, &set, dir.path(), false, &stop, &dev, None, &mut |e| {
                if let TrainEvent::Iteration { losses: l, .. } = e {
                    losses.push(l);
                }
            })
            .unwrap();
            losses
        })
    }

    /// Per iteration, the largest relative difference of the four tasks' losses.
    fn rel_diffs(fast: &[[Option<f32>; 4]], stock: &[[Option<f32>; 4]]) -> Vec<f32> {
        fast.iter()
            .zip(stock)
            .map(|(a, b)| {
                (0..4)
                    .map(|k| {
                        let (a, b) = (a[k].unwrap(), b[k].unwrap());
                        (a - b).abs() / b.abs().max(1e-3)
                    })
                    .fold(0.0, f32::max)
            })
            .collect()
    }

    #[test]
    fn fast_kernels_give_candles_loss_curve() {
        // The fp32 kernels; AMX's bf16 products are the next test's.
        let fast = crate::model::kernels::amx::without(|| curve(Backend::Fast));
        let stock = curve(Backend::Candle);
        assert_eq!(fast.len(), 12);
        let rel = rel_diffs(&fast, &stock);
        // The first step sees identical weights: only the order of fp32 sums differs.
        assert!(rel[0] < 1e-4, "first iteration differs by {}", rel[0]);
        // Adam's normalised steps then amplify those last-bit differences a little each
        // iteration (its update is ±lr wherever a gradient is tiny): 12 steps stay within 1 %.
        let worst = rel.iter().copied().fold(0.0, f32::max);
        assert!(worst < 1e-2, "relative differences per iteration: {rel:?}");
    }

    /// With AMX (where the CPU has it) the 3x3 convs' products take bf16 factors, about
    /// 2^-8 of each product, so the first iteration is within 1e-2 of candle's (not 1e-4),
    /// and the curve follows candle's within the spread such perturbations grow to: the
    /// fp32 test above shows Adam amplifying last-bit differences step by step.
    #[test]
    fn amx_kernels_follow_candles_loss_curve() {
        if !crate::model::kernels::amx::available() {
            eprintln!("no AMX here: nothing to check");
            return;
        }
        let (fast, stock) = (curve(Backend::Fast), curve(Backend::Candle));
        let rel = rel_diffs(&fast, &stock);
        eprintln!("AMX loss curve, relative differences per iteration: {rel:?}");
        assert!(rel[0] < 1e-2, "first iteration differs by {}", rel[0]);
        let mean = rel.iter().sum::<f32>() / rel.len() as f32;
        assert!(mean < 5e-2, "relative differences per iteration: {rel:?}");
    }
}
