//! The workspace folder (`--home`): the database, content-addressed image files, models and
//! training runs. Moves datasets into the store and labels out of it; it is the one place
//! that knows both the files under the home and the store's rows.
//!
//! A home's store is its own `needle.db` by default, or a plant's shared PostgreSQL store
//! ([`Workspace::open_shared`]). With a shared store the home is a cache: every file a row
//! names is also kept in the store (written there with the row: [`Workspace::put_shared_file`],
//! [`Workspace::share`]) and fetched from it, checked by sha256, when this home lacks it
//! ([`Workspace::fetch`], [`Workspace::fetch_image`]); runs found dead are judged by their
//! lease, not by a lock file on another machine ([`Workspace::recover_runs`]).

use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};

use crate::data::export::{ExportCircle, ExportImage};
use crate::data::image_io::{self, DecodeLimits};
use crate::data::import::{ImportItem, ItemResult};
use crate::data::{sha256_hex, write_atomic, DataError, Frame};
use crate::domain::{Circle, ClassId, ClassTable};
use crate::store::{
    ImageRow, ImageSource, ImportCircle, LabelState, Location, NewImage, Origin, SharedOptions,
    Store, StoreError,
};

#[derive(Debug, thiserror::Error)]
pub enum WorkspaceError {
    #[error("{0}")]
    Io(String),
    /// Another process holds a lock on the home for what was asked (training, pruning).
    #[error("{0}")]
    Busy(String),
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// Layout of a home folder and where its store lives. Creating it is idempotent.
#[derive(Debug, Clone)]
pub struct Workspace {
    pub root: PathBuf,
    store: Location,
    shared: SharedOptions,
}

/// The store's file in the home.
pub const DB_FILE: &str = "needle.db";

/// The lock file in a run folder, held while a process trains there.
pub const RUN_LOCK: &str = ".lock";

/// Held for as long as a process trains in a run folder.
#[derive(Debug)]
pub struct RunLock {
    _file: std::fs::File,
}

/// A lock on the whole home for one task that must run once per home (the training job
/// runner, the pruning of model files): held until dropped, released by the OS when the
/// process ends however it ends.
#[derive(Debug)]
pub struct HomeLock {
    _file: std::fs::File,
}

/// What a home lock guards: each is its own file in the home.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HomeTask {
    /// Training (a `needle train`, or a front end's background job): one at a time.
    Training,
    /// Deleting old model files.
    Pruning,
}

impl HomeTask {
    fn file(self) -> &'static str {
        match self {
            HomeTask::Training => ".training.lock",
            HomeTask::Pruning => ".pruning.lock",
        }
    }

    fn doing(self) -> &'static str {
        match self {
            HomeTask::Training => "training",
            HomeTask::Pruning => "pruning model files",
        }
    }
}

/// Creates a folder (and its missing parents) readable by its owner only; an existing one
/// is left as it is.
pub fn create_private_dir(path: &Path) -> std::io::Result<()> {
    let mut b = std::fs::DirBuilder::new();
    b.recursive(true);
    #[cfg(unix)]
    std::os::unix::fs::DirBuilderExt::mode(&mut b, 0o700);
    b.create(path)
}

/// Makes a newly created folder entry durable: fsync of the folder that holds it.
fn sync_dir(dir: &Path) {
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
}

/// What an import did.
#[derive(Debug, Default, Clone, serde::Serialize)]
pub struct ImportSummary {
    pub imported: usize,
    pub labels: usize,
    pub duplicates: usize,
    pub problems: Vec<String>,
}

impl Workspace {
    /// A home with its own store (`needle.db` inside it).
    pub fn open(root: &Path) -> Result<Self, WorkspaceError> {
        Self::open_at(root, None, SharedOptions::default())
    }

    /// A home of a plant: its files are a cache of the shared store at `url`.
    pub fn open_shared(
        root: &Path,
        url: &str,
        shared: SharedOptions,
    ) -> Result<Self, WorkspaceError> {
        Self::open_at(root, Some(url), shared)
    }

