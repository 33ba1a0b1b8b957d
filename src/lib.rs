//! needle: one-shot object segmentation for picking robots.
//!
//! The map of the crate, and the direction of its dependencies (inward only):
//!
//! ```text
//! domain  <-  data, model, store  <-  modelfile, workspace  <-  train, eval  <-  engine  <-  web, tui, cli
//! ```
//!
//! - [`domain`]: classes, circle labels, masks from circles, the seeded RNG. No IO.
//! - [`data`]: image decoding with limits, dataset formats, import/export, synthetic scenes.
//! - [`model`]: the network, losses, presets and weight (de)serialisation: tensors in,
//!   tensors out; it never sees a path, SQL or a terminal.
//! - [`store`]: the workspace database (sqlx + SQLite). Every SQL statement lives here.
//! - [`modelfile`]: model files on disk (weights + card), checked on load.
//! - [`workspace`]: the home folder: content-addressed images, models, runs, and moving
//!   datasets into and out of the store.
//! - [`train`]: the training loop, pair sampling, the optimizer, checkpoints and progress
//!   events. It never prints: front ends render its events.
//! - [`eval`]: the paper's evaluation protocol, metrics over a model's answers, reports.
//! - [`engine`]: the live engine every front end shares: the active model behind a
//!   lock-free swap, prototypes and their cached needle vectors, frame sources, the one
//!   background training job, the gate that decides a swap.
//! - [`tui`]: the floor terminal app (ratatui): keys to actions, state changed only in
//!   `App::update`, engine calls off the UI thread.
//! - [`bench`], [`plot`]: the network's arithmetic for benchmarks; charts as PNG.
//! - [`web`]: the browser labeling page and the robot's JSON API (`needle serve`).
//! - `cli` (in the binary's tree): the subcommands.

pub mod bench;
pub mod data;
pub mod domain;
pub mod engine;
pub mod eval;
pub mod model;
pub mod modelfile;
pub mod plot;
pub mod store;
pub mod train;
pub mod tui;
pub mod web;
pub mod workspace;
