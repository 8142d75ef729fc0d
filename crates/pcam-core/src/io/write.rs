//! What the writers share: the atomic write (through `io::atomic`) and the check that
//! every coordinate written is finite.

use std::io::{self, Write};
use std::path::Path;

use crate::error::{PcamError, Result};
use crate::geometry::Point3;

/// Writes through the one atomic writer ([`super::atomic::write_file_with`]: a temporary file
/// beside the destination, fsync, mode 0644, rename), so the destination is either the old file
/// or the complete new one.
pub(super) fn write_atomically(
    path: &Path,
    write: impl FnOnce(&mut dyn Write) -> io::Result<()>,
) -> Result<()> {
    super::atomic::write_file_with(path, write).map_err(|e| PcamError::io(path, e))
}

pub(super) fn check_finite_output(points: &[Point3]) -> Result<()> {
    match points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        Some(index) => Err(PcamError::NonFiniteCoordinate {
            which: "output",
            index,
        }),
        None => Ok(()),
    }
}