    /// [`Workspace::open`] without a URL, [`Workspace::open_shared`] with one. Opens
    /// (creating) the home: readable by its owner only (0700; an existing home that others
    /// may read is narrowed to that), with its images, models and runs folders.
    pub fn open_at(
        root: &Path,
        shared_url: Option<&str>,
        shared: SharedOptions,
    ) -> Result<Self, WorkspaceError> {
        // Absolute once, here: a relative home (the default `./needle-home`) must mean the
        // same folder after the process changes its own, and paths made from it must never
        // carry the relative prefix into the store.
        let root = &std::path::absolute(root).map_err(|e| {
            WorkspaceError::Io(format!("cannot resolve the home {}: {e}", root.display()))
        })?;
        let store = match shared_url {
            Some(url) => Location::parse(url)?,
            None => Location::File(root.join(DB_FILE)),
        };
        let ws = Self {
            root: root.to_path_buf(),
            store,
            shared,
        };
        create_private_dir(root).map_err(|e| {
            WorkspaceError::Io(format!(
                "cannot create the workspace folder {}: {e}",
                root.display()
            ))
        })?;
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            if let Ok(m) = std::fs::metadata(root) {
                if m.permissions().mode() & 0o077 != 0 {
                    // The token, the labels and the models are the owner's alone.
                    if let Err(e) =
                        std::fs::set_permissions(root, std::fs::Permissions::from_mode(0o700))
                    {
                        tracing::warn!(
                            "the home {} is readable by others and cannot be narrowed: {e}",
                            root.display()
                        );
                    }
                }
            }
        }
        for d in [ws.images_dir(), ws.models_dir(), ws.runs_dir()] {
            std::fs::create_dir_all(&d).map_err(|e| {
                WorkspaceError::Io(format!(
                    "cannot create the workspace folder {}: {e}",
                    d.display()
                ))
            })?;
        }
        Ok(ws)
    }

    pub async fn store(&self) -> Result<Store, WorkspaceError> {
        Ok(Store::open_at(&self.store, &self.shared).await?)
    }

    /// Where this home's store lives.
    pub fn location(&self) -> &Location {
        &self.store
    }

    /// Whether `root` already holds a workspace store (opening one creates it).
    pub fn has_store(root: &Path) -> bool {
        root.join(DB_FILE).exists()
    }

    pub fn db_path(&self) -> PathBuf {
        self.root.join(DB_FILE)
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

    /// Takes the lock that says "a live process trains in this run folder". The OS drops it
    /// when the process ends, however it ends (SIGKILL included), so a `running` row whose
    /// lock is free belongs to a dead process.
    pub fn lock_run(&self, run_dir_rel: &str) -> Result<RunLock, WorkspaceError> {
        let dir = self.path(run_dir_rel)?;
        std::fs::create_dir_all(&dir)
            .map_err(|e| WorkspaceError::Io(format!("cannot create {}: {e}", dir.display())))?;
        let f = std::fs::OpenOptions::new()
            .create(true)
            .mode(0o600)
            .truncate(false)
            .write(true)
            .open(dir.join(RUN_LOCK))
            .map_err(|e| WorkspaceError::Io(format!("cannot open the run lock: {e}")))?;
        match f.try_lock() {
            Ok(()) => Ok(RunLock { _file: f }),
            Err(_) => Err(WorkspaceError::Io(format!(
                "another needle process is training in {}",
                dir.display()
            ))),
        }
    }

    /// Takes the home's lock for `task`, or says in one sentence which process holds it.
    pub fn lock_home(&self, task: HomeTask) -> Result<HomeLock, WorkspaceError> {
        use std::io::{Read, Seek, Write};
        let path = self.root.join(task.file());
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .mode(0o600)
            .truncate(false)
            .read(true)
            .write(true)
            .open(&path)
            .map_err(|e| WorkspaceError::Io(format!("cannot open {}: {e}", path.display())))?;
        match f.try_lock() {
            Ok(()) => {
                // Who holds it, for the next one's message.
                let _ = f.set_len(0);
                let _ = f.rewind();
                let _ = write!(f, "{}", std::process::id());
                Ok(HomeLock { _file: f })
            }
            Err(_) => {
                let mut pid = String::new();
                let _ = f.read_to_string(&mut pid);
                let who = match pid.trim().parse::<u32>() {
                    Ok(p) if p == std::process::id() => "this process".to_string(),
                    Ok(p) => format!("another needle process (pid {p})"),
                    Err(_) => "another needle process".to_string(),
                };
                Err(WorkspaceError::Busy(format!(
                    "{who} is already {} on the home {}; wait for it to finish",
                    task.doing(),
                    self.root.display()
                )))
            }
        }
    }

    /// Marks every `running` run whose process is gone as `interrupted`; live runs (their
    /// lock held by another process) are left alone. Returns the runs marked. In a shared
    /// store a run's process may be on another machine: its lease tells (and a worker's run
    /// is left for the next worker to claim).
    pub async fn recover_runs(
        &self,
        store: &Store,
    ) -> Result<Vec<crate::store::RunRow>, WorkspaceError> {
        if store.is_shared() {
            return Ok(store.interrupt_expired_runs(Origin::Engine).await?);
        }
        let mut out = Vec::new();
        for run in store.runs().await? {
            if run.status != crate::store::RunStatus::Running {
                continue;
            }
            let free = match self.lock_run(&run.checkpoint_dir) {
                Ok(lock) => {
                    drop(lock);
                    true
                }
                Err(_) => false,
            };
            if free {
                if let Some(r) = store.mark_run_interrupted(run.id, Origin::Engine).await? {
                    out.push(r);
                }
            }
        }
        Ok(out)
    }

    /// A path stored in the database (relative to the home) as a file path.
    pub fn path(&self, rel: &str) -> Result<PathBuf, WorkspaceError> {
        crate::data::dataset::check_relative(rel)?;
        Ok(self.root.join(rel))
    }

    /// A file a home's record names (a run's `init_weights`, a model to start from) as a
    /// path: relative names are the home's; an absolute one is taken as it is. Names written
    /// before homes were absolute are mended here, the one place they are read: one that
    /// repeats the home's own relative prefix (`./needle-home/models/…`) or one under a home
    /// that has since moved (`/old/home/models/…`) is read from this home's own folder of
    /// that name when the name as written does not exist.
    pub fn resolve(&self, name: &str) -> Result<PathBuf, WorkspaceError> {
        let p = Path::new(name);
        if p.is_absolute() {
            if p.exists() {
                return Ok(p.to_path_buf());
            }
            return Ok(self.own_tail(p).unwrap_or_else(|| p.to_path_buf()));
        }
        if let Ok(abs) = self.path(name) {
            if abs.exists() {
                return Ok(abs);
            }
        }
        match self.own_tail(p) {
            Some(mended) => Ok(mended),
            None => self.path(name),
        }
    }

    /// `p` from its first component that is one of the home's own folders on, under this
    /// home, when that file exists.
    fn own_tail(&self, p: &Path) -> Option<PathBuf> {
        let parts: Vec<&std::ffi::OsStr> = p
            .components()
            .filter_map(|c| match c {
                std::path::Component::Normal(s) => Some(s),
                _ => None,
            })
            .collect();
        let own = ["models", "runs", "images"];
        let at = parts
            .iter()
            .position(|c| own.iter().any(|o| std::ffi::OsStr::new(o) == *c))?;
        let tail: PathBuf = parts[at..].iter().collect();
        let mended = self.root.join(tail);
        mended.exists().then_some(mended)
    }

    /// A file under the home as the home names it in its records (relative to the home), or
    /// as it is when it lies elsewhere.
    pub fn name_of(&self, path: &Path) -> String {
        match path.strip_prefix(&self.root) {
            Ok(rel) => rel.to_string_lossy().into_owned(),
            Err(_) => path.to_string_lossy().into_owned(),
        }
    }

    /// Writes bytes under their sha256 (once: the same content is never written twice) and
    /// returns (sha256, path relative to the home).
    pub fn put_file(&self, bytes: &[u8], ext: &str) -> Result<(String, String), WorkspaceError> {
        let sha = sha256_hex(bytes);
        let rel = format!("images/{}/{sha}.{ext}", &sha[..2]);
        let abs = self.root.join(&rel);
        if !abs.exists() {
            if let Some(p) = abs.parent() {
                if !p.exists() {
                    std::fs::create_dir_all(p).map_err(|e| {
                        WorkspaceError::Io(format!("cannot create {}: {e}", p.display()))
                    })?;
                    // The new folder's entry must survive a power cut before the file in
                    // it (which `write_atomic` syncs) and the row naming it do.
                    if let Some(up) = p.parent() {
                        sync_dir(up);
                    }
                }
            }
            write_atomic(&abs, bytes)?;
        }
        Ok((sha, rel))
    }

    /// [`Workspace::put_file`], and with a shared store the file goes into it too (before
    /// the caller's row names it), so that every home can read it.
    pub async fn put_shared_file(
        &self,
        store: &Store,
        bytes: &[u8],
        ext: &str,
    ) -> Result<(String, String), WorkspaceError> {
        let (sha, rel) = self.put_file(bytes, ext).inspect_err(|e| {
            if let WorkspaceError::Data(DataError::DiskFull(m)) = e {
                store.note_disk_full(m);
            }
        })?;
        if store.is_shared() {
            store.put_files(&[(&rel, bytes)]).await?;
        }
        Ok((sha, rel))
    }

    /// Copies files under the home (relative paths) into a shared store, in one
    /// transaction; nothing for a home's own store.
    pub async fn share(&self, store: &Store, rels: &[&str]) -> Result<(), WorkspaceError> {
        self.share_for(store, rels, None).await
    }

    /// [`Workspace::share`] for a training run's files: refused in the same transaction
    /// once the run's lease epoch has moved past `fence`'s.
    pub async fn share_for(
        &self,
        store: &Store,
        rels: &[&str],
        fence: Option<crate::store::Fence>,
    ) -> Result<(), WorkspaceError> {
        if !store.is_shared() || rels.is_empty() {
            return Ok(());
        }
        let mut files = Vec::with_capacity(rels.len());
        for rel in rels {
            let p = self.path(rel)?;
            let bytes = std::fs::read(&p)
                .map_err(|e| WorkspaceError::Io(format!("cannot read {}: {e}", p.display())))?;
            files.push((*rel, bytes));
        }
        let refs: Vec<(&str, &[u8])> = files.iter().map(|(r, b)| (*r, b.as_slice())).collect();
        match fence {
            Some(f) => store.put_run_files(f, &refs, &[]).await?,
            None => store.put_files(&refs).await?,
        }
        Ok(())
    }

    /// The path of a file a row names, fetched from a shared store (checked against its
    /// sha256) when this home does not have it yet. With a home's own store, just the path.
    pub async fn fetch(&self, store: &Store, rel: &str) -> Result<PathBuf, WorkspaceError> {
        let p = self.path(rel)?;
        if !store.is_shared() || p.exists() {
            return Ok(p);
        }
        let bytes = store.read_file(rel).await?.ok_or_else(|| {
            WorkspaceError::Io(format!(
                "{rel} is neither in this home nor in the shared store {}",
                store.describe()
            ))
        })?;
        // Writing (and syncing) a model file is blocking work: off the executor.
        let target = p.clone();
        tokio::task::spawn_blocking(move || {
            if let Some(dir) = target.parent() {
                std::fs::create_dir_all(dir).map_err(|e| {
                    WorkspaceError::Io(format!("cannot create {}: {e}", dir.display()))
                })?;
            }
            match write_atomic(&target, &bytes) {
                Ok(()) => Ok(()),
                // Fetched by another request of this process at the same moment.
                Err(_) if target.exists() => Ok(()),
                Err(e) => Err(WorkspaceError::from(e)),
            }
        })
        .await
        .map_err(|e| WorkspaceError::Io(format!("writing {rel} failed: {e}")))??;
        Ok(p)
    }

    /// [`Workspace::fetch`] of an image row's files (colour and depth).
    pub async fn fetch_image(&self, store: &Store, row: &ImageRow) -> Result<(), WorkspaceError> {
        self.fetch(store, &row.file).await?;
        if let Some(d) = &row.depth_file {
            self.fetch(store, d).await?;
        }
        Ok(())
    }

    /// Stores one item: its files, then its image row and, when the image has no labels of
    /// its own, its labels as confirmed, in one transaction. Returns (created, labels
    /// written).
    pub async fn import_item(
        &self,
        store: &Store,
        item: &ImportItem,
        source: ImageSource,
        origin: Origin,
    ) -> Result<(bool, usize), WorkspaceError> {
        let (sha, file) = self.put_shared_file(store, &item.rgb, item.ext).await?;
        let depth_file = match &item.depth_png {
            Some(d) => Some(self.put_shared_file(store, d, "png").await?.1),
            None => None,
        };
        let circles: Vec<ImportCircle> = item
            .objects
            .iter()
            .map(|o| ImportCircle {
                class: o.class.clone(),
                x: o.x as f64,
                y: o.y as f64,
                radius: o.radius as f64,
            })
            .collect();
        // The image, its classes and its labels in one transaction.
        let done = store
            .import_image(
                NewImage {
                    sha256: sha,
                    file,
                    width: item.width,
                    height: item.height,
                    has_depth: depth_file.is_some(),
                    depth_file,
                    source,
                },
                &circles,
                origin,
            )
            .await?;
        Ok((done.created, done.labels))
    }

    /// Imports every item; a bad file is a problem line, not a failure of the whole import.
    pub async fn import(
        &self,
        store: &Store,
        items: impl Iterator<Item = ItemResult>,
        source: ImageSource,
        progress: &mut dyn FnMut(&ImportSummary),
    ) -> Result<ImportSummary, WorkspaceError> {
        let mut s = ImportSummary::default();
        for item in items {
            match item {
                Err(p) => s.problems.push(p.to_string()),
                Ok(item) => match self.import_item(store, &item, source, Origin::Import).await {
                    Ok((true, n)) => {
                        s.imported += 1;
                        s.labels += n;
                    }
                    Ok((false, n)) => {
                        s.duplicates += 1;
                        s.labels += n;
                    }
                    Err(WorkspaceError::Store(e @ StoreError::Db(_))) => return Err(e.into()),
                    Err(e) => s.problems.push(format!("skipped {}: {e}", item.source)),
                },
            }
            progress(&s);
        }
        Ok(s)
    }

    /// The store's classes as a table (ordered by id) and the map from store ids.
    pub async fn class_table(
        &self,
        store: &Store,
    ) -> Result<(ClassTable, Vec<i64>), WorkspaceError> {
        let rows = store.classes().await?;
        let ids = rows.iter().map(|c| c.id).collect();
        Ok((
            ClassTable::new(rows.into_iter().map(|c| c.name).collect()),
            ids,
        ))
    }

    /// Reads an image row's colour (and depth) from its files.
    pub fn read_frame(&self, row: &ImageRow, with_depth: bool) -> Result<Frame, WorkspaceError> {
        let limits = DecodeLimits::default();
        let rgb = image_io::read_rgb(&self.path(&row.file)?, &limits)?;
        let depth = match (&row.depth_file, with_depth) {
            (Some(d), true) => {
                let (w, h, d) = image_io::read_depth(&self.path(d)?, &limits)?;
                if (w, h) != rgb.dimensions() {
                    return Err(DataError::Invalid(format!(
                        "image {}: depth and colour sizes differ",
                        row.id
                    ))
                    .into());
                }
                Some(d)
            }
            _ => None,
        };
        Ok(Frame { rgb, depth })
    }

    /// Every labelled frame with its circles (class ids index the returned table), in id
    /// order: what training on the store's labels reads. Drafts count only once confirmed.
    pub async fn labeled_frames(
        &self,
        store: &Store,
        with_depth: bool,
    ) -> Result<(ClassTable, Vec<(i64, Frame, Vec<Circle>)>), WorkspaceError> {
        let (table, ids) = self.class_table(store).await?;
        let images = store
            .list_images(&crate::store::ImageFilter {
                label_state: Some(LabelState::Confirmed),
                ..Default::default()
            })
            .await?;
        let mut out = Vec::with_capacity(images.len());
        for row in images {
            self.fetch_image(store, &row).await?;
            let labels = store.labels_for_image(row.id).await?;
            let circles: Vec<Circle> = labels
                .iter()
                .filter_map(|l| {
                    ids.iter().position(|&i| i == l.class_id).map(|k| Circle {
                        class: ClassId(k as u32),
                        x: l.x as f32,
                        y: l.y as f32,
                        radius: l.radius as f32,
                    })
                })
                .collect();
            let frame = self.read_frame(&row, with_depth)?;
            out.push((row.id, frame, circles));
        }
        Ok((table, out))
    }

    /// All labels as COCO export input.
    pub async fn export_images(
        &self,
        store: &Store,
    ) -> Result<(Vec<String>, Vec<ExportImage>), WorkspaceError> {
        let (table, ids) = self.class_table(store).await?;
        let mut out = Vec::new();
        for row in store.list_images(&Default::default()).await? {
            let circles = store
                .labels_for_image(row.id)
                .await?
                .into_iter()
                .filter_map(|l| {
                    ids.iter()
                        .position(|&i| i == l.class_id)
                        .map(|k| ExportCircle {
                            class: k,
                            x: l.x as f32,
                            y: l.y as f32,
                            radius: l.radius as f32,
                        })
                })
                .collect();
            out.push(ExportImage {
                id: row.id,
                file_name: row.file.clone(),
                width: row.width as u32,
                height: row.height as u32,
                circles,
            });
        }
        Ok((table.names().to_vec(), out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::dataset::{Dataset, DatasetMeta, ObjectMeta, SceneMeta};
    use crate::data::import::{read_dir, Format};

    fn write_dataset(dir: &Path) {
        std::fs::create_dir_all(dir.join("rgb")).unwrap();
        let mut scenes = Vec::new();
        for (i, objs) in [
            vec![("Axis", 10.0, 12.0)],
            vec![("Axis", 30.0, 20.0), ("M20", 50.0, 40.0)],
        ]
        .into_iter()
        .enumerate()
        {
            let img = image::RgbImage::from_fn(64, 48, |x, y| {
                image::Rgb([x as u8 * 3, y as u8 * 5, i as u8 * 90])
            });
            let rel = format!("rgb/{i:06}.png");
            img.save(dir.join(&rel)).unwrap();
            scenes.push(SceneMeta {
                id: format!("{i:06}"),
                rgb: rel,
                depth: None,
                mask: None,
                width: 64,
                height: 48,
                calibration: None,
                objects: objs
                    .into_iter()
                    .map(|(c, x, y)| ObjectMeta {
                        class: c.into(),
                        x,
                        y,
                        radius: 3.75,
                        depth_mm: None,
                        robot_mm: None,
                        table_mm: None,
                    })
                    .collect(),
            });
        }
        let meta = DatasetMeta {
            format: "needle".into(),
            version: 1,
            classes: vec!["Axis".into(), "M20".into()],
            source: "test".into(),
            scenes,
            episodes: Vec::new(),
        };
        Dataset::write_meta(dir, &meta).unwrap();
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn import_is_idempotent_and_exports_every_circle() {
        let tmp = tempfile::tempdir().unwrap();
        let data = tmp.path().join("data");
        write_dataset(&data);
        let ws = Workspace::open(&tmp.path().join("home")).unwrap();
        let store = ws.store().await.unwrap();
        let items = read_dir(&data, Format::Needle, &DecodeLimits::default()).unwrap();
        let s = ws
            .import(&store, items, ImageSource::Import, &mut |_| {})
            .await
            .unwrap();
        assert_eq!(
            (s.imported, s.labels, s.duplicates, s.problems.len()),
            (2, 3, 0, 0)
        );
        let items = read_dir(&data, Format::Needle, &DecodeLimits::default()).unwrap();
        let s = ws
            .import(&store, items, ImageSource::Import, &mut |_| {})
            .await
            .unwrap();
        assert_eq!((s.imported, s.duplicates), (0, 2));
        assert_eq!(store.count_images().await.unwrap(), 2);

        let (table, frames) = ws.labeled_frames(&store, false).await.unwrap();
        assert_eq!(table.names(), &["Axis".to_string(), "M20".to_string()]);
        assert_eq!(frames.len(), 2);
        assert_eq!(frames[1].2.len(), 2);
        assert_eq!(frames[1].2[1].class, ClassId(1));
        assert_eq!(frames[0].1.rgb.dimensions(), (64, 48));

        let (names, images) = ws.export_images(&store).await.unwrap();
        let doc = crate::data::export::coco(&images, &names);
        let (_, back) = crate::data::export::read_coco(&doc).unwrap();
        assert_eq!(back, images);
        assert_eq!(back[1].circles[1].x, 50.0);
        // Files are content-addressed under the home and nothing escapes it.
        let row = store.image(images[0].id).await.unwrap();
        assert!(row.file.starts_with("images/"));
        assert!(ws.path(&row.file).unwrap().exists());
        assert!(ws.path("../etc/passwd").is_err());
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn labels_of_a_dataset_reach_images_imported_before_without_them() {
        let tmp = tempfile::tempdir().unwrap();
        let data = tmp.path().join("data");
        write_dataset(&data);
        let ws = Workspace::open(&tmp.path().join("home")).unwrap();
        let store = ws.store().await.unwrap();
        // The images first as a plain folder (no labels), then the dataset.
        let items = read_dir(&data.join("rgb"), Format::Folder, &DecodeLimits::default()).unwrap();
        let s = ws
            .import(&store, items, ImageSource::Import, &mut |_| {})
            .await
            .unwrap();
        assert_eq!((s.imported, s.labels), (2, 0));
        let items = read_dir(&data, Format::Needle, &DecodeLimits::default()).unwrap();
        let s = ws
            .import(&store, items, ImageSource::Import, &mut |_| {})
            .await
            .unwrap();
        assert_eq!((s.imported, s.duplicates, s.labels), (0, 2, 3));
        let (_, frames) = ws.labeled_frames(&store, false).await.unwrap();
        assert_eq!(frames.iter().map(|f| f.2.len()).sum::<usize>(), 3);
    }

    #[cfg(unix)]
    #[test]
    fn the_home_is_private_and_its_locks_name_the_holder() {
        use std::os::unix::fs::PermissionsExt;
        let tmp = tempfile::tempdir().unwrap();
        let home = tmp.path().join("home");
        let ws = Workspace::open(&home).unwrap();
        let mode = std::fs::metadata(&home).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o700, "{mode:o}");
        // A home others could read is narrowed.
        std::fs::set_permissions(&home, std::fs::Permissions::from_mode(0o755)).unwrap();
        Workspace::open(&home).unwrap();
        let mode = std::fs::metadata(&home).unwrap().permissions().mode();
        assert_eq!(mode & 0o077, 0, "{mode:o}");
        // Files written under it are the owner's only from the start.
        let (_, rel) = ws.put_file(b"some bytes", "png").unwrap();
        let mode = std::fs::metadata(home.join(rel))
            .unwrap()
            .permissions()
            .mode();
        assert_eq!(mode & 0o077, 0, "{mode:o}");
        // One holder per task; the second is told who holds it.
        let held = ws.lock_home(HomeTask::Training).unwrap();
        let other = Workspace::open(&home).unwrap();
        match other.lock_home(HomeTask::Training) {
            Err(WorkspaceError::Busy(m)) => {
                assert!(m.contains("already training"), "{m}");
                assert!(
                    m.contains(&std::process::id().to_string()) || m.contains("this process"),
                    "{m}"
                );
                assert!(!m.contains('\n'));
            }
            other => panic!("{other:?}"),
        }
        // Pruning is its own lock.
        let p = other.lock_home(HomeTask::Pruning).unwrap();
        drop((held, p));
        assert!(other.lock_home(HomeTask::Training).is_ok());
    }
}
