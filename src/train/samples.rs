//! Training samples in memory at the network's resolution: the input tensor and the
//! circles in network pixels. Loaded from a dataset folder or from the workspace store.

use std::path::Path;

use candle_core::{Device, Tensor};

use super::sampler::SampleClasses;
use super::TrainError;
use crate::data::image_io::{self, DecodeLimits};
use crate::data::prepare::prepare;
use crate::data::{Dataset, Frame};
use crate::domain::{Circle, ClassTable};
use crate::model::net::input_tensor;
use crate::model::preset::{Channels, Preset};

#[derive(Debug, Clone)]
pub struct Sample {
    pub id: String,
    /// [1, C, H, W], normalised for the network.
    pub input: Tensor,
    /// In network pixels.
    pub circles: Vec<Circle>,
}

#[derive(Debug, Clone)]
pub struct TrainSet {
    pub classes: ClassTable,
    pub samples: Vec<Sample>,
}

impl TrainSet {
    pub fn sample_classes(&self) -> Vec<SampleClasses> {
        self.samples
            .iter()
            .map(|s| SampleClasses {
                classes: s.circles.iter().map(|c| c.class).collect(),
            })
            .collect()
    }

    /// Reads every scene of a needle dataset folder, on all cores.
    pub fn from_dataset(
        dir: &Path,
        preset: &Preset,
        channels: Channels,
        device: &Device,
    ) -> Result<Self, TrainError> {
        let ds = Dataset::open(dir)?;
        let limits = DecodeLimits::default();
        let jobs: Vec<(
            String,
            std::path::PathBuf,
            Option<std::path::PathBuf>,
            Vec<Circle>,
        )> = ds
            .meta
            .scenes
            .iter()
            .map(|s| {
                let depth = match channels {
                    Channels::Rgbd => s.depth.as_ref().map(|d| ds.path(d)),
                    Channels::Rgb => None,
                };
                Ok((
                    s.id.clone(),
                    ds.path(&s.rgb),
                    depth,
                    s.circles(&ds.classes)?,
                ))
            })
            .collect::<Result<_, TrainError>>()?;
        if channels == Channels::Rgbd && ds.meta.scenes.iter().any(|s| s.depth.is_none()) {
            return Err(TrainError::Data(
                "--channels rgbd needs depth for every scene; this dataset lacks some (use --channels rgb)"
                    .into(),
            ));
        }
        let load = |(id, rgb, depth, circles): &(
            String,
            std::path::PathBuf,
            Option<std::path::PathBuf>,
            Vec<Circle>,
        )|
         -> Result<Sample, TrainError> {
            let rgb = image_io::read_rgb(rgb, &limits)?;
            let depth = match depth {
                Some(p) => {
                    let (w, h, d) = image_io::read_depth(p, &limits)?;
                    if (w, h) != rgb.dimensions() {
                        return Err(TrainError::Data(format!(
                            "{}: depth and colour sizes differ",
                            p.display()
                        )));
                    }
                    Some(d)
                }
                None => None,
            };
            let frame = Frame { rgb, depth };
            sample_from_frame(id.clone(), &frame, circles, preset, channels, device)
        };
        let samples = parallel_map(&jobs, load)?;
        Ok(Self {
            classes: ds.classes.clone(),
            samples,
        })
    }
}

impl TrainSet {
    /// Samples from frames already read (the workspace store's labelled frames).
    pub fn from_frames(
        classes: ClassTable,
        frames: &[(String, Frame, Vec<Circle>)],
        preset: &Preset,
        channels: Channels,
        device: &Device,
    ) -> Result<Self, TrainError> {
        let samples = parallel_map(frames, |(id, frame, circles)| {
            sample_from_frame(id.clone(), frame, circles, preset, channels, device)
        })?;
        Ok(Self { classes, samples })
    }
}

/// One frame with its circles in frame pixels → a sample at network resolution.
pub fn sample_from_frame(
    id: String,
    frame: &Frame,
    circles: &[Circle],
    preset: &Preset,
    channels: Channels,
    device: &Device,
) -> Result<Sample, TrainError> {
    let p = prepare(frame, preset.input_width, preset.input_height);
    let depth = match channels {
        Channels::Rgbd => Some(p.depth.as_deref().ok_or_else(|| {
            TrainError::Data(format!(
                "image {id} has no depth but --channels rgbd was asked for"
            ))
        })?),
        Channels::Rgb => None,
    };
    let input = input_tensor(&p.rgb, depth, p.width, p.height, channels, device)?;
    Ok(Sample {
        id,
        input,
        circles: circles.iter().map(|c| p.to_net(c)).collect(),
    })
}

/// Maps `f` over `items` on all cores, keeping the order; the first error wins.
pub fn parallel_map<T: Sync, R: Send>(
    items: &[T],
    f: impl Fn(&T) -> Result<R, TrainError> + Sync,
) -> Result<Vec<R>, TrainError> {
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .clamp(1, 8);
    let chunk = items.len().div_ceil(threads).max(1);
    let results: Vec<Result<Vec<R>, TrainError>> = std::thread::scope(|s| {
        let handles: Vec<_> = items
            .chunks(chunk)
            .map(|c| s.spawn(|| c.iter().map(&f).collect::<Result<Vec<R>, TrainError>>()))
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(TrainError::Data("a loader thread failed".into())))
            })
            .collect()
    });
    let mut out = Vec::with_capacity(items.len());
    for r in results {
        out.extend(r?);
    }
    Ok(out)
}
