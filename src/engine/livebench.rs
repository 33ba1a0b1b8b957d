//! The live benchmark (`needle bench --live`): the engine as the default app runs it, on a
//! throw-away home: the bundled model, a prototype captured from a synthetic needle scene,
//! the synthetic camera producing frames faster than inference can take them (so the
//! figure is the inference loop's own rate), and a probe that does what a front end does
//! every few milliseconds (read the newest result, read the store) and times it. The same
//! is measured again while a background training job runs, the case where the floor
//! machine's two cores are shared.
//!
//! It measures; it prints nothing (the CLI renders the report).

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::Serialize;

use super::{CropBox, Engine, EngineOptions, PrototypeImage, Result, SynthSource};
use crate::data::synth::{render_scene, SynthConfig};
use crate::data::Frame;
use crate::infer::BundledModel;
use crate::store::Origin;
use crate::train::TrainSettings;

/// One phase of the benchmark.
#[derive(Debug, Clone, Serialize)]
pub struct LivePhase {
    pub name: String,
    pub seconds: f64,
    /// Segmented frames per second (results published by the live loop).
    pub fps: f64,
    pub frames_in: u64,
    pub frames_dropped: u64,
    /// A front end's request (newest result + one store read): latency in ms.
    pub probe_p50_ms: f64,
    pub probe_p99_ms: f64,
    pub probe_max_ms: f64,
    pub probes: usize,
    /// The engine's own time per segmented frame (prepare, network, instances), median of
    /// the results the probe saw, in ms.
    pub segment_p50_ms: f64,
    /// Training iterations per second during the phase (when a job ran), and how many.
    pub train_iterations_per_s: Option<f64>,
    pub train_iterations: Option<u64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct LiveBench {
    pub model: String,
    pub preset: String,
    pub frame: (u32, u32),
    pub phases: Vec<LivePhase>,
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// A needle scene of `class` (the first single-part scene that shows it), cropped around
/// the part.
fn needle_of(cfg: &SynthConfig, class: &str) -> Option<(Frame, CropBox)> {
    let ncfg = SynthConfig {
        needle_share: 1.0,
        ..cfg.clone()
    };
    (0..500u64).find_map(|i| {
        let s = render_scene(&ncfg, 99, i);
        let [o] = s.objects.as_slice() else {
            return None;
        };
        if o.class != class {
            return None;
        }
        let half = (o.radius * 3.0).max(16.0);
        let (w, h) = (s.rgb.width() as f32, s.rgb.height() as f32);
        let x0 = (o.x - half).clamp(0.0, w - 1.0);
        let y0 = (o.y - half).clamp(0.0, h - 1.0);
        let crop = CropBox {
            x: x0 as u32,
            y: y0 as u32,
            width: ((o.x + half).min(w) - x0).max(1.0) as u32,
            height: ((o.y + half).min(h) - y0).max(1.0) as u32,
        };
        Some((
            Frame {
                rgb: s.rgb,
                depth: s.depth,
            },
            crop,
        ))
    })
}

/// Runs the benchmark in `home` (which should be empty: it becomes a workspace) with
/// `model` as the bundled model; `fixture` (a needle dataset) gives the training job its
/// labels. Each phase runs `seconds`.
pub async fn live_bench(
    home: &Path,
    model: BundledModel,
    fixture: &Path,
    seconds: f64,
) -> Result<LiveBench> {
    let described = model.describe();
    let opts = EngineOptions {
        bundled_model: model,
        ..Default::default()
    };
    let engine = Engine::open(home, opts).await?;
    let active = engine.active().ok_or(super::EngineError::NoModel)?;
    let preset = active.model.config().preset.name.clone();
    let cam = SynthSource::demo();
    let frame = (cam.config().width, cam.config().height);
    let (needle, crop) = needle_of(cam.config(), "M20").ok_or_else(|| {
        super::EngineError::Invalid("no synthetic needle scene of M20 was found".into())
    })?;
    let proto = engine
        .capture_prototype(
            "M20",
            PrototypeImage::Frame {
                frame: needle,
                crop: Some(crop),
            },
            Origin::Cli,
        )
        .await?;
    let fast = SynthSource::new(cam.config().clone(), 2019, 240.0, 240.0);
    let live = engine.start_camera(Box::new(fast), vec![proto.class_id])?;
    // Warm up: the first frames pay for the needle vector and the allocator.
    tokio::time::sleep(Duration::from_millis(500)).await;

    let mut phases = vec![phase(&engine, &live, "live alone", seconds, None).await?];

    // The same with a training job on the fixture's labels.
    let items = crate::data::import::read_dir(
        fixture,
        crate::data::import::Format::Needle,
        &crate::data::image_io::DecodeLimits::default(),
    )
    .map_err(|e| super::EngineError::Invalid(e.to_string()))?;
    engine
        .workspace()
        .import(
            engine.store(),
            items,
            crate::store::ImageSource::Import,
            &mut |_| {},
        )
        .await?;
    let run = engine
        .start_training(
            TrainSettings {
                iterations: 1_000_000,
                checkpoint_every: 1_000_000,
                ..Default::default()
            },
            Origin::Cli,
        )
        .await?;
    // Let the job load its data and start iterating.
    let mut events = engine.subscribe();
    let deadline = Instant::now() + Duration::from_secs(120);
    while Instant::now() < deadline {
        match tokio::time::timeout(Duration::from_secs(1), events.recv()).await {
            Ok(Ok(super::EngineEvent::Training { .. })) => break,
            Ok(Ok(super::EngineEvent::JobFailed { error, .. })) => {
                return Err(super::EngineError::Invalid(format!(
                    "the benchmark's training job failed: {error}"
                )))
            }
            _ => {}
        }
    }
    phases.push(phase(&engine, &live, "live while training", seconds, Some(run.id)).await?);
    let _ = engine.cancel_training(Origin::Cli).await;
    let _ = engine.wait_training().await;
    engine.stop_camera();
    drop(live);
    Ok(LiveBench {
        model: described,
        preset,
        frame,
        phases,
    })
}

async fn phase(
    engine: &Engine,
    live: &Arc<super::LiveHandle>,
    name: &str,
    seconds: f64,
    run: Option<i64>,
) -> Result<LivePhase> {
    let done0 = live.stats();
    // Training progress comes from the job's events (the store hears only checkpoints).
    let mut events = engine.subscribe();
    let (mut it_first, mut it_last) = (None::<(u64, Instant)>, None::<(u64, Instant)>);
    let t0 = Instant::now();
    let mut lat = Vec::new();
    let (mut seg_ms, mut last_seq) = (Vec::new(), 0u64);
    let mut tick = tokio::time::interval(Duration::from_millis(20));
    while t0.elapsed().as_secs_f64() < seconds {
        tick.tick().await;
        let s = Instant::now();
        let latest = live.latest();
        let _ = engine.store().count_images().await?;
        lat.push(s.elapsed().as_secs_f64() * 1e3);
        if let Some(r) = latest {
            if r.seq != last_seq {
                last_seq = r.seq;
                if let Ok(seg) = &r.result {
                    seg_ms.push(seg.elapsed_ms);
                }
            }
        }
        while let Ok(e) = events.try_recv() {
            if let super::EngineEvent::Training {
                progress: crate::train::TrainEvent::Iteration { iteration, .. },
                ..
            } = e
            {
                let now = (iteration, Instant::now());
                it_first.get_or_insert(now);
                it_last = Some(now);
            }
        }
    }
    let dt = t0.elapsed().as_secs_f64();
    let done1 = live.stats();
    let train_rate = match (run, it_first, it_last) {
        (Some(_), Some((i0, t0)), Some((i1, t1))) if t1 > t0 => {
            Some((i1 - i0) as f64 / (t1 - t0).as_secs_f64())
        }
        (Some(_), _, _) => Some(0.0),
        _ => None,
    };
    lat.sort_by(|a, b| a.total_cmp(b));
    seg_ms.sort_by(|a, b| a.total_cmp(b));
    Ok(LivePhase {
        name: name.into(),
        seconds: dt,
        fps: (done1.frames_done - done0.frames_done) as f64 / dt,
        frames_in: done1.frames_in - done0.frames_in,
        frames_dropped: done1.frames_dropped - done0.frames_dropped,
        probe_p50_ms: percentile(&lat, 0.5),
        probe_p99_ms: percentile(&lat, 0.99),
        probe_max_ms: lat.last().copied().unwrap_or(f64::NAN),
        probes: lat.len(),
        segment_p50_ms: percentile(&seg_ms, 0.5),
        train_iterations_per_s: train_rate,
        train_iterations: run.map(|_| match (it_first, it_last) {
            (Some((a, _)), Some((b, _))) => b - a + 1,
            _ => 0,
        }),
    })
}
