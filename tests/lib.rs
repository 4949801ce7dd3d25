//! Cross-crate end-to-end tests of the flight stack live beside this file: closed-loop runs
//! over several seeds (with noise, lags and model mismatch), and, as the process set lands,
//! tests that spawn the real processes.

use std::path::{Path, PathBuf};

/// The workspace root.
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").canonicalize().expect("workspace root")
}

/// A shipped scenario, resolved.
pub fn scenario(name: &str) -> omav_experiment::Resolved {
    let p = root().join("deploy/scenarios").join(name);
    omav_experiment::resolve(&p).unwrap_or_else(|e| panic!("{e}"))
}
