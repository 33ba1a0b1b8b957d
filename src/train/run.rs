//! The training loop, written once for every method: resume from the last checkpoint,
//! iterations of the method's [`TrainStep`] with one Adam step each, checkpoints (every
//! `checkpoint_every` iterations and when stopped), progress events, the evaluation hook and
//! the finish. Deterministic for a seed: all randomness (init, sampling, dropout) comes from
//! one saved [`Rng`], so a run resumed from a checkpoint reaches the same weights as one that
//! never stopped.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use candle_core::Device;

use super::adam::{Adam, AdamParams};
use super::checkpoint::{self, CheckpointMeta};
use super::methods::TrainStep;
use super::{TrainConfig, TrainError, TrainEvent};
use crate::domain::Rng;
use crate::model::weighting::LossStats;

/// What a finished (or stopped) run leaves behind.
pub struct TrainOutcome {
    pub iterations_done: u64,
    /// True when the stop flag ended the run before its last iteration.
    pub stopped: bool,
    pub seconds: f64,
    /// The model file's weights (safetensors): the network alone.
    pub weights: Vec<u8>,
    pub last_losses: [Option<f32>; 4],
    /// The sidecar of the last checkpoint written.
    pub checkpoint: PathBuf,
    pub classes: Vec<String>,
}

/// A periodic evaluation during training (`needle train --eval-every N`): called with the
/// iteration and the network as it stands (an unsaved `infer::Model`, eval mode); its JSON
/// result becomes a [`TrainEvent::Eval`].
pub struct EvalHook<'a> {
    pub every: u64,
    #[allow(clippy::type_complexity)]
    pub run: &'a mut dyn FnMut(u64, &crate::infer::Model) -> Result<serde_json::Value, TrainError>,
}

/// Trains (or resumes) a run in `run_dir`: `cfg.iterations` iterations of `trainer`'s step;
/// checkpoints every `cfg.checkpoint_every` and when `stop` is raised. `init` (a model's
/// weights as safetensors) starts a new run from a trained model instead of random weights:
/// re-training.
#[allow(clippy::too_many_arguments)]
pub fn train(
    cfg: &TrainConfig,
    trainer: &mut dyn TrainStep,
    init: Option<&[u8]>,
    run_dir: &Path,
    resume: bool,
    stop: &AtomicBool,
    device: &Device,
    mut eval: Option<EvalHook<'_>>,
    on_event: &mut dyn FnMut(TrainEvent),
) -> Result<TrainOutcome, TrainError> {
    cfg.validate()?;
    let vars = trainer.vars();
    let params = AdamParams::with_lr(cfg.lr);
    let mut rng = Rng::derive(cfg.seed, trainer.rng_salt());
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
        trainer.load_checkpoint(&l.weights)?;
        let moments = candle_core::safetensors::load_buffer(&l.adam, device)?;
        adam = Adam::restore(params, l.meta.adam_step, moments, &vars, device)?;
        rng = l.meta.rng.clone();
        stats = l.meta.loss_stats.clone();
        start = l.meta.iteration;
        seconds_before = l.meta.seconds;
        last_losses = l.meta.last_losses;
    } else {
        trainer.init(cfg.seed, init)?;
    }
    trainer.skip_to(start);

    let classes = trainer.classes();
    let (pairs, shown) = trainer.started();
    on_event(TrainEvent::Started {
        preset: cfg.preset.name.clone(),
        iterations: cfg.iterations,
        start_iteration: start,
        pairs,
        classes: shown,
        parameters: trainer.parameters(),
        loss_names: crate::infer::method::info(&cfg.preset)
            .loss_names
            .map(str::to_string),
    });

    let save = |trainer: &dyn TrainStep,
                iteration: u64,
                rng: &Rng,
                stats: &LossStats,
                adam: &Adam,
                last: [Option<f32>; 4],
                seconds: f64|
     -> Result<PathBuf, TrainError> {
        let w = trainer.checkpoint_weights()?;
        let a = safetensors::serialize(adam.state_tensors(), None)
            .map_err(|e| TrainError::Checkpoint(format!("cannot encode optimizer state: {e}")))?;
        let meta = CheckpointMeta {
            iteration,
            config: cfg.clone(),
            classes: classes.clone(),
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
            let side = save(&*trainer, it, &rng, &stats, &adam, last_losses, secs)?;
            on_event(TrainEvent::Stopped { iteration: it });
            return Ok(TrainOutcome {
                iterations_done: it,
                stopped: true,
                seconds: secs,
                weights: trainer.model_weights()?,
                last_losses,
                checkpoint: side,
                classes,
            });
        }
        let step_start = Instant::now();
        let step = trainer.step(&mut rng, &stats)?;
        let total = step.total.to_scalar::<f32>()?;
        if !total.is_finite() {
            return Err(TrainError::NotFinite(it + 1));
        }
        let grads = step.total.backward()?;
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
            total_loss: total,
            similarity_loss: step.similarity,
            pickup_px: step.pickup_px,
            iterations_per_second: rate,
            eta_seconds: (cfg.iterations - it) as f32 / rate.max(1e-6),
        });
        if let Some(hook) = eval.as_mut() {
            if hook.every > 0 && (it.is_multiple_of(hook.every) || it == cfg.iterations) {
                let model = trainer.model(device);
                let metrics = (hook.run)(it, &model)?;
                on_event(TrainEvent::Eval {
                    iteration: it,
                    metrics,
                });
            }
        }
        if it.is_multiple_of(cfg.checkpoint_every) || it == cfg.iterations {
            let secs = seconds_before + t0.elapsed().as_secs_f64();
            let side = save(&*trainer, it, &rng, &stats, &adam, last_losses, secs)?;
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
        None => save(&*trainer, it, &rng, &stats, &adam, last_losses, seconds)?,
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
        weights: trainer.model_weights()?,
        last_losses,
        checkpoint,
        classes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ops::{with_backend, Backend};
    use crate::model::preset::{Channels, Preset};
    use crate::train::TrainSet;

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
            let mut t = crate::train::methods::trainer(&cfg, Some(&set), &dev).unwrap();
            train(
                &cfg,
                &mut *t,
                None,
                dir.path(),
                false,
                &stop,
                &dev,
                None,
                &mut |e| {
                    if let TrainEvent::Iteration { losses: l, .. } = e {
                        losses.push(l);
                    }
                },
            )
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
