//! The workspace store: by default `needle.db` (SQLite through sqlx) inside the home folder;
//! for a plant, one shared PostgreSQL database (`--store postgres://...`) that several
//! homes (stations and a training worker) use at once.
//!
//! It owns every SQL statement of needle and the schemas' migrations, append-only and
//! embedded in the binary: `src/store/migrations` (SQLite) and
//! `src/store/migrations_postgres` beside it. It knows images only as rows (a content
//! address, a relative file name, a size), never their pixels; it knows nothing of
//! tensors, models' weights or the user interfaces. A shared store also keeps the bytes of
//! the files its rows name (images, model files, checkpoints), so that every home can
//! fetch them; what a file means is the workspace's business.
//!
//! The structure: [`Store`] is the one public type, a facade over two backends with the
//! same methods, `sqlite::Db` and `postgres::Db`. The statements both share live once, in
//! `classes.rs`, `events.rs`, `images.rs`, `labels.rs`, `models.rs` and `runs.rs`, which
//! each backend compiles as its own submodules (with its own `Db`, `Conn` and the few
//! dialect items: the write lock, a case-insensitive name, notifications), so the versions,
//! the conflicts and the audit log are the same code on both. What only a shared store
//! does (the worker's queue, leases, files, listening for changes) is in `postgres/`. The
//! row types are in `rows.rs`, the text enums in `states.rs`.
//!
//! Durability and concurrency rules, the same on both backends:
//! - A method that returned `Ok` has committed (SQLite: WAL and `synchronous=FULL`, set
//!   explicitly; PostgreSQL: its own durable commit), so a kill -9 after it loses nothing.
//! - Every write runs under one write lock taken by its transaction's first statement
//!   (SQLite: `BEGIN IMMEDIATE`; PostgreSQL: a transaction-scoped advisory lock), so a
//!   check and the change it guards see the same rows and writers queue instead of failing.
//! - An audit event is written in the same transaction as the change it records.
//! - Label edits name the version they read; a stale one is a [`StoreError::Conflict`]
//!   carrying the current state, never a silent overwrite.
//!
//! Queries are checked at run time (`sqlx::query*` with bound `$N` parameters, which both
//! drivers read), so building needle needs no `DATABASE_URL`.

mod health;
mod postgres;
mod rows;
mod sqlite;
mod states;
mod watch;

#[cfg(test)]
mod tests;

#[doc(hidden)]
pub mod test_server;

use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

pub use health::StoreHealth;
pub use rows::{
    ClassRow, EventRow, Fence, FileRow, FrameLabels, ImageFilter, ImageOrder, ImageRow,
    ImportCircle, ImportedImage, LabelEdit, LabelRow, ModelRow, NewCircle, NewImage, NewLabel,
    NewModel, RunRow,
};
pub use states::{ImageSource, LabelState, ModelState, Origin, RunStatus, UnknownState};
pub use watch::StoreWatch;

pub type Result<T, E = StoreError> = std::result::Result<T, E>;

/// What a stale edit ran into: the state it would have overwritten.
#[derive(Debug, Clone, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Current {
    /// The label as it is now.
    Label(LabelRow),
    /// The whole frame's labels as they are now.
    Frame(FrameLabels),
}

impl Current {
    /// The version the caller should have named.
    pub fn version(&self) -> i64 {
        match self {
            Current::Label(l) => l.version,
            Current::Frame(f) => f.labels_version,
        }
    }
}

/// The store's errors. Callers match on the variant (the web layer maps `NotFound` to 404,
/// `Conflict` to 409, `Invalid` to 400/422 and `Db` to a logged 500).
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{what} {id} does not exist")]
    NotFound { what: &'static str, id: i64 },
    #[error(
        "{what} {id} was changed by someone else: the edit was based on version {expected} but it is now at version {}; reload and try again",
        .current.version()
    )]
    Conflict {
        what: &'static str,
        id: i64,
        expected: i64,
        current: Box<Current>,
    },
    #[error("{0}")]
    Invalid(String),
    /// The database cannot be reached now (a restarted or stopped server, a cut network, a
    /// full pool): nothing was written. A state to wait out: connections come back by
    /// themselves (the web layer answers 503).
    #[error("{0}")]
    Unavailable(String),
    /// The connection died while a commit was on its way: the change may or may not have
    /// been recorded (the web layer answers 503 and says so; reload to see).
    #[error("{0}")]
    OutcomeUnknown(String),
    /// No room left on the disk (the home's or the database server's): nothing was written
    /// (the web layer answers 507).
    #[error("{0}")]
    DiskFull(String),
    /// A write for a training run whose lease moved on: another worker claimed the run
    /// (a later epoch), so this one's checkpoints, progress and model are refused.
    #[error("training run {run} was taken over by another worker (lease epoch {now}; this worker held epoch {held}): stopping it here")]
    Fenced { run: i64, held: i64, now: i64 },
    #[error("the workspace database failed: {0}")]
    Db(String),
}

