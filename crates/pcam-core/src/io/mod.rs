//! Point-cloud files: readers for PLY, XYZ-style text, NPY, PCD, KITTI `.bin`, OFF and OBJ
//! vertices, and atomic writers for PLY, XYZ and NPY.
//!
//! Readers load the whole file, then parse it from memory: an error while opening or reading is
//! [`PcamError::Io`]; anything wrong with the content is [`PcamError::MalformedFile`] (with the
//! reason), or [`PcamError::UnsupportedFormat`] for valid files of a variant pcam does not read.
//! A cloud with no points, or with a NaN/infinite coordinate, is rejected as malformed.
//!
//! This file holds the public entry points (format detection by extension, read and parse with
//! their memory guard); the error plumbing and text helpers the parsers share are in `parse.rs`,
//! the atomic writer in `write.rs`, both below every format; each format's parser (and writer,
//! where there is one) lives in its own file: `ply.rs`, `xyz.rs` (XYZ-style text), `npy.rs`,
//! `pcd.rs`, `kitti.rs` (KITTI `.bin`), `off.rs` and `obj.rs`.

use std::fs;
use std::io;
use std::path::Path;

use crate::error::{PcamError, Result};
use crate::geometry::Point3;

pub mod atomic;
mod kitti;
mod npy;
mod obj;
mod off;
mod parse;
mod pcd;
mod ply;
mod write;
mod xyz;

pub use npy::{write_npy, write_npy_header};
pub use ply::{write_ply, write_ply_with_colors};
pub use xyz::write_xyz;

use parse::Fail;

/// The point-cloud formats pcam reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PointCloudFormat {
    /// `.ply`: ascii, binary_little_endian or binary_big_endian; `vertex` x, y, z of any scalar
    /// type.
    Ply,
    /// `.xyz`, `.txt`, `.pts`, `.csv`: the first three columns of each line, separated by
    /// whitespace or commas; `#` comment lines and blank lines are skipped, as is a first line of
    /// column names or (`.pts`) a first line holding only the point count (which is checked).
    Text,
    /// `.npy`: a 2-D float32/float64 array with at least 3 columns (extra columns ignored).
    Npy,
    /// `.pcd`: ascii or binary, fields x, y, z of TYPE F and SIZE 4 or 8 (other fields skipped).
    Pcd,
    /// `.bin`: KITTI velodyne scans, little-endian float32 × 4 (x, y, z, reflectance) per point.
    KittiBin,
    /// `.off`: the vertices of an OFF mesh (also the ModelNet `OFF<nv> <nf> <ne>` header quirk).
    Off,
    /// `.obj`: the `v` lines of a Wavefront OBJ mesh.
    Obj,
}

impl PointCloudFormat {
    /// The format implied by the file extension (case-insensitive), if any.
    pub fn from_path(path: &Path) -> Option<Self> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        Some(match ext.as_str() {
            "ply" => Self::Ply,
            "xyz" | "txt" | "pts" | "csv" => Self::Text,
            "npy" => Self::Npy,
            "pcd" => Self::Pcd,
            "bin" => Self::KittiBin,
            "off" => Self::Off,
            "obj" => Self::Obj,
            _ => return None,
        })
    }

    /// Whether the format's clouds are, by its definition, in their sensor's frame (the sensor at
    /// the origin): KITTI velodyne scans are. Then the verdict's free-space test applies unless
    /// the user says otherwise ([`crate::PipelineSettings::inputs_in_sensor_frames`]).
    pub fn in_sensor_frame(self) -> bool {
        matches!(self, Self::KittiBin)
    }

    /// Short name used in error messages.
    pub fn name(self) -> &'static str {
        match self {
            Self::Ply => "PLY",
            Self::Text => "XYZ text",
            Self::Npy => "NPY",
            Self::Pcd => "PCD",
            Self::KittiBin => "KITTI bin",
            Self::Off => "OFF",
            Self::Obj => "OBJ",
        }
    }
}

const SUPPORTED_EXTENSIONS: &str =
    ".ply, .xyz, .txt, .pts, .csv, .npy, .pcd, .bin (KITTI), .off, .obj";

/// Reads the points of a cloud file, choosing the format from the extension (case-insensitive).
pub fn read_point_cloud(path: &Path) -> Result<Vec<Point3>> {
    read_point_cloud_limited(path, usize::MAX)
}

