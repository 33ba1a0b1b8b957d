//! The paper's evaluation: which needle is asked for in which haystack ([`protocol`]), the
//! images at network resolution ([`scenes`]), running a model over the queries in batches
//! and scoring every answer with the metrics of `domain::metrics` ([`run`]), and the report
//! as a table, JSON and a folder with pictures ([`report`]).
//!
//! The model is behind the small [`run::Segmenter`] trait, so the measuring code is tested
//! with doubles whose right answers are known; the real one is an `infer::Model`, and every
//! input, prototype and map comes from `infer`. This module reads files only through
//! `data`; it never touches the store (the CLI resolves models and runs).

pub mod controls;
pub mod protocol;
pub mod report;
pub mod run;
pub mod scenes;
pub mod step0;

pub use protocol::{
    all_pairs, episode_protocol, holdout_protocol, parse_holdout, split_80_20, split_protocol,
    split_protocol_with_needles, EpisodeRef, HoldoutSpec, Mode, Protocol, ProtocolOptions, Query,
    QueryKind,
};
pub use run::{evaluate, EvalOptions, EvalOutcome, EvalReport, HookState, Segmenter};
pub use scenes::{EvalData, EvalScene};

/// Errors of the evaluation.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// The user asked for something impossible (an unknown class, a bad option).
    #[error("{0}")]
    BadInput(String),
    /// The data cannot support the evaluation, or a file of it is unreadable.
    #[error("{0}")]
    Data(String),
    #[error("model: {0}")]
    Model(String),
    #[error("model: {0}")]
    Infer(#[from] crate::infer::InferError),
    #[error("{0}")]
    Io(String),
    #[error("drawing: {0}")]
    Plot(String),
}

impl From<crate::model::ModelError> for EvalError {
    fn from(e: crate::model::ModelError) -> Self {
        EvalError::Model(e.to_string())
    }
}

impl From<candle_core::Error> for EvalError {
    fn from(e: candle_core::Error) -> Self {
        EvalError::Model(e.to_string())
    }
}
