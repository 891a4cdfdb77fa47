//! Output helpers: files are written to a temporary file in the target folder and renamed into
//! place, so an interrupted write never leaves a half-written result.

use std::path::Path;

use anyhow::{Context, Result};

/// Writes `bytes` to `path` atomically ([`d3d_core::fsx::write_atomic`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    d3d_core::fsx::write_atomic(path, bytes)
        .with_context(|| format!("cannot write {}", path.display()))
}
