//! Open3D-style ICP: point-to-point (Kabsch on the nearest-neighbour pairs) or linearised
//! point-to-plane (target normals from [`estimate_normals`]), iterated from an initial pose until
//! fitness and rmse settle; [`icp`] builds the target index itself, and `icp_with_index` reuses a
//! prebuilt one so that many starts share one tree.

use nalgebra::{Isometry3, Matrix6, Rotation3, Vector3, Vector6};
use rayon::prelude::*;

use super::parallel::CHUNK;
use crate::error::{PcamError, Result};
use crate::geometry::metrics::{
    RegistrationQuality, check_max_distance, isometry_from_parts, quality_from_sums,
    transform_points,
};
use crate::geometry::procrustes::weighted_procrustes;
use crate::geometry::sampling::{PointIndex, estimate_normals};
use crate::geometry::{Point3, squared_distance};

/// Number of neighbours used for the target normals of point-to-plane ICP.
pub const ICP_NORMAL_NEIGHBORS: usize = 30;

/// The error metric ICP minimises.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum IcpMethod {
    /// Kabsch on the nearest-neighbour pairs (Open3D `TransformationEstimationPointToPoint`).
    #[default]
    PointToPoint,
    /// Linearised point-to-plane (Open3D `TransformationEstimationPointToPlane`), with target
    /// normals from [`estimate_normals`] on [`ICP_NORMAL_NEIGHBORS`] neighbours.
    PointToPlane,
}

/// ICP settings; the defaults are Open3D's `ICPConvergenceCriteria` and the spec's KITTI distance.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IcpOptions {
    /// Maximum correspondence distance (inclusive). Default 0.6 (the KITTI `ICP: 0.6` setting).
    pub max_distance: f64,
    /// Maximum number of updates. Default 30.
    pub max_iterations: usize,
    /// Stop when |Δfitness| < this **and** |Δrmse| < `relative_rmse`. Default 1e-6.
    pub relative_fitness: f64,
    /// See `relative_fitness`. Default 1e-6.
    pub relative_rmse: f64,
    /// Default point-to-point.
    pub method: IcpMethod,
}

impl Default for IcpOptions {
    fn default() -> Self {
        IcpOptions {
            max_distance: 0.6,
            max_iterations: 30,
            relative_fitness: 1e-6,
            relative_rmse: 1e-6,
            method: IcpMethod::PointToPoint,
        }
    }
}

/// Outcome of [`icp`].
#[derive(Clone, Copy, Debug)]
pub struct IcpResult {
    /// The final pose.
    pub target_from_source: Isometry3<f64>,
    /// Share of source points with a target point within `max_distance` at the final pose.
    pub fitness: f64,
    /// RMS correspondence distance at the final pose.
    pub inlier_rmse: f64,
    /// Number of updates applied.
    pub iterations: usize,
}

/// ICP from `init`, with Open3D's loop: find correspondences, compute an update, apply it,
/// re-evaluate, and stop when both fitness and rmse change by less than the thresholds.
pub fn icp(
    source: &[Point3],
    target: &[Point3],
    init: &Isometry3<f64>,
    opts: &IcpOptions,
) -> Result<IcpResult> {
    check_icp_inputs(source, opts)?;
    if target.is_empty() {
        return Err(PcamError::EmptyCloud { which: "target" });
    }
    let index = PointIndex::new(target)?;
    let normals = match opts.method {
        IcpMethod::PointToPlane => Some(estimate_normals(target, ICP_NORMAL_NEIGHBORS)),
        IcpMethod::PointToPoint => None,
    };
    icp_loop(source, target, &index, normals.as_deref(), init, opts)
}

fn check_icp_inputs(source: &[Point3], opts: &IcpOptions) -> Result<()> {
    check_max_distance(opts.max_distance)?;
    if source.is_empty() {
        return Err(PcamError::EmptyCloud { which: "source" });
    }
    Ok(())
}

/// [`icp`] against a prebuilt target index (and target normals for point-to-plane; without
/// them the update is point-to-point), so that many starts share one tree.
pub(crate) fn icp_with_index(
    source: &[Point3],
    target: &[Point3],
    index: &PointIndex,
    normals: Option<&[[f64; 3]]>,
    init: &Isometry3<f64>,
    opts: &IcpOptions,
) -> Result<IcpResult> {
    check_icp_inputs(source, opts)?;
    icp_loop(source, target, index, normals, init, opts)
}

