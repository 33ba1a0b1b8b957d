//! `needle train`: flags to [`TrainSettings`], then the library's training run
//! (`train::execute_run`) with a progress bar or JSON lines; Ctrl-C stops at a checkpoint.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

use anyhow::{bail, Result};
use clap::Args;
use indicatif::ProgressBar;

use needle::infer::InputSpec;
use needle::infer::Model;
use needle::model::losses::TaskSet;
use needle::model::preset::Channels;
use needle::model::weighting::Weighting;
use needle::store::Origin;
use needle::train::stream::StreamSpec;
use needle::train::{
    execute_run, prepare_new_run, prepare_resume, EvalHook, RunEnd, RunParams, TrainData,
    TrainError, TrainEvent, TrainSettings,
};
use needle::workspace::HomeTask;

use super::{bar, device, parse_channels, parse_wxh, runtime, BadInput, Home, Interrupted};

#[derive(Args, Debug)]
pub struct TrainArgs {
    #[command(flatten)]
    pub place: super::HomeArgs,
    #[command(flatten)]
    pub gate: super::GateArgs,
    /// Training iterations (default: the preset's, 4000 as in the paper).
    #[arg(long)]
    pub iterations: Option<u64>,
    /// The one-shot method: match (candidates described by a frozen ImageNet backbone; its
    /// training trains the candidate head), compare (candidates compared by the cosine of
    /// learned embeddings) or paper (the paper's gated network). Default: the preset's.
    #[arg(long)]
    pub method: Option<String>,
    /// The network: a full name (match, match-tiny, compare, compare-tiny, compare-paper,
    /// cpu, tiny, paper; cpu, tiny and paper are the paper's method), or with --method a
    /// size (cpu, tiny, paper) of that method's table. Default: match (the method that won
    /// the one-shot figures, BENCHMARKS.md), or that method's cpu size with --method.
    #[arg(long)]
    pub preset: Option<String>,
    /// Start from this model file's weights (a match- or compare-method model of the same
    /// preset):
    /// re-training fine-tunes instead of starting from random weights.
    #[arg(long, value_name = "MODEL")]
    pub init_from: Option<PathBuf>,
    /// rgb (the paper's headline) or rgbd.
    #[arg(long, default_value = "rgb")]
    pub channels: String,
    /// Classes held out of training, comma separated (e.g. Distance_Tube,M20).
    #[arg(long, value_delimiter = ',')]
    pub holdout: Vec<String>,
    /// Tasks to train: 1, 1-3 or 1-4 (the paper's ablation), or a list like 1,2,4.
    #[arg(long, default_value = "1-4")]
    pub tasks: String,
    /// aux (the paper's auxiliary network), kgc (the code's variance weighting), equal.
    #[arg(long, default_value = "aux")]
    pub weighting: String,
    /// Needle/haystack pairs per batch (default: the preset's, 6). A batch draws its needle
    /// kinds without replacement, so it holds min(batch, trainable kinds) different kinds.
    #[arg(long)]
    pub batch: Option<usize>,
    /// Adam's learning rate (default: the preset's).
    #[arg(long)]
    pub lr: Option<f64>,
    /// The random seed of the initialisation, the batches and the episodes.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Train on a dataset folder instead of the workspace's labels, or on a stream of
    /// freshly rendered one-shot episodes: synth:procedural, synth:mixed or synth:robocup,
    /// optionally with the stream's seed (synth:procedural:7). Streams train the compare
    /// method; every episode is rendered once, in the background.
    #[arg(long, value_name = "DIR|synth:KINDS[:SEED]")]
    pub data: Option<String>,
    /// With --data synth:..., how many procedural kinds exist (ids 0 to N-1).
    #[arg(long, value_name = "N")]
    pub procedural_kinds: Option<u32>,
    /// With --data synth:..., kinds that never appear in any training episode, as a list
    /// like p03700-p03999,Axis,M20 (--holdout class names are added to it).
    #[arg(long, value_name = "SPEC")]
    pub holdout_kinds: Option<String>,
    /// With --data synth:..., parts per haystack, MIN-MAX.
    #[arg(long, value_name = "MIN-MAX")]
    pub parts: Option<String>,
    /// The dataset folder --eval-every evaluates on (default: the --data folder, or the
    /// workspace's labels). A stream run needs one: for example a `needle synth
    /// --episodes` set of held-out kinds.
    #[arg(long, value_name = "DIR")]
    pub eval_data: Option<PathBuf>,
    /// Save a resumable checkpoint every N iterations.
    #[arg(long, default_value_t = 500)]
    pub checkpoint_every: u64,
    /// Continue the last interrupted or stopped run from its last checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Without --holdout, the seed of the 4:1 split: training uses the 4/5, evaluation the 1/5.
    #[arg(long, default_value_t = 1)]
    pub split_seed: u64,
    /// Train on every image (no 1/5 kept back for evaluation).
    #[arg(long)]
    pub all_data: bool,
    /// Evaluate every N iterations on a small fixed validation set (learning curves).
    #[arg(long, default_value_t = 0)]
    pub eval_every: u64,
    /// Crop each needle around its part, F circle diameters high (at most the frame's height),
    /// centred on it, as a prototype box does (6.4 keeps the haystack's scale at 640x480);
    /// default: the whole single-part image, as in the paper.
    #[arg(long, value_name = "F")]
    pub needle_crop: Option<f32>,
    /// Ask every haystack of a batch for two kinds it holds (the switch test as a training
    /// signal); default: the paper's independent pairs.
    #[arg(long)]
    pub switch_pairs: bool,
    /// How the needle vector's gates are scaled: unit_rms (default), per_stack (each
    /// stack's slice to unit RMS) or code (the authors' code: they compound over stacks).
    #[arg(long)]
    pub gate_norm: Option<String>,
    /// Add the similarity gate (needs --needle-crop): the haystack's features at
    /// --similarity-stack are multiplied by their cosine similarity to the needle part's own
    /// (an SG-One-style prototype); default: the paper's gates only.
    #[arg(long)]
    pub similarity_gate: bool,
    /// The stack (1 to 4) whose output the similarity gate compares: lower stacks see a
    /// smaller neighbourhood of each pixel (finer, less context).
    #[arg(long, value_name = "N", default_value_t = needle::model::preset::SIMILARITY_STACK)]
    pub similarity_stack: usize,
    /// Add W times a similarity loss to the training loss (needs --similarity-gate): in
    /// Task 1's haystack pass, the binary cross-entropy of sigmoid(10·(cos − 0.5)), cos the
    /// gate's cosine map at --similarity-stack, against the queried kind's circles at the
    /// map's resolution (cells at least half inside a circle are positives; positives and
    /// negatives weigh equally); default: off.
    #[arg(long, value_name = "W")]
    pub similarity_loss: Option<f32>,
    /// Multiply the final belief map by the similarity gate's cosine map, negatives set to 0,
    /// each cell spread over the pixels it covers (needs --similarity-gate): wherever the
    /// haystack does not resemble the needle's part, the map is pushed to 0. Applies to every
    /// pass with a needle (Tasks 1 and 3, and later eval and inference, from the model file),
    /// not to Task 2's needle-agnostic map; default: off.
    #[arg(long)]
    pub similarity_output: bool,
    /// The network's input size WxH instead of the preset's (the same layer table at another
    /// resolution; the model file keeps it), e.g. 256x192 for the `cpu` table at the
    /// paper's resolution.
    #[arg(long, value_name = "WxH")]
    pub input: Option<String>,
    /// What happens to the trained model: gate (the default: the same gate as the app's
    /// re-training, which promotes it only if it scores at least as well as the active
    /// model on the store's validation fifth), always (make it active), never (leave it a
    /// candidate).
    #[arg(long, default_value = "gate", value_parser = ["gate", "always", "never"])]
    pub promote: String,
    /// One JSON object per line on stdout instead of a progress bar.
    #[arg(long)]
    pub json: bool,
}

