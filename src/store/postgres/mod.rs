//! The shared backend: one PostgreSQL database for a plant (several stations and a
//! training worker, each with its own home). It owns the connection pool, its write lock,
//! its migrations (`src/store/migrations_postgres`), and compiles the backend-shared
//! statements (`classes.rs`, `images.rs`, ...) as its own submodules; what only a shared
//! store does lives beside it: the worker's queue ([`queue`]), leases, the files every
//! home fetches ([`files`]) and the announcements of changes ([`listen`]).
//!
//! - Every write takes one transaction-scoped advisory lock first (`Db::write`), so writers
//!   run one at a time as on SQLite: a version check and the change it guards see the same
//!   rows (READ COMMITTED reads the latest commit once the lock is held), and a writer
//!   waits its turn (up to `lock_timeout`) instead of failing. The queue's claim and the
//!   files take row locks instead, so that a worker or an upload never waits behind label
//!   saves.
//! - Reads that must agree with each other (a frame's version and its labels) run in one
//!   REPEATABLE READ snapshot (`Db::read`).
//! - A session (one `Store`) names itself (`host:pid:random`); a run it trains carries that
//!   name and an expiry on the server's clock, renewed by a background task while the
//!   store is open. A process killed with -9 stops renewing, so its runs are free once the
//!   lease runs out: a worker's for the next claim, a station's to be marked interrupted.
//! - A change other processes follow is announced with `pg_notify` inside its transaction:
//!   listeners hear it when, and only if, it commits.

pub(super) mod files;
pub(super) mod listen;
pub(super) mod queue;

use std::str::FromStr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use sqlx::migrate::Migrator;
use sqlx::postgres::{PgConnectOptions, PgPool, PgPoolOptions};
use sqlx::{Postgres, Transaction};
use tokio::sync::{broadcast, watch};

use super::{redact, Change, Result, RunRow, SharedOptions, StoreError};

// The backend-shared statements, compiled here against `Db` and `Conn` below (and once
// more by `sqlite`): one source, so both backends keep the same versions and audit log.
#[allow(clippy::duplicate_mod)]
#[path = "../classes.rs"]
mod classes;
#[allow(clippy::duplicate_mod)]
#[path = "../events.rs"]
pub(super) mod events;
#[allow(clippy::duplicate_mod)]
#[path = "../images.rs"]
mod images;
#[allow(clippy::duplicate_mod)]
#[path = "../import.rs"]
mod import;
#[allow(clippy::duplicate_mod)]
#[path = "../labels.rs"]
mod labels;
#[allow(clippy::duplicate_mod)]
#[path = "../models.rs"]
mod models;
#[allow(clippy::duplicate_mod)]
#[path = "../runs.rs"]
pub(super) mod runs;

pub(super) static MIGRATOR: Migrator = sqlx::migrate!("src/store/migrations_postgres");

/// The key of the advisory lock every write takes ("needle" in ASCII).
const WRITE_LOCK: i64 = 0x6e65_6564_6c65;
/// How long a caller waits for a pooled connection: during an outage, a save is refused
/// (503) within it rather than hanging, and the pool keeps reconnecting behind it.
const ACQUIRE_TIMEOUT: Duration = crate::store::UNAVAILABLE_AFTER;
/// How long connecting may take before it is an error (a wrong host should not hang).
const CONNECT_TIMEOUT: Duration = Duration::from_secs(20);
/// The channel every change is announced on.
pub(super) const CHANNEL: &str = "needle";

/// The server's clock in unix milliseconds: leases compare against one clock, whichever
/// machine renews them.
macro_rules! db_now_ms {
    () => {
        "(extract(epoch from clock_timestamp()) * 1000)::bigint"
    };
}
pub(super) use db_now_ms;

/// The connection the shared statements run on.
pub(super) type Conn = sqlx::PgConnection;

/// A run's row, locked for the rest of the transaction (a claim skips it meanwhile).
const RUN_LOCKED: &str = "SELECT * FROM training_runs WHERE id = $1 FOR UPDATE";

