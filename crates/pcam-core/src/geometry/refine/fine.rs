//! The fine stage: point-to-plane ICP on the input clouds (the source sampled), at distances that
//! halve from the search's ICP distance down to a few times the input's own point spacing, with a
//! Geman–McClure kernel; then the pose's uncertainty at that resolution.
//!
//! The search finds the basin on voxelised clouds; this stage only descends into it. It refuses
//! (and keeps the starting pose, with the reason) when the geometry leaves a direction of motion
//! unconstrained (a plane, a corridor), when too few points match at a level, or when the pose
//! runs off further than the starting distance allows.
//!
//! Parametrisation of every 6-vector and 6×6 matrix here, as Open3D's: `(ωx, ωy, ωz, tx, ty, tz)`,
//! a small motion `p ↦ p + ω × p + t` applied on the left, in the target frame.

use nalgebra::{
    Isometry3, Matrix3, Matrix6, Rotation3, SymmetricEigen, Translation3, Vector3, Vector6,
};
use rayon::prelude::*;

use super::parallel::CHUNK;
use crate::geometry::metrics::{RegistrationQuality, quality_from_sums, transform_points};
use crate::geometry::sampling::{PointIndex, normal_from_neighbours};
use crate::geometry::{Point3, squared_distance};

/// Neighbours of a target point's normal (Open3D's customary `max_nn`).
pub const FINE_NORMAL_NEIGHBORS: usize = 30;
/// The last level's distance, in input point spacings: at 1 (2 before 2026-12-24) the median TE
/// against FPFH + RANSAC + ICP's fell from 0.95x to 0.72x on 3DMatch and from 1.55x to 0.38x on
/// the car pair, at the same successes (BENCHMARKS.md, "The fine stage down to the input's
/// spacing").
pub const FINE_END_SPACINGS: f64 = 1.0;
/// At most this many source points take part (a seeded sample of the input).
pub const FINE_SOURCE_POINTS: usize = 8000;
/// Gauss–Newton updates per level, at most.
const LEVEL_ITERATIONS: usize = 15;
/// At most this many levels (distances halving).
const MAX_LEVELS: usize = 8;
/// A level stops when an update turns less than this (radians) and moves less than this share of
/// the level's distance.
const STOP_ROTATION: f64 = 1e-5;
const STOP_TRANSLATION_RATIO: f64 = 1e-4;
/// Fewer correspondences than this at a level: the stage refuses.
pub const MIN_FINE_CORRESPONDENCES: usize = 50;
/// The smallest eigenvalue of the normalised point-to-plane Hessian (rotations in units of the
/// inliers' RMS radius) over the largest, below which a direction is unconstrained.
pub const MIN_CONSTRAINT_RATIO: f64 = 2e-3;

/// One level of the fine stage.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct FineLevel {
    /// Maximum correspondence distance of the level.
    pub max_distance: f64,
    /// Gauss–Newton updates applied.
    pub iterations: usize,
    /// Correspondences at the level's last update.
    pub correspondences: usize,
}

/// What the fine stage did.
#[derive(Clone, Debug)]
pub struct FineResult {
    /// The refined pose, or the starting pose when the stage refused (`warnings` says why).
    pub target_from_source: Isometry3<f64>,
    /// Whether the refined pose was kept.
    pub applied: bool,
    /// The ICP levels run, coarse to fine.
    pub levels: Vec<FineLevel>,
    /// `σ² (JᵀJ)⁻¹` of the point-to-plane residuals at the last level (`None` when singular).
    pub covariance: Option<Matrix6<f64>>,
    /// σ: the standard deviation of the last level's point-to-plane residuals.
    pub residual_std: f64,
    /// Residuals behind `covariance` (inliers of the last level).
    pub num_residuals: usize,
    /// The normalised Hessian's smallest eigenvalue over its largest (1: every direction as well
    /// constrained; 0: a direction free).
    pub constraint_ratio: f64,
    /// Why the refined pose was not kept.
    pub warnings: Vec<String>,
}

/// Target normals computed on first use: a fine cloud can be large, and only the points that a
/// source point matches need one.
struct LazyNormals {
    normals: Vec<[f64; 3]>,
    known: Vec<bool>,
}