impl From<sqlx::Error> for StoreError {
    fn from(e: sqlx::Error) -> Self {
        classify(e, false)
    }
}

/// What a database error means to the caller. `committing`: the error came from the
/// commit itself, where a lost connection leaves the outcome unknown (the server may have
/// committed before it died) rather than "not saved".
fn classify(e: sqlx::Error, committing: bool) -> StoreError {
    use sqlx::Error as E;
    let lost = |what: String| {
        if committing {
            StoreError::OutcomeUnknown(format!(
                "the connection to the workspace database was lost while saving ({what}): the change may or may not have been recorded; reload to see"
            ))
        } else {
            StoreError::Unavailable(format!(
                "the workspace database cannot be reached ({what}): nothing was changed; needle reconnects by itself"
            ))
        }
    };
    match &e {
        E::PoolTimedOut => StoreError::Unavailable(format!(
            "the workspace database cannot be reached (no connection within {} s): nothing was changed; needle reconnects by itself",
            UNAVAILABLE_AFTER.as_secs()
        )),
        E::Io(io) if is_disk_full(io) => disk_full(io),
        E::Io(_) | E::Tls(_) | E::Protocol(_) | E::WorkerCrashed => lost(e.to_string()),
        E::Database(d) => match d.code().as_deref() {
            // PostgreSQL's disk_full; SQLite's SQLITE_FULL (and its extended codes).
            Some("53100") => StoreError::DiskFull(format!(
                "the database server's disk is full: nothing was saved ({})",
                d.message()
            )),
            Some(c) if c.parse::<i64>().is_ok_and(|n| n & 0xff == 13) => StoreError::DiskFull(
                format!("the disk is full: nothing was saved ({})", d.message()),
            ),
            // Connection exceptions, and a server shutting down or starting up.
            Some(c) if c.starts_with("08") || matches!(c, "57P01" | "57P02" | "57P03") => {
                lost(d.message().to_string())
            }
            _ => StoreError::Db(e.to_string()),
        },
        _ => StoreError::Db(e.to_string()),
    }
}

/// ENOSPC (and EDQUOT: a quota is a full disk to its user).
pub fn is_disk_full(e: &std::io::Error) -> bool {
    e.kind() == std::io::ErrorKind::StorageFull
        || e.kind() == std::io::ErrorKind::QuotaExceeded
        || matches!(e.raw_os_error(), Some(libc::ENOSPC) | Some(libc::EDQUOT))
}

fn disk_full(e: &std::io::Error) -> StoreError {
    StoreError::DiskFull(format!("the disk is full: nothing was saved ({e})"))
}

/// Commits a write transaction; a connection lost during the commit is
/// [`StoreError::OutcomeUnknown`], not "not saved".
pub(crate) async fn commit<DB: sqlx::Database>(tx: sqlx::Transaction<'_, DB>) -> Result<()> {
    tx.commit().await.map_err(|e| classify(e, true))
}

/// How long a caller waits for a connection of a shared store before the store is
/// [`StoreError::Unavailable`] (a label save is answered within it during an outage).
pub const UNAVAILABLE_AFTER: Duration = Duration::from_secs(4);

impl StoreError {
    /// A state the caller waits out (an outage, a full disk), not a wrong request.
    pub fn is_outage(&self) -> bool {
        matches!(
            self,
            StoreError::Unavailable(_) | StoreError::OutcomeUnknown(_) | StoreError::DiskFull(_)
        )
    }
}

impl From<sqlx::migrate::MigrateError> for StoreError {
    fn from(e: sqlx::migrate::MigrateError) -> Self {
        StoreError::Db(format!("migrating the schema failed: {e}"))
    }
}

/// Where a store lives.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Location {
    /// A home's own SQLite file (the embedded default).
    File(PathBuf),
    /// A shared PostgreSQL database, as a `postgres://user:password@host:port/database`
    /// URL (the plant's store).
    Postgres(String),
}

impl Location {
    /// A `--store` value: a `postgres://` (or `postgresql://`) URL. Anything else is
    /// refused: a home's own SQLite file needs no flag.
    pub fn parse(s: &str) -> Result<Location> {
        let s = s.trim();
        if s.starts_with("postgres://") || s.starts_with("postgresql://") {
            Ok(Location::Postgres(s.to_string()))
        } else {
            Err(invalid(format!(
                "--store {:?} is not a postgres:// URL (without --store, the home's own needle.db is used)",
                redact(s)
            )))
        }
    }

    /// For messages: the URL without its password.
    pub fn describe(&self) -> String {
        match self {
            Location::File(p) => p.display().to_string(),
            Location::Postgres(url) => redact(url),
        }
    }
}

