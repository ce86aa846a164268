//! Message codecs (DESIGN.md §4).

pub mod depth;
pub mod estimate;
pub mod truth;