/// [`read_point_cloud`] with a memory guard: a file that declares (or holds) more than
/// `max_points` points is refused with [`PcamError::TooManyPoints`] before its points are
/// parsed (formats with a count in the header: PLY, PCD, NPY, OFF, `.pts`, KITTI by file size).
pub fn read_point_cloud_limited(path: &Path, max_points: usize) -> Result<Vec<Point3>> {
    check_readable(path)?;
    let Some(format) = PointCloudFormat::from_path(path) else {
        let reason = match path.extension() {
            Some(e) => format!(
                "unknown extension '.{}'; supported: {SUPPORTED_EXTENSIONS}",
                e.to_string_lossy()
            ),
            None => format!("no file extension; supported: {SUPPORTED_EXTENSIONS}"),
        };
        return Err(PcamError::UnsupportedFormat {
            path: path.to_path_buf(),
            reason,
        });
    };
    read_limited_as(path, format, max_points)
}

/// Reads the points of a cloud file in the given format, whatever its extension.
pub fn read_point_cloud_as(path: &Path, format: PointCloudFormat) -> Result<Vec<Point3>> {
    read_limited_as(path, format, usize::MAX)
}

fn read_limited_as(
    path: &Path,
    format: PointCloudFormat,
    max_points: usize,
) -> Result<Vec<Point3>> {
    check_readable(path)?;
    let bytes = fs::read(path).map_err(|e| PcamError::io(path, e))?;
    parse_with_path(&bytes, format, path, max_points)
}

/// Parses an in-memory file (errors name the path `<memory>`).
pub fn parse_point_cloud(bytes: &[u8], format: PointCloudFormat) -> Result<Vec<Point3>> {
    parse_with_path(bytes, format, Path::new("<memory>"), usize::MAX)
}

/// [`parse_point_cloud`] with the memory guard of [`read_point_cloud_limited`].
pub fn parse_point_cloud_limited(
    bytes: &[u8],
    format: PointCloudFormat,
    max_points: usize,
) -> Result<Vec<Point3>> {
    parse_with_path(bytes, format, Path::new("<memory>"), max_points)
}

fn check_readable(path: &Path) -> Result<()> {
    let meta = fs::metadata(path).map_err(|e| PcamError::io(path, e))?;
    if meta.is_dir() {
        return Err(PcamError::io(
            path,
            io::Error::new(
                io::ErrorKind::IsADirectory,
                "is a directory, not a point-cloud file",
            ),
        ));
    }
    Ok(())
}

fn parse_with_path(
    bytes: &[u8],
    format: PointCloudFormat,
    path: &Path,
    limit: usize,
) -> Result<Vec<Point3>> {
    let parsed = match format {
        PointCloudFormat::Ply => ply::parse_ply(bytes, limit),
        PointCloudFormat::Text => xyz::parse_text(bytes, limit),
        PointCloudFormat::Npy => npy::parse_npy(bytes, limit),
        PointCloudFormat::Pcd => pcd::parse_pcd(bytes, limit),
        PointCloudFormat::KittiBin => kitti::parse_kitti_bin(bytes, limit),
        PointCloudFormat::Off => off::parse_off(bytes, limit),
        PointCloudFormat::Obj => obj::parse_obj(bytes, limit),
    };
    let points = match parsed {
        Ok(p) => p,
        Err(Fail::Malformed(reason)) => {
            return Err(PcamError::malformed(path, format.name(), reason));
        }
        Err(Fail::Unsupported(reason)) => {
            return Err(PcamError::UnsupportedFormat {
                path: path.to_path_buf(),
                reason: format!("{}: {reason}", format.name()),
            });
        }
        Err(Fail::TooMany(num_points)) => {
            return Err(PcamError::TooManyPoints {
                which: "input",
                num_points,
                limit,
            });
        }
    };
    if points.is_empty() {
        return Err(PcamError::malformed(path, format.name(), "no points"));
    }
    if let Some(i) = points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        let p = points[i];
        return Err(PcamError::malformed(
            path,
            format.name(),
            format!(
                "point {i} has a non-finite coordinate ({}, {}, {})",
                p[0], p[1], p[2]
            ),
        ));
    }
    Ok(points)
}

#[cfg(test)]
mod tests {
    //! The fixtures shared by the per-format tests, and the tests of the entry points and
    //! writers as a whole.

    use super::*;
    use std::path::PathBuf;

    pub(super) fn sample_points() -> Vec<Point3> {
        (0..37)
            .map(|i| {
                let t = i as f64;
                [0.25 * t - 3.0, (t * 0.7).sin() * 2.5, 1e-3 * t * t + 0.125]
            })
            .collect()
    }

