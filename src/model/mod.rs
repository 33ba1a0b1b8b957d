//! The one-shot network (filled in by the model work).

pub mod kernels;