/// The ICP iterations on checked inputs.
fn icp_loop(
    source: &[Point3],
    target: &[Point3],
    index: &PointIndex,
    normals: Option<&[[f64; 3]]>,
    init: &Isometry3<f64>,
    opts: &IcpOptions,
) -> Result<IcpResult> {
    let normals = if opts.method == IcpMethod::PointToPlane {
        normals
    } else {
        None
    };
    let mut transformation = *init;
    let mut moved = transform_points(&transformation, source);
    let (mut corr, mut quality) = correspondences(&moved, target, index, None, opts.max_distance);
    let mut iterations = 0;
    for _ in 0..opts.max_iterations {
        let update = match normals {
            None => point_to_point_update(&moved, target, &corr),
            Some(n) => point_to_plane_update(&moved, target, n, &corr),
        };
        transformation = update * transformation;
        moved = transform_points(&transformation, source);
        let previous = quality;
        (corr, quality) = correspondences(&moved, target, index, Some(&corr), opts.max_distance);
        iterations += 1;
        if (previous.fitness - quality.fitness).abs() < opts.relative_fitness
            && (previous.inlier_rmse - quality.inlier_rmse).abs() < opts.relative_rmse
        {
            break;
        }
    }
    Ok(IcpResult {
        target_from_source: transformation,
        fitness: quality.fitness,
        inlier_rmse: quality.inlier_rmse,
        iterations,
    })
}

/// Nearest target point of each moved source point within `max_distance` (inclusive):
/// `(source index, target index)` pairs in source order, and the matching quality. The pairs of
/// the previous iteration, where given, bound each search by the distance to the last match.
fn correspondences(
    moved: &[Point3],
    target: &[Point3],
    index: &PointIndex,
    previous: Option<&[(usize, usize)]>,
    max_distance: f64,
) -> (Vec<(usize, usize)>, RegistrationQuality) {
    let max_d2 = max_distance * max_distance;
    let mut last_match = Vec::new();
    if let Some(prev) = previous {
        last_match = vec![u32::MAX; moved.len()];
        for &(i, j) in prev {
            last_match[i] = j as u32;
        }
    }
    let parts: Vec<(Vec<(usize, usize)>, f64)> = moved
        .par_chunks(CHUNK)
        .enumerate()
        .map(|(c, chunk)| {
            let mut pairs = Vec::with_capacity(chunk.len());
            let mut sum = 0.0;
            for (k, p) in chunk.iter().enumerate() {
                let i = c * CHUNK + k;
                let found = match last_match.get(i) {
                    Some(&j) if j != u32::MAX => {
                        let hint_d2 = squared_distance(p, &target[j as usize]);
                        index.nearest_within_hinted(p, max_d2, hint_d2)
                    }
                    _ => index.nearest_within(p, max_d2),
                };
                if let Some((j, d2)) = found {
                    pairs.push((i, j));
                    sum += d2;
                }
            }
            (pairs, sum)
        })
        .collect();
    let mut pairs = Vec::new();
    let mut sum = 0.0;
    for (p, s) in parts {
        pairs.extend(p);
        sum += s;
    }
    let q = quality_from_sums(pairs.len(), sum, moved.len());
    (pairs, q)
}

/// Kabsch on the pairs; identity when they do not determine a rotation.
fn point_to_point_update(
    moved: &[Point3],
    target: &[Point3],
    corr: &[(usize, usize)],
) -> Isometry3<f64> {
    if corr.len() < 3 {
        return Isometry3::identity();
    }
    let x: Vec<Point3> = corr.iter().map(|&(i, _)| moved[i]).collect();
    let y: Vec<Point3> = corr.iter().map(|&(_, j)| target[j]).collect();
    let w = vec![1.0; corr.len()];
    match weighted_procrustes(&x, &y, &w) {
        Ok(fit) => fit.isometry(),
        Err(_) => Isometry3::identity(),
    }
}