/// A class by name, any case (the unique index is on `lower(name)`).
const CLASS_BY_NAME: &str = "SELECT * FROM classes WHERE lower(name) = lower($1)";

/// A running run whose process is alive (its lease has not run out).
const LIVE_RUN: &str = concat!(
    "SELECT id FROM training_runs WHERE status = 'running' AND lease_expires_at >= ",
    db_now_ms!(),
    " ORDER BY id LIMIT 1"
);

#[derive(Debug, Clone)]
pub(super) struct Db {
    pub(super) pool: PgPool,
    inner: Arc<Inner>,
}

#[derive(Debug)]
struct Inner {
    session: String,
    lease: Duration,
    shown: String,
    /// Every change heard, for the feeds ([`listen`]).
    changes: broadcast::Sender<Change>,
    /// Whether the listening task runs (started by the first feed).
    listening: Mutex<bool>,
    /// Dropped with the last clone of the store: the background tasks end.
    _alive: watch::Sender<()>,
    alive: watch::Receiver<()>,
}

impl Db {
    pub(super) async fn connect(url: &str, opts: &SharedOptions) -> Result<Db> {
        let shown = redact(url);
        let connect = PgConnectOptions::from_str(url)
            .map_err(|e| {
                StoreError::Invalid(format!(
                    "the store URL {shown} is not a PostgreSQL URL: {e}"
                ))
            })?
            .application_name("needle");
        let pool = PgPoolOptions::new()
            .max_connections(opts.pool_size.max(2))
            .acquire_timeout(ACQUIRE_TIMEOUT)
            .connect_with(connect);
        let pool = tokio::time::timeout(CONNECT_TIMEOUT, pool)
            .await
            .map_err(|_| {
                StoreError::Db(format!(
                    "could not reach the store {shown} within {} s",
                    CONNECT_TIMEOUT.as_secs()
                ))
            })?
            .map_err(|e| match e {
                // Refused connections are retried until the acquire timeout.
                sqlx::Error::PoolTimedOut => StoreError::Db(format!(
                    "could not reach the store {shown} within {} s (is the server running?)",
                    ACQUIRE_TIMEOUT.as_secs()
                )),
                e => StoreError::Db(format!("could not connect to the store {shown}: {e}")),
            })?;
        MIGRATOR.run(&pool).await?;
        let (alive_tx, alive) = watch::channel(());
        let db = Db {
            pool,
            inner: Arc::new(Inner {
                session: session_name(),
                lease: opts.lease.max(Duration::from_secs(1)),
                shown,
                changes: broadcast::channel(1024).0,
                listening: Mutex::new(false),
                _alive: alive_tx,
                alive,
            }),
        };
        db.start_heartbeat();
        Ok(db)
    }

    pub(super) fn describe(&self) -> &str {
        &self.inner.shown
    }

    pub(super) fn session(&self) -> &str {
        &self.inner.session
    }

    fn lease_ms(&self) -> i64 {
        self.inner.lease.as_millis() as i64
    }

