//! Images and datasets on disk: decoding with limits, needle's dataset format, import of
//! the authors' RoboCup@Work layout and of plain folders, COCO export, and the synthetic
//! RoboCup@Work scenes. Knows files and pixels; knows nothing of tensors, SQL or the UI.

pub mod calibration;
pub mod dataset;
pub mod draw;
pub mod export;
pub mod image_io;
pub mod import;
pub mod npy;
pub mod prepare;
pub mod synth;

use std::io::Write;
use std::path::Path;

pub use dataset::{Dataset, DatasetMeta, EpisodeMeta, ObjectMeta, SceneMeta};
pub use image_io::{DecodeLimits, Frame};

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{0}")]
    Io(String),
    #[error("{0}")]
    Invalid(String),
    #[error("{0}")]
    Unsupported(String),
    #[error("{0}")]
    TooLarge(String),
    /// No room left on the disk: nothing was written (what was half-written is removed).
    #[error("{0}")]
    DiskFull(String),
}

/// Writes a file so that readers see the old content or the new one, never a mix: a temp
/// file beside it, fsync, rename over, fsync the folder. The target is replaced by a new
/// inode, so a process that has the old file memory-mapped keeps reading the old bytes.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), DataError> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    // Unique per process and call: two threads writing the same content-addressed file
    // must not share a temp file.
    static SEQ: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let seq = SEQ.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = dir.join(format!(".{name}.tmp-{}-{seq}", std::process::id()));
    let io = |e: std::io::Error| {
        // A half-written temp file would hold on to the room a full disk needs back.
        let _ = std::fs::remove_file(&tmp);
        if crate::store::is_disk_full(&e) {
            DataError::DiskFull(format!(
                "the disk is full: cannot write {} ({e}); nothing was saved",
                path.display()
            ))
        } else {
            DataError::Io(format!("cannot write {}: {e}", path.display()))
        }
    };
    {
        let mut o = std::fs::OpenOptions::new();
        o.write(true).create_new(true);
        // Readable by the owner only from the first byte (tokens, labels' images, models).
        #[cfg(unix)]
        std::os::unix::fs::OpenOptionsExt::mode(&mut o, 0o600);
        let mut f = o.open(&tmp).map_err(io)?;
        f.write_all(bytes).map_err(io)?;
        f.sync_all().map_err(io)?;
    }
    std::fs::rename(&tmp, path).map_err(io)?;
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Hex sha256 of some bytes: the content address of images and model files.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    let d = Sha256::digest(bytes);
    d.iter().map(|b| format!("{b:02x}")).collect()
}