/// A URL with its password replaced by `***` (for messages and logs).
fn redact(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_string();
    };
    let (auth, host) = match rest.rsplit_once('@') {
        Some(x) => x,
        None => return url.to_string(),
    };
    match auth.split_once(':') {
        Some((user, _)) => format!("{scheme}://{user}:***@{host}"),
        None => url.to_string(),
    }
}

/// How a shared store's session behaves.
#[derive(Debug, Clone)]
pub struct SharedOptions {
    /// How long a run this process trains stays its own without a renewal. The session
    /// renews every lease it holds a few times per period; a killed process's runs are free
    /// (for a worker to resume, or marked interrupted) once it runs out.
    pub lease: Duration,
    /// Connections in the pool (one of them listens for changes).
    pub pool_size: u32,
}

impl Default for SharedOptions {
    fn default() -> Self {
        Self {
            lease: Duration::from_secs(30),
            pool_size: 6,
        }
    }
}

/// A change another process may care about, as a shared store announces it (PostgreSQL
/// `NOTIFY`, sent when the change commits) to every [`ChangeFeed`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "change", rename_all = "snake_case")]
pub enum Change {
    /// Another model became active (a promotion or a rollback).
    Model { active: i64 },
    /// A training run was queued, claimed, progressed or ended.
    Run { id: i64, status: RunStatus },
    /// A class got a new prototype image.
    Prototype { class_id: i64 },
    /// A frame's labels changed.
    Frame {
        image_id: i64,
        labels_version: i64,
        origin: Origin,
    },
    /// The feed may have missed changes (its connection was lost, or the reader fell
    /// behind): re-read whatever you follow.
    Lost,
}

/// The changes of a shared store, as they commit (see [`Store::changes`]).
pub struct ChangeFeed {
    rx: tokio::sync::broadcast::Receiver<Change>,
}

impl ChangeFeed {
    /// The next change; `None` once the store is closed.
    pub async fn next(&mut self) -> Option<Change> {
        use tokio::sync::broadcast::error::RecvError;
        match self.rx.recv().await {
            Ok(c) => Some(c),
            Err(RecvError::Lagged(_)) => Some(Change::Lost),
            Err(RecvError::Closed) => None,
        }
    }
}

#[derive(Debug, Clone)]
enum Backend {
    Sqlite(sqlite::Db),
    Postgres(postgres::Db),
}

/// The workspace database. Cheap to clone (the pool is shared).
#[derive(Debug, Clone)]
pub struct Store {
    backend: Backend,
    /// What calls have seen of the database lately (shared by every clone).
    health: std::sync::Arc<health::Health>,
}

/// Runs the same call on whichever backend the store has.
macro_rules! on_backend {
    ($self:ident, $db:ident => $call:expr) => {{
        let r = match &$self.backend {
            Backend::Sqlite($db) => $call,
            Backend::Postgres($db) => $call,
        };
        $self.health.observe(&r);
        r
    }};
}

/// Runs a call only a shared store can answer; a home's own file says why not.
macro_rules! shared_only {
    ($self:ident, $what:literal, $db:ident => $call:expr) => {{
        let r = match &$self.backend {
            Backend::Postgres($db) => $call,
            Backend::Sqlite(_) => Err(not_shared($what)),
        };
        $self.health.observe(&r);
        r
    }};
}

fn not_shared(what: &str) -> StoreError {
    invalid(format!(
        "{what} needs a shared PostgreSQL store (--store postgres://... or NEEDLE_STORE); this home uses its own needle.db"
    ))
}

impl Store {
    /// Opens (creating if missing) a home's SQLite file and brings its schema up to date.
    /// The parent folder must exist. Never an in-memory database: a pooled
    /// `sqlite::memory:` gives every connection its own empty database.
    pub async fn open(db_path: &Path) -> Result<Store> {
        Ok(Store {
            backend: Backend::Sqlite(sqlite::Db::open(db_path).await?),
            health: Default::default(),
        })
    }

    /// Connects to a shared PostgreSQL database and brings its schema up to date (several
    /// processes may start at once: the migrations take a lock).
    pub async fn connect(url: &str, opts: &SharedOptions) -> Result<Store> {
        Ok(Store {
            backend: Backend::Postgres(postgres::Db::connect(url, opts).await?),
            health: Default::default(),
        })
    }

    /// [`Store::open`] or [`Store::connect`], by where it lives.
    pub async fn open_at(location: &Location, opts: &SharedOptions) -> Result<Store> {
        match location {
            Location::File(p) => Store::open(p).await,
            Location::Postgres(url) => Store::connect(url, opts).await,
        }
    }

    /// The database file this store was opened on; `None` for a shared store.
    pub fn path(&self) -> Option<&Path> {
        match &self.backend {
            Backend::Sqlite(db) => Some(db.path()),
            Backend::Postgres(_) => None,
        }
    }

