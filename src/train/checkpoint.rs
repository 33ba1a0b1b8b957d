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

#[cfg(test)]
mod tests {
    use super::*;

    fn meta(iteration: u64) -> CheckpointMeta {
        CheckpointMeta {
            iteration,
            config: crate::train::TrainSettings::default()
                .config("tiny")
                .unwrap(),
            classes: vec!["Axis".into()],
            rng: Rng::new(iteration),
            loss_stats: LossStats::new(),
            adam_step: iteration,
            weights_file: String::new(),
            weights_sha256: String::new(),
            adam_file: String::new(),
            adam_sha256: String::new(),
            last_losses: [Some(0.5), None, None, None],
            seconds: iteration as f64,
        }
    }

    fn weights(iteration: u64) -> Vec<u8> {
        format!("weights of iteration {iteration}").into_bytes()
    }

    fn save_at(dir: &Path, iteration: u64) {
        save(dir, meta(iteration), &weights(iteration), b"adam moments").unwrap();
    }

    fn newest(dir: &Path) -> (Option<u64>, Vec<String>) {
        let (l, skipped) = latest(dir).unwrap();
        if let Some(l) = &l {
            assert_eq!(l.weights, weights(l.meta.iteration));
            assert_eq!(l.adam, b"adam moments");
        }
        (l.map(|l| l.meta.iteration), skipped)
    }

    fn names(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn a_corrupt_newest_checkpoint_falls_back_to_the_one_before() {
        let tmp = tempfile::tempdir().unwrap();
        save_at(tmp.path(), 3);
        save_at(tmp.path(), 6);
        assert_eq!(newest(tmp.path()).0, Some(6));
        // A disk flips the newest weights: its sha no longer matches.
        std::fs::write(
            tmp.path().join("ckpt-000006.safetensors"),
            b"weights of iteratioN 6",
        )
        .unwrap();
        let (it, skipped) = newest(tmp.path());
        assert_eq!(it, Some(3));
        assert_eq!(skipped.len(), 1);
        assert!(skipped[0].contains("corrupt"), "{skipped:?}");
        // A sidecar that is not JSON is skipped too; nothing usable is no checkpoint.
        std::fs::write(tmp.path().join("ckpt-000003.json"), b"{").unwrap();
        let (it, skipped) = newest(tmp.path());
        assert_eq!(it, None);
        assert_eq!(skipped.len(), 2);
    }

    /// A process killed at any point of `save` (each file goes temp, fsync, rename; the
    /// sidecar last) leaves the previous checkpoint as the newest one, until the sidecar's
    /// rename; `prune` clears the temp file the kill left.
    #[test]
    fn a_kill_in_the_middle_of_a_save_leaves_the_previous_checkpoint() {
        let partial = |dir: &Path, name: &str| {
            std::fs::write(dir.join(format!(".{name}.tmp-4242-0")), b"half of it").unwrap();
        };
        // The states a kill can leave behind, in the order `save` makes them.
        type Step = fn(&Path);
        let states: [(&str, Step); 5] = [
            ("the weights' temp file half written", |d| {
                std::fs::write(d.join(".ckpt-000009.safetensors.tmp-4242-0"), b"half").unwrap()
            }),
            ("the weights renamed", |d| {
                std::fs::write(d.join("ckpt-000009.safetensors"), weights(9)).unwrap()
            }),
            ("the moments' temp file half written", |d| {
                std::fs::write(d.join(".ckpt-000009.adam.safetensors.tmp-4242-0"), b"ha").unwrap()
            }),
            ("the moments renamed", |d| {
                std::fs::write(d.join("ckpt-000009.adam.safetensors"), b"adam moments").unwrap()
            }),
            ("the sidecar's temp file half written", |d| {
                std::fs::write(d.join(".ckpt-000009.json.tmp-4242-0"), b"{\"iterat").unwrap()
            }),
        ];
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        save_at(dir, 6);
        for (what, step) in states {
            step(dir);
            assert_eq!(newest(dir).0, Some(6), "killed with {what}");
        }
        partial(dir, "ckpt-000012.safetensors");
        prune(dir, 2);
        assert!(
            names(dir).iter().all(|n| !n.contains(".tmp-")),
            "{:?}",
            names(dir)
        );
        // The complete save that follows is the newest.
        save_at(dir, 9);
        assert_eq!(newest(dir).0, Some(9));
    }

    #[test]
    fn prune_keeps_the_newest_and_removes_all_three_files_of_the_rest() {
        let tmp = tempfile::tempdir().unwrap();
        for it in [2, 4, 6, 8] {
            save_at(tmp.path(), it);
        }
        prune(tmp.path(), 2);
        assert_eq!(
            names(tmp.path()),
            vec![
                "ckpt-000006.adam.safetensors",
                "ckpt-000006.json",
                "ckpt-000006.safetensors",
                "ckpt-000008.adam.safetensors",
                "ckpt-000008.json",
                "ckpt-000008.safetensors",
            ]
        );
        assert_eq!(newest(tmp.path()).0, Some(8));
        // Keep 0 still keeps one: a run always has a checkpoint to resume from.
        prune(tmp.path(), 0);
        assert_eq!(newest(tmp.path()).0, Some(8));
        assert_eq!(names(tmp.path()).len(), 3);
    }
}
