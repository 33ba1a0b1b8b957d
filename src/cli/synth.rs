//! `needle synth`: a synthetic RoboCup@Work-like dataset.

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
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Number of scenes (needles and haystacks together).
    #[arg(long, default_value_t = 1000)]
    pub scenes: usize,
    #[arg(long, default_value_t = 640)]
    pub width: u32,
    #[arg(long, default_value_t = 480)]
    pub height: u32,
    /// Share of single-part scenes (needles), 0..1.
    #[arg(long, default_value_t = 0.5)]
    pub needle_share: f32,
    /// Do not write depth images.
    #[arg(long)]
    pub no_depth: bool,
}

pub(super) fn run(a: SynthArgs) -> Result<()> {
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
