//! Plain types of the problem: classes, circle labels, the seeded random generator and the
//! geometry that turns circles into masks. No IO, no tensors, no SQL: every other layer
//! depends on this one and this one depends on nothing of needle's.

pub mod camera;
pub mod class;
pub mod geometry;
pub mod instances;
pub mod label;
pub mod metrics;
pub mod peaks;
pub mod rng;
pub mod split;

pub use class::{ClassId, ClassTable, ROBOCUP_CLASSES};
pub use label::{Circle, DEFAULT_RADIUS_AT_NET, NET_HEIGHT, NET_WIDTH};
pub use rng::Rng;
