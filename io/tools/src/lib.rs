//! plyfollow's offline data and ML tools, apart from the runtime an edge PC runs
//! (`plyfollow-io`): acquiring a dataset on a cell ([`dataset::acquire`]), the paper's split
//! ([`dataset::split`]), the deployment preprocessing over a dataset ([`dataset::prepare`]), a
//! model's evaluation over a split ([`eval`]) and the plots they share ([`plot`]); the
//! `plyfollow-data` CLI lives in `src/bin/plyfollow-data/`. The deployed `plyfollow` binary
//! links none of it.

pub mod calibration;
pub mod dataset;
pub mod eval;
pub mod plot;
