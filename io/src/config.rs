//! `plyfollow.toml` / `sim.toml`: the configuration of a cell (in progress).