    /// Whether several homes share this store (PostgreSQL): it then keeps the files its
    /// rows name, leases running runs, queues runs for a worker and announces changes.
    pub fn is_shared(&self) -> bool {
        matches!(self.backend, Backend::Postgres(_))
    }

    /// Where it lives, for messages (no password).
    pub fn describe(&self) -> String {
        match &self.backend {
            Backend::Sqlite(db) => db.path().display().to_string(),
            Backend::Postgres(db) => db.describe().to_string(),
        }
    }

    /// The consistency check of the database: SQLite's `integrity_check` of the whole file;
    /// for PostgreSQL (which checks itself), that it answers.
    pub async fn integrity_check(&self) -> Result<bool> {
        on_backend!(self, db => db.integrity_check().await)
    }

    /// The store as its callers have seen it lately (reachable, the disk's room).
    pub fn health(&self) -> StoreHealth {
        self.health.get()
    }

    /// Asks the database for an answer within `UNAVAILABLE_AFTER` (the monitor's ping): its
    /// outcome goes into [`Store::health`] like every call's.
    pub async fn ping(&self) -> Result<()> {
        let r = match tokio::time::timeout(UNAVAILABLE_AFTER, self.integrity_check_light()).await {
            Ok(r) => r,
            Err(_) => Err(StoreError::Unavailable(format!(
                "the workspace database did not answer within {} s",
                UNAVAILABLE_AFTER.as_secs()
            ))),
        };
        self.health.observe(&r);
        r
    }

    async fn integrity_check_light(&self) -> Result<()> {
        match &self.backend {
            Backend::Sqlite(db) => db.ping().await,
            Backend::Postgres(db) => db.integrity_check().await.map(|_| ()),
        }
    }

    /// A write of the home's own files (images, checkpoints, models) found the disk full:
    /// the store's health says so too.
    pub fn note_disk_full(&self, why: &str) {
        self.health.disk_full(why)
    }

    /// The home's disk has room again (the monitor's check).
    pub fn note_room(&self) {
        self.health.room_again()
    }

    /// Waits for queries in flight, then closes every connection (SQLite: and checkpoints
    /// the WAL; PostgreSQL: this session's leases stop being renewed).
    pub async fn close(&self) {
        match &self.backend {
            Backend::Sqlite(db) => db.close().await,
            Backend::Postgres(db) => db.close().await,
        }
    }

    /// The changes other processes make, as they commit: `None` for a home's own file (one
    /// process serves a home; another one polls it).
    pub fn changes(&self) -> Option<ChangeFeed> {
        match &self.backend {
            Backend::Sqlite(_) => None,
            Backend::Postgres(db) => Some(db.changes()),
        }
    }

    /// This process's session name in a shared store (what its leases carry): host, pid
    /// and a random part. `None` for a home's own file.
    pub fn session(&self) -> Option<&str> {
        match &self.backend {
            Backend::Sqlite(_) => None,
            Backend::Postgres(db) => Some(db.session()),
        }
    }

    // ---- classes ---------------------------------------------------------------------

    /// The class of this name (any case), created if missing. The name is trimmed; the
    /// first spelling stored is kept.
    pub async fn ensure_class(&self, name: &str, origin: Origin) -> Result<ClassRow> {
        on_backend!(self, db => db.ensure_class(name, origin).await)
    }

    pub async fn class(&self, id: i64) -> Result<ClassRow> {
        on_backend!(self, db => db.class(id).await)
    }

    /// Case-insensitive; `None` if no class has this name.
    pub async fn class_by_name(&self, name: &str) -> Result<Option<ClassRow>> {
        on_backend!(self, db => db.class_by_name(name).await)
    }

    /// Like [`Store::class_by_name`], but an unknown name is an `Invalid` error (for names
    /// typed by a user or found in a file).
    pub async fn require_class(&self, name: &str) -> Result<ClassRow> {
        self.class_by_name(name)
            .await?
            .ok_or_else(|| invalid(format!("there is no class named '{}'", name.trim())))
    }

    /// All classes, in the order they were created.
    pub async fn classes(&self) -> Result<Vec<ClassRow>> {
        on_backend!(self, db => db.classes().await)
    }

    /// Makes `image_id` the prototype (needle) of the class.
    pub async fn set_prototype(
        &self,
        class_id: i64,
        image_id: i64,
        origin: Origin,
    ) -> Result<ClassRow> {
        on_backend!(self, db => db.set_prototype(class_id, image_id, origin).await)
    }

    /// A class's confidence threshold (None: the engine's default), audit-logged.
    pub async fn set_class_threshold(
        &self,
        class_id: i64,
        threshold: Option<f64>,
        origin: Origin,
    ) -> Result<ClassRow> {
        on_backend!(self, db => db.set_class_threshold(class_id, threshold, origin).await)
    }

