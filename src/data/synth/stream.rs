//! A stream of fresh episodes for training: background threads render episodes ahead into
//! a bounded buffer, and `next` hands them out in index order (0, 1, 2, ... of the seed),
//! so the sequence is the same whatever the thread count and timing, and no episode comes
//! twice. Dropping the stream stops its threads at once (they finish at most the episode
//! in hand). Owns threads and ordering only; the episodes are `render_episode`'s.

use std::collections::BTreeMap;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;

use super::episode::{render_episode, Episode, EpisodeConfig};

struct State {
    /// Rendered and waiting; `None` marks an episode whose rendering panicked, which
    /// `next` renders again itself so that the panic reaches the caller instead of a hang.
    done: BTreeMap<u64, Option<Episode>>,
    /// The next index a worker will take.
    claim: u64,
    /// The next index `next` returns.
    want: u64,
    stop: bool,
}

struct Shared {
    cfg: EpisodeConfig,
    seed: u64,
    /// How far ahead of `want` workers may render.
    ahead: u64,
    state: Mutex<State>,
    /// Signalled when an episode is done.
    ready: Condvar,
    /// Signalled when room frees up or the stream stops.
    room: Condvar,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        // A poisoned lock only means a worker panicked mid-update of plain data.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// Episodes `first`, `first + 1`, ... of a seed, rendered on background threads.
pub struct EpisodeStream {
    shared: Arc<Shared>,
    workers: Vec<JoinHandle<()>>,
}

impl EpisodeStream {
    /// Starts `threads` renderers (at least 1) at episode 0.
    pub fn start(cfg: EpisodeConfig, seed: u64, threads: usize) -> EpisodeStream {
        EpisodeStream::start_at(cfg, seed, threads, 0)
    }

    /// Starts at episode `first`, so that a resumed training run continues the sequence.
    pub fn start_at(cfg: EpisodeConfig, seed: u64, threads: usize, first: u64) -> EpisodeStream {
        let threads = threads.clamp(1, 64);
        let shared = Arc::new(Shared {
            cfg,
            seed,
            ahead: 2 * threads as u64 + 2,
            state: Mutex::new(State {
                done: BTreeMap::new(),
                claim: first,
                want: first,
                stop: false,
            }),
            ready: Condvar::new(),
            room: Condvar::new(),
        });
        // A renderer that cannot be spawned is done without; with none, `next_episode`
        // renders on the caller's thread.
        let workers = (0..threads)
            .filter_map(|k| {
                let s = Arc::clone(&shared);
                std::thread::Builder::new()
                    .name(format!("episodes-{k}"))
                    .spawn(move || work(&s))
                    .ok()
            })
            .collect();
        EpisodeStream { shared, workers }
    }

    /// The index of the episode `next` returns.
    pub fn position(&self) -> u64 {
        self.shared.lock().want
    }

    /// The next episode, waiting for it if it is not rendered yet.
    pub fn next_episode(&mut self) -> Episode {
        let mut st = self.shared.lock();
        let i = st.want;
        if self.workers.is_empty() {
            st.want = i + 1;
            drop(st);
            return render_episode(&self.shared.cfg, self.shared.seed, i);
        }
        loop {
            if let Some(slot) = st.done.remove(&i) {
                st.want = i + 1;
                drop(st);
                self.shared.room.notify_all();
                return match slot {
                    Some(e) => e,
                    None => render_episode(&self.shared.cfg, self.shared.seed, i),
                };
            }
            st = self
                .shared
                .ready
                .wait(st)
                .unwrap_or_else(|e| e.into_inner());
        }
    }
}

impl Iterator for EpisodeStream {
    type Item = Episode;

    /// Never ends.
    fn next(&mut self) -> Option<Episode> {
        Some(self.next_episode())
    }
}

fn work(s: &Shared) {
    loop {
        let i = {
            let mut st = s.lock();
            while !st.stop && st.claim >= st.want + s.ahead {
                st = s.room.wait(st).unwrap_or_else(|e| e.into_inner());
            }
            if st.stop {
                return;
            }
            st.claim += 1;
            st.claim - 1
        };
        let e = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            render_episode(&s.cfg, s.seed, i)
        }))
        .ok();
        let mut st = s.lock();
        if st.stop {
            return;
        }
        st.done.insert(i, e);
        drop(st);
        s.ready.notify_all();
    }
}

impl Drop for EpisodeStream {
    fn drop(&mut self) {
        self.shared.lock().stop = true;
        self.shared.room.notify_all();
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}