impl LazyNormals {
    fn new(len: usize) -> Self {
        LazyNormals {
            normals: vec![[0.0; 3]; len],
            known: vec![false; len],
        }
    }

    fn ensure(&mut self, target: &[Point3], index: &PointIndex, wanted: &[(usize, usize)]) {
        let mut missing: Vec<usize> = wanted
            .iter()
            .map(|&(_, j)| j)
            .filter(|&j| !self.known[j])
            .collect();
        missing.sort_unstable();
        missing.dedup();
        let k = FINE_NORMAL_NEIGHBORS.min(target.len());
        let found: Vec<[f64; 3]> = missing
            .par_iter()
            .map(|&j| normal_from_neighbours(target, &index.knn(&target[j], k)))
            .collect();
        for (j, n) in missing.into_iter().zip(found) {
            self.normals[j] = n;
            self.known[j] = true;
        }
    }
}

/// Nearest target point of each moved source point within `max_distance`, the last match (where
/// given) bounding the search: `(source, target)` pairs in source order.
fn matches(
    moved: &[Point3],
    target: &[Point3],
    index: &PointIndex,
    previous: &[u32],
    max_distance: f64,
) -> Vec<(usize, usize)> {
    let max_d2 = max_distance * max_distance;
    let parts: Vec<Vec<(usize, usize)>> = moved
        .par_chunks(CHUNK)
        .enumerate()
        .map(|(c, chunk)| {
            let mut out = Vec::with_capacity(chunk.len());
            for (k, p) in chunk.iter().enumerate() {
                let i = c * CHUNK + k;
                let found = match previous.get(i) {
                    Some(&j) if j != u32::MAX => {
                        let hint_d2 = squared_distance(p, &target[j as usize]);
                        index.nearest_within_hinted(p, max_d2, hint_d2)
                    }
                    _ => index.nearest_within(p, max_d2),
                };
                if let Some((j, _)) = found {
                    out.push((i, j));
                }
            }
            out
        })
        .collect();
    parts.concat()
}

/// The point-to-plane residual of a pair and its Jacobian row (Open3D's order).
#[inline]
fn residual_row(s: &Point3, q: &Point3, n: &[f64; 3]) -> (f64, Vector6<f64>) {
    let s = Vector3::from(*s);
    let n = Vector3::from(*n);
    let r = (s - Vector3::from(*q)).dot(&n);
    let c = s.cross(&n);
    (r, Vector6::new(c[0], c[1], c[2], n[0], n[1], n[2]))
}

/// `Σ w jjᵀ`, `Σ w j r`, over fixed chunks in order (thread-count independent); `kernel`
/// `Some(c)`: Geman–McClure weights `c⁴ / (c² + r²)²`, else 1.
fn normal_equations(
    moved: &[Point3],
    target: &[Point3],
    normals: &[[f64; 3]],
    corr: &[(usize, usize)],
    kernel: Option<f64>,
) -> (Matrix6<f64>, Vector6<f64>, f64) {
    let parts: Vec<(Matrix6<f64>, Vector6<f64>, f64)> = corr
        .par_chunks(CHUNK)
        .map(|chunk| {
            let mut h = Matrix6::zeros();
            let mut g = Vector6::zeros();
            let mut rr = 0.0;
            for &(i, j) in chunk {
                let (r, row) = residual_row(&moved[i], &target[j], &normals[j]);
                let w = match kernel {
                    Some(c) => {
                        let c2 = c * c;
                        (c2 / (c2 + r * r)).powi(2)
                    }
                    None => 1.0,
                };
                h += w * row * row.transpose();
                g += w * r * row;
                rr += r * r;
            }
            (h, g, rr)
        })
        .collect();
    let mut out = (Matrix6::zeros(), Vector6::zeros(), 0.0);
    for (h, g, rr) in parts {
        out.0 += h;
        out.1 += g;
        out.2 += rr;
    }
    out
}

/// The left update `exp(ω) · + t` of a 6-vector.
fn update_from(x: &Vector6<f64>) -> Isometry3<f64> {
    let rotation = Rotation3::new(Vector3::new(x[0], x[1], x[2]));
    Isometry3::from_parts(
        Translation3::new(x[3], x[4], x[5]),
        nalgebra::UnitQuaternion::from_rotation_matrix(&rotation),
    )
}