    pub(super) fn assert_close(a: &[Point3], b: &[Point3], tol: f64) {
        assert_eq!(a.len(), b.len());
        for (p, q) in a.iter().zip(b) {
            for k in 0..3 {
                assert!(
                    (p[k] - q[k]).abs() <= tol * (1.0 + p[k].abs()),
                    "{p:?} vs {q:?}"
                );
            }
        }
    }

    pub(super) fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
        let p = dir.join(name);
        fs::write(&p, bytes).unwrap();
        p
    }

    /// `hay` with the first occurrence of `from` replaced by `to`.
    pub(super) fn replace_bytes(hay: &[u8], from: &[u8], to: &[u8]) -> Vec<u8> {
        let at = hay
            .windows(from.len())
            .position(|w| w == from)
            .expect("pattern present");
        let mut out = hay[..at].to_vec();
        out.extend(to);
        out.extend(&hay[at + from.len()..]);
        out
    }

    pub(super) fn malformed_reason(r: Result<Vec<Point3>>) -> String {
        match r {
            Err(PcamError::MalformedFile { reason, .. }) => reason,
            other => panic!("expected MalformedFile, got {other:?}"),
        }
    }

    #[test]
    fn only_kitti_scans_are_in_their_sensors_frame_by_format() {
        for (name, in_frame) in [
            ("000000.bin", true),
            ("scan.BIN", true),
            ("scan.ply", false),
            ("scan.pcd", false),
            ("scan.xyz", false),
        ] {
            let format = PointCloudFormat::from_path(Path::new(name)).unwrap();
            assert_eq!(format.in_sensor_frame(), in_frame, "{name}");
        }
    }

    #[test]
    fn file_level_errors() {
        let dir = tempfile::tempdir().unwrap();
        // Missing file, directory (even with a point-cloud extension).
        assert!(matches!(
            read_point_cloud(&dir.path().join("nope.ply")),
            Err(PcamError::Io { .. })
        ));
        assert!(matches!(
            read_point_cloud(dir.path()),
            Err(PcamError::Io { .. })
        ));
        let sub = dir.path().join("cloud.ply");
        fs::create_dir(&sub).unwrap();
        assert!(matches!(read_point_cloud(&sub), Err(PcamError::Io { .. })));
        // Unknown extension, no extension.
        let p = write(dir.path(), "a.las", b"x");
        assert!(matches!(
            read_point_cloud(&p),
            Err(PcamError::UnsupportedFormat { .. })
        ));
        let p = write(dir.path(), "noext", b"x");
        assert!(matches!(
            read_point_cloud(&p),
            Err(PcamError::UnsupportedFormat { .. })
        ));
        // Empty files of every format are malformed, never a panic.
        for ext in ["ply", "xyz", "npy", "pcd", "bin", "off", "obj"] {
            let p = write(dir.path(), &format!("empty.{ext}"), b"");
            assert!(
                matches!(read_point_cloud(&p), Err(PcamError::MalformedFile { .. })),
                "{ext}"
            );
        }
        // Explicit format override.
        let p = write(dir.path(), "points.dat", b"1 2 3\n");
        assert_eq!(
            read_point_cloud_as(&p, PointCloudFormat::Text).unwrap(),
            vec![[1.0, 2.0, 3.0]]
        );
    }

    #[test]
    fn writers_are_atomic_and_checked() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("out.ply");
        write_ply(&p, &sample_points()).unwrap();
        // A failed write (non-finite input) leaves the previous file untouched.
        let before = fs::read(&p).unwrap();
        let mut bad = sample_points();
        bad[3][1] = f64::NAN;
        assert!(matches!(
            write_ply(&p, &bad),
            Err(PcamError::NonFiniteCoordinate { index: 3, .. })
        ));
        assert_eq!(fs::read(&p).unwrap(), before);
        // Writing onto a directory fails cleanly and leaves no temporary file behind.
        let sub = dir.path().join("sub.xyz");
        fs::create_dir(&sub).unwrap();
        assert!(matches!(
            write_xyz(&sub, &sample_points()),
            Err(PcamError::Io { .. })
        ));
        assert!(write_npy(&dir.path().join("missing_dir/x.npy"), &sample_points()).is_err());
        let names: Vec<String> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert!(names.iter().all(|n| !n.ends_with(".tmp")), "{names:?}");
    }
}
