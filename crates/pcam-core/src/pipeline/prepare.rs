//! Preprocessing, written once for the exact path and the search: each cloud voxelised then
//! sampled (seeded), with its point counts, and the conversions to and from the network's
//! float32.

use super::types::PointCounts;
use crate::Point3;
use crate::error::Result;
use crate::sampling;

/// One cloud after preprocessing.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Downsampled {
    /// The voxelised cloud (ICP and fitness run on it).
    pub full: Vec<Point3>,
    /// The seeded sample of `full` that goes to the network.
    pub sample: Vec<Point3>,
    /// Point counts: `input` as given, then after the voxel and the sample.
    pub counts: PointCounts,
}

/// `points` (already centred or clipped: `input` is the count the user gave) voxelised at
/// `voxel`, then a seeded sample of `num_points` of them (0: every point).
pub(crate) fn downsample(
    points: Vec<Point3>,
    input: usize,
    voxel: Option<f64>,
    num_points: usize,
    seed: u64,
) -> Result<Downsampled> {
    let full = match voxel {
        Some(v) => sampling::voxel_downsample(&points, v)?,
        None => points,
    };
    let sample = sampling::random_sample(&full, num_points, seed);
    let counts = PointCounts {
        input,
        voxelized: full.len(),
        sampled: sample.len(),
    };
    Ok(Downsampled {
        full,
        sample,
        counts,
    })
}

/// The points rounded to the network's float32.
pub(crate) fn to_f32(points: &[Point3]) -> Vec<[f32; 3]> {
    points.iter().map(|p| p.map(|v| v as f32)).collect()
}

/// Float32 points widened back to float64.
pub(crate) fn to_f64(points: &[[f32; 3]]) -> Vec<Point3> {
    points.iter().map(|p| p.map(|v| v as f64)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn downsample_counts_every_step_and_is_seeded() {
        // A 10 × 10 grid at spacing 0.1, twice over: a voxel of 0.1 keeps one of each pair.
        let grid: Vec<Point3> = (0..200)
            .map(|i| {
                [
                    ((i % 100) % 10) as f64 * 0.1 + 0.05,
                    ((i % 100) / 10) as f64 * 0.1 + 0.05,
                    0.0,
                ]
            })
            .collect();
        let d = downsample(grid.clone(), 250, Some(0.1), 40, 7).unwrap();
        assert_eq!(
            d.counts,
            PointCounts {
                input: 250,
                voxelized: 100,
                sampled: 40
            }
        );
        assert_eq!(d.sample.len(), 40);
        assert!(d.sample.iter().all(|p| d.full.contains(p)));
        assert_eq!(d, downsample(grid.clone(), 250, Some(0.1), 40, 7).unwrap());
        assert_ne!(
            d.sample,
            downsample(grid.clone(), 250, Some(0.1), 40, 8)
                .unwrap()
                .sample
        );
        let all = downsample(grid.clone(), 200, None, 0, 7).unwrap();
        assert_eq!((all.full.len(), all.sample.len()), (200, 200));
        assert!(downsample(grid, 200, Some(-1.0), 0, 7).is_err());
    }

    #[test]
    fn float32_round_trip() {
        let p = vec![[0.1f64, -2.5, 1e3]];
        let back = to_f64(&to_f32(&p));
        assert_eq!(back[0][1], -2.5);
        assert!((back[0][0] - 0.1).abs() < 1e-7 && back[0][0] != 0.1);
    }
}