/// The flags as the library's training settings (`TrainSettings::config` checks them).
fn settings(a: &TrainArgs) -> Result<TrainSettings> {
    let tasks: TaskSet = a
        .tasks
        .parse()
        .map_err(|e| BadInput(format!("--tasks: {e}")))?;
    let weighting: Weighting = a
        .weighting
        .parse()
        .map_err(|e| BadInput(format!("--weighting: {e}")))?;
    let gate_norm = match &a.gate_norm {
        Some(g) => Some(
            g.parse()
                .map_err(|e| BadInput(format!("--gate-norm: {e}")))?,
        ),
        None => None,
    };
    let input = match &a.input {
        Some(spec) => Some(
            parse_wxh(spec)
                .ok_or_else(|| BadInput(format!("--input {spec:?}: expected WxH, e.g. 256x192")))?,
        ),
        None => None,
    };
    let method = match &a.method {
        Some(m) => Some(m.parse().map_err(|e| BadInput(format!("--method: {e}")))?),
        None => None,
    };
    let init_weights = match &a.init_from {
        Some(p) => {
            let abs = std::fs::canonicalize(p)
                .map_err(|e| BadInput(format!("--init-from {}: {e}", p.display())))?;
            Some(abs.to_string_lossy().into_owned())
        }
        None => None,
    };
    let stream = match a.data.as_deref().and_then(StreamSpec::parse_data) {
        Some(spec) => {
            let mut spec = spec.map_err(|e| BadInput(e.to_string()))?;
            if let Some(n) = a.procedural_kinds {
                spec.procedural_kinds = n;
            }
            spec.holdout_kinds = a.holdout_kinds.clone();
            if let Some(p) = &a.parts {
                spec.parts = p.clone();
            }
            Some(spec)
        }
        None => {
            if a.procedural_kinds.is_some() || a.holdout_kinds.is_some() || a.parts.is_some() {
                return Err(BadInput(
                    "--procedural-kinds, --holdout-kinds and --parts shape a rendered stream: add --data synth:procedural"
                        .into(),
                )
                .into());
            }
            None
        }
    };
    // A stream with a size for a preset (cpu, tiny, paper) trains the default method, match
    // (its candidate head), unless told otherwise: the paper's network does not stream.
    let method = method.or_else(|| {
        let sized = matches!(preset_name(a).as_str(), "cpu" | "tiny" | "paper");
        (stream.is_some() && sized).then_some(needle::model::preset::Method::Match)
    });
    Ok(TrainSettings {
        stream,
        method,
        init_weights,
        preset: Some(preset_name(a)),
        channels: parse_channels(&a.channels)?,
        iterations: a.iterations.unwrap_or(4000),
        holdout: a.holdout.clone(),
        tasks,
        weighting,
        batch: a.batch,
        lr: a.lr,
        seed: a.seed,
        checkpoint_every: a.checkpoint_every,
        split_seed: (!a.all_data).then_some(a.split_seed),
        needle_crop: a.needle_crop,
        switch_pairs: a.switch_pairs,
        gate_norm,
        input,
        similarity_gate: a.similarity_gate,
        similarity_stack: a.similarity_stack,
        similarity_loss: a.similarity_loss,
        similarity_output: a.similarity_output,
    })
}

