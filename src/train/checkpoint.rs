//! Checkpoints of a training run, in the run's folder: `ckpt-NNNNNN.safetensors` (weights),
//! `ckpt-NNNNNN.adam.safetensors` (optimizer moments) and `ckpt-NNNNNN.json` (everything
//! else: settings, iteration, RNG and loss statistics, and the sha256 of both tensor files).
//! Each file is written through a temp file, fsync and rename, and the sidecar last, so a
//! checkpoint counts only once all of it is durable. Names are never reused, so a file that
//! another process has memory-mapped is never overwritten.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::{TrainConfig, TrainError};
use crate::data::{sha256_hex, write_atomic};
use crate::domain::Rng;
use crate::model::weighting::LossStats;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointMeta {
    pub iteration: u64,
    pub config: TrainConfig,
    pub classes: Vec<String>,
    pub rng: Rng,
    pub loss_stats: LossStats,
    pub adam_step: u64,
    pub weights_file: String,
    pub weights_sha256: String,
    pub adam_file: String,
    pub adam_sha256: String,
    pub last_losses: [Option<f32>; 4],
    /// Training seconds up to this checkpoint (over all resumes).
    pub seconds: f64,
}

/// A checkpoint read back and verified.
pub struct Loaded {
    pub meta: CheckpointMeta,
    pub weights: Vec<u8>,
    pub adam: Vec<u8>,
}

fn stem(iteration: u64) -> String {
    format!("ckpt-{iteration:06}")
}

/// Writes the three files of a checkpoint; returns the sidecar's path.
pub fn save(
    dir: &Path,
    mut meta: CheckpointMeta,
    weights: &[u8],
    adam: &[u8],
) -> Result<PathBuf, TrainError> {
    std::fs::create_dir_all(dir)
        .map_err(|e| TrainError::Io(format!("cannot create {}: {e}", dir.display())))?;
    let s = stem(meta.iteration);
    meta.weights_file = format!("{s}.safetensors");
    meta.adam_file = format!("{s}.adam.safetensors");
    meta.weights_sha256 = sha256_hex(weights);
    meta.adam_sha256 = sha256_hex(adam);
    write_atomic(&dir.join(&meta.weights_file), weights)?;
    write_atomic(&dir.join(&meta.adam_file), adam)?;
    let json = serde_json::to_vec_pretty(&meta)
        .map_err(|e| TrainError::Checkpoint(format!("cannot encode: {e}")))?;
    let side = dir.join(format!("{s}.json"));
    write_atomic(&side, &json)?;
    Ok(side)
}

/// Sidecars in the folder, newest first.
fn sidecars(dir: &Path) -> Vec<(u64, PathBuf)> {
    let mut out: Vec<(u64, PathBuf)> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let n = name.strip_prefix("ckpt-")?.strip_suffix(".json")?;
            Some((n.parse::<u64>().ok()?, e.path()))
        })
        .collect();
    out.sort_by_key(|e| std::cmp::Reverse(e.0));
    out
}

/// Reads and verifies one checkpoint by its sidecar.
pub fn load(side: &Path) -> Result<Loaded, TrainError> {
    let name = side.display();
    let text = std::fs::read(side).map_err(|e| TrainError::Checkpoint(format!("{name}: {e}")))?;
    let meta: CheckpointMeta = serde_json::from_slice(&text)
        .map_err(|e| TrainError::Checkpoint(format!("{name} is not a needle checkpoint: {e}")))?;
    let dir = side.parent().unwrap_or(Path::new("."));
    let read = |file: &str, sha: &str| -> Result<Vec<u8>, TrainError> {
        crate::data::dataset::check_relative(file)
            .map_err(|e| TrainError::Checkpoint(e.to_string()))?;
        let p = dir.join(file);
        let bytes = std::fs::read(&p)
            .map_err(|e| TrainError::Checkpoint(format!("{}: {e}", p.display())))?;
        if sha256_hex(&bytes) != sha {
            return Err(TrainError::Checkpoint(format!(
                "{} is corrupt (its sha256 does not match the checkpoint's record)",
                p.display()
            )));
        }
        Ok(bytes)
    };
    let weights = read(&meta.weights_file, &meta.weights_sha256)?;
    let adam = read(&meta.adam_file, &meta.adam_sha256)?;
    Ok(Loaded {
        meta,
        weights,
        adam,
    })
}

/// The newest checkpoint that verifies. A broken newer one (a crash while writing leaves
/// none, but a disk can still corrupt one) is skipped and reported in `skipped`.
pub fn latest(dir: &Path) -> Result<(Option<Loaded>, Vec<String>), TrainError> {
    let mut skipped = Vec::new();
    for (_, side) in sidecars(dir) {
        match load(&side) {
            Ok(l) => return Ok((Some(l), skipped)),
            Err(e) => skipped.push(e.to_string()),
        }
    }
    Ok((None, skipped))
}

/// Deletes all but the newest `keep` checkpoints, and temp files of crashed writes.
pub fn prune(dir: &Path, keep: usize) {
    for (i, (n, side)) in sidecars(dir).into_iter().enumerate() {
        if i >= keep.max(1) {
            let s = stem(n);
            // Sidecar first: a checkpoint without its sidecar is ignored, never half-used.
            let _ = std::fs::remove_file(&side);
            let _ = std::fs::remove_file(dir.join(format!("{s}.safetensors")));
            let _ = std::fs::remove_file(dir.join(format!("{s}.adam.safetensors")));
        }
    }
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') && name.contains(".tmp-") {
            let _ = std::fs::remove_file(e.path());
        }
    }
}
