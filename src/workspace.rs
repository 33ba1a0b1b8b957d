//! The workspace folder (`--home`): where the database, images and models live.

use std::path::{Path, PathBuf};

/// Layout of a home folder. Creating it is idempotent.
#[derive(Debug, Clone)]
pub struct Workspace {
    pub root: PathBuf,
}

impl Workspace {
    pub fn open(root: &Path) -> std::io::Result<Self> {
        let ws = Self {
            root: root.to_path_buf(),
        };
        std::fs::create_dir_all(ws.images_dir())?;
        std::fs::create_dir_all(ws.models_dir())?;
        std::fs::create_dir_all(ws.runs_dir())?;
        Ok(ws)
    }

    pub fn db_path(&self) -> PathBuf {
        self.root.join("needle.db")
    }

    /// Content-addressed image files: `images/ab/abcdef....png`.
    pub fn images_dir(&self) -> PathBuf {
        self.root.join("images")
    }

    pub fn models_dir(&self) -> PathBuf {
        self.root.join("models")
    }

    /// Checkpoints and logs of training runs, one folder per run.
    pub fn runs_dir(&self) -> PathBuf {
        self.root.join("runs")
    }
}
