//! `needle eval`: the paper's evaluation of a model (found by `infer::resolve`), as a table,
//! JSON and a report folder; `--holdout all` over every pair's registered model.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;

use needle::infer::{self, BundledModel, Model, Source};
use needle::modelfile::{self, ModelCard};

use super::{check_threshold, device, infer_err, runtime, BadInput, Home};

#[derive(Args, Debug)]
pub struct EvalArgs {
    #[command(flatten)]
    pub place: super::HomeArgs,
    /// A model: a store id (see needle status) or a model file; default the home's active
    /// model, then the bundled one.
    #[arg(long)]
    pub model: Option<String>,
    /// Two held-out classes (A,B: the paper's one-shot protocol), or `all` (every pair's
    /// registered model). Default: the model's own training hold-out, else the 4:1 split.
    #[arg(long)]
    pub holdout: Option<String>,
    /// A needle dataset folder; default the workspace's labelled images.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Write report.md, metrics.json and pictures into this folder.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// The protocol's seed (needle draws, split, haystack order).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// At most this many queries (whole haystacks are kept together).
    #[arg(long)]
    pub max_queries: Option<usize>,
    /// Needles drawn per (haystack, kind).
    #[arg(long, default_value_t = 1)]
    pub needles_per_query: usize,
    /// Images per forward pass.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// The hard IoU's and the instances' threshold.
    #[arg(long, default_value_t = 0.5)]
    pub threshold: f32,
    /// Also score the paper network's own encoder features, pooled over candidate parts
    /// (the true parts, and its ungated map's regions), by cosine with the needle part's:
    /// the compare method's "step 0", for a model of the paper's method.
    #[arg(long)]
    pub step0: bool,
    /// The training run's event log for the learning curves; default the model's run
    /// (runs/run-N/events.jsonl in the home) when the model is a registered one.
    #[arg(long)]
    pub run_log: Option<PathBuf>,
}

fn eval_err(e: needle::eval::EvalError) -> anyhow::Error {
    use needle::eval::EvalError as E;
    match e {
        E::BadInput(m) | E::Data(m) => BadInput(m).into(),
        e => anyhow::Error::from(e),
    }
}

/// The evaluation data: `--data DIR` or the workspace's labelled images.
fn eval_data(home: &Home, data: Option<&Path>) -> Result<(needle::eval::EvalData, String)> {
    use needle::eval::EvalData;
    if let Some(dir) = data {
        return Ok((
            EvalData::open_dataset(dir).map_err(eval_err)?,
            dir.display().to_string(),
        ));
    }
    let ws = home.workspace()?;
    let rt = runtime()?;
    let (classes, frames) = rt.block_on(async {
        let store = ws.store().await?;
        anyhow::Ok(ws.labeled_frames(&store, true).await?)
    })?;
    if frames.is_empty() {
        bail!(BadInput(format!(
            "the workspace {} has no labelled images: import some (needle import DIR) or pass --data DIR",
            ws.root.display()
        )));
    }
    let frames = frames
        .into_iter()
        .map(|(id, f, c)| (format!("image {id}"), f, c))
        .collect();
    Ok((
        EvalData::Frames { classes, frames },
        format!("workspace {}", ws.root.display()),
    ))
}

/// The hold-out a model was trained with (its card's training settings), by name.
fn trained_holdout(card: &ModelCard) -> Vec<String> {
    card.training["holdout"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|v| v.as_str().map(str::to_string))
                .collect()
        })
        .unwrap_or_default()
}

fn eval_one(
    model: &Model,
    data: &needle::eval::EvalData,
    data_label: &str,
    spec: &needle::eval::HoldoutSpec,
    a: &EvalArgs,
) -> Result<needle::eval::EvalOutcome> {
    use needle::eval::{self as ev, HoldoutSpec};
    let infos = data.scene_classes().map_err(eval_err)?;
    let popts = ev::ProtocolOptions {
        needles_per_query: a.needles_per_query.max(1),
        max_queries: a.max_queries,
        ..Default::default()
    };
    let episodes = data.episodes().map_err(eval_err)?;
    let protocol = match spec {
        // A set of episodes is judged on its own episodes unless a pair is named.
        HoldoutSpec::None if !episodes.is_empty() => {
            ev::episode_protocol(&episodes, a.seed, &popts)
        }
        HoldoutSpec::Pair(x, y) => {
            ev::holdout_protocol(&infos, &[*x, *y], a.seed, &popts, data.classes())
        }
        _ => ev::split_protocol(&infos, &data.ids(), a.seed, &popts),
    }
    .map_err(eval_err)?;
    let cfg = model.config().clone();
    let scenes = data
        .load(
            &protocol.scenes(),
            &model.input_spec(),
            model.card().needle_crop(),
            model.device(),
        )
        .map_err(eval_err)?;
    let opts = ev::EvalOptions {
        batch: a.batch.max(1),
        threshold: a.threshold,
        examples: 6,
        controls: true,
    };
    let mut out =
        ev::evaluate(model, &scenes, &protocol, data.classes(), &opts).map_err(eval_err)?;
    if a.step0 {
        let net = model.paper_net().ok_or_else(|| {
            BadInput(
                "--step0 looks inside the paper's network; this model is of the compare method"
                    .into(),
            )
        })?;
        let figures = ev::step0::step0(net, &scenes, &protocol).map_err(eval_err)?;
        out.report.controls.extend(figures);
    }
    let s = &mut out.report.settings;
    s.model = model.label();
    s.data = data_label.to_string();
    s.max_queries = a.max_queries;
    s.preset = cfg.preset.name.clone();
    s.channels = cfg.channels.to_string();
    Ok(out)
}

