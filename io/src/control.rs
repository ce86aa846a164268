//! The fixed-rate control node (in progress).
