//! What the store's callers have seen of it lately: reachable or not, and whether the disk
//! refused a write. Every call through [`super::Store`] reports its outcome here, and a
//! station's monitor pings a shared store each second, so that the terminal app and the
//! web page can say "store unreachable" while it lasts, and stop saying it when it ends.

use std::sync::Mutex;
use std::time::{Duration, Instant};

use serde::Serialize;

use super::{now_ms, StoreError};

/// How long a full disk is reported after the last write it refused, unless the monitor
/// sees room again sooner.
const DISK_FULL_SHOWN: Duration = Duration::from_secs(10);

/// The store as it is now, for status lines and `/api/status`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StoreHealth {
    /// `ok`, `unreachable` or `disk_full` (unreachable wins when both hold).
    pub state: &'static str,
    /// Why, in one line (the last error seen); none when `ok`.
    pub reason: Option<String>,
    /// Since when (unix ms) it has been in this state; none when `ok`.
    pub since_ms: Option<i64>,
    /// Outages seen since the process started (the state went from ok to unreachable).
    pub outages: u64,
    /// When the last outage ended (unix ms), and how long it lasted.
    pub last_outage_ms: Option<u64>,
}

impl StoreHealth {
    pub fn ok(&self) -> bool {
        self.state == "ok"
    }

    /// One line for a status bar: "store unreachable for 4 s: …".
    pub fn line(&self) -> Option<String> {
        if self.ok() {
            return None;
        }
        let secs = self
            .since_ms
            .map(|t| ((now_ms() - t).max(0) as f64 / 1000.0).round() as i64)
            .unwrap_or(0);
        let what = match self.state {
            "disk_full" => "disk full",
            _ => "store unreachable",
        };
        Some(format!(
            "{what} for {secs} s: {}",
            self.reason.as_deref().unwrap_or("")
        ))
    }
}

#[derive(Debug, Default)]
struct State {
    unreachable: Option<(i64, Instant, String)>,
    disk_full: Option<(i64, Instant, String)>,
    outages: u64,
    last_outage_ms: Option<u64>,
}

#[derive(Debug, Default)]
pub(super) struct Health {
    state: Mutex<State>,
}

impl Health {
    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A call's outcome: an outage error marks the store unreachable, any answer from it
    /// reachable again; a full disk is remembered a while.
    pub(super) fn observe<T>(&self, r: &Result<T, StoreError>) {
        match r {
            Ok(_) => self.reachable(),
            Err(StoreError::Unavailable(m) | StoreError::OutcomeUnknown(m)) => self.unreachable(m),
            Err(StoreError::DiskFull(m)) => {
                self.reachable();
                self.disk_full(m)
            }
            // The database answered (a refusal is an answer).
            Err(StoreError::Db(_)) => {}
            Err(_) => self.reachable(),
        }
    }

    pub(super) fn unreachable(&self, why: &str) {
        let mut s = self.lock();
        if s.unreachable.is_none() {
            s.outages += 1;
            s.unreachable = Some((now_ms(), Instant::now(), why.to_string()));
        } else if let Some(u) = s.unreachable.as_mut() {
            u.2 = why.to_string();
        }
    }

    pub(super) fn reachable(&self) {
        let mut s = self.lock();
        if let Some((_, t, _)) = s.unreachable.take() {
            s.last_outage_ms = Some(t.elapsed().as_millis() as u64);
        }
    }

    pub(super) fn disk_full(&self, why: &str) {
        let mut s = self.lock();
        let since = s.disk_full.as_ref().map(|d| d.0).unwrap_or_else(now_ms);
        s.disk_full = Some((since, Instant::now(), why.to_string()));
    }

    /// The monitor saw room on the disk: a full disk older than a moment is over.
    pub(super) fn room_again(&self) {
        let mut s = self.lock();
        if s.disk_full
            .as_ref()
            .is_some_and(|d| d.1.elapsed() >= Duration::from_secs(2))
        {
            s.disk_full = None;
        }
    }

    pub(super) fn get(&self) -> StoreHealth {
        let mut s = self.lock();
        if s.disk_full
            .as_ref()
            .is_some_and(|d| d.1.elapsed() > DISK_FULL_SHOWN)
        {
            s.disk_full = None;
        }
        let (state, on) = match (&s.unreachable, &s.disk_full) {
            (Some(u), _) => ("unreachable", Some(u)),
            (None, Some(d)) => ("disk_full", Some(d)),
            (None, None) => ("ok", None),
        };
        StoreHealth {
            state,
            reason: on.map(|x| x.2.clone()),
            since_ms: on.map(|x| x.0),
            outages: s.outages,
            last_outage_ms: s.last_outage_ms,
        }
    }
}
