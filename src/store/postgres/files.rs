//! The files a plant's homes share through the store: images, model files and training
//! checkpoints, by their path relative to a home, in chunks, with the sha256 a reader
//! checks. What the files mean (and writing them under a home) is the workspace's.
//!
//! Uploads take row locks, not the store's write lock: a large model file never holds up a
//! label save.

use sqlx::Row;

use super::runs::fenced_run_on;
use super::Db;
use crate::store::{check_relative_path, now_ms, Fence, FileRow, Result, StoreError};

/// Bytes per stored chunk: small enough for one bind, many per model file.
const CHUNK: usize = 4 << 20;

impl Db {
    /// With `fence`, the files are a run's (its checkpoints, its model): refused, in the
    /// same transaction, unless its trainer still holds the lease's epoch, and `delete`
    /// (its older checkpoints) goes in the same transaction.
    pub(crate) async fn put_files(
        &self,
        files: &[(&str, &[u8])],
        fence: Option<Fence>,
        delete: &[&str],
    ) -> Result<()> {
        for (path, _) in files {
            check_relative_path("stored file", path)?;
        }
        let mut tx = self.pool.begin().await?;
        if let Some(fence) = fence {
            fenced_run_on(&mut tx, fence).await?;
        }
        if !delete.is_empty() {
            let paths: Vec<String> = delete.iter().map(|p| p.to_string()).collect();
            sqlx::query("DELETE FROM files WHERE path = ANY($1)")
                .bind(&paths)
                .execute(&mut *tx)
                .await?;
        }
        for (path, bytes) in files {
            let sha = data_sha256(bytes);
            // Inserted or replaced (other bytes): write the chunks; the same bytes: done.
            let changed: Option<String> = sqlx::query_scalar(
                "INSERT INTO files (path, sha256, size, created_at) VALUES ($1, $2, $3, $4)
                 ON CONFLICT (path) DO UPDATE
                     SET sha256 = EXCLUDED.sha256, size = EXCLUDED.size,
                         created_at = EXCLUDED.created_at
                     WHERE files.sha256 <> EXCLUDED.sha256
                 RETURNING path",
            )
            .bind(path)
            .bind(&sha)
            .bind(bytes.len() as i64)
            .bind(now_ms())
            .fetch_optional(&mut *tx)
            .await?;
            if changed.is_none() {
                continue;
            }
            sqlx::query("DELETE FROM file_chunks WHERE path = $1")
                .bind(path)
                .execute(&mut *tx)
                .await?;
            for (seq, chunk) in bytes.chunks(CHUNK).enumerate() {
                sqlx::query("INSERT INTO file_chunks (path, seq, data) VALUES ($1, $2, $3)")
                    .bind(path)
                    .bind(seq as i32)
                    .bind(chunk)
                    .execute(&mut *tx)
                    .await?;
            }
        }
        crate::store::commit(tx).await?;
        Ok(())
    }

    pub(crate) async fn read_file(&self, path: &str) -> Result<Option<Vec<u8>>> {
        check_relative_path("stored file", path)?;
        // One snapshot: the row and its chunks of the same upload.
        let mut tx = self.read().await?;
        let Some(row) = file_on(&mut tx, path).await? else {
            return Ok(None);
        };
        let rows = sqlx::query("SELECT data FROM file_chunks WHERE path = $1 ORDER BY seq")
            .bind(path)
            .fetch_all(&mut *tx)
            .await?;
        crate::store::commit(tx).await?;
        let mut bytes = Vec::with_capacity(row.size.max(0) as usize);
        for r in rows {
            let chunk: &[u8] = r.try_get("data")?;
            bytes.extend_from_slice(chunk);
        }
        if bytes.len() as i64 != row.size || data_sha256(&bytes) != row.sha256 {
            return Err(StoreError::Db(format!(
                "the stored file {path} is corrupt: its bytes do not match its recorded sha256"
            )));
        }
        Ok(Some(bytes))
    }

    pub(crate) async fn file(&self, path: &str) -> Result<Option<FileRow>> {
        let mut conn = self.pool.acquire().await?;
        file_on(&mut conn, path).await
    }

    pub(crate) async fn files_under(&self, prefix: &str) -> Result<Vec<FileRow>> {
        Ok(
            sqlx::query_as("SELECT * FROM files WHERE starts_with(path, $1) ORDER BY path")
                .bind(prefix)
                .fetch_all(&self.pool)
                .await?,
        )
    }

    pub(crate) async fn delete_files(&self, paths: &[&str]) -> Result<u64> {
        let paths: Vec<String> = paths.iter().map(|p| p.to_string()).collect();
        Ok(sqlx::query("DELETE FROM files WHERE path = ANY($1)")
            .bind(&paths)
            .execute(&self.pool)
            .await?
            .rows_affected())
    }
}

async fn file_on(conn: &mut super::Conn, path: &str) -> Result<Option<FileRow>> {
    Ok(sqlx::query_as("SELECT * FROM files WHERE path = $1")
        .bind(path)
        .fetch_optional(conn)
        .await?)
}

/// Lowercase hex sha256, as the content addresses are written.
fn data_sha256(bytes: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}