/// The normalised Hessian's eigenvalue ratio about the inliers' centroid (so that it does not
/// depend on where the origin lies), rotations in units of their RMS radius; and a word on the
/// weakest direction.
fn constraint(
    moved: &[Point3],
    normals: &[[f64; 3]],
    corr: &[(usize, usize)],
) -> (f64, &'static str) {
    let n = corr.len() as f64;
    let mut centre = Vector3::zeros();
    for &(i, _) in corr {
        centre += Vector3::from(moved[i]);
    }
    centre /= n;
    let mut radius2 = 0.0;
    for &(i, _) in corr {
        radius2 += (Vector3::from(moved[i]) - centre).norm_squared();
    }
    let radius = (radius2 / n).sqrt().max(f64::MIN_POSITIVE);
    let mut h = Matrix6::zeros();
    for &(i, j) in corr {
        let s = (Vector3::from(moved[i]) - centre) / radius;
        let nv = Vector3::from(normals[j]);
        let c = s.cross(&nv);
        let row = Vector6::new(c[0], c[1], c[2], nv[0], nv[1], nv[2]);
        h += row * row.transpose();
    }
    h /= n;
    let eig = SymmetricEigen::new(h);
    let (mut lo, mut hi) = (0, 0);
    for k in 1..6 {
        if eig.eigenvalues[k] < eig.eigenvalues[lo] {
            lo = k;
        }
        if eig.eigenvalues[k] > eig.eigenvalues[hi] {
            hi = k;
        }
    }
    let ratio = if eig.eigenvalues[hi] > 0.0 {
        (eig.eigenvalues[lo] / eig.eigenvalues[hi]).max(0.0)
    } else {
        0.0
    };
    let v = eig.eigenvectors.column(lo);
    let rot = v.rows(0, 3).norm_squared();
    (
        ratio,
        if rot > 0.5 {
            "a rotation"
        } else {
            "a translation"
        },
    )
}

/// A halving that lands less than this factor above the end distance goes to the end instead:
/// a level at 1.02 of the last one (0.1145 then 0.1122 on a BALM sweep) only repeats it.
const LAST_LEVEL_MERGE: f64 = 1.25;

/// The distances of the fine levels: halving from `start_distance` (at least `end_distance`)
/// down to `end_distance`, at most [`MAX_LEVELS`] of them.
fn level_distances(start_distance: f64, end_distance: f64) -> Vec<f64> {
    let mut distances = Vec::new();
    let mut d = start_distance.max(end_distance);
    loop {
        distances.push(d);
        if d <= end_distance || distances.len() == MAX_LEVELS {
            break;
        }
        d = if d / 2.0 < LAST_LEVEL_MERGE * end_distance {
            end_distance
        } else {
            d / 2.0
        };
    }
    distances
}

impl FineResult {
    /// The fine stage declined: `init` kept, with the levels run so far and the reason.
    fn refused(init: &Isometry3<f64>, levels: Vec<FineLevel>, reason: String) -> Self {
        FineResult {
            target_from_source: *init,
            applied: false,
            levels,
            covariance: None,
            residual_std: 0.0,
            num_residuals: 0,
            constraint_ratio: 0.0,
            warnings: vec![reason],
        }
    }
}

