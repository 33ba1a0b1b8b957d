//! needle: one-shot object segmentation for picking robots.
//!
//! The map of the crate, and the direction of its dependencies (inward only):
//!
//! ```text
//! domain  <-  data, model, store  <-  modelfile, workspace  <-  infer  <-  train, eval  <-  engine  <-  web, tui, cli
//! ```
//!
//! (`eval` borrows `train`'s parallel loader; `bench` sits beside `engine`, over `train` and
//! `infer`.) `ARCHITECTURE.md` follows a needle image from the web upload or the command
//! line to the pickup points.
//!
//! - [`domain`]: classes, circle labels, masks from circles, the seeded RNG. No IO.
//! - [`data`]: image decoding with limits, dataset formats, import/export, synthetic scenes,
//!   drawing for people (class colours, the belief tint).
//! - [`model`]: the network, losses, presets and weight (de)serialisation: tensors in,
//!   tensors out; it never sees a path, SQL or a terminal.
//! - [`store`]: the workspace database (sqlx): a home's own SQLite file, or a plant's
//!   shared PostgreSQL store (the same statements, plus a worker's queue, leases, shared
//!   files and change announcements). Every SQL statement lives here.
//! - [`modelfile`]: model files on disk (weights + card), checked on load.
//! - [`workspace`]: the home folder: content-addressed images, models, runs, and moving
//!   datasets into and out of the store (with a shared store, the home caches its files).
//! - [`infer`]: the one path from an image to pickup points: a frame becomes input, a needle
//!   a prototype, a haystack a belief map, a map instances in frame pixels; which model a
//!   command uses (`--model`, the active one, the bundled one built into the binary).
//! - [`train`]: the settings of a run and their one mapping to a configuration, the training
//!   loop, pair sampling, the optimizer, checkpoints, progress events, and a whole run in the
//!   workspace. It never prints: front ends render its events.
//! - [`eval`]: the paper's evaluation protocol, metrics over a model's answers, reports.
//! - [`engine`]: the live engine every front end shares: the active model behind a
//!   lock-free swap, prototypes and their cached needle vectors, frame sources, the one
//!   background training job, the gate that decides a swap; on a shared store, following
//!   what other processes change, queueing runs for a plant's worker, and the worker.
//! - [`tui`]: the floor terminal app (ratatui): keys to actions, state changed only in
//!   `App::update`, engine calls off the UI thread.
//! - [`bench`], [`plot`]: the network's arithmetic and timing for benchmarks; charts as PNG.
//! - [`web`]: the browser labeling page and the robot's JSON API (`needle serve`).
//! - `cli` (in the binary's tree, `src/cli/`): the subcommands, one file each.

pub mod bench;
pub mod data;
pub mod domain;
pub mod engine;
pub mod eval;
pub mod infer;
pub mod model;
pub mod modelfile;
pub mod plot;
pub mod store;
pub mod train;
pub mod tui;
pub mod web;
pub mod workspace;
