//! `needle status`: what the workspace holds.

use anyhow::Result;
use clap::Args;

use super::{runtime, Home};

#[derive(Args, Debug)]
pub struct StatusArgs {
    #[command(flatten)]
    pub place: super::HomeArgs,
    /// One JSON object on stdout instead of text.
    #[arg(long)]
    pub json: bool,
}

pub(super) fn run(home: &Home, a: StatusArgs) -> Result<()> {
    let ws = home.workspace()?;
    let rt = runtime()?;
    let (images, classes, models, runs, active) = rt.block_on(async {
        let store = ws.store().await?;
        ws.recover_runs(&store).await?;
        anyhow::Ok((
            store.count_images().await?,
            store.classes().await?,
            store.models().await?,
            store.runs().await?,
            store.active_model().await?,
        ))
    })?;
    let serving = needle::engine::serving::describe(active.as_ref());
    if a.json {
        println!(
            "{}",
            serde_json::json!({"home": ws.root, "images": images, "classes": classes,
                               "serving": serving, "models": models, "runs": runs})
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
    println!(
        "  serving: {}",
        serving["summary"].as_str().unwrap_or("none")
    );
    println!("  models:");
    if models.is_empty() {
        println!("    none trained here yet");
    }
    for m in &models {
        println!("    {:>4}  {:<9}  {}", m.id, m.state.as_str(), m.file);
        if let Some(r) = m.reason.as_deref().filter(|r| !r.is_empty()) {
            println!("          {}", one_line(r));
        }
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
        if let Some(e) = r.error.as_deref().filter(|e| !e.is_empty()) {
            println!("          {}", one_line(e));
        }
    }
    Ok(())
}

/// A message as one line (a stored error may hold a chain across lines).
fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}
