//! The checks of the input clouds and of the network's samples, with the errors that name
//! which cloud and why.

use nalgebra::Vector3;

use super::types::PointCounts;
use crate::Point3;
use crate::error::{PcamError, Result};
use crate::knn::NUM_NEIGHBORS;
use crate::sampling;

/// A sample smaller than the network's neighbourhood is an error, which names the voxel where it
/// is what removed the points (the count before it in `before_voxel`), and the duplicates where
/// the `input` has too few distinct points for any voxel to keep.
pub(crate) fn check_sample_size(
    which: &'static str,
    counts: &PointCounts,
    input: &[Point3],
) -> Result<()> {
    if counts.sampled >= NUM_NEIGHBORS {
        return Ok(());
    }
    let voxel_removed = counts.voxelized < NUM_NEIGHBORS && counts.input > counts.voxelized;
    if voxel_removed {
        let distinct = count_distinct(input);
        if distinct < NUM_NEIGHBORS {
            return Err(PcamError::DegenerateGeometry {
                reason: format!(
                    "the {which} cloud has {distinct} distinct points among its {}, fewer than the {NUM_NEIGHBORS} neighbours the network needs",
                    input.len()
                ),
            });
        }
    }
    Err(PcamError::TooFewPoints {
        which,
        num_points: counts.sampled,
        num_neighbors: NUM_NEIGHBORS,
        before_voxel: voxel_removed.then_some(counts.input),
    })
}

/// How many different points `points` holds (exact coordinates).
fn count_distinct(points: &[Point3]) -> usize {
    let mut bits: Vec<[u64; 3]> = points
        .iter()
        .map(|p| p.map(|v| (v + 0.0).to_bits()))
        .collect();
    bits.sort_unstable();
    bits.dedup();
    bits.len()
}

pub(crate) fn rename(which: &'static str) -> impl Fn(PcamError) -> PcamError {
    move |e| match e {
        PcamError::TooFewPoints {
            num_points,
            num_neighbors,
            before_voxel,
            ..
        } => PcamError::TooFewPoints {
            which,
            num_points,
            num_neighbors,
            before_voxel,
        },
        other => other,
    }
}

pub(crate) fn check_input(points: &[Point3], which: &'static str, limit: usize) -> Result<()> {
    if points.is_empty() {
        return Err(PcamError::EmptyCloud { which });
    }
    if points.len() > limit {
        return Err(PcamError::TooManyPoints {
            which,
            num_points: points.len(),
            limit,
        });
    }
    if let Some(index) = points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
        return Err(PcamError::NonFiniteCoordinate { which, index });
    }
    let first = points[0];
    if points.len() == 1 {
        return Err(PcamError::DegenerateGeometry {
            reason: format!(
                "the {which} cloud has a single point: a rigid motion needs at least three that are not collinear"
            ),
        });
    }
    if points.iter().all(|p| *p == first) {
        return Err(PcamError::DegenerateGeometry {
            reason: format!(
                "all {} points of the {which} cloud are identical",
                points.len()
            ),
        });
    }
    if is_collinear(points) {
        return Err(PcamError::DegenerateGeometry {
            reason: format!(
                "the points of the {which} cloud are collinear: the rotation about their line is undetermined"
            ),
        });
    }
    Ok(())
}

/// Relative size of the second principal variance below which a cloud counts as collinear (the
/// same tolerance as the rank test of the Procrustes fit).
const COLLINEAR_TOLERANCE: f64 = 1e-9;

/// True when the covariance of the points (float64, about their centroid, in units of the
/// bounding-box diagonal so that tiny and huge clouds neither underflow nor overflow) has rank
/// ≤ 1. A planar cloud (rank 2) is valid input: its registration carries the planar warning.
fn is_collinear(points: &[Point3]) -> bool {
    let c = sampling::centroid(points);
    let extent = sampling::bounding_extent(points);
    if !(extent > 0.0 && extent.is_finite()) {
        return false; // identical points or out of range: reported by the other checks
    }
    let mut cov = nalgebra::Matrix3::<f64>::zeros();
    for p in points {
        let d = Vector3::new(p[0] - c[0], p[1] - c[1], p[2] - c[2]) / extent;
        cov += d * d.transpose();
    }
    if cov.iter().any(|v| !v.is_finite()) {
        return false; // out of range: check_float32_range reports it with a clearer message
    }
    let mut eig: Vec<f64> = cov.symmetric_eigenvalues().iter().copied().collect();
    eig.sort_by(|a, b| b.total_cmp(a));
    eig[1] <= COLLINEAR_TOLERANCE * eig[0]
}

