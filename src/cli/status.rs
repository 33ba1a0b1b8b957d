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
    let serving = serving(active.as_ref());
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

/// What serves: the store's active model, else the bundled one built into the binary
/// (unless `NEEDLE_BUNDLED=off`), with its method, training and validation figures.
fn serving(active: Option<&needle::store::ModelRow>) -> serde_json::Value {
    let figures = |m: &serde_json::Value| {
        let v = m.get("validation").unwrap_or(m);
        match (v["accuracy"].as_f64(), v["queries"].as_u64()) {
            (Some(a), Some(q)) => format!(", validation accuracy {a:.3} on {q} queries"),
            (Some(a), None) => format!(", validation accuracy {a:.3}"),
            _ => String::new(),
        }
    };
    if let Some(m) = active {
        let preset = m.preset["preset"]["name"]
            .as_str()
            .or(m.preset["name"].as_str())
            .unwrap_or("?");
        let method = needle::model::preset::Preset::by_name(preset)
            .map(|p| p.method().to_string())
            .unwrap_or_else(|| "?".into());
        let iterations = m.metrics["iterations"].as_u64();
        return serde_json::json!({
            "model_id": m.id, "bundled": false, "method": method, "preset": preset,
            "file": m.file, "metrics": m.metrics,
            "summary": format!(
                "model {} ({method}, preset {preset}{}{})",
                m.id,
                iterations.map_or(String::new(), |i| format!(", {i} iterations")),
                figures(&m.metrics)
            ),
        });
    }
    if needle::infer::bundled::switched_off() {
        return serde_json::json!({ "bundled": false, "summary": "none (NEEDLE_BUNDLED=off)" });
    }
    match needle::modelfile::parse_card(needle::infer::bundled::CARD, "bundled") {
        Ok(card) => {
            let method = card.config.preset.method().to_string();
            serde_json::json!({
                "model_id": null, "bundled": true, "method": method,
                "preset": card.config.preset.name, "iterations": card.iterations,
                "classes": card.classes.len(), "training": card.training, "metrics": card.metrics,
                "summary": format!(
                    "the bundled model ({method}, preset {}, {} iterations{}; built into needle, see datasets/bundled/README.md)",
                    card.config.preset.name, card.iterations, figures(&card.metrics)
                ),
            })
        }
        Err(e) => {
            serde_json::json!({ "bundled": true, "summary": format!("the bundled model, whose card does not read: {e}") })
        }
    }
}

/// A message as one line (a stored error may hold a chain across lines).
fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}
