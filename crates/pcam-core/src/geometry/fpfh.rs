//! Fast Point Feature Histograms (Rusu, Blodow, Beetz, ICRA 2009) and the poses they vote for:
//! the rotation-invariant descriptors from which the search draws its first hypotheses.
//!
//! Per point: a 33-bin histogram (three angular features of each neighbour pair, 11 bins each)
//! of its neighbours within a radius, plus its neighbours' own histograms weighted by inverse
//! squared distance. Source points are matched to their nearest target descriptor, and RANSAC
//! with an edge-length check on those matches gives a pose.

use faer::{Accum, MatMut, MatRef, Par};
use nalgebra::{Isometry3, Vector3};
use rayon::prelude::*;

use crate::error::Result;
use crate::geometry::Point3;
use crate::geometry::refine::{self, CompatibilityOptions, RansacOptions, RansacResult};
use crate::geometry::sampling::{self, PointIndex};

/// Bins per angular feature; a descriptor holds three of them.
const BINS: usize = 11;
/// Two matches are compatible when their distances differ by less than this many voxels: each
/// right match is off by up to the inlier distance (1.5 voxels), so their distances by up to 3.
const COMPATIBILITY_TOLERANCE_VOXELS: f64 = 2.0;
/// Matches fitted per compatibility seed: the seed and its most compatible neighbours.
const COMPATIBILITY_CONSENSUS: usize = 30;
/// Length of a descriptor.
pub const FPFH_LEN: usize = 3 * BINS;
/// Neighbours used for a normal (at most, within the normal radius).
const NORMAL_MAX_NEIGHBORS: usize = 30;
/// Neighbours used for a descriptor (at most, within the feature radius).
const FEATURE_MAX_NEIGHBORS: usize = 100;

/// One descriptor: three 11-bin histograms, each summing to 200 (100 for the point's own pairs,
/// 100 for its neighbours').
pub type Fpfh = [f32; FPFH_LEN];

/// Unit normals from the neighbours within `radius` (at most 30; the 3 nearest when fewer lie
/// within it), each turned to face the cloud's centroid: a rule that moves with the cloud, so
/// that a turned copy gets turned normals.
pub(crate) fn oriented_normals(
    points: &[Point3],
    index: &PointIndex,
    radius: f64,
) -> Vec<Vector3<f64>> {
    let centre = Vector3::from(sampling::centroid(points));
    let r2 = radius * radius;
    points
        .par_iter()
        .map(|p| {
            let mut nn = index.knn_within(p, NORMAL_MAX_NEIGHBORS, r2);
            if nn.len() < 3 {
                nn = index.knn(p, 3);
            }
            let n = Vector3::from(sampling::normal_from_neighbours(points, &nn));
            if n.dot(&(centre - Vector3::from(*p))) < 0.0 {
                -n
            } else {
                n
            }
        })
        .collect()
}

/// The three angles of a point pair (Rusu's Darboux frame at whichever point sees the other at
/// the smaller angle): `(atan2(w·n₂, u·n₂), v·n₂, u·d)`, or `None` for coincident points or a
/// pair whose frame is undefined.
fn pair_features(
    p1: &Vector3<f64>,
    n1: &Vector3<f64>,
    p2: &Vector3<f64>,
    n2: &Vector3<f64>,
) -> Option<[f64; 3]> {
    let mut d = p2 - p1;
    let dist = d.norm();
    if dist == 0.0 {
        return None;
    }
    d /= dist;
    let (a1, a2) = (n1.dot(&d), n2.dot(&d));
    // Rusu's acos(|a1|) > acos(|a2|), without the two arc cosines: acos falls on [0, 1].
    let (u, n_other, d, along) = if a1.abs() < a2.abs() {
        (n2, n1, -d, -a2)
    } else {
        (n1, n2, d, a1)
    };
    let v = d.cross(u);
    let v_norm = v.norm();
    if v_norm == 0.0 {
        return None;
    }
    let v = v / v_norm;
    let w = u.cross(&v);
    Some([w.dot(n_other).atan2(u.dot(n_other)), v.dot(n_other), along])
}

