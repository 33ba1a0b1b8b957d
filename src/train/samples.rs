//! Training samples in memory at the network's resolution: the input tensor (made by
//! `infer::prepare`, as every model input is) and the circles in network pixels. Loaded from
//! a dataset folder or from the workspace store.

use std::path::Path;

use candle_core::{Device, Tensor};

use super::sampler::SampleClasses;
use super::TrainError;
use crate::data::image_io::{self, DecodeLimits};
use crate::data::{Dataset, Frame};
use crate::domain::{Circle, ClassId, ClassTable};
use crate::infer::{self, InferError, InputSpec};
use crate::model::preset::{Channels, Preset};

#[derive(Debug, Clone)]
pub struct Sample {
    pub id: String,
    /// [1, C, H, W], normalised for the network.
    pub input: Tensor,
    /// In network pixels.
    pub circles: Vec<Circle>,
    /// The same image cropped around its one part, when the run crops needles: what the
    /// needle pass and Task 3 see of it.
    pub needle: Option<Box<Sample>>,
}

impl Sample {
    /// What this image is when it serves as a needle.
    pub fn as_needle(&self) -> &Sample {
        self.needle.as_deref().unwrap_or(self)
    }
}

#[derive(Debug, Clone)]
pub struct TrainSet {
    pub classes: ClassTable,
    pub samples: Vec<Sample>,
}

impl TrainSet {
    /// The ids of held-out class names; an unknown name is an error that lists the known.
    pub fn class_ids(&self, names: &[String]) -> Result<Vec<ClassId>, TrainError> {
        names
            .iter()
            .map(|n| {
                self.classes.id(n).ok_or_else(|| {
                    TrainError::Config(format!(
                        "unknown class {n:?} in --holdout (known: {})",
                        self.classes.names().join(", ")
                    ))
                })
            })
            .collect()
    }

    /// Which images training leaves out: without a hold-out and with a split seed, the
    /// fixed-seed 1/5 that `needle eval` and the swap gate judge on; with a hold-out, none
    /// here (the samplers drop the images that show a held-out class).
    pub fn split_skip(&self, holdout: &[ClassId], split_seed: Option<u64>) -> Vec<bool> {
        let mut skip = vec![false; self.samples.len()];
        if let (true, Some(seed)) = (holdout.is_empty(), split_seed) {
            let ids: Vec<&str> = self.samples.iter().map(|s| s.id.as_str()).collect();
            let (_, held) = crate::domain::split::split_80_20(&ids, seed);
            for i in held {
                skip[i] = true;
            }
        }
        skip
    }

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
        needle_crop: Option<f32>,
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
            sample_from_frame(
                id.clone(),
                &frame,
                circles,
                preset,
                channels,
                needle_crop,
                device,
            )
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
        needle_crop: Option<f32>,
        device: &Device,
    ) -> Result<Self, TrainError> {
        let samples = parallel_map(frames, |(id, frame, circles)| {
            sample_from_frame(
                id.clone(),
                frame,
                circles,
                preset,
                channels,
                needle_crop,
                device,
            )
        })?;
        Ok(Self { classes, samples })
    }
}

/// One frame with its circles in frame pixels → a sample at network resolution (with its
/// needle crop, when `needle_crop` is set and the frame shows one part).
pub fn sample_from_frame(
    id: String,
    frame: &Frame,
    circles: &[Circle],
    preset: &Preset,
    channels: Channels,
    needle_crop: Option<f32>,
    device: &Device,
) -> Result<Sample, TrainError> {
    let needle = match (needle_crop, circles) {
        (Some(f), [c]) => {
            let aspect = preset.input_width as f32 / preset.input_height as f32;
            let (crop, cc) = crate::data::prepare::crop_around(frame, c, f, aspect);
            Some(Box::new(sample_from_frame(
                id.clone(),
                &crop,
                &[cc],
                preset,
                channels,
                None,
                device,
            )?))
        }
        _ => None,
    };
    let spec = InputSpec::of_preset(preset, channels);
    let (input, p) = infer::prepare(frame, &spec, device).map_err(|e| match e {
        InferError::NoDepth => TrainError::Data(format!(
            "image {id} has no depth but --channels rgbd was asked for"
        )),
        e => e.into(),
    })?;
    Ok(Sample {
        id,
        input: input.into_tensor(),
        circles: circles.iter().map(|c| p.to_net(c)).collect(),
        needle,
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::ClassId;

    #[test]
    fn single_part_images_get_a_needle_crop_when_asked() {
        let frame = Frame {
            rgb: image::RgbImage::from_pixel(640, 480, image::Rgb([10, 20, 30])),
            depth: None,
        };
        let one = [Circle {
            class: ClassId(1),
            x: 100.0,
            y: 400.0,
            radius: 37.5,
        }];
        let p = Preset::tiny();
        let dev = Device::Cpu;
        let s = sample_from_frame("a".into(), &frame, &one, &p, Channels::Rgb, Some(2.0), &dev)
            .unwrap();
        let n = s.needle.as_deref().expect("a needle crop");
        assert_eq!(n.input.dims(), s.input.dims());
        // The crop is 2 diameters (150 px) high: the part fills it, 37.5 * 48 / 150 network
        // pixels in radius instead of 37.5 * 48 / 480 in the whole image.
        let r = n.circles[0].radius;
        assert!(
            (r - 37.5 * p.input_height as f32 / 150.0).abs() < 1e-3,
            "{r}"
        );
        assert!((s.circles[0].radius - 37.5 * p.input_height as f32 / 480.0).abs() < 1e-3);
        // Centred on the part (the box did not have to shift here).
        assert!((n.circles[0].x - p.input_width as f32 / 2.0).abs() < 0.5);
        assert!((n.circles[0].y - p.input_height as f32 / 2.0).abs() < 0.5);
        assert!(std::ptr::eq(s.as_needle(), n));
        // Haystacks and runs without the option keep the whole image.
        let two = [one[0], Circle { x: 500.0, ..one[0] }];
        let h = sample_from_frame("b".into(), &frame, &two, &p, Channels::Rgb, Some(2.0), &dev)
            .unwrap();
        assert!(h.needle.is_none());
        let w = sample_from_frame("c".into(), &frame, &one, &p, Channels::Rgb, None, &dev).unwrap();
        assert!(w.needle.is_none() && std::ptr::eq(w.as_needle(), &w));
    }
}
