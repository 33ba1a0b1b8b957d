//! The workspace store.