fn bin(value: f64, lo: f64, hi: f64) -> usize {
    (((value - lo) / (hi - lo) * BINS as f64) as usize).min(BINS - 1)
}

/// The simplified histogram of one point over its neighbours (`nn`, itself included or not).
fn spfh(
    i: usize,
    nn: &[(usize, f64)],
    points: &[Point3],
    normals: &[Vector3<f64>],
) -> [f64; FPFH_LEN] {
    let mut h = [0.0; FPFH_LEN];
    let p = Vector3::from(points[i]);
    let pi = std::f64::consts::PI;
    let mut count = 0usize;
    for &(j, _) in nn {
        if j == i {
            continue;
        }
        if let Some(f) = pair_features(&p, &normals[i], &Vector3::from(points[j]), &normals[j]) {
            h[bin(f[0], -pi, pi)] += 1.0;
            h[BINS + bin(f[1], -1.0, 1.0)] += 1.0;
            h[2 * BINS + bin(f[2], -1.0, 1.0)] += 1.0;
            count += 1;
        }
    }
    if count > 0 {
        let unit = 100.0 / count as f64;
        h.iter_mut().for_each(|x| *x *= unit);
    }
    h
}

/// One descriptor per point, from the neighbours within `radius` (at most 100).
pub(crate) fn fpfh(
    points: &[Point3],
    normals: &[Vector3<f64>],
    index: &PointIndex,
    radius: f64,
) -> Vec<Fpfh> {
    let r2 = radius * radius;
    let neighbours: Vec<Vec<(usize, f64)>> = points
        .par_iter()
        .map(|p| index.knn_within(p, FEATURE_MAX_NEIGHBORS + 1, r2))
        .collect();
    let simple: Vec<[f64; FPFH_LEN]> = (0..points.len())
        .into_par_iter()
        .map(|i| spfh(i, &neighbours[i], points, normals))
        .collect();
    (0..points.len())
        .into_par_iter()
        .map(|i| {
            let mut mixed = [0.0; FPFH_LEN];
            for &(j, d2) in &neighbours[i] {
                if j == i || d2 == 0.0 {
                    continue;
                }
                for (m, s) in mixed.iter_mut().zip(&simple[j]) {
                    *m += s / d2;
                }
            }
            let mut out = [0.0f32; FPFH_LEN];
            for part in 0..3 {
                let range = part * BINS..(part + 1) * BINS;
                let sum: f64 = mixed[range.clone()].iter().sum();
                let scale = if sum > 0.0 { 100.0 / sum } else { 0.0 };
                for k in range {
                    out[k] = (mixed[k] * scale + simple[i][k]) as f32;
                }
            }
            out
        })
        .collect()
}

/// Source descriptors whose distances to every target descriptor one product computes, at most.
const NEAREST_BLOCK: usize = 256;
/// Entries of one block's product at most (16 MB of f32 per thread), so that a large target takes
/// fewer source rows at a time rather than more memory.
const NEAREST_BLOCK_ENTRIES: usize = 4 << 20;

/// For each source descriptor, the index of the nearest target descriptor (Euclidean; the lower
/// index on ties). By blocks of products, `|t|² − 2 s·t` (faer's f32 GEMM): a k-d tree in 33
/// dimensions visits most of its leaves, and took 55 ms for 2000 against 4000 descriptors where
/// the products take a few.
pub(crate) fn nearest_descriptors(source: &[Fpfh], target: &[Fpfh]) -> Vec<usize> {
    if target.is_empty() {
        return Vec::new();
    }
    let n = target.len();
    let norms: Vec<f32> = target
        .iter()
        .map(|t| t.iter().map(|x| x * x).sum())
        .collect();
    let t = MatRef::from_row_major_slice(target.as_flattened(), n, FPFH_LEN);
    let rows = (NEAREST_BLOCK_ENTRIES / n).clamp(1, NEAREST_BLOCK);
    source
        .par_chunks(rows)
        .flat_map_iter(|block| {
            let m = block.len();
            let a = MatRef::from_row_major_slice(block.as_flattened(), m, FPFH_LEN);
            // dots[r·n + j] = s_r · t_j, written as its transpose seen column-major.
            let mut dots = vec![0.0f32; m * n];
            let dst = MatMut::from_column_major_slice_mut(&mut dots, n, m);
            faer::linalg::matmul::matmul(dst, Accum::Replace, t, a.transpose(), 1.0f32, Par::Seq);
            (0..m)
                .map(|r| {
                    let row = &dots[r * n..(r + 1) * n];
                    let mut best = (0, f32::INFINITY);
                    for (j, (&dot, &norm)) in row.iter().zip(&norms).enumerate() {
                        let d = norm - 2.0 * dot;
                        if d < best.1 {
                            best = (j, d);
                        }
                    }
                    best.0
                })
                .collect::<Vec<_>>()
        })
        .collect()
}

