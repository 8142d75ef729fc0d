//! Voxel downsampling, seeded random sampling, simple cloud statistics and normal estimation
//! (spec §11.1, §12 step 2).

use std::collections::HashSet;
use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rayon::prelude::*;

use crate::error::{PcamError, Result};
use crate::geometry::Point3;

/// Keeps one original point per occupied voxel `floor(p / voxel)` (an integer key in a hash set):
/// the first one in input order.
/// The output lists the kept points in the order of their first occurrence.
///
/// `voxel` must be finite and > 0 ([`PcamError::InvalidOption`] otherwise).
pub fn voxel_downsample(points: &[Point3], voxel: f64) -> Result<Vec<Point3>> {
    Ok(voxel_downsample_indices(points, voxel)?
        .into_iter()
        .map(|i| points[i])
        .collect())
}

/// Indices of the points [`voxel_downsample`] keeps, in output order.
pub fn voxel_downsample_indices(points: &[Point3], voxel: f64) -> Result<Vec<usize>> {
    if !(voxel.is_finite() && voxel > 0.0) {
        return Err(PcamError::InvalidOption {
            name: "voxel",
            reason: format!("the voxel size must be finite and > 0, got {voxel}"),
        });
    }
    let mut seen: HashSet<[i64; 3]> = HashSet::with_capacity(points.len() / 4 + 1);
    let mut kept = Vec::new();
    for (i, p) in points.iter().enumerate() {
        let scaled = [p[0] / voxel, p[1] / voxel, p[2] / voxel];
        // A finite point whose voxel index leaves i64 would share a saturated edge voxel with
        // every other such point: the voxel is too fine for these coordinates.
        if let Some(a) = (0..3).find(|&a| p[a].is_finite() && !(scaled[a].abs() < 9.0e18)) {
            return Err(PcamError::InvalidOption {
                name: "voxel",
                reason: format!(
                    "the voxel {voxel:e} is too fine for coordinates as large as {:e}: their voxel indices overflow (a voxel above {:e})",
                    p[a].abs(),
                    p[a].abs() / 9.0e18
                ),
            });
        }
        // `as` saturates for non-finite values: no panic, just a shared edge voxel.
        let key = scaled.map(|x| x.floor() as i64);
        if seen.insert(key) {
            kept.push(i);
        }
    }
    Ok(kept)
}

/// Indices of a seeded random permutation of `0..len`, truncated to `n` (all of them, still
/// permuted, when `n >= len`). `n == 0` means "keep everything" and returns `0..len` in order.
pub fn random_sample_indices(len: usize, n: usize, seed: u64) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..len).collect();
    if n == 0 {
        return idx;
    }
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    idx.shuffle(&mut rng);
    idx.truncate(n);
    idx
}

/// Seeded random subset of `n` points (see [`random_sample_indices`] for the conventions).
pub fn random_sample(points: &[Point3], n: usize, seed: u64) -> Vec<Point3> {
    random_sample_indices(points.len(), n, seed)
        .into_iter()
        .map(|i| points[i])
        .collect()
}

/// Mean of the points; `[0, 0, 0]` for an empty cloud.
pub fn centroid(points: &[Point3]) -> [f64; 3] {
    if points.is_empty() {
        return [0.0; 3];
    }
    let mut s = [0.0f64; 3];
    for p in points {
        s[0] += p[0];
        s[1] += p[1];
        s[2] += p[2];
    }
    let n = points.len() as f64;
    [s[0] / n, s[1] / n, s[2] / n]
}