    // ---- events ----------------------------------------------------------------------

    /// Records an event that is not part of a store change: a caller's own, like `import`
    /// (a summary of a dataset import).
    pub async fn append_event(
        &self,
        kind: &str,
        origin: Origin,
        subject: &str,
        detail: serde_json::Value,
    ) -> Result<EventRow> {
        on_backend!(self, db => db.append_event(kind, origin, subject, detail).await)
    }

    /// The newest `limit` events, newest first; with `after_id`, only those newer than it
    /// (a poller passes the highest id it has seen).
    pub async fn events(&self, limit: u32, after_id: Option<i64>) -> Result<Vec<EventRow>> {
        on_backend!(self, db => db.events(limit, after_id).await)
    }

    // ---- images ----------------------------------------------------------------------

    /// Adds an image, or returns the one with the same sha256 (`false`: not created). The
    /// caller has already written the file under the home (and, for a shared store, into
    /// it: `Workspace::put_shared_file`).
    pub async fn put_image(&self, new: NewImage, origin: Origin) -> Result<(ImageRow, bool)> {
        on_backend!(self, db => db.put_image(new, origin).await)
    }

    /// An image with its labels as confirmed, all in one write transaction: the image row
    /// (or the one with the same content), the classes its labels name and the labels, so a
    /// crash or a refusal leaves all of it or none. An image already stored gets the labels
    /// only when it has none of its own; a person's labels are never replaced.
    pub async fn import_image(
        &self,
        new: NewImage,
        circles: &[ImportCircle],
        origin: Origin,
    ) -> Result<ImportedImage> {
        on_backend!(self, db => db.import_image(new, circles, origin).await)
    }

    pub async fn image(&self, id: i64) -> Result<ImageRow> {
        on_backend!(self, db => db.image(id).await)
    }

    pub async fn image_by_sha(&self, sha256: &str) -> Result<Option<ImageRow>> {
        on_backend!(self, db => db.image_by_sha(sha256).await)
    }

    pub async fn list_images(&self, filter: &ImageFilter) -> Result<Vec<ImageRow>> {
        on_backend!(self, db => db.list_images(filter).await)
    }

    pub async fn count_images(&self) -> Result<i64> {
        on_backend!(self, db => db.count_images().await)
    }

    // ---- labels ----------------------------------------------------------------------

    /// The labels of one image, in the order they were drawn.
    pub async fn labels_for_image(&self, image_id: i64) -> Result<Vec<LabelRow>> {
        on_backend!(self, db => db.labels_for_image(image_id).await)
    }

    /// One frame's labels with the `labels_version` a whole-frame save must name, read in
    /// one snapshot so that the version matches the labels.
    pub async fn frame_labels(&self, image_id: i64) -> Result<FrameLabels> {
        on_backend!(self, db => db.frame_labels(image_id).await)
    }

    pub async fn label(&self, id: i64) -> Result<LabelRow> {
        on_backend!(self, db => db.label(id).await)
    }

    /// Adds one circle. A frame that had no labels becomes a draft.
    pub async fn add_label(&self, new: NewLabel, origin: Origin) -> Result<LabelRow> {
        on_backend!(self, db => db.add_label(new, origin).await)
    }

    /// Changes one label if it is still at `expected_version`; otherwise `Conflict` with the
    /// label as it is now.
    pub async fn update_label(
        &self,
        id: i64,
        expected_version: i64,
        edit: LabelEdit,
        origin: Origin,
    ) -> Result<LabelRow> {
        on_backend!(self, db => db.update_label(id, expected_version, edit, origin).await)
    }

    /// Removes one label if it is still at `expected_version`; otherwise `Conflict`.
    pub async fn delete_label(&self, id: i64, expected_version: i64, origin: Origin) -> Result<()> {
        on_backend!(self, db => db.delete_label(id, expected_version, origin).await)
    }

    /// Replaces all of a frame's labels and sets its state, if the frame is still at
    /// `expected_labels_version`; otherwise `Conflict` with the frame as it is now. The
    /// labels get new ids (version 1).
    pub async fn save_frame_labels(
        &self,
        image_id: i64,
        expected_labels_version: i64,
        circles: &[NewCircle],
        state: LabelState,
        origin: Origin,
    ) -> Result<FrameLabels> {
        on_backend!(self, db => {
            db.save_frame_labels(image_id, expected_labels_version, circles, state, origin)
                .await
        })
    }

    /// Writes a model's predictions as the frame's draft labels. `None` (nothing written)
    /// when a person's work is there: the frame is confirmed, or any of its labels came from
    /// somewhere other than a model (a draft someone has started to fix).
    pub async fn set_draft(
        &self,
        image_id: i64,
        circles: &[NewCircle],
        confidence: f64,
        model_id: Option<i64>,
        origin: Origin,
    ) -> Result<Option<FrameLabels>> {
        on_backend!(self, db => db.set_draft(image_id, circles, confidence, model_id, origin).await)
    }

