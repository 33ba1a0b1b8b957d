//! What the compare-method training (and the match method's head) learns from: one-shot
//! episodes at network resolution, and the trait of their sources (a labelled set in
//! `compare.rs`, the procedural stream in `stream.rs`).

use candle_core::Tensor;

use super::TrainError;
use crate::domain::Rng;

/// One part in an image: its pickup point (network pixels) and its kind.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Part {
    pub x: f32,
    pub y: f32,
    pub kind: u32,
}

/// One needle of an episode.
#[derive(Debug, Clone)]
pub struct Needle {
    /// The image the needle comes from, `[1, C, h, w]` at the haystack's scale (any size:
    /// a window of it is cut around the needle's part).
    pub image: Tensor,
    /// The needle's part (network pixels of `image`).
    pub at: (f32, f32),
    /// Every part of the needle image (for the centre head's targets in the window).
    pub parts: Vec<(f32, f32)>,
    /// The needle's kind; the haystack's parts of this kind are its positives.
    pub kind: u32,
}

/// One training episode at network resolution: a haystack and the needles it is asked
/// for. Asking one haystack for several kinds (the switch test as a training signal) costs
/// one haystack pass for several comparisons, and makes the same candidates right for one
/// needle and wrong for another.
#[derive(Debug, Clone)]
pub struct Episode {
    /// `[1, C, H, W]` at the preset's input size.
    pub haystack: Tensor,
    pub hay_parts: Vec<Part>,
    /// At least one.
    pub needles: Vec<Needle>,
}

/// Where a run's episodes come from.
pub trait EpisodeSource {
    /// The next episode; `rng` is the run's generator (saved in checkpoints).
    fn next(&mut self, rng: &mut Rng) -> Result<Episode, TrainError>;
    /// Called once before the first `next` with the number of episodes a resumed run has
    /// already used, so that a position-based source continues where it was.
    fn skip_to(&mut self, _episodes: u64) {}
    /// The names of the kinds it can show, for the run's `Started` event.
    fn kinds(&self) -> Vec<String>;
    /// How many distinct (needle kind, haystack) combinations it offers, for the event
    /// (0 = unbounded, a stream).
    fn pairs(&self) -> usize;
}

/// The share of labelled episodes whose haystack lacks the needle's kind.
pub const ABSENT_SHARE: f32 = 0.1;
/// Needles per haystack in a training episode: the first of the wanted kind (or, now and
/// then, of a kind the haystack lacks), the others of other kinds it holds.
pub const NEEDLES_PER_HAYSTACK: usize = 2;