/// Length of the diagonal of the axis-aligned bounding box; 0 for an empty cloud.
pub fn bounding_extent(points: &[Point3]) -> f64 {
    let Some(first) = points.first() else {
        return 0.0;
    };
    let mut lo = *first;
    let mut hi = *first;
    for p in points {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let d = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
}

/// Per-point unit normals: the eigenvector of the smallest eigenvalue of the covariance of the
/// `num_neighbors` nearest neighbours (the point itself included). Orientation is deterministic:
/// the first non-zero component among (z, y, x) is made positive. Points with fewer than 3
/// neighbours available, or a zero covariance, get `[0, 0, 1]`.
pub fn estimate_normals(points: &[Point3], num_neighbors: usize) -> Vec<[f64; 3]> {
    let Ok(index) = PointIndex::new(points) else {
        return vec![[0.0, 0.0, 1.0]; points.len()];
    };
    estimate_normals_with_index(points, &index, num_neighbors)
}

/// [`estimate_normals`] with the cloud's index already built (`index` must index `points`).
pub(crate) fn estimate_normals_with_index(
    points: &[Point3],
    index: &PointIndex,
    num_neighbors: usize,
) -> Vec<[f64; 3]> {
    let k = num_neighbors.min(points.len());
    if k < 3 {
        return vec![[0.0, 0.0, 1.0]; points.len()];
    }
    points
        .par_iter()
        .map(|q| normal_from_neighbours(points, &index.knn(q, k)))
        .collect()
}

pub(crate) fn normal_from_neighbours(points: &[Point3], nn: &[(usize, f64)]) -> [f64; 3] {
    let n = nn.len() as f64;
    let mut mean = Vector3::zeros();
    for &(j, _) in nn {
        mean += Vector3::from(points[j]);
    }
    mean /= n;
    let mut cov = Matrix3::zeros();
    for &(j, _) in nn {
        let d = Vector3::from(points[j]) - mean;
        cov += d * d.transpose();
    }
    cov /= n;
    if cov.iter().any(|v| !v.is_finite()) || cov.abs().max() <= 0.0 {
        return [0.0, 0.0, 1.0];
    }
    let eig = SymmetricEigen::new(cov);
    let mut imin = 0;
    for i in 1..3 {
        if eig.eigenvalues[i] < eig.eigenvalues[imin] {
            imin = i;
        }
    }
    let mut v: Vector3<f64> = eig.eigenvectors.column(imin).into_owned();
    let norm = v.norm();
    if norm <= 0.0 || !norm.is_finite() {
        return [0.0, 0.0, 1.0];
    }
    v /= norm;
    orient(&mut v);
    [v[0], v[1], v[2]]
}

/// Flip `v` so that its first non-zero component among (z, y, x) is positive.
fn orient(v: &mut Vector3<f64>) {
    for k in [2, 1, 0] {
        if v[k] != 0.0 {
            if v[k] < 0.0 {
                *v = -*v;
            }
            return;
        }
    }
}

/// A k-d tree over a cloud, answering nearest-neighbour queries with squared distances.
pub(crate) struct PointIndex {
    tree: ImmutableKdTree<f64, 3>,
    len: usize,
}

impl PointIndex {
    /// Builds the tree; errors on an empty cloud or one too large for u32 indices.
    pub(crate) fn new(points: &[Point3]) -> Result<Self> {
        if points.is_empty() {
            return Err(PcamError::EmptyCloud { which: "search" });
        }
        let tree = ImmutableKdTree::<f64, 3>::new_from_slice(points).map_err(|_| {
            PcamError::TooManyPoints {
                which: "search",
                num_points: points.len(),
                limit: u32::MAX as usize,
            }
        })?;
        Ok(PointIndex {
            tree,
            len: points.len(),
        })
    }

    /// The nearest point if it lies within `sqrt(max_d2)` (inclusive): (index, squared
    /// distance). The bound prunes the search: 2-3x faster than an unbounded query where
    /// many points have nothing near (ICP, fitness).
    pub(crate) fn nearest_within(&self, q: &Point3, max_d2: f64) -> Option<(usize, f64)> {
        self.tree
            .query(q)
            .nearest_n::<SquaredEuclidean<f64>>(NonZeroUsize::MIN)
            .within(max_d2)
            .execute()
            .first()
            .map(|r| (r.item as usize, r.distance))
    }

    /// [`PointIndex::nearest_within`] given a candidate: `hint` (squared distance `hint_d2` from
    /// `q`) bounds the search, so that a query near its last answer (ICP's next iteration) prunes
    /// most of the tree. The answer is the same: the nearest point within `max_d2`.
    pub(crate) fn nearest_within_hinted(
        &self,
        q: &Point3,
        max_d2: f64,
        hint_d2: f64,
    ) -> Option<(usize, f64)> {
        if hint_d2 <= max_d2 {
            // A hair wider than the hint, so that rounding never drops the hinted point.
            let bound = (hint_d2 * (1.0 + 1e-9)).min(max_d2);
            if let Some(found) = self.nearest_within(q, bound) {
                return Some(found);
            }
        }
        self.nearest_within(q, max_d2)
    }

    /// The `k` nearest points within `sqrt(max_d2)` (inclusive), closest first: (index, squared
    /// distance). The same as [`PointIndex::knn`] cut at the bound, and faster for a large `k`:
    /// the bound prunes the search (FPFH's 100 neighbours: 3x).
    pub(crate) fn knn_within(&self, q: &Point3, k: usize, max_d2: f64) -> Vec<(usize, f64)> {
        let Some(k) = NonZeroUsize::new(k.min(self.len)) else {
            return Vec::new();
        };
        self.tree
            .query(q)
            .nearest_n::<SquaredEuclidean<f64>>(k)
            .within(max_d2)
            .execute()
            .into_iter()
            .map(|r| (r.item as usize, r.distance))
            .collect()
    }

    /// The `k` nearest points, closest first: (index, squared distance).
    pub(crate) fn knn(&self, q: &Point3, k: usize) -> Vec<(usize, f64)> {
        let Some(k) = NonZeroUsize::new(k.min(self.len)) else {
            return Vec::new();
        };
        self.tree
            .query(q)
            .nearest_n::<SquaredEuclidean<f64>>(k)
            .execute()
            .into_iter()
            .map(|r| (r.item as usize, r.distance))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn a_voxel_too_fine_for_the_coordinates_is_an_error() {
        let pts = vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]];
        let err = voxel_downsample(&pts, 1e-30).unwrap_err().to_string();
        assert!(err.contains("too fine"), "{err}");
        assert_eq!(voxel_downsample(&pts, 1e-12).unwrap().len(), 2);
    }

    #[test]
    fn voxel_keeps_first_point_per_voxel_in_order() {
        let pts = vec![
            [0.01, 0.01, 0.01],
            [0.5, 0.5, 0.5],
            [0.02, 0.03, 0.04], // same voxel as 0
            [-0.01, 0.0, 0.0],  // negative side: voxel -1
            [0.55, 0.52, 0.58], // same voxel as 1
            [1.0, 0.0, 0.0],    // boundary: floor(1.0/0.1)=10
        ];
        let out = voxel_downsample(&pts, 0.1).unwrap();
        assert_eq!(out, vec![pts[0], pts[1], pts[3], pts[5]]);
        let out = voxel_downsample(&pts, 1.0).unwrap();
        assert_eq!(out, vec![pts[0], pts[3], pts[5]]);
    }

    #[test]
    fn voxel_rejects_bad_sizes() {
        for v in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(
                matches!(
                    voxel_downsample(&[[0.0; 3]], v),
                    Err(PcamError::InvalidOption { .. })
                ),
                "voxel {v}"
            );
        }
        assert!(voxel_downsample(&[], 0.1).unwrap().is_empty());
    }

    #[test]
    fn random_sample_conventions() {
        let pts: Vec<Point3> = (0..100).map(|i| [i as f64, 0.0, 0.0]).collect();
        assert_eq!(random_sample(&pts, 0, 5), pts);
        let a = random_sample(&pts, 10, 5);
        let b = random_sample(&pts, 10, 5);
        assert_eq!(a, b);
        assert_eq!(a.len(), 10);
        assert_ne!(a, random_sample(&pts, 10, 6));
        let all = random_sample(&pts, 1000, 5);
        assert_eq!(all.len(), 100);
        assert_ne!(all, pts, "permuted");
        let mut sorted = all.clone();
        sorted.sort_by(|x, y| x[0].total_cmp(&y[0]));
        assert_eq!(sorted, pts);
        // The first n of a larger draw with the same seed are the same points.
        assert_eq!(&all[..10], &a[..]);
    }

    #[test]
    fn stats() {
        let pts = vec![[0.0, 0.0, 0.0], [1.0, 2.0, 2.0], [0.5, 1.0, 1.0]];
        assert_eq!(centroid(&pts), [0.5, 1.0, 1.0]);
        assert!((bounding_extent(&pts) - 3.0).abs() < 1e-15);
        assert_eq!(centroid(&[]), [0.0; 3]);
        assert_eq!(bounding_extent(&[]), 0.0);
    }

    #[test]
    fn normals_of_a_tilted_plane() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
        let n = Vector3::new(0.3, -0.4, 1.0).normalize();
        let u = n.cross(&Vector3::x()).normalize();
        let v = n.cross(&u);
        let pts: Vec<Point3> = (0..500)
            .map(|_| {
                let p = u * rng.random_range(-1.0..1.0) + v * rng.random_range(-1.0..1.0);
                [p[0], p[1], p[2]]
            })
            .collect();
        let normals = estimate_normals(&pts, 30);
        assert_eq!(normals.len(), pts.len());
        for m in &normals {
            let m = Vector3::from(*m);
            assert!((m.norm() - 1.0).abs() < 1e-12, "{m:?}");
            assert!(m.dot(&n) > 1.0 - 1e-9, "{m:?}");
        }
        assert_eq!(estimate_normals(&pts[..2], 30), vec![[0.0, 0.0, 1.0]; 2]);
    }

    #[test]
    fn index_matches_brute_force() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(2);
        let pts: Vec<Point3> = (0..300)
            .map(|_| [rng.random(), rng.random(), rng.random()])
            .collect();
        let idx = PointIndex::new(&pts).unwrap();
        for trial in 0..50 {
            let q: Point3 = [rng.random(), rng.random(), rng.random()];
            let d2 = |p: &Point3| (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>();
            let best = (0..pts.len())
                .min_by(|&a, &b| d2(&pts[a]).total_cmp(&d2(&pts[b])))
                .unwrap();
            let (i, d) = idx.knn(&q, 1)[0];
            assert_eq!(i, best, "query {trial}");
            assert!((d - d2(&pts[best])).abs() < 1e-15, "query {trial}");
            let r2 = d2(&pts[best]);
            assert_eq!(idx.nearest_within(&q, r2), Some((best, d)), "query {trial}");
            assert_eq!(idx.nearest_within(&q, r2 * 0.999), None, "query {trial}");
            let k = idx.knn(&q, 5);
            assert_eq!(k.len(), 5, "query {trial}");
            assert_eq!(k[0].0, best, "query {trial}");
            assert!(k.windows(2).all(|w| w[0].1 <= w[1].1), "query {trial}");
            // The bounded k nearest: the k nearest cut at the bound, inclusive.
            let bound = idx.knn(&q, 12)[7].1;
            let mut cut = idx.knn(&q, 30);
            cut.retain(|&(_, d2)| d2 <= bound);
            assert_eq!(idx.knn_within(&q, 30, bound), cut, "query {trial}");
            assert_eq!(idx.knn_within(&q, 3, bound), cut[..3], "query {trial}");
        }
        assert!(PointIndex::new(&[]).is_err());
    }

    #[test]
    fn a_hinted_query_answers_as_the_bounded_one() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        let pts: Vec<Point3> = (0..400)
            .map(|_| [rng.random(), rng.random(), rng.random()])
            .collect();
        let idx = PointIndex::new(&pts).unwrap();
        let max_d2 = 0.01;
        let (mut near_hints, mut far_hints) = (0, 0);
        for trial in 0..300 {
            let q: Point3 = [rng.random(), rng.random(), rng.random()];
            let expected = idx.nearest_within(&q, max_d2);
            // Any point as the hint: the nearest itself, a neighbour, or one out of range.
            let hint = rng.random_range(0..pts.len());
            let hint = match rng.random_range(0..3) {
                0 => expected.map_or(hint, |(j, _)| j),
                1 => idx.knn(&q, 4)[3].0,
                _ => hint,
            };
            let hint_d2: f64 = (0..3).map(|k| (pts[hint][k] - q[k]).powi(2)).sum();
            if hint_d2 <= max_d2 {
                near_hints += 1;
            } else {
                far_hints += 1;
            }
            assert_eq!(
                idx.nearest_within_hinted(&q, max_d2, hint_d2),
                expected,
                "query {trial}"
            );
        }
        assert!(
            near_hints > 30 && far_hints > 30,
            "{near_hints} {far_hints}"
        );
    }
}
