//! The embedded backend: a home's own `needle.db` (SQLite, bundled). It owns the file's
//! connection settings, its write lock (`BEGIN IMMEDIATE`) and its migrations, and
//! compiles the backend-shared statements (`classes.rs`, `images.rs`, ...) as its own
//! submodules. It has none of a shared store's extras: one process serves a home, its
//! files are under the home, so there is nothing to lease, queue, keep or announce.
//!
//! - WAL journal and `synchronous=FULL`, set explicitly (sqlx sets neither): a method that
//!   returned `Ok` has committed and synced, so a kill -9 or power cut after it loses
//!   nothing.
//! - Every write runs in a `BEGIN IMMEDIATE` transaction. A deferred transaction that reads
//!   and then writes gets `SQLITE_BUSY` at once, ignoring the busy timeout; an immediate one
//!   takes the write lock first and waits its turn, so writers queue instead of failing.

use std::path::{Path, PathBuf};
use std::time::Duration;

use sqlx::migrate::Migrator;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::{Sqlite, Transaction};

use super::{Change, Result, RunRow, StoreError};

// The backend-shared statements, compiled here against `Db` and `Conn` below (and once
// more by `postgres`): one source, so both backends keep the same versions and audit log.
#[allow(clippy::duplicate_mod)]
#[path = "classes.rs"]
mod classes;
#[allow(clippy::duplicate_mod)]
#[path = "events.rs"]
pub(super) mod events;
#[allow(clippy::duplicate_mod)]
#[path = "images.rs"]
mod images;
#[allow(clippy::duplicate_mod)]
#[path = "import.rs"]
mod import;
#[allow(clippy::duplicate_mod)]
#[path = "labels.rs"]
mod labels;
#[allow(clippy::duplicate_mod)]
#[path = "models.rs"]
mod models;
#[allow(clippy::duplicate_mod)]
#[path = "runs.rs"]
mod runs;

pub(super) static MIGRATOR: Migrator = sqlx::migrate!("src/store/migrations");

/// A few connections: SQLite has one writer at a time anyway; the rest serve readers (WAL
/// lets them read while a write is in progress).
pub(super) const POOL_SIZE: u32 = 4;
/// How long a writer waits for the write lock before giving up. Generous: a commit with
/// `synchronous=FULL` costs an fsync (a few ms, rarely a few hundred).
pub(super) const BUSY_TIMEOUT: Duration = Duration::from_secs(30);
/// How long a caller waits for a free pooled connection.
const ACQUIRE_TIMEOUT: Duration = Duration::from_secs(60);

/// The connection the shared statements run on.
pub(super) type Conn = sqlx::SqliteConnection;

/// A class by name, any case: the column's NOCASE collation makes `=` case-insensitive.
const CLASS_BY_NAME: &str = "SELECT * FROM classes WHERE name = $1";

/// The running run, if any (one process per home: its lock file tells a dead one).
/// A run's row (the write lock, taken by `BEGIN IMMEDIATE`, already keeps it).
const RUN_LOCKED: &str = "SELECT * FROM training_runs WHERE id = $1";
const LIVE_RUN: &str = "SELECT id FROM training_runs WHERE status = 'running' ORDER BY id LIMIT 1";

#[derive(Debug, Clone)]
pub(super) struct Db {
    pub(super) pool: SqlitePool,
    path: PathBuf,
    /// For connections outside the pool ([`super::Store::watch`]); boxed, it is large.
    pub(super) options: Box<SqliteConnectOptions>,
}

impl Db {
    pub(super) async fn open(db_path: &Path) -> Result<Db> {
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
        Ok(Db {
            pool,
            path: db_path.to_path_buf(),
            options: Box::new(options),
        })
    }

    pub(super) fn path(&self) -> &Path {
        &self.path
    }

    /// A write transaction holding the write lock from its first statement. Dropping it
    /// without `commit` (an early `?` return) rolls it back.
    pub(super) async fn write(&self) -> Result<Transaction<'static, Sqlite>> {
        Ok(self.pool.begin_with("BEGIN IMMEDIATE").await?)
    }

    /// A read transaction: one snapshot for all its statements (read-only, so the deferred
    /// `BEGIN` cannot hit the busy trap that writes avoid with `BEGIN IMMEDIATE`).
    pub(super) async fn read(&self) -> Result<Transaction<'static, Sqlite>> {
        Ok(self.pool.begin().await?)
    }

    /// A run started here is this process's by its lock file, not by a lease.
    async fn hold_lease(&self, _conn: &mut Conn, row: RunRow) -> Result<RunRow> {
        Ok(row)
    }

    /// Checkpoints are files under the home only.
    async fn drop_checkpoints(&self, _conn: &mut Conn, _checkpoint_dir: &str) -> Result<()> {
        Ok(())
    }

    /// No other process listens to a home's own file.
    async fn notify(&self, _conn: &mut Conn, _change: &Change) -> Result<()> {
        Ok(())
    }

    pub(super) async fn ping(&self) -> Result<()> {
        sqlx::query("SELECT 1").execute(&self.pool).await?;
        Ok(())
    }

    pub(super) async fn integrity_check(&self) -> Result<bool> {
        let rows: Vec<String> = sqlx::query_scalar("PRAGMA integrity_check")
            .fetch_all(&self.pool)
            .await?;
        Ok(rows.len() == 1 && rows[0] == "ok")
    }

    pub(super) async fn close(&self) {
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
