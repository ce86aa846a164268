//! The project's plotting helpers live in `plyfollow_io::plot` (the `plyfollow` CLI draws too).

pub use plyfollow_io::plot::*;