pub(super) fn run(home: &Home, a: EvalArgs) -> Result<()> {
    use needle::eval::{self as ev, HoldoutSpec};
    check_threshold(a.threshold)?;
    let dev = device()?;
    let (data, data_label) = eval_data(home, a.data.as_deref())?;
    let mut spec = ev::parse_holdout(a.holdout.as_deref(), data.classes()).map_err(eval_err)?;
    if spec == HoldoutSpec::All {
        return eval_all(home, &a, &data, &data_label, &dev);
    }
    let model = runtime()?
        .block_on(infer::resolve_in(
            &home.dir,
            home.store.as_deref(),
            a.model.as_deref(),
            &BundledModel::Embedded,
            &dev,
        ))
        .map_err(infer_err)?;
    let has_episodes = !data.episodes().map_err(eval_err)?.is_empty();
    if spec == HoldoutSpec::None && !has_episodes {
        // A model trained with a hold-out is judged on it unless told otherwise (an
        // episode set is judged on its own episodes).
        let trained = trained_holdout(model.card());
        if trained.len() == 2 {
            spec = ev::parse_holdout(Some(&trained.join(",")), data.classes()).map_err(eval_err)?;
        }
    }
    let out = eval_one(&model, &data, &data_label, &spec, &a)?;
    if let Some(dir) = &a.report {
        let run_id = match model.source() {
            Source::Stored { run_id, .. } => *run_id,
            _ => None,
        };
        let log = a.run_log.clone().or_else(|| {
            run_id.map(|id| {
                home.dir
                    .join(format!("runs/run-{id}"))
                    .join(needle::train::EVENTS_FILE)
            })
        });
        let curves = match log {
            Some(p) if p.exists() => Some(ev::report::read_curves(&p).map_err(eval_err)?),
            Some(p) if a.run_log.is_some() => {
                bail!(BadInput(format!(
                    "the run log {} does not exist",
                    p.display()
                )))
            }
            _ => None,
        };
        ev::report::write_dir(dir, &out, data.classes(), curves.as_deref()).map_err(eval_err)?;
        if !a.json {
            eprintln!("wrote the report to {}", dir.display());
        }
    }
    if a.json {
        println!("{}", serde_json::to_string(&out.report)?);
    } else {
        print!("{}", ev::report::text_table(&out.report));
    }
    Ok(())
}