/// The fine stage from `init`: point-to-plane ICP on `source` (already sampled) against the
/// indexed `target`, at distances halving from `start_distance` to `end_distance`.
pub(crate) fn fine_icp(
    source: &[Point3],
    target: &[Point3],
    index: &PointIndex,
    init: &Isometry3<f64>,
    start_distance: f64,
    end_distance: f64,
) -> FineResult {
    let distances = level_distances(start_distance, end_distance);
    let refuse = |levels: Vec<FineLevel>, reason: String| FineResult::refused(init, levels, reason);
    let mut normals = LazyNormals::new(target.len());
    let mut pose = *init;
    let mut last = vec![u32::MAX; source.len()];
    let mut levels = Vec::with_capacity(distances.len());
    for &d in &distances {
        let mut level = FineLevel {
            max_distance: d,
            iterations: 0,
            correspondences: 0,
        };
        for _ in 0..LEVEL_ITERATIONS {
            let moved = transform_points(&pose, source);
            let corr = matches(&moved, target, index, &last, d);
            level.correspondences = corr.len();
            if corr.len() < MIN_FINE_CORRESPONDENCES {
                levels.push(level);
                return refuse(
                    levels,
                    format!(
                        "fine refinement skipped: only {} source points lie within {d:.4} of the target (at least {MIN_FINE_CORRESPONDENCES} needed); the coarse pose is kept",
                        corr.len()
                    ),
                );
            }
            last.fill(u32::MAX);
            for &(i, j) in &corr {
                last[i] = j as u32;
            }
            normals.ensure(target, index, &corr);
            let (h, g, _) =
                normal_equations(&moved, target, &normals.normals, &corr, Some(d / 2.0));
            let Some(chol) = h.cholesky() else { break };
            let x = chol.solve(&(-g));
            if x.iter().any(|v| !v.is_finite()) {
                break;
            }
            pose = update_from(&x) * pose;
            level.iterations += 1;
            let turn = Vector3::new(x[0], x[1], x[2]).norm();
            let shift = Vector3::new(x[3], x[4], x[5]).norm();
            if turn < STOP_ROTATION && shift < STOP_TRANSLATION_RATIO * d {
                break;
            }
        }
        levels.push(level);
    }

    // The uncertainty and the checks, on the last level's unweighted inliers.
    let moved = transform_points(&pose, source);
    let corr = matches(&moved, target, index, &last, end_distance);
    if corr.len() < MIN_FINE_CORRESPONDENCES {
        return refuse(
            levels,
            format!(
                "fine refinement skipped: only {} source points lie within {end_distance:.4} of the target at the end (at least {MIN_FINE_CORRESPONDENCES} needed); the coarse pose is kept",
                corr.len()
            ),
        );
    }
    normals.ensure(target, index, &corr);
    let (ratio, weakest) = constraint(&moved, &normals.normals, &corr);
    if ratio < MIN_CONSTRAINT_RATIO {
        let mut out = refuse(
            levels,
            format!(
                "fine refinement skipped: the geometry barely constrains {weakest} (constraint ratio {ratio:.1e}, below {MIN_CONSTRAINT_RATIO:.0e}: a plane, a corridor or a surface of revolution); the coarse pose is kept"
            ),
        );
        out.constraint_ratio = ratio;
        return out;
    }
    let init_moved = transform_points(init, source);
    let drift = corr
        .iter()
        .map(|&(i, _)| squared_distance(&moved[i], &init_moved[i]))
        .sum::<f64>()
        / corr.len() as f64;
    if drift.sqrt() > 2.0 * start_distance {
        return refuse(
            levels,
            format!(
                "fine refinement skipped: it moved the points {:.4} on average, beyond twice the coarse ICP distance {start_distance:.4}; the coarse pose is kept",
                drift.sqrt()
            ),
        );
    }
    let (h, _, rr) = normal_equations(&moved, target, &normals.normals, &corr, None);
    let dof = corr.len().saturating_sub(6).max(1) as f64;
    let sigma2 = rr / dof;
    let covariance = h.try_inverse().map(|inv| inv * sigma2);
    FineResult {
        target_from_source: pose,
        applied: true,
        levels,
        covariance,
        residual_std: sigma2.sqrt(),
        num_residuals: corr.len(),
        constraint_ratio: ratio,
        warnings: Vec::new(),
    }
}

/// Standard deviations of the pose from a covariance in Open3D's order: the rotation's about each
/// axis (degrees), and the translation vector's (the `t` of the 4×4, whose uncertainty also takes
/// the rotation's about the origin: `δt = δθ × t + δt₀`).
pub fn pose_std(
    covariance: &Matrix6<f64>,
    target_from_source: &Isometry3<f64>,
) -> ([f64; 3], [f64; 3]) {
    let t = target_from_source.translation.vector;
    // t' = exp(ω) t + τ  ⇒  ∂t'/∂(ω, τ) = [−[t]×, I].
    let mut a = nalgebra::Matrix3x6::zeros();
    let skew = Matrix3::new(0.0, -t.z, t.y, t.z, 0.0, -t.x, -t.y, t.x, 0.0);
    a.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-skew));
    a.fixed_view_mut::<3, 3>(0, 3)
        .copy_from(&Matrix3::identity());
    let ct = a * covariance * a.transpose();
    let rot = [0, 1, 2].map(|k| covariance[(k, k)].max(0.0).sqrt().to_degrees());
    let tra = [0, 1, 2].map(|k| ct[(k, k)].max(0.0).sqrt());
    (rot, tra)
}