/// One Gauss–Newton step of `Σ ((R s + t − q) · n)²` linearised at the identity; identity when
/// the 6×6 system is singular.
fn point_to_plane_update(
    moved: &[Point3],
    target: &[Point3],
    normals: &[[f64; 3]],
    corr: &[(usize, usize)],
) -> Isometry3<f64> {
    if corr.is_empty() {
        return Isometry3::identity();
    }
    let parts: Vec<(Matrix6<f64>, Vector6<f64>)> = corr
        .par_chunks(CHUNK)
        .map(|chunk| {
            let mut jtj = Matrix6::zeros();
            let mut jtr = Vector6::zeros();
            for &(i, j) in chunk {
                let s = Vector3::from(moved[i]);
                let q = Vector3::from(target[j]);
                let n = Vector3::from(normals[j]);
                let r = (s - q).dot(&n);
                let c = s.cross(&n);
                let jac = Vector6::new(c[0], c[1], c[2], n[0], n[1], n[2]);
                jtj += jac * jac.transpose();
                jtr += jac * r;
            }
            (jtj, jtr)
        })
        .collect();
    let (mut jtj, mut jtr) = (Matrix6::zeros(), Vector6::zeros());
    for (a, b) in parts {
        jtj += a;
        jtr += b;
    }
    let Some(chol) = jtj.cholesky() else {
        return Isometry3::identity();
    };
    let x = chol.solve(&(-jtr));
    if x.iter().any(|v| !v.is_finite()) {
        return Isometry3::identity();
    }
    // Open3D's TransformVector6dToMatrix4d: R = Rz(γ) Ry(β) Rx(α), t = (x3, x4, x5).
    let r = Rotation3::from_axis_angle(&Vector3::z_axis(), x[2])
        * Rotation3::from_axis_angle(&Vector3::y_axis(), x[1])
        * Rotation3::from_axis_angle(&Vector3::x_axis(), x[0]);
    isometry_from_parts(r.matrix(), &Vector3::new(x[3], x[4], x[5]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::metrics::transform_point;
    use crate::geometry::refine::tests::{motion, pose_errors};
    use rand::{Rng, SeedableRng};

    /// A smooth, asymmetric height field, `n` random samples.
    fn surface(n: usize, seed: u64) -> Vec<Point3> {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let x: f64 = rng.random_range(-1.0..1.0);
                let y: f64 = rng.random_range(-1.0..1.0);
                let z = 0.4 * (2.5 * x).sin() * (2.0 * y).cos() + 0.3 * x * x - 0.2 * x * y;
                [x, y, z]
            })
            .collect()
    }

    #[test]
    fn icp_recovers_a_known_motion() {
        let gt = motion(5.0, [0.3, -0.5, 1.0], [0.05, -0.03, 0.02]);
        let source = surface(2500, 1);
        for method in [IcpMethod::PointToPoint, IcpMethod::PointToPlane] {
            // Identical sampling: exact recovery.
            let target: Vec<Point3> = source.iter().map(|p| transform_point(&gt, p)).collect();
            let opts = IcpOptions {
                max_distance: 0.3,
                max_iterations: 200,
                relative_fitness: 1e-9,
                relative_rmse: 1e-9,
                method,
            };
            let res = icp(&source, &target, &Isometry3::identity(), &opts).unwrap();
            let (re, te) = pose_errors(&res.target_from_source, &gt);
            assert!(
                re < 1e-3 && te < 1e-5,
                "{method:?}: {re} deg, {te}, {} its, rmse {}",
                res.iterations,
                res.inlier_rmse
            );
            assert!(
                (res.fitness - 1.0).abs() < 1e-12,
                "{method:?}: fitness {}",
                res.fitness
            );
            assert!(
                res.inlier_rmse < 1e-5,
                "{method:?}: rmse {}",
                res.inlier_rmse
            );
            // Different sampling of the same surface: close, not exact.
            let target: Vec<Point3> = surface(2500, 2)
                .iter()
                .map(|p| transform_point(&gt, p))
                .collect();
            let res = icp(&source, &target, &Isometry3::identity(), &opts).unwrap();
            let (re, te) = pose_errors(&res.target_from_source, &gt);
            assert!(
                re < 0.5 && te < 0.01,
                "{method:?} resampled: {re} deg, {te} ({} its)",
                res.iterations
            );
        }
    }

    #[test]
    fn icp_swapped_gives_the_inverse() {
        let gt = motion(4.0, [1.0, 0.2, 0.5], [-0.04, 0.05, 0.01]);
        let source = surface(1600, 3);
        let target: Vec<Point3> = surface(1600, 4)
            .iter()
            .map(|p| transform_point(&gt, p))
            .collect();
        for method in [IcpMethod::PointToPoint, IcpMethod::PointToPlane] {
            let opts = IcpOptions {
                max_distance: 0.3,
                max_iterations: 200,
                relative_fitness: 1e-9,
                relative_rmse: 1e-9,
                method,
            };
            let fwd = icp(&source, &target, &Isometry3::identity(), &opts).unwrap();
            let bwd = icp(&target, &source, &Isometry3::identity(), &opts).unwrap();
            let (re, te) = pose_errors(
                &(bwd.target_from_source * fwd.target_from_source),
                &Isometry3::identity(),
            );
            // Both runs carry the resampling bias (about 0.4° for point-to-point here).
            let tol = if method == IcpMethod::PointToPoint {
                1.0
            } else {
                0.2
            };
            assert!(re < tol && te < 0.01, "{method:?}: {re} deg, {te}");
        }
    }

    #[test]
    fn icp_default_iterations_and_errors() {
        let source = surface(400, 5);
        let res = icp(
            &source,
            &source,
            &Isometry3::identity(),
            &IcpOptions::default(),
        )
        .unwrap();
        assert_eq!(res.iterations, 1, "already converged");
        assert_eq!(res.fitness, 1.0);
        assert!(icp(&[], &source, &Isometry3::identity(), &IcpOptions::default()).is_err());
        assert!(icp(&source, &[], &Isometry3::identity(), &IcpOptions::default()).is_err());
        let bad = IcpOptions {
            max_distance: -1.0,
            ..IcpOptions::default()
        };
        assert!(icp(&source, &source, &Isometry3::identity(), &bad).is_err());
        // Far away: no correspondences, the pose stays at init.
        let far: Vec<Point3> = source.iter().map(|p| [p[0] + 100.0, p[1], p[2]]).collect();
        let res = icp(
            &source,
            &far,
            &Isometry3::identity(),
            &IcpOptions::default(),
        )
        .unwrap();
        assert_eq!(res.fitness, 0.0);
        assert_eq!(res.target_from_source, Isometry3::identity());
    }
}
