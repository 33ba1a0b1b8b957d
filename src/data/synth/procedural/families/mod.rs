//! One builder per family of procedural parts: each draws a [`super::Built`] (the shape
//! and its likely materials) from the kind's random stream, and nothing else.

mod block;
mod board;
mod bracket;
mod gear;
mod grommet;
mod nut;
mod plate;
mod shaft;
mod spring;
mod strip;
mod washer;

pub(super) use block::block;
pub(super) use board::board;
pub(super) use bracket::bracket;
pub(super) use gear::gear;
pub(super) use grommet::grommet;
pub(super) use nut::nut;
pub(super) use plate::plate;
pub(super) use shaft::shaft;
pub(super) use spring::spring;
pub(super) use strip::strip;
pub(super) use washer::washer;
