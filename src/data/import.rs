//! Import of datasets into the workspace.
