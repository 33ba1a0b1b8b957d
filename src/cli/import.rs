//! `needle import`: a dataset folder into the workspace.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;

use needle::data::image_io::DecodeLimits;
use needle::data::import::{self, Format};
use needle::store::{ImageSource, Origin};

use super::{runtime, BadInput, Home};

#[derive(Args, Debug)]
pub struct ImportArgs {
    #[command(flatten)]
    pub place: super::HomeArgs,
    /// The dataset folder.
    pub dir: PathBuf,
    /// needle (dataset.json), robocup (the authors' RGBD PNG + coords .npy), folder (plain images, unlabelled).
    #[arg(long, default_value = "needle")]
    pub format: String,
    /// One JSON object on stdout (the counts and the skipped files) instead of text.
    #[arg(long)]
    pub json: bool,
}

pub(super) fn run(home: &Home, a: ImportArgs) -> Result<()> {
    let format: Format = a.format.parse().map_err(BadInput)?;
    let items = import::read_dir(&a.dir, format, &DecodeLimits::default())
        .map_err(|e| BadInput(e.to_string()))?;
    let ws = home.workspace()?;
    let rt = runtime()?;
    let summary = rt.block_on(async {
        let store = ws.store().await?;
        let mut shown = 0usize;
        let s = ws
            .import(&store, items, ImageSource::Import, &mut |s| {
                for p in &s.problems[shown..] {
                    eprintln!("needle: {p}");
                }
                shown = s.problems.len();
            })
            .await?;
        store
            .append_event(
                "import",
                Origin::Cli,
                &format!("dir:{}", a.dir.display()),
                serde_json::to_value(&s)?,
            )
            .await?;
        anyhow::Ok(s)
    })?;
    if a.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        println!(
            "imported {} images with {} labels into {}; {} duplicates skipped, {} problems",
            summary.imported,
            summary.labels,
            ws.root.display(),
            summary.duplicates,
            summary.problems.len()
        );
    }
    if summary.imported == 0 && summary.duplicates == 0 && !summary.problems.is_empty() {
        bail!(BadInput(format!(
            "nothing could be imported from {}",
            a.dir.display()
        )));
    }
    Ok(())
}
