//! What a training run is asked for, in the terms of `needle train`'s flags (a preset by
//! name, the options that change it), and the one mapping from there to a [`TrainConfig`]:
//! the CLI and the engine's background jobs both go through [`TrainSettings::config`], so
//! a flag means the same wherever a run starts.

use super::{TrainConfig, TrainError};
use crate::model::losses::TaskSet;
use crate::model::preset::{Channels, GateNorm, Method, Preset, SIMILARITY_STACK};
use crate::model::weighting::Weighting;

/// A run's settings before they are checked. `Default` is `needle train`'s defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainSettings {
    /// The one-shot method; `None`: the preset's (a full preset name such as `compare`
    /// or `cpu` says it), else the caller's default preset's.
    pub method: Option<Method>,
    /// A preset name; `None`: the caller's default (the engine: the active model's preset,
    /// else its default preset). With a method, a size (`cpu`, `tiny`, `paper`) picks
    /// that method's table of that size.
    pub preset: Option<String>,
    /// See [`TrainConfig::init_weights`].
    pub init_weights: Option<String>,
    /// See [`TrainConfig::stream`].
    pub stream: Option<super::stream::StreamSpec>,
    pub channels: Channels,
    pub iterations: u64,
    /// Class names held out of training.
    pub holdout: Vec<String>,
    pub tasks: TaskSet,
    pub weighting: Weighting,
    /// `None`: the preset's.
    pub batch: Option<usize>,
    /// `None`: the preset's.
    pub lr: Option<f64>,
    pub seed: u64,
    pub checkpoint_every: u64,
    /// See [`TrainConfig::split_seed`].
    pub split_seed: Option<u64>,
    /// See [`TrainConfig::needle_crop`].
    pub needle_crop: Option<f32>,
    /// See [`TrainConfig::switch_pairs`].
    pub switch_pairs: bool,
    /// `None`: the preset's.
    pub gate_norm: Option<GateNorm>,
    /// The network's input size (W, H) instead of the preset's.
    pub input: Option<(usize, usize)>,
    /// Adds the similarity gate (needs `needle_crop`).
    pub similarity_gate: bool,
    /// The stack whose output the similarity gate compares.
    pub similarity_stack: usize,
    /// The similarity loss's weight (needs the similarity gate).
    pub similarity_loss: Option<f32>,
    /// The similarity output mask (needs the similarity gate).
    pub similarity_output: bool,
}

impl Default for TrainSettings {
    fn default() -> Self {
        Self {
            method: None,
            preset: None,
            init_weights: None,
            stream: None,
            channels: Channels::Rgb,
            iterations: 4000,
            holdout: Vec::new(),
            tasks: TaskSet::default(),
            weighting: Weighting::Aux,
            batch: None,
            lr: None,
            seed: 1,
            checkpoint_every: 500,
            split_seed: Some(1),
            needle_crop: None,
            switch_pairs: false,
            gate_norm: None,
            input: None,
            similarity_gate: false,
            similarity_stack: SIMILARITY_STACK,
            similarity_loss: None,
            similarity_output: false,
        }
    }
}

