//! The audit log: what changed, when, and from where. Append-only (the schema's triggers
//! refuse UPDATE and DELETE). The store's own methods append inside the transaction of the
//! change they record, so a change and its event commit or vanish together.

use serde::{Deserialize, Serialize};
use sqlx::SqliteConnection;

use super::{check_text, invalid, now_ms, Origin, Result, Store};

#[derive(Debug, Clone, Serialize, Deserialize, sqlx::FromRow)]
pub struct EventRow {
    pub id: i64,
    /// Unix milliseconds.
    pub at: i64,
    /// Dotted and lowercase: `label.update`, `model.promote`, `train.finish`, `import`, ...
    pub kind: String,
    pub origin: Origin,
    /// What it is about, as `table:id`: `label:12`, `image:3`, `model:2`, `run:1`.
    pub subject: String,
    #[sqlx(json)]
    pub detail: serde_json::Value,
}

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

/// Appends one event on `conn`, which should be inside the caller's write transaction.
/// Returns the event's id.
pub async fn append_event(
    conn: &mut SqliteConnection,
    kind: &str,
    origin: Origin,
    subject: &str,
    detail: &serde_json::Value,
) -> Result<i64> {
    check_kind(kind)?;
    check_text("event subject", subject, 200)?;
    let id = sqlx::query_scalar(
        "INSERT INTO events (at, kind, origin, subject, detail) VALUES (?, ?, ?, ?, ?)
         RETURNING id",
    )
    .bind(now_ms())
    .bind(kind)
    .bind(origin)
    .bind(subject)
    .bind(detail.to_string())
    .fetch_one(conn)
    .await?;
    Ok(id)
}

impl Store {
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
        let row = sqlx::query_as("SELECT * FROM events WHERE id = ?")
            .bind(id)
            .fetch_one(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(row)
    }

    /// The newest `limit` events, newest first; with `after_id`, only those newer than it
    /// (a poller passes the highest id it has seen).
    pub async fn events(&self, limit: u32, after_id: Option<i64>) -> Result<Vec<EventRow>> {
        let rows = sqlx::query_as(
            "SELECT * FROM events WHERE (?1 IS NULL OR id > ?1) ORDER BY id DESC LIMIT ?2",
        )
        .bind(after_id)
        .bind(i64::from(limit))
        .fetch_all(&self.pool)
        .await?;
        Ok(rows)
    }
}
