//! Whether another connection (another process on the same home, or another of this
//! process's pooled connections) has committed a change: SQLite's `PRAGMA data_version` on
//! a connection of its own, outside the pool. One cheap read per poll; no table, no
//! trigger. The engine polls it to follow a promote made by another process.

use sqlx::{ConnectOptions, SqliteConnection};

use super::{Backend, Result, Store, StoreError};

/// A dedicated connection that tells whether the database changed since the last look.
pub struct StoreWatch {
    conn: SqliteConnection,
    last: Option<i64>,
}

impl Store {
    /// A watch on a home's own store; its first [`StoreWatch::changed`] sets the baseline.
    /// A shared store announces its changes instead ([`Store::changes`]).
    pub async fn watch(&self) -> Result<StoreWatch> {
        match &self.backend {
            Backend::Sqlite(db) => {
                let conn = db.options.connect().await.map_err(|e| {
                    StoreError::Db(format!(
                        "could not open a watch on {}: {e}",
                        db.path().display()
                    ))
                })?;
                Ok(StoreWatch { conn, last: None })
            }
            Backend::Postgres(_) => Err(super::invalid(
                "a shared store is followed through its change feed, not a file watch",
            )),
        }
    }
}

impl StoreWatch {
    /// True when some other connection committed since the previous call (false on the
    /// first call, which only records where the store is).
    pub async fn changed(&mut self) -> Result<bool> {
        let v: i64 = sqlx::query_scalar("PRAGMA data_version")
            .fetch_one(&mut self.conn)
            .await?;
        let changed = self.last.is_some_and(|l| l != v);
        self.last = Some(v);
        Ok(changed)
    }
}
