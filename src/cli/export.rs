//! `needle export`: the workspace's labels as COCO JSON.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;

use super::{runtime, BadInput, Home};

#[derive(Args, Debug)]
pub struct ExportArgs {
    #[command(flatten)]
    pub place: super::HomeArgs,
    /// The file to write.
    pub file: PathBuf,
    /// The file format: coco (circles as polygons and keypoints).
    #[arg(long, default_value = "coco")]
    pub format: String,
}

pub(super) fn run(home: &Home, a: ExportArgs) -> Result<()> {
    if a.format != "coco" {
        bail!(BadInput(format!(
            "unknown export format {:?} (expected coco)",
            a.format
        )));
    }
    let ws = home.workspace()?;
    let rt = runtime()?;
    let (classes, images) = rt.block_on(async {
        let store = ws.store().await?;
        anyhow::Ok(ws.export_images(&store).await?)
    })?;
    let doc = needle::data::export::coco(&images, &classes);
    let n = doc["annotations"].as_array().map(|a| a.len()).unwrap_or(0);
    needle::data::write_atomic(&a.file, serde_json::to_string_pretty(&doc)?.as_bytes())?;
    println!(
        "wrote {} images and {} circles to {}",
        images.len(),
        n,
        a.file.display()
    );
    Ok(())
}
