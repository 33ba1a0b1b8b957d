//! A run's checkpoints in a shared store, so that another machine can resume it: each
//! checkpoint the loop writes is copied into the store as one transaction (weights,
//! optimizer moments and the sidecar that names both, so a half-copied checkpoint never
//! exists there), and a run taken up elsewhere first replaces its local checkpoints with
//! the store's. With a home's own store both are no-ops: the checkpoints are the files of
//! the run folder. The checkpoint format itself is [`super::checkpoint`]'s.

use std::path::Path;

use super::{checkpoint, TrainError};
use crate::store::{RunRow, Store};
use crate::workspace::Workspace;

/// Copies the checkpoint whose sidecar is `sidecar` (in the run's folder) into a shared
/// store, then drops the store's older checkpoints of the run beyond `keep`. Blocking
/// file reads: call it from a training thread (through the runtime handle).
pub async fn push_checkpoint(
    store: &Store,
    run: &RunRow,
    sidecar: &Path,
    keep: usize,
) -> Result<(), TrainError> {
    if !store.is_shared() {
        return Ok(());
    }
    let loaded = checkpoint::load(sidecar)?;
    let side_bytes = std::fs::read(sidecar)
        .map_err(|e| TrainError::Checkpoint(format!("{}: {e}", sidecar.display())))?;
    let side_name = sidecar
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .ok_or_else(|| TrainError::Checkpoint("a checkpoint without a file name".into()))?;
    let dir = run.checkpoint_dir.trim_end_matches('/');
    let rel = |name: &str| format!("{dir}/{name}");
    let (w, a, s) = (
        rel(&loaded.meta.weights_file),
        rel(&loaded.meta.adam_file),
        rel(&side_name),
    );
    // Older checkpoints of this run, beyond `keep` counting this one: their three files go
    // in the same transaction as this one comes in, which also checks the lease's epoch.
    let mut iterations: Vec<u64> = stored_checkpoints(store, dir).await?;
    iterations.retain(|&n| n != loaded.meta.iteration);
    iterations.sort_unstable_by(|a, b| b.cmp(a));
    let old: Vec<String> = iterations
        .iter()
        .skip(keep.max(1) - 1)
        .flat_map(|n| {
            let stem = format!("ckpt-{n:06}");
            [
                rel(&format!("{stem}.json")),
                rel(&format!("{stem}.safetensors")),
                rel(&format!("{stem}.adam.safetensors")),
            ]
        })
        .collect();
    let refs: Vec<&str> = old.iter().map(String::as_str).collect();
    store
        .put_run_files(
            run.fence(),
            &[(&w, &loaded.weights), (&a, &loaded.adam), (&s, &side_bytes)],
            &refs,
        )
        .await?;
    Ok(())
}

/// Makes the run's folder under this home hold the store's checkpoints of the run (the
/// store's are the truth: a local one from an earlier attempt on this machine may be newer
/// than what was copied, or another worker's may have replaced it). Returns whether a
/// usable checkpoint is there to resume from. With a home's own store, only the answer.
pub async fn pull_checkpoints(
    ws: &Workspace,
    store: &Store,
    run: &RunRow,
) -> Result<bool, TrainError> {
    let dir = ws.path(&run.checkpoint_dir)?;
    if store.is_shared() {
        std::fs::create_dir_all(&dir)
            .map_err(|e| TrainError::Io(format!("cannot create {}: {e}", dir.display())))?;
        for e in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
            if e.file_name().to_string_lossy().starts_with("ckpt-") {
                let _ = std::fs::remove_file(e.path());
            }
        }
        let prefix = format!("{}/", run.checkpoint_dir.trim_end_matches('/'));
        for f in store.files_under(&prefix).await? {
            ws.fetch(store, &f.path).await?;
        }
    }
    let dir2 = dir.clone();
    let found = tokio::task::spawn_blocking(move || checkpoint::latest(&dir2))
        .await
        .map_err(|e| TrainError::Io(format!("reading the checkpoints failed: {e}")))??;
    Ok(found.0.is_some())
}

/// The iterations of the checkpoints (complete: their sidecar) the store has for a run.
async fn stored_checkpoints(store: &Store, dir: &str) -> Result<Vec<u64>, TrainError> {
    let prefix = format!("{dir}/ckpt-");
    Ok(store
        .files_under(&prefix)
        .await?
        .into_iter()
        .filter_map(|f| {
            f.path
                .strip_prefix(&prefix)?
                .strip_suffix(".json")?
                .parse::<u64>()
                .ok()
        })
        .collect())
}