impl TrainSettings {
    /// The run's configuration, checked; `default_preset` names the preset when the
    /// settings do not. Every refusal is a [`TrainError::Config`] naming the flag.
    pub fn config(&self, default_preset: &str) -> Result<TrainConfig, TrainError> {
        let bad = |m: String| TrainError::Config(m);
        let name = self.preset.as_deref().unwrap_or(default_preset);
        let mut preset = match self.method {
            Some(m) => Preset::for_method(m, name).ok_or_else(|| {
                bad(format!(
                    "preset {name:?} is not a {m} preset (sizes: cpu, tiny, paper; names: {})",
                    Preset::names().join(", ")
                ))
            })?,
            None => Preset::by_name(name).ok_or_else(|| {
                bad(format!(
                    "unknown preset {name:?} (known: {})",
                    Preset::names().join(", ")
                ))
            })?,
        };
        let method = crate::infer::method::info(&preset);
        if !method.gated {
            let paper_only = [
                (self.needle_crop.is_some(), "--needle-crop"),
                (self.switch_pairs, "--switch-pairs"),
                (self.gate_norm.is_some(), "--gate-norm"),
                (self.similarity_gate, "--similarity-gate"),
                (self.similarity_loss.is_some(), "--similarity-loss"),
                (self.similarity_output, "--similarity-output"),
                (self.tasks != TaskSet::default(), "--tasks"),
                (self.weighting != Weighting::Aux, "--weighting"),
            ];
            if let Some((_, flag)) = paper_only.iter().find(|(set, _)| *set) {
                return Err(bad(format!(
                    "{flag} is an option of the paper's method; the {} method has no gates, tasks or crops (use --method paper)",
                    method.name
                )));
            }
        }
        if self.stream.is_some() && !method.streams {
            return Err(bad(format!(
                "--data synth:KINDS trains on rendered episodes, which the {} method does not; add --method compare",
                method.name
            )));
        }
        if self.init_weights.is_some() && !method.fine_tunes {
            return Err(bad(format!(
                "--init-from fine-tunes a model; the {} method trains from scratch",
                method.name
            )));
        }
        if let Some(g) = self.gate_norm {
            preset.gate_norm = g;
        }
        if let Some((w, h)) = self.input {
            (preset.input_width, preset.input_height) = (w, h);
            preset
                .validate()
                .map_err(|e| bad(format!("--input: {e}")))?;
        }
        if let Some(w) = self.similarity_loss {
            if !self.similarity_gate {
                return Err(bad(
                    "--similarity-loss needs --similarity-gate: it trains the gate's cosine map"
                        .into(),
                ));
            }
            if !(w.is_finite() && w > 0.0) {
                return Err(bad(format!(
                    "--similarity-loss {w}: must be a positive number"
                )));
            }
            preset.similarity_loss = Some(w);
        }
        if self.similarity_output {
            if !self.similarity_gate {
                return Err(bad(
                    "--similarity-output needs --similarity-gate: it multiplies the map by the gate's cosine map"
                        .into(),
                ));
            }
            preset.similarity_output = true;
        }
        if self.similarity_gate {
            let f = self.needle_crop.ok_or_else(|| {
                bad("--similarity-gate needs --needle-crop F: the prototype is pooled over the part at the needle's centre".into())
            })?;
            if f.is_nan() || f < 1.0 {
                return Err(bad(format!("--needle-crop {f}: must be at least 1")));
            }
            preset.similarity = Some(1.0 / f);
            preset.similarity_stack = self.similarity_stack;
            preset
                .validate()
                .map_err(|e| bad(format!("--similarity-stack: {e}")))?;
        }
        let mut cfg = TrainConfig::new(preset, self.channels);
        cfg.iterations = self.iterations;
        cfg.holdout = self.holdout.clone();
        cfg.tasks = self.tasks;
        cfg.weighting = self.weighting;
        cfg.seed = self.seed;
        cfg.checkpoint_every = self.checkpoint_every;
        cfg.split_seed = self.split_seed;
        cfg.needle_crop = self.needle_crop;
        cfg.switch_pairs = self.switch_pairs;
        cfg.init_weights = self.init_weights.clone();
        cfg.stream = self.stream.clone();
        if let Some(b) = self.batch {
            cfg.batch = b;
        }
        if let Some(lr) = self.lr {
            cfg.lr = lr;
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_needle_trains() {
        let cfg = TrainSettings::default().config("tiny").unwrap();
        let plain = TrainConfig::new(Preset::tiny(), Channels::Rgb);
        assert_eq!(cfg, plain);
        let named = TrainSettings {
            preset: Some("cpu".into()),
            ..Default::default()
        };
        assert_eq!(named.config("tiny").unwrap().preset.name, "cpu");
    }

    #[test]
    fn options_that_change_the_preset_are_checked_here() {
        let s = TrainSettings {
            preset: Some("tiny".into()),
            similarity_loss: Some(0.5),
            ..Default::default()
        };
        let e = s.config("tiny").unwrap_err().to_string();
        assert!(
            e.contains("--similarity-loss needs --similarity-gate"),
            "{e}"
        );
        let s = TrainSettings {
            similarity_gate: true,
            ..Default::default()
        };
        let e = s.config("tiny").unwrap_err().to_string();
        assert!(e.contains("needs --needle-crop"), "{e}");
        let s = TrainSettings {
            similarity_gate: true,
            needle_crop: Some(3.0),
            similarity_output: true,
            ..Default::default()
        };
        let p = s.config("tiny").unwrap().preset;
        assert_eq!(p.similarity, Some(1.0 / 3.0));
        assert!(p.similarity_output);
        let e = TrainSettings {
            preset: Some("huge".into()),
            ..Default::default()
        }
        .config("tiny")
        .unwrap_err();
        assert!(matches!(e, TrainError::Config(ref m) if m.contains("unknown preset")));
        let e = TrainSettings {
            batch: Some(0),
            ..Default::default()
        }
        .config("tiny")
        .unwrap_err();
        assert!(e.to_string().contains("--batch"), "{e}");
    }
}