/// Settings of [`fpfh_poses`], in the clouds' units.
#[derive(Clone, Copy, Debug)]
pub struct FpfhOptions {
    /// The spacing of the (voxelised) clouds: normals at 2×, descriptors at 5×, RANSAC's inlier
    /// distance 1.5× (Open3D's global-registration recipe).
    pub voxel: f64,
    /// RANSAC samples at most.
    pub max_iterations: usize,
    /// Seed of RANSAC's samples and of the source sample.
    pub seed: u64,
    /// Source points matched at most (a seeded sample); every target point is a match candidate.
    pub max_source_points: usize,
    /// RANSAC's poses returned at most: its best ones whose rotations differ pairwise by more
    /// than `min_angle_deg` (see [`refine::ransac_distinct_poses`]); 0 runs no RANSAC.
    pub num_poses: usize,
    /// Poses from the matches' spatial compatibility returned at most
    /// ([`refine::compatible_poses`]), beside RANSAC's: where one lies within `min_angle_deg`
    /// of a RANSAC pose, the one with more inliers stays. 0 computes none.
    pub compatible_poses: usize,
    /// The least angle, in degrees, between two returned poses' rotations.
    pub min_angle_deg: f64,
}

/// A voxelised cloud with one FPFH descriptor per point (normals within 2 voxels, descriptors
/// within 5): what [`poses_between`] matches. It depends on the cloud and the voxel only, so the
/// reverse check's search, the clouds swapped, takes it as it is.
#[derive(Clone, Debug, PartialEq)]
pub struct DescribedCloud {
    /// The points, as given.
    pub points: Vec<Point3>,
    /// The voxel the descriptors' radii follow.
    pub voxel: f64,
    features: Vec<Fpfh>,
}

impl DescribedCloud {
    /// The descriptors of `points` (already voxelised at `voxel`).
    pub fn new(points: Vec<Point3>, voxel: f64) -> Result<Self> {
        let index = PointIndex::new(&points)?;
        let normals = oriented_normals(&points, &index, 2.0 * voxel);
        let features = fpfh(&points, &normals, &index, 5.0 * voxel);
        Ok(DescribedCloud {
            points,
            voxel,
            features,
        })
    }
}

/// Poses from descriptor matches: FPFH on both voxelised clouds ([`DescribedCloud`]), then
/// [`poses_between`] them.
pub fn fpfh_poses(
    source: &[Point3],
    target: &[Point3],
    opts: &FpfhOptions,
) -> Result<Vec<Isometry3<f64>>> {
    let (s, t) = rayon::join(
        || DescribedCloud::new(source.to_vec(), opts.voxel),
        || DescribedCloud::new(target.to_vec(), opts.voxel),
    );
    poses_between(&s?, &t?, opts)
}

