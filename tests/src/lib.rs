//! Helpers shared by plyfollow's end-to-end tests (`tests/tests/*.rs`): free loopback ports,
//! Zenoh sessions of their own, waiting for conditions with a deadline.