/// `--holdout all`: every pair's newest registered model trained with that hold-out.
fn eval_all(
    home: &Home,
    a: &EvalArgs,
    data: &needle::eval::EvalData,
    data_label: &str,
    dev: &candle_core::Device,
) -> Result<()> {
    use needle::eval::{self as ev, HoldoutSpec};
    let classes = data.classes();
    let pairs = ev::all_pairs(classes);
    let ws = home.workspace()?;
    let rt = runtime()?;
    let rows = rt.block_on(async {
        let store = ws.store().await?;
        let rows = store.models().await?;
        // A shared store's model files, for the cards below.
        for r in &rows {
            infer::fetch_stored(&ws, &store, r).await?;
        }
        anyhow::Ok(rows)
    })?;
    let key = |names: &[String]| {
        let mut v: Vec<String> = names.iter().map(|n| n.to_ascii_lowercase()).collect();
        v.sort();
        v
    };
    let mut evaluated = Vec::new();
    let mut missing = Vec::new();
    let mut pooled = needle::domain::metrics::Confusion::new(classes.len());
    for (x, y) in pairs {
        let names = vec![
            classes.name(x).unwrap_or("?").to_string(),
            classes.name(y).unwrap_or("?").to_string(),
        ];
        let want = key(&names);
        let found = rows.iter().rev().find(|r| {
            ws.path(&r.file)
                .ok()
                .and_then(|p| modelfile::read_card(&p).ok())
                .is_some_and(|c| key(&trained_holdout(&c)) == want)
        });
        let Some(row) = found else {
            missing.push(names);
            continue;
        };
        let model = Model::load_stored(&ws, row, dev).map_err(infer_err)?;
        let out = eval_one(&model, data, data_label, &HoldoutSpec::Pair(x, y), a)?;
        if let Some(g) = &out.report.one_shot {
            for (i, r) in g.confusion.matrix.iter().enumerate() {
                for (j, &v) in r.iter().enumerate() {
                    pooled.matrix[i][j] += v;
                }
            }
        }
        if !a.json {
            eprintln!(
                "{}: accuracy {} (baseline {}), switch {}",
                names.join(","),
                out.report
                    .one_shot
                    .as_ref()
                    .and_then(|g| g.accuracy)
                    .map(|v| format!("{:.1} %", 100.0 * v))
                    .unwrap_or("–".into()),
                out.report
                    .one_shot
                    .as_ref()
                    .and_then(|g| g.baseline_accuracy)
                    .map(|v| format!("{:.1} %", 100.0 * v))
                    .unwrap_or("–".into()),
                out.report
                    .switch
                    .share
                    .map(|v| format!("{:.1} %", 100.0 * v))
                    .unwrap_or("–".into()),
            );
        }
        evaluated.push(serde_json::json!({
            "holdout": names,
            "model": model.label(),
            "summary": out.report.summary(),
            "report": out.report,
        }));
    }
    let mean_of = |k: &str| {
        needle::domain::metrics::mean(evaluated.iter().filter_map(|e| e["summary"][k].as_f64()))
    };
    let means = serde_json::json!({
        "accuracy": mean_of("accuracy"),
        "baseline_accuracy": mean_of("baseline_accuracy"),
        "iou": mean_of("iou"),
        "pickup_success": mean_of("pickup_success"),
        "switch": mean_of("switch"),
        "known_accuracy": mean_of("known_accuracy"),
    });
    let per_class: Vec<serde_json::Value> = pooled
        .scores()
        .into_iter()
        .map(|s| serde_json::json!({"class": classes.name(s.class), "precision": s.precision, "recall": s.recall, "support": s.support}))
        .collect();
    let doc = serde_json::json!({
        "mode": "all",
        "pairs_total": evaluated.len() + missing.len(),
        "evaluated": evaluated.len(),
        "missing": missing,
        "mean_over_pairs": means,
        "confusion": pooled,
        "per_class": per_class,
        "pairs": evaluated,
    });
    if let Some(dir) = &a.report {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        needle::data::write_atomic(
            &dir.join("metrics.json"),
            serde_json::to_string_pretty(&doc)?.as_bytes(),
        )?;
        let mut md = format!(
            "# needle evaluation: all hold-out pairs\n\n{} of {} pairs evaluated on {data_label}.\n\n| held out | model | accuracy | baseline | IoU | pickup success | switch |\n|---|---|---|---|---|---|---|\n",
            evaluated.len(),
            evaluated.len() + missing.len()
        );
        let f = |v: &serde_json::Value| {
            v.as_f64()
                .map(|x| format!("{:.3}", x))
                .unwrap_or("–".into())
        };
        for e in &evaluated {
            let s = &e["summary"];
            md += &format!(
                "| {} | {} | {} | {} | {} | {} | {} |\n",
                e["holdout"]
                    .as_array()
                    .map(|v| v
                        .iter()
                        .filter_map(|x| x.as_str())
                        .collect::<Vec<_>>()
                        .join(", "))
                    .unwrap_or_default(),
                e["model"].as_str().unwrap_or(""),
                f(&s["accuracy"]),
                f(&s["baseline_accuracy"]),
                f(&s["iou"]),
                f(&s["pickup_success"]),
                f(&s["switch"])
            );
        }
        md += &format!(
            "| **mean** | | {} | {} | {} | {} | {} |\n\nThe paper (mean over 78 pairs, RGB): accuracy 0.731, IoU 0.45, pickup success 0.8753.\n\n",
            f(&means["accuracy"]), f(&means["baseline_accuracy"]), f(&means["iou"]), f(&means["pickup_success"]), f(&means["switch"])
        );
        if !missing.is_empty() {
            md += "Missing (no registered model trained with this hold-out):\n\n";
            for m in &missing {
                md += &format!("- {}\n", m.join(", "));
            }
        }
        if pooled.total() > 0 {
            ev::report::confusion_png(
                &dir.join("confusion.png"),
                &pooled,
                classes,
                "Confusion over all pairs, held-out kinds",
            )
            .map_err(eval_err)?;
            md += "\n![confusion](confusion.png)\n";
        }
        needle::data::write_atomic(&dir.join("report.md"), md.as_bytes())?;
    }
    if a.json {
        println!("{doc}");
    } else {
        println!(
            "{} of {} hold-out pairs evaluated; mean accuracy {}, baseline {}, IoU {}, switch {}",
            evaluated.len(),
            evaluated.len() + missing.len(),
            means["accuracy"],
            means["baseline_accuracy"],
            means["iou"],
            means["switch"]
        );
        if !missing.is_empty() {
            println!(
                "missing ({}): {}",
                missing.len(),
                missing
                    .iter()
                    .map(|m| m.join("+"))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
    }
    if evaluated.is_empty() {
        bail!(BadInput(
            "no registered model was trained with any of the hold-out pairs: train them with needle train --holdout A,B".into()
        ));
    }
    Ok(())
}
