//! Recordings: every key of a cell into an MCAP file (chunked, zstd-compressed, crash-safe up to
//! the last complete chunk), and reading MCAP files back — plyfollow's own recordings and ROS 2
//! bags (docs/design.md §8.4).

pub mod format;
pub mod frames;
pub mod reader;
pub mod writer;

pub use reader::{ChannelCount, McapFile, Msg, ReadEnd, ReadError};
pub use writer::{McapSink, RecordError, RecordOptions, RecordQueue, RecordReport, Recorder};
