//! Message codecs (docs/design.md §4).

pub mod camera;
pub mod control;
pub mod depth;
pub mod estimate;
pub mod robot;
pub mod truth;