/// Clouds whose centroid lies farther from the origin than this many times their bounding-box
/// diagonal are moved near it (in float64) before anything is rounded to float32.
const FAR_FROM_ORIGIN: f64 = 100.0;

/// The common translation subtracted from both clouds (in float64, and added back to the result)
/// when they lie far from the origin relative to their size, e.g. georeferenced scans near 1e7:
/// float32 keeps only about 1 m of resolution there. It is zero for clouds near the origin (the
/// network sees the input frame unchanged). Per-cloud centring
/// ([`super::types::RegisterOptions::center`]) replaces it when asked for.
pub(crate) fn precision_offset(source: &[Point3], target: &[Point3]) -> [f64; 3] {
    far_offset(source, target, FAR_FROM_ORIGIN).unwrap_or([0.0; 3])
}

/// The offset that brings a pair near the origin when the midpoint of its two centroids lies
/// farther from it than `far_extents` times the larger cloud's bounding-box diagonal (largest
/// coordinate against diagonal), else `None`: that midpoint rounded to a multiple of a power of
/// two at least as large as the clouds, so that the subtraction is exact for coordinates on that
/// grid and the same clouds moved by such a multiple land exactly where they were.
pub(crate) fn far_offset(
    source: &[Point3],
    target: &[Point3],
    far_extents: f64,
) -> Option<[f64; 3]> {
    let (cs, ct) = (sampling::centroid(source), sampling::centroid(target));
    let mid: [f64; 3] = std::array::from_fn(|k| 0.5 * cs[k] + 0.5 * ct[k]);
    let extent = sampling::bounding_extent(source).max(sampling::bounding_extent(target));
    let distance = mid.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if !(extent > 0.0 && extent.is_finite() && distance > far_extents * extent) {
        return None;
    }
    let period = 2f64.powi(extent.log2().ceil() as i32);
    Some(mid.map(|m| (m / period).round() * period))
}

/// Largest coordinate magnitude (after centring) that the float32 network accepts: its squared
/// distances and moments must stay far from float32 overflow.
const MAX_NETWORK_COORDINATE: f64 = 1e15;

pub(crate) fn check_float32_range(points: &[Point3], which: &'static str) -> Result<()> {
    if let Some(p) = points
        .iter()
        .find(|p| p.iter().any(|v| v.abs() > MAX_NETWORK_COORDINATE))
    {
        return Err(PcamError::DegenerateGeometry {
            reason: format!(
                "the {which} cloud spans coordinates up to {:e} (after centring), beyond the {MAX_NETWORK_COORDINATE:e} the float32 network accepts; rescale it",
                p.iter().fold(0.0f64, |m, v| m.max(v.abs()))
            ),
        });
    }
    Ok(())
}

/// Distinct float64 points can round to a single float32 point (extents near 1e-40).
pub(crate) fn check_distinct_f32(points: &[[f32; 3]], which: &'static str) -> Result<()> {
    if let Some(first) = points.first()
        && points.iter().all(|p| p == first)
    {
        return Err(PcamError::DegenerateGeometry {
            reason: format!(
                "every point of the {which} cloud is identical at float32 precision (the cloud is too small; rescale it)"
            ),
        });
    }
    Ok(())
}

pub(crate) fn check_cloud(points: &[[f32; 3]], which: &'static str) -> Result<()> {
    if points.is_empty() {
        return Err(PcamError::EmptyCloud { which });
    }
    if let Some(index) = points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
        return Err(PcamError::NonFiniteCoordinate { which, index });
    }
    if points.len() < NUM_NEIGHBORS {
        return Err(PcamError::TooFewPoints {
            which,
            num_points: points.len(),
            num_neighbors: NUM_NEIGHBORS,
            before_voxel: None,
        });
    }
    Ok(())
}