pub(super) fn run(home: &Home, a: TrainArgs) -> Result<()> {
    let ws = home.workspace()?;
    // One training per home (a running app's background job included): a second one says
    // so in one line instead of racing it.
    let _home_lock = ws.lock_home(HomeTask::Training)?;
    let rt = runtime()?;
    let store = rt.block_on(ws.store())?;
    rt.block_on(ws.recover_runs(&store))?;
    let dev = device()?;
    needle::model::kernels::tune_allocator();
    // Input errors (a bad flag, no data, an unknown class) exit 2; the rest exit 1.
    let bad = |e: TrainError| -> anyhow::Error {
        match e {
            TrainError::Config(m) | TrainError::Data(m) => BadInput(m).into(),
            e => e.into(),
        }
    };

    // The run: a new one, or the last one that did not finish.
    let (run, cfg, resume, _lock) = if a.resume {
        let (run, cfg, lock) = rt
            .block_on(prepare_resume(&ws, &store, None, a.iterations, Origin::Cli))
            .map_err(bad)?;
        (run, cfg, true, lock)
    } else {
        let cfg = settings(&a)?.config(&preset_name(&a)).map_err(bad)?;
        let (run, lock) = rt
            .block_on(prepare_new_run(&ws, &store, &cfg, Origin::Cli))
            .map_err(bad)?;
        (run, cfg, false, lock)
    };

    let stop = Arc::new(AtomicBool::new(false));
    install_ctrlc(stop.clone());
    let json = a.json;
    let pb = if json {
        ProgressBar::hidden()
    } else {
        bar(cfg.iterations, "training")
    };
    let plain = !json && pb.is_hidden();
    let step_print = (cfg.iterations / 20).max(1);
    // The four loss slots: the paper's tasks, or the compare method's terms.
    let loss_names = needle::infer::method::info(&cfg.preset).loss_names;
    let mut on_event = |e: TrainEvent| {
        if json {
            if let Ok(s) = serde_json::to_string(&e) {
                println!("{s}");
            }
        }
        match &e {
            TrainEvent::Started {
                start_iteration,
                pairs,
                classes,
                parameters,
                ..
            } => {
                pb.set_position(*start_iteration);
                if !json {
                    let data = match (pairs, classes.as_slice()) {
                        (0, [about]) => format!("a stream of fresh episodes ({about})"),
                        _ => format!("{} pairs of {} classes", pairs, classes.len()),
                    };
                    eprintln!(
                        "training {} ({} parameters) on {}, from iteration {}",
                        cfg.preset.name, parameters, data, start_iteration
                    );
                }
            }
            TrainEvent::Iteration {
                iteration,
                total,
                losses,
                total_loss,
                similarity_loss,
                eta_seconds,
                ..
            } => {
                pb.set_position(*iteration);
                let l: Vec<String> = losses
                    .iter()
                    .enumerate()
                    .filter_map(|(k, v)| v.map(|v| format!("{} {v:.3}", loss_names[k])))
                    .chain(similarity_loss.map(|v| format!("sim {v:.3}")))
                    .collect();
                pb.set_message(format!("loss {total_loss:.3} ({})", l.join(" ")));
                if plain && (iteration % step_print == 0 || iteration == total) {
                    eprintln!(
                        "iteration {iteration}/{total}: loss {total_loss:.4} ({}), ETA {:.0} s",
                        l.join(", "),
                        eta_seconds
                    );
                }
            }
            TrainEvent::Eval { iteration, metrics } if !json => {
                pb.println(format!("evaluation at iteration {iteration}: {metrics}"));
            }
            _ => {}
        }
    };

    let hook_state = if a.eval_every > 0 {
        let dir = match (&a.eval_data, dataset_dir(&a)) {
            (Some(d), _) => Some(d.clone()),
            (None, Some(d)) => Some(d),
            (None, None) if cfg.stream.is_some() => {
                bail!(BadInput(
                    "--eval-every on a synth: stream needs --eval-data DIR (a needle synth --episodes set)"
                        .into()
                ))
            }
            (None, None) => None,
        };
        let data = match dir.as_deref() {
            Some(dir) => needle::eval::EvalData::open_dataset(dir)?,
            None => {
                let (classes, frames) =
                    rt.block_on(ws.labeled_frames(&store, cfg.channels == Channels::Rgbd))?;
                needle::eval::EvalData::Frames {
                    classes,
                    frames: frames
                        .into_iter()
                        .map(|(id, f, c)| (format!("image {id}"), f, c))
                        .collect(),
                }
            }
        };
        let holdout: Vec<_> = cfg
            .holdout
            .iter()
            .filter_map(|n| data.classes().id(n))
            .collect();
        Some(
            needle::eval::HookState::new(
                &data,
                &holdout,
                cfg.split_seed.unwrap_or(1),
                48,
                &InputSpec::of_preset(&cfg.preset, cfg.channels),
                cfg.needle_crop,
                &dev,
            )
            .map_err(|e| BadInput(format!("--eval-every: {e}")))?,
        )
    } else {
        None
    };
    let mut hook_fn = |it: u64, net: &Model| {
        hook_state
            .as_ref()
            .map(|h| h.run(it, net))
            .unwrap_or(Ok(serde_json::Value::Null))
            .map_err(|e| TrainError::Data(e.to_string()))
    };
    let hook = hook_state.is_some().then_some(EvalHook {
        every: a.eval_every,
        run: &mut hook_fn,
    });
    let data_dir = dataset_dir(&a);
    let data = match data_dir.as_deref() {
        Some(dir) => TrainData::Dataset(dir),
        None => TrainData::Store { exclude: &[] },
    };
    let end = execute_run(
        RunParams {
            rt: rt.handle(),
            ws: &ws,
            store: &store,
            run: &run,
            cfg: &cfg,
            resume,
            data,
            stop: &stop,
            device: &dev,
            origin: Origin::Cli,
        },
        hook,
        &mut on_event,
    );
    pb.finish_and_clear();
    let (row, iterations, seconds) = match end.map_err(bad)? {
        RunEnd::Stopped { iteration } => {
            rt.block_on(store.cancel_run(run.fence(), Origin::Cli))?;
            bail!(Interrupted(format!(
                "stopped at iteration {iteration} after saving a checkpoint; continue with: needle train --resume"
            )));
        }
        RunEnd::Model {
            row,
            iterations,
            seconds,
            ..
        } => (row, iterations, seconds),
    };
    // The same gate as the app's re-training, unless asked otherwise; a running app on
    // this home follows what the store decides within its poll interval.
    let (state, reason) = match a.promote.as_str() {
        "never" => (
            "candidate",
            "left a candidate (--promote never): promote it from the app, or with --promote always"
                .to_string(),
        ),
        "always" => {
            let why = "promoted by needle train --promote always";
            rt.block_on(store.promote(row.id, Origin::Cli, Some(why)))?;
            ("active", why.to_string())
        }
        _ => {
            let expected = needle::model::preset::ModelConfig {
                preset: cfg.preset.clone(),
                channels: cfg.channels,
            };
            let d = rt.block_on(async {
                let engine = needle::engine::Engine::open(
                    &home.dir,
                    needle::engine::EngineOptions {
                        shared_store: home.store.clone(),
                        shared: home.shared.clone(),
                        device: dev.clone(),
                        follow_every: None,
                        min_validation_queries: home.gate_min_queries,
                        ..Default::default()
                    },
                )
                .await?;
                let d = engine
                    .gate_expecting(row.id, Some(expected), Origin::Cli)
                    .await?;
                engine.store().close().await;
                anyhow::Ok(d)
            })?;
            let state = if d.promoted { "active" } else { "candidate" };
            let state = match rt.block_on(store.model(row.id)) {
                Ok(r) => r.state.as_str(),
                Err(_) => state,
            };
            (state, format!("gate: {}", d.reason))
        }
    };
    if json {
        println!(
            "{}",
            serde_json::json!({"event": "model", "id": row.id, "file": row.file, "sha256": row.sha256, "state": state, "promote": a.promote, "decision": reason})
        );
    } else {
        println!(
            "trained {iterations} iterations in {seconds:.0} s; model {} ({state}) saved as {}",
            row.id,
            ws.root.join(&row.file).display()
        );
        println!("{reason}");
    }
    Ok(())
}

/// The first Ctrl-C asks the loop to stop at the next iteration and save; a second one
/// ends the process at once.
fn install_ctrlc(stop: Arc<AtomicBool>) {
    static PRESSES: AtomicUsize = AtomicUsize::new(0);
    let _ = ctrlc::set_handler(move || {
        if PRESSES.fetch_add(1, Ordering::SeqCst) > 0 {
            std::process::exit(130);
        }
        eprintln!("\nneedle: stopping after this iteration (Ctrl-C again to quit at once)");
        stop.store(true, Ordering::SeqCst);
    });
}

/// `--data` when it names a folder (not a `synth:` stream).
fn dataset_dir(a: &TrainArgs) -> Option<PathBuf> {
    a.data
        .as_deref()
        .filter(|d| StreamSpec::parse_data(d).is_none())
        .map(PathBuf::from)
}

/// `--preset`, or the default: the match method's CPU table, or a method's CPU size with
/// `--method`.
fn preset_name(a: &TrainArgs) -> String {
    match (&a.preset, a.method.as_deref()) {
        (Some(p), _) => p.clone(),
        (None, Some("paper")) => "cpu".into(),
        (None, Some(_)) => "cpu".into(),
        (None, None) => "match".into(),
    }
}
