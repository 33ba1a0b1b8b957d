//! `needle status`: what the workspace holds.

use anyhow::Result;
use clap::Args;

use super::{runtime, Home};

#[derive(Args, Debug)]
pub struct StatusArgs {
    #[arg(long)]
    pub json: bool,
}

pub(super) fn run(home: &Home, a: StatusArgs) -> Result<()> {
    let ws = home.workspace()?;
    let rt = runtime()?;
    let (images, classes, models, runs) = rt.block_on(async {
        let store = ws.store().await?;
        ws.recover_runs(&store).await?;
        anyhow::Ok((
            store.count_images().await?,
            store.classes().await?,
            store.models().await?,
            store.runs().await?,
        ))
    })?;
    if a.json {
        println!(
            "{}",
            serde_json::json!({"home": ws.root, "images": images, "classes": classes,
                               "models": models, "runs": runs})
        );
        return Ok(());
    }
    println!("workspace {}", ws.root.display());
    println!("  images:  {images}");
    println!(
        "  classes: {}",
        classes
            .iter()
            .map(|c| c.name.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    );
    println!("  models:");
    for m in &models {
        println!("    {:>4}  {:<9}  {}", m.id, m.state.as_str(), m.file);
    }
    println!("  training runs:");
    for r in runs.iter().take(10) {
        println!(
            "    {:>4}  {:<11}  {}/{} iterations",
            r.id,
            r.status.as_str(),
            r.iterations_done,
            r.iterations_total
        );
    }
    Ok(())
}
