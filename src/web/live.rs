//! The live results this server has shown, by sequence number: the page draws a box on
//! the frame it saw (capture a prototype) or keeps it, and the camera has moved on by
//! then, so the request names the frame's `seq` and the server takes it from here. Only
//! the last [`HELD`] results are kept; their PNG is encoded once.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, OnceLock};

use crate::engine::LiveResult;

/// How many recent live results are held.
pub const HELD: usize = 16;

pub struct HeldResult {
    pub result: Arc<LiveResult>,
    pub png: OnceLock<Arc<Vec<u8>>>,
}

#[derive(Default)]
pub struct Held {
    ring: Mutex<VecDeque<Arc<HeldResult>>>,
}

impl Held {
    /// Holds `r` (once per seq) and returns the held entry.
    pub fn hold(&self, r: Arc<LiveResult>) -> Arc<HeldResult> {
        let mut ring = self.ring.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(h) = ring.iter().find(|h| Arc::ptr_eq(&h.result, &r)) {
            return h.clone();
        }
        let h = Arc::new(HeldResult {
            result: r,
            png: OnceLock::new(),
        });
        ring.push_back(h.clone());
        while ring.len() > HELD {
            ring.pop_front();
        }
        h
    }

    /// The held result with this seq, if still held.
    pub fn get(&self, seq: u64) -> Option<Arc<HeldResult>> {
        let ring = self.ring.lock().unwrap_or_else(|p| p.into_inner());
        ring.iter().rev().find(|h| h.result.seq == seq).cloned()
    }
}