/// Open3D's `evaluate_registration` and `get_information_matrix_from_point_clouds` of `source`
/// moved by `target_from_source` against `target`, at `max_distance`: the quality and the 6×6
/// information matrix (order ωx, ωy, ωz, tx, ty, tz), from the same correspondences.
pub fn information_matrix(
    source: &[Point3],
    target: &[Point3],
    target_from_source: &Isometry3<f64>,
    max_distance: f64,
) -> crate::error::Result<(RegistrationQuality, Matrix6<f64>)> {
    crate::geometry::metrics::check_max_distance(max_distance)?;
    if target.is_empty() {
        return Err(crate::error::PcamError::EmptyCloud { which: "target" });
    }
    let index = PointIndex::new(target)?;
    Ok(quality_and_information(
        source,
        target,
        &index,
        target_from_source,
        max_distance,
    ))
}

/// Open3D's `evaluate_registration` and `get_information_matrix_from_point_clouds` in one pass:
/// each moved source point's nearest target point within `max_distance` is a correspondence;
/// the information matrix sums, over the correspondences' target points `q`, `GᵀG` with
/// `G = [−[q]×  I]` (Open3D's order, rotation first).
pub(crate) fn quality_and_information(
    source: &[Point3],
    target: &[Point3],
    index: &PointIndex,
    target_from_source: &Isometry3<f64>,
    max_distance: f64,
) -> (RegistrationQuality, Matrix6<f64>) {
    let max_d2 = max_distance * max_distance;
    let parts: Vec<(usize, f64, Matrix6<f64>)> = source
        .par_chunks(CHUNK)
        .map(|chunk| {
            let mut count = 0;
            let mut sum = 0.0;
            // The sums of the target points' coordinates and products: GᵀG is linear in them.
            let mut s = Vector3::zeros();
            let mut ss = Matrix3::zeros();
            for p in chunk {
                let q = crate::geometry::metrics::transform_point(target_from_source, p);
                if let Some((j, d2)) = index.nearest_within(&q, max_d2) {
                    count += 1;
                    sum += d2;
                    let t = Vector3::from(target[j]);
                    s += t;
                    ss += t * t.transpose();
                }
            }
            (count, sum, information_from_moments(count, &s, &ss))
        })
        .collect();
    let mut count = 0;
    let mut sum = 0.0;
    let mut info = Matrix6::zeros();
    for (c, d, m) in parts {
        count += c;
        sum += d;
        info += m;
    }
    (quality_from_sums(count, sum, source.len()), info)
}

