//! `needle plot-losses`: per-task training losses from run logs, as a PNG chart.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;

use needle::train::TrainEvent;

use super::BadInput;

#[derive(Args, Debug)]
pub struct PlotLossesArgs {
    /// Training event logs; each becomes one group of lines, named by its file name.
    #[arg(required = true)]
    pub logs: Vec<PathBuf>,
    /// The PNG picture to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Moving-average window in iterations.
    #[arg(long, default_value_t = 50)]
    pub smooth: usize,
    /// Only these tasks (e.g. 1 or 1,2).
    #[arg(long, value_delimiter = ',')]
    pub task: Vec<usize>,
    /// The plot's title.
    #[arg(long, default_value = "Training loss per task")]
    pub title: String,
}

pub(super) fn run(a: PlotLossesArgs) -> Result<()> {
    use needle::plot::{line_chart, smooth, Series};
    let mut series = Vec::new();
    for log in &a.logs {
        let text = std::fs::read_to_string(log)
            .map_err(|e| BadInput(format!("cannot read {}: {e}", log.display())))?;
        let name = log
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let mut per_task: [Vec<(f64, f64)>; 4] = Default::default();
        for line in text.lines() {
            let Ok(TrainEvent::Iteration {
                iteration, losses, ..
            }) = serde_json::from_str::<TrainEvent>(line)
            else {
                continue;
            };
            for (k, l) in losses.iter().enumerate() {
                if let Some(l) = l {
                    per_task[k].push((iteration as f64, *l as f64));
                }
            }
        }
        for (k, pts) in per_task.iter().enumerate() {
            if pts.is_empty() || (!a.task.is_empty() && !a.task.contains(&(k + 1))) {
                continue;
            }
            series.push(Series {
                name: format!("{name}: T{}", k + 1),
                points: smooth(pts, a.smooth),
            });
        }
    }
    if series.is_empty() {
        bail!(BadInput("the logs hold no training iterations".into()));
    }
    line_chart(&a.out, &a.title, "iteration", "loss", &series, (960, 600))?;
    println!("wrote {} ({} lines)", a.out.display(), series.len());
    Ok(())
}