    /// Every label of every frame, by image then drawing order.
    pub async fn all_labels(&self) -> Result<Vec<LabelRow>> {
        on_backend!(self, db => db.all_labels().await)
    }

    /// The labels of the frames in one state (training wants `Confirmed`: a model's
    /// unreviewed drafts would teach it its own mistakes).
    pub async fn labels_in_state(&self, state: LabelState) -> Result<Vec<LabelRow>> {
        on_backend!(self, db => db.labels_in_state(state).await)
    }

    // ---- models ----------------------------------------------------------------------

    /// Registers a trained model as a `candidate`. The event's origin is `engine`: models
    /// come from training runs.
    pub async fn register_model(&self, new: NewModel) -> Result<ModelRow> {
        on_backend!(self, db => db.register_model(new).await)
    }

    pub async fn model(&self, id: i64) -> Result<ModelRow> {
        on_backend!(self, db => db.model(id).await)
    }

    /// All models, newest first.
    pub async fn models(&self) -> Result<Vec<ModelRow>> {
        on_backend!(self, db => db.models().await)
    }

    pub async fn active_model(&self) -> Result<Option<ModelRow>> {
        on_backend!(self, db => db.active_model().await)
    }

    /// Makes a candidate (or retired) model the active one; the previous active one is
    /// retired in the same transaction.
    pub async fn promote(&self, id: i64, origin: Origin, reason: Option<&str>) -> Result<ModelRow> {
        on_backend!(self, db => db.promote(id, origin, reason).await)
    }

    /// [`Store::promote`], but only while the active model is still `expected_active`
    /// (checked inside the same transaction): `None`, and nothing changed, when someone
    /// else made another model active meanwhile. What the gate uses, so that an
    /// operator's promote during its evaluation is never undone.
    pub async fn promote_if_active_is(
        &self,
        id: i64,
        expected_active: Option<i64>,
        origin: Origin,
        reason: Option<&str>,
    ) -> Result<Option<ModelRow>> {
        on_backend!(self, db => db.promote_if_active_is(id, expected_active, origin, reason).await)
    }

    /// Makes a previously active (now retired) model the active one again.
    pub async fn rollback(&self, to_id: i64, origin: Origin) -> Result<ModelRow> {
        on_backend!(self, db => db.rollback(to_id, origin).await)
    }

    /// Marks a model as refused (by the gate or a person). The active model cannot be
    /// rejected: roll back or promote another first.
    pub async fn reject(&self, id: i64, reason: &str, origin: Origin) -> Result<ModelRow> {
        on_backend!(self, db => db.reject(id, reason, origin).await)
    }

    /// Replaces a model's metrics (after an evaluation).
    pub async fn set_model_metrics(&self, id: i64, metrics_json: &str) -> Result<ModelRow> {
        on_backend!(self, db => db.set_model_metrics(id, metrics_json).await)
    }

    /// Removes a model's row (pruning old retired or rejected ones; the caller deletes the
    /// file). The active model cannot be removed. Drafts and runs that point at it keep
    /// their rows, with the reference cleared.
    pub async fn delete_model_row(&self, id: i64) -> Result<()> {
        on_backend!(self, db => db.delete_model_row(id).await)
    }

    // ---- training runs ---------------------------------------------------------------

    /// Starts a run here (this process trains it). Refused (`Invalid`) while another run is
    /// `running` (in a shared store: and its lease is alive). In a shared store the run's
    /// lease is this session's.
    pub async fn start_run(
        &self,
        iterations_total: i64,
        config_json: &str,
        checkpoint_dir: &str,
        origin: Origin,
    ) -> Result<RunRow> {
        on_backend!(self, db => {
            db.start_run(iterations_total, config_json, checkpoint_dir, origin)
                .await
        })
    }

    /// Records progress of a running run. No event (it is called often): one statement.
    /// Refused ([`StoreError::Fenced`]) once the lease's epoch has moved past `fence`'s.
    pub async fn update_run_progress(&self, fence: Fence, done: i64, seconds: f64) -> Result<()> {
        on_backend!(self, db => db.update_run_progress(fence, done, seconds).await)
    }

    /// Ends a running run successfully, with the model it produced (if one was registered).
    /// Refused ([`StoreError::Fenced`]) once the lease's epoch has moved past `fence`'s.
    pub async fn finish_run(
        &self,
        fence: Fence,
        model_id: Option<i64>,
        seconds: f64,
        origin: Origin,
    ) -> Result<RunRow> {
        on_backend!(self, db => db.finish_run(fence, model_id, seconds, origin).await)
    }