/// `Σ GᵀG` over `count` points with `Σ q = s` and `Σ q qᵀ = ss`, `G = [−[q]×  I]`:
/// `[[tr(ss) I − ss, [s]×], [[s]×ᵀ, count I]]`.
fn information_from_moments(count: usize, s: &Vector3<f64>, ss: &Matrix3<f64>) -> Matrix6<f64> {
    let mut m = Matrix6::zeros();
    let rr = Matrix3::identity() * ss.trace() - ss;
    let skew = Matrix3::new(0.0, -s.z, s.y, s.z, 0.0, -s.x, -s.y, s.x, 0.0);
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&rr);
    m.fixed_view_mut::<3, 3>(0, 3).copy_from(&skew);
    m.fixed_view_mut::<3, 3>(3, 0).copy_from(&skew.transpose());
    m.fixed_view_mut::<3, 3>(3, 3)
        .copy_from(&(Matrix3::identity() * count as f64));
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::metrics::transform_point;
    use crate::geometry::refine::tests::{motion, pose_errors};
    use rand::{Rng, SeedableRng};

    /// Two samplings of a smooth, asymmetric surface (every direction constrained), the second
    /// moved by `gt`, with uniform noise of `noise` on the target.
    fn pair(gt: &Isometry3<f64>, noise: f64) -> (Vec<Point3>, Vec<Point3>) {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        let mut surface = |n: usize| -> Vec<Point3> {
            (0..n)
                .map(|_| {
                    let x: f64 = rng.random_range(-1.0..1.0);
                    let y: f64 = rng.random_range(-1.0..1.0);
                    [
                        x,
                        y,
                        0.4 * (2.5 * x).sin() * (2.0 * y).cos() + 0.3 * x * x - 0.2 * x * y,
                    ]
                })
                .collect()
        };
        let source = surface(6000);
        let target: Vec<Point3> = surface(20000)
            .iter()
            .map(|p| transform_point(gt, p))
            .collect();
        let mut rng = rand_pcg::Pcg64::seed_from_u64(8);
        let target = target
            .into_iter()
            .map(|q| q.map(|v| v + noise * (rng.random::<f64>() - 0.5)))
            .collect();
        (source, target)
    }

    #[test]
    fn the_levels_halve_to_the_end_without_a_near_repeat() {
        assert_eq!(level_distances(0.2, 0.03), [0.2, 0.1, 0.05, 0.03]);
        assert_eq!(level_distances(0.4, 0.11), [0.4, 0.2, 0.11]);
        assert_eq!(level_distances(0.01, 0.03), [0.03]);
        assert_eq!(level_distances(1e6, 1e-6).len(), MAX_LEVELS);
    }

    #[test]
    fn fine_icp_descends_to_the_surface_from_a_coarse_pose() {
        let gt = motion(20.0, [0.2, 1.0, -0.3], [0.3, -0.1, 0.2]);
        let (source, target) = pair(&gt, 0.002);
        let index = PointIndex::new(&target).unwrap();
        // A coarse pose: 1.5° and 4 cm off, about what the search's ICP leaves on sparse voxels.
        let init = motion(1.5, [1.0, 0.0, 0.5], [0.03, 0.02, -0.015]) * gt;
        let r = fine_icp(&source, &target, &index, &init, 0.2, 0.03);
        assert!(r.applied, "{:?}", r.warnings);
        let (re0, te0) = pose_errors(&init, &gt);
        let (re, te) = pose_errors(&r.target_from_source, &gt);
        assert!(re < 0.05 && te < 1e-3, "{re}° {te} from {re0}° {te0}");
        let distances: Vec<f64> = r.levels.iter().map(|l| l.max_distance).collect();
        assert_eq!(distances, [0.2, 0.1, 0.05, 0.03]);
        // σ is the target noise's (uniform on ±0.001 per axis: about 0.00058 along a normal).
        assert!(
            (r.residual_std - 0.000577).abs() < 0.0002,
            "σ {}",
            r.residual_std
        );
        let cov = r.covariance.unwrap();
        let (rot, tra) = pose_std(&cov, &r.target_from_source);
        // The errors left are within a few standard deviations (the covariance is not absurd)...
        assert!(rot.iter().all(|&s| s > 0.0 && s < 0.05), "{rot:?}");
        assert!(tra.iter().all(|&s| s > 0.0 && s < 1e-3), "{tra:?}");
        assert!(r.constraint_ratio > MIN_CONSTRAINT_RATIO);
    }

    #[test]
    fn fine_icp_refuses_a_plane_and_too_few_points() {
        let plane: Vec<Point3> = (0..4000)
            .map(|i| [(i % 63) as f64 * 0.01, (i / 63) as f64 * 0.01, 0.0])
            .collect();
        let moved: Vec<Point3> = plane
            .iter()
            .map(|p| [p[0] + 0.003, p[1], p[2] + 0.002])
            .collect();
        let index = PointIndex::new(&plane).unwrap();
        let init = Isometry3::identity();
        let r = fine_icp(&moved, &plane, &index, &init, 0.04, 0.02);
        assert!(!r.applied);
        assert_eq!(r.target_from_source, init);
        assert!(
            r.warnings[0].contains("barely constrains"),
            "{:?}",
            r.warnings
        );
        assert!(r.constraint_ratio < MIN_CONSTRAINT_RATIO);
        // Nothing near: refused, the pose kept.
        let far: Vec<Point3> = moved.iter().map(|p| [p[0], p[1], p[2] + 10.0]).collect();
        let r = fine_icp(&far, &plane, &index, &init, 0.04, 0.02);
        assert!(
            !r.applied && r.warnings[0].contains("only 0 source points"),
            "{:?}",
            r.warnings
        );
        assert_eq!(r.target_from_source, init);
    }

    /// Open3D's loop, written out: per correspondence, `GᵀG` of the three rows of
    /// `GetInformationMatrixFromPointClouds`.
    fn information_brute_force(
        source: &[Point3],
        target: &[Point3],
        pose: &Isometry3<f64>,
        d: f64,
    ) -> Matrix6<f64> {
        let mut m = Matrix6::zeros();
        for p in source {
            let q = transform_point(pose, p);
            let best = target
                .iter()
                .map(|t| squared_distance(&q, t))
                .enumerate()
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap();
            if best.1 > d * d {
                continue;
            }
            let [x, y, z] = target[best.0];
            for g in [
                Vector6::new(0.0, z, -y, 1.0, 0.0, 0.0),
                Vector6::new(-z, 0.0, x, 0.0, 1.0, 0.0),
                Vector6::new(y, -x, 0.0, 0.0, 0.0, 1.0),
            ] {
                m += g * g.transpose();
            }
        }
        m
    }

    #[test]
    fn information_matrix_is_open3ds_sum() {
        let gt = motion(10.0, [0.0, 1.0, 0.0], [0.5, 1.0, -2.0]);
        let (source, target) = pair(&gt, 0.0);
        let (source, target) = (&source[..700], &target[..2500]);
        let index = PointIndex::new(target).unwrap();
        let (q, info) = quality_and_information(source, target, &index, &gt, 0.05);
        let brute = information_brute_force(source, target, &gt, 0.05);
        assert!(q.num_inliers > 100);
        assert_eq!(info[(3, 3)], q.num_inliers as f64);
        let scale = brute.abs().max();
        assert!(
            (info - brute).abs().max() < 1e-12 * scale,
            "{info} vs {brute}"
        );
    }

    /// The Jacobian rows against central differences of the residuals on the demo pair (two real
    /// bunny scans at their ground-truth pose), correspondences and normals held fixed.
    #[test]
    fn jacobian_matches_finite_differences_on_a_real_pair() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/demo");
        let source = crate::io::read_point_cloud(&root.join("bun000.ply")).unwrap();
        let target = crate::io::read_point_cloud(&root.join("bun045.ply")).unwrap();
        let gt = {
            let text = std::fs::read_to_string(root.join("bun000_to_bun045_gt.txt")).unwrap();
            let v: Vec<f64> = text
                .split_whitespace()
                .filter_map(|s| s.parse().ok())
                .collect();
            let m: [[f64; 4]; 4] = std::array::from_fn(|i| std::array::from_fn(|j| v[4 * i + j]));
            crate::geometry::metrics::isometry_from_matrix(&m).unwrap()
        };
        let source = crate::geometry::sampling::random_sample(&source, 300, 1);
        let index = PointIndex::new(&target).unwrap();
        let moved = transform_points(&gt, &source);
        let corr = matches(&moved, &target, &index, &[], 0.003);
        assert!(corr.len() > 100, "{} pairs", corr.len());
        let mut normals = LazyNormals::new(target.len());
        normals.ensure(&target, &index, &corr);
        let h = 1e-6;
        let mut worst: f64 = 0.0;
        for &(i, j) in &corr {
            let (_, row) = residual_row(&moved[i], &target[j], &normals.normals[j]);
            for k in 0..6 {
                let mut dx = Vector6::zeros();
                dx[k] = h;
                let plus = transform_point(&update_from(&dx), &moved[i]);
                let minus = transform_point(&update_from(&(-dx)), &moved[i]);
                let rp = residual_row(&plus, &target[j], &normals.normals[j]).0;
                let rm = residual_row(&minus, &target[j], &normals.normals[j]).0;
                worst = worst.max(((rp - rm) / (2.0 * h) - row[k]).abs());
            }
        }
        // Central differences of a function with second derivatives of the coordinates' size
        // (0.1 m): the error is O(h²) plus rounding, ~1e-9.
        assert!(worst < 1e-7, "worst |∂r numeric − analytic| {worst}");
    }
}