    /// A write transaction holding the store's write lock from its first statement.
    /// Dropping it without `commit` rolls it back and frees the lock.
    pub(super) async fn write(&self) -> Result<Transaction<'static, Postgres>> {
        let mut tx = self.pool.begin().await?;
        // As long as SQLite's busy timeout: a stuck writer is an error, not a hang.
        sqlx::query("SET LOCAL lock_timeout = '30s'")
            .execute(&mut *tx)
            .await?;
        sqlx::query("SELECT pg_advisory_xact_lock($1)")
            .bind(WRITE_LOCK)
            .execute(&mut *tx)
            .await?;
        Ok(tx)
    }

    /// A read transaction: one snapshot for all its statements.
    pub(super) async fn read(&self) -> Result<Transaction<'static, Postgres>> {
        Ok(self
            .pool
            .begin_with("BEGIN ISOLATION LEVEL REPEATABLE READ READ ONLY")
            .await?)
    }

    /// Makes a run this session's: it trains it, and renews its lease until it ends.
    async fn hold_lease(&self, conn: &mut Conn, row: RunRow) -> Result<RunRow> {
        Ok(sqlx::query_as(concat!(
            "UPDATE training_runs SET lease_owner = $1, lease_expires_at = ",
            db_now_ms!(),
            " + $2, cancel_requested = FALSE WHERE id = $3 RETURNING *"
        ))
        .bind(&self.inner.session)
        .bind(self.lease_ms())
        .bind(row.id)
        .fetch_one(conn)
        .await?)
    }

    /// A run that will never resume drops its checkpoints from the store.
    async fn drop_checkpoints(&self, conn: &mut Conn, checkpoint_dir: &str) -> Result<()> {
        sqlx::query("DELETE FROM files WHERE starts_with(path, $1)")
            .bind(format!("{}/", checkpoint_dir.trim_end_matches('/')))
            .execute(conn)
            .await?;
        Ok(())
    }

    /// Renews this session's leases a few times per lease, for as long as the store is
    /// open. A missed renewal (a slow network) is retried at the next tick; only a process
    /// that stops renewing for a whole lease loses its runs.
    fn start_heartbeat(&self) {
        let pool = self.pool.clone();
        let session = self.inner.session.clone();
        let lease_ms = self.lease_ms();
        let every = (self.inner.lease / 4).max(Duration::from_millis(200));
        let mut alive = self.inner.alive.clone();
        tokio::spawn(async move {
            loop {
                tokio::select! {
                    _ = tokio::time::sleep(every) => {}
                    _ = alive.changed() => return,
                }
                if pool.is_closed() {
                    return;
                }
                let r = sqlx::query(concat!(
                    "UPDATE training_runs SET lease_expires_at = ",
                    db_now_ms!(),
                    " + $1 WHERE lease_owner = $2 AND status = 'running'"
                ))
                .bind(lease_ms)
                .bind(&session)
                .execute(&pool)
                .await;
                match r {
                    Ok(_) => {}
                    Err(sqlx::Error::PoolClosed) => return,
                    Err(e) => tracing::warn!("could not renew the training leases: {e}"),
                }
            }
        });
    }

    /// Announces a change to every listening process (but this session's own feeds), when
    /// the caller's transaction commits.
    async fn notify(&self, conn: &mut Conn, change: &Change) -> Result<()> {
        let payload = serde_json::to_string(&listen::Heard {
            by: self.session().to_string(),
            change: change.clone(),
        })
        .map_err(|e| StoreError::Db(format!("cannot encode a change: {e}")))?;
        sqlx::query("SELECT pg_notify($1, $2)")
            .bind(CHANNEL)
            .bind(payload)
            .execute(conn)
            .await?;
        Ok(())
    }

    pub(super) async fn integrity_check(&self) -> Result<bool> {
        let one: i32 = sqlx::query_scalar("SELECT 1").fetch_one(&self.pool).await?;
        Ok(one == 1)
    }

    pub(super) async fn close(&self) {
        self.pool.close().await;
    }
}

/// `host:pid:random`: unique per process and store, and says where a run trains.
fn session_name() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: the buffer is valid for its length; gethostname NUL-terminates within it
    // when the name fits, and the last byte is kept 0 in case it does not.
    let host = unsafe {
        if libc::gethostname(buf.as_mut_ptr().cast(), buf.len() - 1) == 0 {
            let end = buf.iter().position(|&b| b == 0).unwrap_or(0);
            String::from_utf8_lossy(&buf[..end]).into_owned()
        } else {
            String::new()
        }
    };
    let host: String = host
        .chars()
        .filter(|c| c.is_ascii_alphanumeric() || *c == '-' || *c == '.')
        .take(64)
        .collect();
    let mut r = [0u8; 4];
    let _ = getrandom::fill(&mut r);
    format!(
        "{}:{}:{:08x}",
        if host.is_empty() { "host" } else { &host },
        std::process::id(),
        u32::from_le_bytes(r)
    )
}