/// Poses from descriptor matches: each (sampled) source point matched to its nearest target
/// descriptor, then RANSAC over those matches and the matches' spatial compatibility
/// ([`refine::compatible_poses`]); best first by the matches they agree with. Empty when
/// neither finds a pose (too few matches, degenerate samples).
pub fn poses_between(
    source: &DescribedCloud,
    target: &DescribedCloud,
    opts: &FpfhOptions,
) -> Result<Vec<Isometry3<f64>>> {
    let (feat_s, feat_t) = (&source.features, &target.features);
    let (source, target) = (&source.points, &target.points);
    let chosen = sampling::random_sample_indices(source.len(), opts.max_source_points, opts.seed);
    let chosen_feat: Vec<Fpfh> = chosen.iter().map(|&i| feat_s[i]).collect();
    let nearest = nearest_descriptors(&chosen_feat, feat_t);
    let xs: Vec<Point3> = chosen.iter().map(|&i| source[i]).collect();
    let ys: Vec<Point3> = nearest.iter().map(|&j| target[j]).collect();
    if xs.len() < 3 || ys.len() != xs.len() {
        return Ok(Vec::new());
    }
    let max_distance = 1.5 * opts.voxel;
    let mut found = if opts.num_poses > 0 && opts.max_iterations > 0 {
        refine::ransac_distinct_poses(
            &xs,
            &ys,
            &RansacOptions {
                max_distance,
                sample_size: 3,
                max_iterations: opts.max_iterations,
                edge_length_ratio: Some(0.9),
                seed: opts.seed,
                ..RansacOptions::default()
            },
            opts.num_poses,
            opts.min_angle_deg,
        )
        .unwrap_or_default()
    } else {
        Vec::new()
    };
    if opts.compatible_poses > 0 {
        let compatible = refine::compatible_poses(
            &xs,
            &ys,
            &CompatibilityOptions {
                tolerance: COMPATIBILITY_TOLERANCE_VOXELS * opts.voxel,
                max_distance,
                consensus_size: COMPATIBILITY_CONSENSUS,
                num_poses: opts.compatible_poses,
                min_angle_deg: opts.min_angle_deg,
            },
        )?;
        let min_angle = opts.min_angle_deg.to_radians();
        for pose in compatible {
            let near = |r: &RansacResult| {
                r.target_from_source
                    .rotation
                    .angle_to(&pose.target_from_source.rotation)
                    <= min_angle
            };
            match found.iter().position(near) {
                Some(i) if found[i].num_inliers < pose.num_inliers => found[i] = pose,
                Some(_) => {}
                None => found.push(pose),
            }
        }
        found.sort_by_key(|r| std::cmp::Reverse(r.num_inliers));
    }
    Ok(found.iter().map(|r| r.target_from_source).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Translation3, UnitQuaternion};
    use rand::{Rng, SeedableRng};

    /// A bumpy surface patch: enough curvature for distinctive descriptors.
    fn surface(n: usize, seed: u64) -> Vec<Point3> {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let (x, y): (f64, f64) = (rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
                let z = 0.3 * (3.0 * x).sin() * (2.0 * y).cos() + 0.2 * x * y;
                [x, y, z]
            })
            .collect()
    }

    #[test]
    fn nearest_descriptors_are_the_brute_force_nearest() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(4);
        let mut histogram = || -> Fpfh { std::array::from_fn(|_| rng.random_range(0.0..40.0)) };
        // More source descriptors than a block, so that blocks end mid-way.
        let source: Vec<Fpfh> = (0..NEAREST_BLOCK + 37).map(|_| histogram()).collect();
        let target: Vec<Fpfh> = (0..500).map(|_| histogram()).collect();
        let d2 = |a: &Fpfh, b: &Fpfh| -> f64 {
            a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum()
        };
        let found = nearest_descriptors(&source, &target);
        assert_eq!(found.len(), source.len());
        for (s, &j) in source.iter().zip(&found) {
            let best = (0..target.len())
                .map(|k| d2(s, &target[k]))
                .fold(f64::INFINITY, f64::min);
            // f32 products: the nearest, or one as near to within rounding.
            assert!(
                d2(s, &target[j]) <= best * (1.0 + 1e-4),
                "{} > {best}",
                d2(s, &target[j])
            );
        }
        assert!(nearest_descriptors(&source, &[]).is_empty());
        assert!(nearest_descriptors(&[], &target).is_empty());
    }

    #[test]
    fn pair_features_are_symmetric_in_the_pair_and_bounded() {
        let (p1, p2) = (Vector3::new(0.0, 0.0, 0.0), Vector3::new(1.0, 0.2, 0.1));
        let (n1, n2) = (
            Vector3::new(0.0, 0.1, 1.0).normalize(),
            Vector3::new(0.3, 0.0, 1.0).normalize(),
        );
        let a = pair_features(&p1, &n1, &p2, &n2).unwrap();
        let b = pair_features(&p2, &n2, &p1, &n1).unwrap();
        for k in 0..3 {
            assert!((a[k] - b[k]).abs() < 1e-12, "feature {k}: {a:?} vs {b:?}");
        }
        assert!(a[1].abs() <= 1.0 && a[2].abs() <= 1.0);
        assert!(pair_features(&p1, &n1, &p1, &n2).is_none());
    }

    #[test]
    fn descriptors_do_not_change_when_the_cloud_moves() {
        let points = surface(800, 1);
        let motion = Isometry3::from_parts(
            Translation3::new(0.4, -2.0, 1.0),
            UnitQuaternion::from_euler_angles(0.7, -0.4, 2.1),
        );
        let moved: Vec<Point3> = points
            .iter()
            .map(|p| (motion * nalgebra::Point3::from(*p)).coords.into())
            .collect();
        let describe = |pts: &[Point3]| {
            let index = PointIndex::new(pts).unwrap();
            let normals = oriented_normals(pts, &index, 0.15);
            fpfh(pts, &normals, &index, 0.3)
        };
        let (a, b) = (describe(&points), describe(&moved));
        let worst = a
            .iter()
            .zip(&b)
            .map(|(x, y)| {
                x.iter()
                    .zip(y)
                    .map(|(u, v)| (u - v).abs())
                    .fold(0.0f32, f32::max)
            })
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-2, "largest bin difference {worst}");
        let sums: Vec<f32> = (0..3)
            .map(|k| a[0][k * BINS..(k + 1) * BINS].iter().sum())
            .collect();
        for s in sums {
            assert!((s - 200.0).abs() < 1e-2, "a histogram sums to {s}");
        }
    }

    #[test]
    fn matching_descriptors_recover_a_large_rotation() {
        let target = surface(3000, 2);
        let truth = Isometry3::from_parts(
            Translation3::new(0.3, 0.1, -0.2),
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_euler_angles(0.2, 2.5, -1.0)),
        );
        // The source: a shifted sample of the same surface, moved by the inverse motion.
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        let source: Vec<Point3> = target
            .iter()
            .filter(|p| p[0] > -0.5)
            .map(|p| {
                let jitter = Vector3::new(rng.random_range(-1e-3..1e-3), 0.0, 0.0);
                (truth.inverse() * nalgebra::Point3::from(Vector3::from(*p) + jitter))
                    .coords
                    .into()
            })
            .collect();
        // RANSAC alone, the compatibility alone, and both.
        for (num_poses, compatible_poses) in [(3, 0), (0, 3), (3, 3)] {
            let case = format!("{num_poses} RANSAC poses, {compatible_poses} compatible ones");
            let poses = fpfh_poses(
                &source,
                &target,
                &FpfhOptions {
                    voxel: 0.04,
                    max_iterations: 20_000,
                    seed: 5,
                    max_source_points: 1000,
                    num_poses,
                    compatible_poses,
                    min_angle_deg: 15.0,
                },
            )
            .unwrap();
            let pose = poses.first().unwrap_or_else(|| panic!("{case}: no pose"));
            for (k, a) in poses.iter().enumerate() {
                for b in &poses[..k] {
                    let apart = a.rotation.angle_to(&b.rotation).to_degrees();
                    assert!(
                        apart > 15.0,
                        "{case}: poses {k} and an earlier one {apart}° apart"
                    );
                }
            }
            let (rotation_error, translation_error) =
                crate::geometry::metrics::pose_errors(pose, &truth);
            assert!(
                rotation_error < 3.0,
                "{case}: rotation off by {rotation_error}°"
            );
            assert!(
                translation_error < 0.05,
                "{case}: translation off by {translation_error}"
            );
        }
    }
}
