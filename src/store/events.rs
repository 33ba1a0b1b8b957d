//! The audit log: what changed, when, and from where. Append-only (the schema's triggers
//! refuse UPDATE and DELETE, on both backends). The store's own methods append inside the
//! transaction of the change they record, so a change and its event commit or vanish
//! together.
//!
//! Backend-shared: compiled once inside each backend module (see `store/mod.rs`).

use sqlx::types::Json;

use super::{Conn, Db};
use crate::store::{check_kind, check_text, now_ms, EventRow, Origin, Result};

/// Appends one event on `conn`, which should be inside the caller's write transaction.
/// Returns the event's id.
pub async fn append_event(
    conn: &mut Conn,
    kind: &str,
    origin: Origin,
    subject: &str,
    detail: &serde_json::Value,
) -> Result<i64> {
    check_kind(kind)?;
    check_text("event subject", subject, 200)?;
    let id = sqlx::query_scalar(
        "INSERT INTO events (at, kind, origin, subject, detail) VALUES ($1, $2, $3, $4, $5)
         RETURNING id",
    )
    .bind(now_ms())
    .bind(kind)
    .bind(origin)
    .bind(subject)
    .bind(Json(detail))
    .fetch_one(conn)
    .await?;
    Ok(id)
}

impl Db {
    /// Records an event that is not part of a store change: a caller's own, like `import`
    /// (a summary of a dataset import).
    pub async fn append_event(
        &self,
        kind: &str,
        origin: Origin,
        subject: &str,
        detail: serde_json::Value,
    ) -> Result<EventRow> {
        let mut tx = self.write().await?;
        let id = append_event(&mut tx, kind, origin, subject, &detail).await?;
        let row = sqlx::query_as("SELECT * FROM events WHERE id = $1")
            .bind(id)
            .fetch_one(&mut *tx)
            .await?;
        crate::store::commit(tx).await?;
        Ok(row)
    }

    /// The newest `limit` events, newest first; with `after_id`, only those newer than it
    /// (a poller passes the highest id it has seen).
    pub async fn events(&self, limit: u32, after_id: Option<i64>) -> Result<Vec<EventRow>> {
        let rows = sqlx::query_as(
            "SELECT * FROM events WHERE ($1 IS NULL OR id > $1) ORDER BY id DESC LIMIT $2",
        )
        .bind(after_id)
        .bind(i64::from(limit))
        .fetch_all(&self.pool)
        .await?;
        Ok(rows)
    }
}