    /// Ends a running run with an error message (fenced like [`Store::finish_run`]).
    pub async fn fail_run(&self, fence: Fence, error: &str, origin: Origin) -> Result<RunRow> {
        on_backend!(self, db => db.fail_run(fence, error, origin).await)
    }

    /// Ends a running run at the caller's request (its last checkpoint stays resumable;
    /// fenced like [`Store::finish_run`]).
    pub async fn cancel_run(&self, fence: Fence, origin: Origin) -> Result<RunRow> {
        on_backend!(self, db => db.cancel_run(fence, origin).await)
    }

    /// Marks one `running` run `interrupted` (its process is known to be gone: the caller
    /// checked the run's lock). `None` when the run was no longer running.
    pub async fn mark_run_interrupted(&self, id: i64, origin: Origin) -> Result<Option<RunRow>> {
        on_backend!(self, db => db.mark_run_interrupted(id, origin).await)
    }

    /// Sets an interrupted or cancelled run running again (the trainer continues from its
    /// checkpoint). Refused while another run is running.
    pub async fn resume_run(&self, id: i64, origin: Origin) -> Result<RunRow> {
        on_backend!(self, db => db.resume_run(id, origin).await)
    }

    pub async fn run(&self, id: i64) -> Result<RunRow> {
        on_backend!(self, db => db.run(id).await)
    }

    /// All runs, newest first.
    pub async fn runs(&self) -> Result<Vec<RunRow>> {
        on_backend!(self, db => db.runs().await)
    }

    /// The most recently started run.
    pub async fn last_run(&self) -> Result<Option<RunRow>> {
        on_backend!(self, db => db.last_run().await)
    }

    // ---- a plant's worker (shared stores only) ----------------------------------------

    /// Queues a run for a plant's worker (`needle worker`): it waits, `queued`, until one
    /// claims it. Its checkpoints go to `runs/run-ID` under the worker's home and into the
    /// store.
    pub async fn queue_run(
        &self,
        iterations_total: i64,
        config_json: &str,
        origin: Origin,
    ) -> Result<RunRow> {
        shared_only!(self, "queueing a run for a worker", db => {
            db.queue_run(iterations_total, config_json, origin).await
        })
    }

    /// Claims the oldest run a worker may take (`FOR UPDATE SKIP LOCKED`, so two workers
    /// never take the same one): a queued one, or a worker's running one whose lease ran out
    /// (its worker died: it resumes from its checkpoint in the store). The run's lease is
    /// then this session's. `None` when there is nothing to do.
    pub async fn claim_run(&self) -> Result<Option<RunRow>> {
        shared_only!(self, "claiming a queued run", db => db.claim_run().await)
    }

    /// Gives a run this session trains back to the queue (a worker stopping cleanly): the
    /// next claim resumes it from its last checkpoint. `None` when it was no longer this
    /// session's.
    pub async fn release_run(&self, fence: Fence) -> Result<Option<RunRow>> {
        shared_only!(self, "releasing a run", db => db.release_run(fence).await)
    }

    /// Puts an interrupted or cancelled run back in the worker's queue.
    pub async fn requeue_run(&self, id: i64, origin: Origin) -> Result<RunRow> {
        shared_only!(self, "queueing a run for a worker", db => db.requeue_run(id, origin).await)
    }

    /// Asks for a run to stop, wherever it trains: a queued one is cancelled at once; a
    /// running one is marked, and its trainer stops it at its next checkpoint (resumable).
    pub async fn request_cancel(&self, id: i64, origin: Origin) -> Result<RunRow> {
        shared_only!(self, "cancelling a run in another process", db => {
            db.request_cancel(id, origin).await
        })
    }

    /// Marks `interrupted` every running run started where it was trained (not a worker's)
    /// whose lease ran out: its process is gone. A worker's run is left for the next claim.
    pub async fn interrupt_expired_runs(&self, origin: Origin) -> Result<Vec<RunRow>> {
        shared_only!(self, "finding runs whose process died by their lease", db => {
            db.interrupt_expired_runs(origin).await
        })
    }

    // ---- files (shared stores only) --------------------------------------------------

    /// Stores files (path relative to a home, bytes) in one transaction, so that every
    /// home can fetch them: a path already there with the same sha256 is left alone, with
    /// other bytes it is replaced.
    pub async fn put_files(&self, files: &[(&str, &[u8])]) -> Result<()> {
        shared_only!(self, "keeping files in the store", db => db.put_files(files, None, &[]).await)
    }

    /// A training run's files (a checkpoint, its model), refused in the same transaction
    /// ([`StoreError::Fenced`]) once the lease's epoch has moved past `fence`'s; `delete`
    /// (the run's older checkpoints) goes in the same transaction.
    pub async fn put_run_files(
        &self,
        fence: Fence,
        files: &[(&str, &[u8])],
        delete: &[&str],
    ) -> Result<()> {
        shared_only!(self, "keeping files in the store", db => {
            db.put_files(files, Some(fence), delete).await
        })
    }

