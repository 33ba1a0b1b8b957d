//! The workspace store: `needle.db` (SQLite through sqlx) inside the home folder.
//!
//! It owns every SQL statement of needle and the schema's migrations
//! (`src/store/migrations`, append-only, embedded in the binary). It knows images only as
//! rows (a content address, a relative file name, a size), never their pixels; it knows
//! nothing of tensors, models' weights or the user interfaces.
//!
//! Durability and concurrency rules, kept in one place ([`Store::open`], [`Store::write`]):
//! - WAL journal and `synchronous=FULL`, set explicitly (sqlx sets neither): a method that
//!   returned `Ok` has committed and synced, so a kill -9 or power cut after it loses nothing.
//! - Every write runs in a `BEGIN IMMEDIATE` transaction. A deferred transaction that reads
//!   and then writes gets `SQLITE_BUSY` at once, ignoring the busy timeout; an immediate one
//!   takes the write lock first and waits its turn, so writers queue instead of failing.
//! - An audit event is written in the same transaction as the change it records.
//! - Label edits name the version they read; a stale one is a [`StoreError::Conflict`]
//!   carrying the current state, never a silent overwrite.
//!
//! Queries are checked at run time (`sqlx::query*` with bound parameters), so building needle
//! needs no `DATABASE_URL`.

mod classes;
mod events;
mod images;
mod import;
mod labels;
mod models;
mod runs;
mod states;
mod watch;

#[cfg(test)]
mod tests;

use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::Serialize;
use sqlx::migrate::Migrator;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::{Sqlite, Transaction};

pub use classes::ClassRow;
pub use events::{append_event, EventRow};
pub use images::{ImageFilter, ImageOrder, ImageRow, NewImage};
pub use import::{ImportCircle, ImportedImage};
pub use labels::{FrameLabels, LabelEdit, LabelRow, NewCircle, NewLabel};
pub use models::{ModelRow, NewModel};
pub use runs::RunRow;
pub use states::{ImageSource, LabelState, ModelState, Origin, RunStatus, UnknownState};
pub use watch::StoreWatch;

static MIGRATOR: Migrator = sqlx::migrate!("src/store/migrations");

/// A few connections: SQLite has one writer at a time anyway; the rest serve readers (WAL
/// lets them read while a write is in progress).
const POOL_SIZE: u32 = 4;
/// How long a writer waits for the write lock before giving up. Generous: a commit with
/// `synchronous=FULL` costs an fsync (a few ms, rarely a few hundred).
const BUSY_TIMEOUT: Duration = Duration::from_secs(30);
/// How long a caller waits for a free pooled connection.
const ACQUIRE_TIMEOUT: Duration = Duration::from_secs(60);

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
    #[error("the workspace database failed: {0}")]
    Db(String),
}

impl From<sqlx::Error> for StoreError {
    fn from(e: sqlx::Error) -> Self {
        StoreError::Db(e.to_string())
    }
}

impl From<sqlx::migrate::MigrateError> for StoreError {
    fn from(e: sqlx::migrate::MigrateError) -> Self {
        StoreError::Db(format!("migrating the schema failed: {e}"))
    }
}

/// The workspace database. Cheap to clone (the pool is shared).
#[derive(Debug, Clone)]
pub struct Store {
    pool: SqlitePool,
    path: PathBuf,
    /// For connections outside the pool ([`Store::watch`]).
    options: SqliteConnectOptions,
}

impl Store {
    /// Opens (creating if missing) the database file and brings its schema up to date.
    /// The parent folder must exist. Never an in-memory database: a pooled
    /// `sqlite::memory:` gives every connection its own empty database.
    pub async fn open(db_path: &Path) -> Result<Store> {
        private_file(db_path)?;
        let options = SqliteConnectOptions::new()
            .filename(db_path)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Full)
            .foreign_keys(true)
            .busy_timeout(BUSY_TIMEOUT);
        // `connect_with` opens one connection before returning: it switches a fresh file to
        // WAL (an exclusive lock the busy timeout does not cover) before any other exists.
        let pool = SqlitePoolOptions::new()
            .max_connections(POOL_SIZE)
            .acquire_timeout(ACQUIRE_TIMEOUT)
            .connect_with(options.clone())
            .await
            .map_err(|e| StoreError::Db(format!("could not open {}: {e}", db_path.display())))?;
        MIGRATOR.run(&pool).await?;
        Ok(Store {
            pool,
            path: db_path.to_path_buf(),
            options,
        })
    }

    /// The database file this store was opened on.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// A write transaction holding the write lock from its first statement. Dropping it
    /// without `commit` (an early `?` return) rolls it back.
    async fn write(&self) -> Result<Transaction<'static, Sqlite>> {
        Ok(self.pool.begin_with("BEGIN IMMEDIATE").await?)
    }

    /// SQLite's own consistency check of the whole file: `true` when it reports `ok`.
    pub async fn integrity_check(&self) -> Result<bool> {
        let rows: Vec<String> = sqlx::query_scalar("PRAGMA integrity_check")
            .fetch_all(&self.pool)
            .await?;
        Ok(rows.len() == 1 && rows[0] == "ok")
    }

    /// Waits for queries in flight, then closes every connection (and checkpoints the WAL).
    pub async fn close(&self) {
        self.pool.close().await;
    }
}

/// The database readable by its owner only: a new file is created 0600 before SQLite opens
/// it (SQLite gives its `-wal` and `-shm` files the database's mode), an existing one (and
/// its companions) is narrowed to 0600.
fn private_file(db_path: &Path) -> Result<()> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
        let io = |e: std::io::Error| StoreError::Db(format!("{}: {e}", db_path.display()));
        match std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(db_path)
        {
            Ok(_) => {}
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                for suffix in ["", "-wal", "-shm"] {
                    let mut p = db_path.as_os_str().to_owned();
                    p.push(suffix);
                    let p = PathBuf::from(p);
                    if let Ok(m) = std::fs::metadata(&p) {
                        if m.permissions().mode() & 0o077 != 0 {
                            // Not ours to change (another user's file): SQLite says so later.
                            let _ = std::fs::set_permissions(
                                &p,
                                std::fs::Permissions::from_mode(0o600),
                            );
                        }
                    }
                }
            }
            Err(e) => return Err(io(e)),
        }
    }
    #[cfg(not(unix))]
    let _ = db_path;
    Ok(())
}

/// Now, in unix milliseconds: the store's one clock.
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

/// A JSON text field: it must parse, since the schema's `json_valid` CHECK would otherwise
/// turn the caller's mistake into a database error.
fn check_json(field: &str, value: &str) -> Result<()> {
    serde_json::from_str::<serde_json::Value>(value)
        .map(|_| ())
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
