//! Hearing other processes' changes: one `LISTEN` connection per store, started by the
//! first feed, whose notifications (sent by `notify` inside the changing transaction) go to
//! every [`ChangeFeed`]. A lost connection is re-made; what may have been missed meanwhile
//! is announced as [`Change::Lost`], so a follower re-reads rather than trusting silence.

use std::time::Duration;

use serde::{Deserialize, Serialize};
use sqlx::postgres::PgListener;

use super::{Db, CHANNEL};
use crate::store::{Change, ChangeFeed};

/// How soon a lost listening connection is tried again.
const RETRY: Duration = Duration::from_millis(500);

/// What a notification carries: the change, and the session that made it (its own feeds
/// skip it: the process already knows).
#[derive(Debug, Serialize, Deserialize)]
pub(crate) struct Heard {
    pub by: String,
    #[serde(flatten)]
    pub change: Change,
}

impl Db {
    pub(crate) fn changes(&self) -> ChangeFeed {
        let feed = ChangeFeed {
            rx: self.inner.changes.subscribe(),
        };
        let mut started = self
            .inner
            .listening
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        if !*started {
            *started = true;
            self.start_listening();
        }
        feed
    }

    fn start_listening(&self) {
        let pool = self.pool.clone();
        let tx = self.inner.changes.clone();
        let me = self.session().to_string();
        let mut alive = self.inner.alive.clone();
        tokio::spawn(async move {
            let mut listener: Option<PgListener> = None;
            loop {
                if pool.is_closed() {
                    return;
                }
                if listener.is_none() {
                    match connect(&pool).await {
                        Ok(l) => {
                            // Whatever happened before we listened is unknown.
                            listener = Some(l);
                            let _ = tx.send(Change::Lost);
                        }
                        Err(e) => {
                            tracing::debug!("cannot listen for the store's changes: {e}");
                            // Soon again: a promote after the server's return must reach
                            // this station within 2 s.
                            tokio::select! {
                                _ = tokio::time::sleep(RETRY) => continue,
                                _ = alive.changed() => return,
                            }
                        }
                    }
                }
                let Some(l) = listener.as_mut() else {
                    continue;
                };
                let heard = tokio::select! {
                    r = l.try_recv() => r,
                    _ = alive.changed() => return,
                };
                match heard {
                    Ok(Some(n)) => match serde_json::from_str::<Heard>(n.payload()) {
                        Ok(h) if h.by == me => {}
                        Ok(h) => {
                            let _ = tx.send(h.change);
                        }
                        Err(e) => tracing::warn!("an unreadable change was announced: {e}"),
                    },
                    // The connection dropped and was made again: changes may be lost.
                    Ok(None) => {
                        let _ = tx.send(Change::Lost);
                    }
                    Err(sqlx::Error::PoolClosed) => return,
                    Err(e) => {
                        tracing::warn!("listening for the store's changes failed: {e}");
                        listener = None;
                        let _ = tx.send(Change::Lost);
                        tokio::select! {
                            _ = tokio::time::sleep(RETRY) => {}
                            _ = alive.changed() => return,
                        }
                    }
                }
            }
        });
    }
}

/// A listening connection, or an error within `UNAVAILABLE_AFTER` (a cut network never
/// answers: the loop must get to try again).
async fn connect(pool: &sqlx::PgPool) -> Result<PgListener, sqlx::Error> {
    let attempt = async {
        let mut l = PgListener::connect_with(pool).await?;
        l.listen(CHANNEL).await?;
        Ok(l)
    };
    tokio::time::timeout(crate::store::UNAVAILABLE_AFTER, attempt)
        .await
        .map_err(|_| sqlx::Error::PoolTimedOut)?
}
