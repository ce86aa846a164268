//! Shared helpers of the simulator's integration tests.
#![allow(dead_code, clippy::unwrap_used)]

use std::path::PathBuf;

use plyfollow_world::config::{Resolved, SimConfig};
use plyfollow_world::person::{PersonScript, Scenario};

/// The repository's `config/` folder.
pub fn config_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../config")
}

/// The shipped `config/sim.toml`, resolved.
pub fn shipped() -> Resolved {
    SimConfig::load(&config_dir().join("sim.toml")).unwrap()
}

/// A configuration edited in code, resolved as if it were `config/sim.toml`.
pub fn with(edit: impl FnOnce(&mut SimConfig)) -> Resolved {
    let mut c = shipped().config;
    edit(&mut c);
    c.resolve(&config_dir().join("sim.toml")).unwrap()
}

/// A scenario of the repository.
pub fn script(name: &str) -> PersonScript {
    Scenario::load(&config_dir().join("scenarios"), name).unwrap().script().unwrap()
}

/// A free TCP port on loopback.
pub fn free_port() -> u16 {
    plyfollow_io::util::free_port().unwrap()
}