    /// A stored file's bytes, checked against its sha256; `None` when it is not stored.
    pub async fn read_file(&self, path: &str) -> Result<Option<Vec<u8>>> {
        shared_only!(self, "reading files from the store", db => db.read_file(path).await)
    }

    /// A stored file's row (sha256, size), without its bytes.
    pub async fn file(&self, path: &str) -> Result<Option<FileRow>> {
        shared_only!(self, "reading files from the store", db => db.file(path).await)
    }

    /// The stored files whose path starts with `prefix`, by path.
    pub async fn files_under(&self, prefix: &str) -> Result<Vec<FileRow>> {
        shared_only!(self, "reading files from the store", db => db.files_under(prefix).await)
    }

    /// Removes stored files; returns how many there were.
    pub async fn delete_files(&self, paths: &[&str]) -> Result<u64> {
        shared_only!(self, "removing files from the store", db => db.delete_files(paths).await)
    }
}

/// Now, in unix milliseconds: the store's one clock (leases use the database server's).
fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

fn invalid(msg: impl Into<String>) -> StoreError {
    StoreError::Invalid(msg.into())
}

/// A text field from outside: not empty, not huge, no control characters (these end up in
/// terminals and log lines).
fn check_text(field: &str, value: &str, max_chars: usize) -> Result<()> {
    if value.trim().is_empty() {
        return Err(invalid(format!("the {field} must not be empty")));
    }
    if value.chars().count() > max_chars {
        return Err(invalid(format!(
            "the {field} is longer than {max_chars} characters"
        )));
    }
    if value.chars().any(char::is_control) {
        return Err(invalid(format!(
            "the {field} must not contain control characters"
        )));
    }
    if value.chars().any(is_bidi_control) {
        return Err(invalid(format!(
            "the {field} must not contain bidirectional-text controls (they reorder what \
             terminals and pages show)"
        )));
    }
    Ok(())
}

/// The Unicode bidirectional controls (embeddings, overrides, isolates, marks): a class
/// named with one can show as another name in a terminal or on the page (CVE-2021-42574's
/// trick).
fn is_bidi_control(c: char) -> bool {
    matches!(
        c,
        '\u{061C}' | '\u{200E}' | '\u{200F}' | '\u{202A}'..='\u{202E}' | '\u{2066}'..='\u{2069}'
    )
}

/// A JSON text field: it must parse (the caller's mistake is `Invalid`, not a database
/// error); the parsed value is what is bound (SQLite text, PostgreSQL jsonb).
fn parse_json(field: &str, value: &str) -> Result<serde_json::Value> {
    serde_json::from_str::<serde_json::Value>(value)
        .map_err(|e| invalid(format!("the {field} is not valid JSON: {e}")))
}

/// A lowercase hex sha256, as the content addresses are written.
fn check_sha256(value: &str) -> Result<()> {
    if value.len() == 64
        && value
            .bytes()
            .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
    {
        Ok(())
    } else {
        Err(invalid(format!(
            "'{}' is not a sha256 (64 lowercase hex digits)",
            value.chars().take(80).collect::<String>()
        )))
    }
}

/// A path relative to the home folder that stays inside it: no root, no drive, no `..`,
/// no backslashes (a Windows separator would be a traversal elsewhere).
fn check_relative_path(field: &str, value: &str) -> Result<()> {
    check_text(field, value, 512)?;
    let bad = value.starts_with('/')
        || value.contains('\\')
        || value.contains(':')
        || value.contains('\0')
        || value
            .split('/')
            .any(|part| part.is_empty() || part == "." || part == "..");
    if bad {
        return Err(invalid(format!(
            "the {field} '{value}' is not a plain relative path inside the home folder"
        )));
    }
    Ok(())
}

fn check_origin_for_label(origin: Origin) -> Result<()> {
    if origin.is_label_origin() {
        Ok(())
    } else {
        Err(invalid(format!(
            "a label cannot have the origin '{origin}'"
        )))
    }
}

/// An event kind: lowercase letters, digits, '.' and '_'.
fn check_kind(kind: &str) -> Result<()> {
    let ok = !kind.is_empty()
        && kind.len() <= 64
        && kind
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'.' || b == b'_');
    if ok {
        Ok(())
    } else {
        Err(invalid(format!(
            "'{}' is not an event kind (lowercase letters, digits, '.' and '_')",
            kind.chars().take(80).collect::<String>()
        )))
    }
}

fn check_seconds(seconds: f64) -> Result<()> {
    if seconds.is_finite() && seconds >= 0.0 {
        Ok(())
    } else {
        Err(invalid(format!(
            "a run's time must be a non-negative number of seconds, not {seconds}"
        )))
    }
}
