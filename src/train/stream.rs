//! Training on a stream of fresh synthetic episodes (`needle train --data synth:KINDS`):
//! the episodes of `data::synth` rendered on a background thread at the network's size,
//! turned into network inputs and part lists, each used once. The stream's settings are part
//! of the run's configuration, so a resumed run asks for exactly the episodes it had not
//! used yet (episode i of a seed is a pure function of i).

use std::collections::HashMap;
use std::str::FromStr;

use candle_core::Device;
use serde::{Deserialize, Serialize};

use super::episodes::{Episode, EpisodeSource, Needle, Part, NEEDLES_PER_HAYSTACK};
use super::TrainError;
use crate::data::synth::{EpisodeConfig, EpisodeOptions, EpisodeStream, SynthScene};
use crate::data::Frame;
use crate::domain::Rng;
use crate::infer::{self, InputSpec};

/// What a stream run renders. Stored in the run's configuration.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct StreamSpec {
    /// `robocup`, `procedural` or `mixed`.
    pub kinds: String,
    /// How many procedural kinds exist (ids 0..N).
    pub procedural_kinds: u32,
    /// Kinds that never appear (a list like `p03700-p03999,Axis,M20`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub holdout_kinds: Option<String>,
    /// Parts per haystack, `MIN-MAX`.
    pub parts: String,
    /// The stream's seed (episode i of it is always the same episode).
    pub seed: u64,
}

pub use crate::data::synth::DEFAULT_PROCEDURAL_KINDS;

impl StreamSpec {
    /// `synth:procedural`, `synth:mixed`, `synth:robocup` (with `:SEED` optionally); `None`
    /// for anything that is not a `synth:` source (a folder).
    pub fn parse_data(s: &str) -> Option<Result<StreamSpec, TrainError>> {
        let rest = s.strip_prefix("synth:")?;
        let (kinds, seed) = match rest.split_once(':') {
            Some((k, seed)) => match u64::from_str(seed) {
                Ok(v) => (k, v),
                Err(_) => {
                    return Some(Err(TrainError::Config(format!(
                        "--data {s}: the seed after the second ':' must be a number"
                    ))))
                }
            },
            None => (rest, 1),
        };
        Some(Ok(StreamSpec {
            kinds: kinds.to_string(),
            procedural_kinds: DEFAULT_PROCEDURAL_KINDS,
            holdout_kinds: None,
            parts: "3-8".into(),
            seed,
        }))
    }

    /// The episode configuration at `spec`'s size, with `holdout` class names added to the
    /// held-out kinds; checked (an unknown kind name or a bad range is one sentence).
    pub fn episode_config(
        &self,
        spec: &InputSpec,
        holdout: &[String],
    ) -> Result<EpisodeConfig, TrainError> {
        let mut held: Vec<String> = self.holdout_kinds.iter().cloned().collect();
        held.extend(holdout.iter().cloned());
        let held = (!held.is_empty()).then(|| held.join(","));
        let o = EpisodeOptions {
            kinds: &self.kinds,
            procedural_kinds: self.procedural_kinds,
            only_kinds: None,
            holdout_kinds: held.as_deref(),
            target_kinds: None,
            parts: &self.parts,
            width: spec.width as u32,
            height: spec.height as u32,
            depth: spec.channels == crate::model::preset::Channels::Rgbd,
            absent_share: 0.1,
            random_colour_share: 0.2,
            hard_share: 0.5,
            // The second needle of a haystack (NEEDLES_PER_HAYSTACK) is a switch needle.
            switch_needles: true,
        };
        EpisodeConfig::from_options(&o).map_err(|e| TrainError::Config(e.to_string()))
    }
}

/// A stream of rendered episodes as training episodes.
pub struct StreamSource {
    cfg: EpisodeConfig,
    seed: u64,
    threads: usize,
    stream: Option<EpisodeStream>,
    spec: InputSpec,
    device: Device,
    kinds: HashMap<String, u32>,
}

impl StreamSource {
    /// `threads` renderers in the background (1 is enough at 256x192: rendering an episode
    /// costs a few ms against a training step's hundreds).
    pub fn new(
        cfg: EpisodeConfig,
        seed: u64,
        threads: usize,
        spec: InputSpec,
        device: &Device,
    ) -> Self {
        Self {
            cfg,
            seed,
            threads,
            stream: None,
            spec,
            device: device.clone(),
            kinds: HashMap::new(),
        }
    }

    fn kind(&mut self, name: &str) -> u32 {
        let n = self.kinds.len() as u32;
        *self.kinds.entry(name.to_string()).or_insert(n)
    }

    fn image(&self, s: &SynthScene) -> Result<(candle_core::Tensor, (f32, f32)), TrainError> {
        let frame = Frame {
            rgb: s.rgb.clone(),
            depth: s.depth.clone(),
        };
        let (input, _) = infer::prepare(&frame, &self.spec, &self.device)
            .map_err(|e| TrainError::Data(e.to_string()))?;
        let scale = input.scale();
        Ok((input.into_tensor(), scale))
    }
}

impl StreamSource {
    /// A needle scene as a training needle of `kind` (its part: the object of that kind).
    fn needle(&mut self, s: &SynthScene, kind: &str, index: u64) -> Result<Needle, TrainError> {
        let (image, (nx, ny)) = self.image(s)?;
        let at = s
            .objects
            .iter()
            .find(|o| o.class == kind)
            .map(|o| (o.x * nx, o.y * ny))
            .ok_or_else(|| {
                TrainError::Data(format!("episode {index} has no {kind} needle part"))
            })?;
        Ok(Needle {
            image,
            at,
            parts: s.objects.iter().map(|o| (o.x * nx, o.y * ny)).collect(),
            kind: self.kind(kind),
        })
    }
}

impl EpisodeSource for StreamSource {
    fn next(&mut self, _rng: &mut Rng) -> Result<Episode, TrainError> {
        if self.stream.is_none() {
            self.skip_to(0);
        }
        let ep = match self.stream.as_mut() {
            Some(s) => s.next_episode(),
            None => return Err(TrainError::Data("the episode stream did not start".into())),
        };
        let (haystack, (sx, sy)) = self.image(&ep.haystack)?;
        let hay_parts = ep
            .haystack
            .objects
            .iter()
            .map(|o| {
                let kind = self.kind(&o.class);
                Part {
                    x: o.x * sx,
                    y: o.y * sy,
                    kind,
                }
            })
            .collect();
        let mut needles = vec![self.needle(&ep.needle, &ep.target, ep.index)?];
        for (kind, scene) in ep.switch_needles.iter().take(NEEDLES_PER_HAYSTACK - 1) {
            needles.push(self.needle(scene, kind, ep.index)?);
        }
        Ok(Episode {
            haystack,
            hay_parts,
            needles,
        })
    }

    fn skip_to(&mut self, episodes: u64) {
        self.stream = Some(EpisodeStream::start_at(
            self.cfg.clone(),
            self.seed,
            self.threads,
            episodes,
        ));
    }

    fn kinds(&self) -> Vec<String> {
        vec![self.cfg.pool.about().to_string()]
    }

    fn pairs(&self) -> usize {
        0
    }
}
