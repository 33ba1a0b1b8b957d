//! `needle synth`: a synthetic RoboCup@Work-like dataset, or one-shot episodes over
//! procedural part kinds (`--episodes`).

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;

use needle::data::synth::{self, SynthConfig};

use super::{bar, BadInput};

#[derive(Args, Debug)]
pub struct SynthArgs {
    /// Output folder (created; must be empty or not exist).
    #[arg(long)]
    pub out: PathBuf,
    /// The random seed: the same seed renders the same dataset.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Number of scenes (needles and haystacks together).
    #[arg(long, default_value_t = 1000)]
    pub scenes: usize,
    /// Image width in pixels.
    #[arg(long, default_value_t = 640)]
    pub width: u32,
    /// Image height in pixels.
    #[arg(long, default_value_t = 480)]
    pub height: u32,
    /// Share of single-part scenes (needles), 0..1.
    #[arg(long, default_value_t = 0.5)]
    pub needle_share: f32,
    /// Do not write depth images.
    #[arg(long)]
    pub no_depth: bool,
    /// Write N one-shot episodes instead of --scenes: per episode a haystack, a needle of
    /// its target kind and a switch needle per other kind, indexed under "episodes" in
    /// dataset.json.
    #[arg(long, value_name = "N")]
    pub episodes: Option<usize>,
    /// Part kinds of the episodes: robocup (the 13 parts), procedural (--procedural-kinds
    /// generated kinds, p00000...), or mixed (both). Other than robocup needs --episodes.
    #[arg(long, default_value = "robocup")]
    pub kinds: String,
    /// How many procedural kinds exist (ids 0 to N-1).
    #[arg(long, value_name = "N", default_value_t = needle::data::synth::DEFAULT_PROCEDURAL_KINDS)]
    pub procedural_kinds: u32,
    /// Kinds that never appear, in any part of any episode (a training set), as a list
    /// like p03700-p03999,Axis,M20 or 3700-3999.
    #[arg(long, value_name = "SPEC")]
    pub holdout_kinds: Option<String>,
    /// Only these kinds appear at all (an evaluation set of unseen kinds); same list form.
    #[arg(long, value_name = "SPEC")]
    pub only_kinds: Option<String>,
    /// Needles only of these kinds, distractors from all that may appear (unseen targets
    /// among known distractors, the paper's protocol); same list form.
    #[arg(long, value_name = "SPEC")]
    pub target_kinds: Option<String>,
    /// Parts per haystack, MIN-MAX.
    #[arg(long, default_value = "3-8")]
    pub parts: String,
    /// Share of haystacks without the needle's kind.
    #[arg(long, default_value_t = 0.1)]
    pub absent_share: f32,
    /// Share of episodes in which every part gets a random colour (shape alone decides).
    #[arg(long, default_value_t = 0.2)]
    pub random_colour_share: f32,
    /// Share of episodes with hard distractors: another kind in the target's colour, the
    /// target's shape in another colour (class KIND.vK).
    #[arg(long, default_value_t = 0.5)]
    pub hard_share: f32,
    /// Do not render switch needles.
    #[arg(long)]
    pub no_switch_needles: bool,
}

pub(super) fn run(a: SynthArgs) -> Result<()> {
    if a.episodes.is_none()
        && (a.kinds != "robocup"
            || a.holdout_kinds.is_some()
            || a.only_kinds.is_some()
            || a.target_kinds.is_some())
    {
        bail!(BadInput(
            "--kinds and the kind lists choose the kinds of one-shot episodes: add --episodes N"
                .into()
        ));
    }
    if let Some(n) = a.episodes {
        return episodes(&a, n);
    }
    if a.scenes == 0 {
        bail!(BadInput("--scenes must be at least 1".into()));
    }
    if !(32..=4096).contains(&a.width) || !(24..=4096).contains(&a.height) {
        bail!(BadInput(
            "--width must be 32..4096 and --height 24..4096".into()
        ));
    }
    if !(0.0..=1.0).contains(&a.needle_share) {
        bail!(BadInput("--needle-share must be between 0 and 1".into()));
    }
    if a.out.join(needle::data::dataset::DATASET_FILE).exists() {
        bail!(BadInput(format!(
            "{} already holds a dataset; choose an empty folder",
            a.out.display()
        )));
    }
    let cfg = SynthConfig {
        width: a.width,
        height: a.height,
        needle_share: a.needle_share,
        depth: !a.no_depth,
    };
    let pb = bar(a.scenes as u64, "rendering");
    let t0 = std::time::Instant::now();
    let meta = synth::write_dataset(&a.out, &cfg, a.seed, a.scenes, &mut |done, _| {
        pb.set_position(done as u64)
    })?;
    pb.finish_and_clear();
    let needles = meta.scenes.iter().filter(|s| s.is_needle()).count();
    println!(
        "wrote {} scenes ({} needles, {} haystacks) to {} in {:.1} s",
        meta.scenes.len(),
        needles,
        meta.scenes.len() - needles,
        a.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

fn episodes(a: &SynthArgs, n: usize) -> Result<()> {
    if n == 0 {
        bail!(BadInput("--episodes must be at least 1".into()));
    }
    let cfg = synth::EpisodeConfig::from_options(&synth::EpisodeOptions {
        kinds: &a.kinds,
        procedural_kinds: a.procedural_kinds,
        only_kinds: a.only_kinds.as_deref(),
        holdout_kinds: a.holdout_kinds.as_deref(),
        target_kinds: a.target_kinds.as_deref(),
        parts: &a.parts,
        width: a.width,
        height: a.height,
        depth: !a.no_depth,
        absent_share: a.absent_share,
        random_colour_share: a.random_colour_share,
        hard_share: a.hard_share,
        switch_needles: !a.no_switch_needles,
    })
    .map_err(|e| BadInput(e.to_string()))?;
    if a.out.join(needle::data::dataset::DATASET_FILE).exists() {
        bail!(BadInput(format!(
            "{} already holds a dataset; choose an empty folder",
            a.out.display()
        )));
    }
    let pb = bar(n as u64, "rendering episodes");
    let t0 = std::time::Instant::now();
    let meta = synth::write_episodes(&a.out, &cfg, a.seed, n, &mut |done, _| {
        pb.set_position(done as u64)
    })?;
    pb.finish_and_clear();
    let absent = meta.episodes.iter().filter(|e| e.absent).count();
    println!(
        "wrote {} episodes ({} scenes, {} absent, {} classes) to {} in {:.1} s",
        meta.episodes.len(),
        meta.scenes.len(),
        absent,
        meta.classes.len(),
        a.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
