//! Pose refinement and robust fallbacks (spec §12 steps 5–7): Open3D-style ICP (point-to-point
//! and point-to-plane), RANSAC over given correspondences (the DGR safeguard), and DGR's
//! gradient-based "opt." refinement.
//!
//! All transforms are `target_from_source` (`p_tgt = R p_src + t`). Sums over points are taken
//! over fixed-size chunks in a fixed order, so results do not depend on the number of threads.

use nalgebra::{Isometry3, Matrix3, Matrix6, Rotation3, Vector3, Vector6};
use rand::SeedableRng;
use rayon::prelude::*;

use crate::Point3;
use crate::error::{PcamError, Result};
use crate::metrics::{
    RegistrationQuality, check_max_distance, isometry_from_parts, quality_from_sums,
    transform_point, transform_points,
};
use crate::procrustes::weighted_procrustes;
use crate::sampling::{PointIndex, estimate_normals};

/// Points per work item in the parallel loops (fixed, for thread-count-independent sums).
const CHUNK: usize = 1024;

/// Number of neighbours used for the target normals of point-to-plane ICP.
pub const ICP_NORMAL_NEIGHBORS: usize = 30;

// ------------------------------------------------------------------------------------------------
// ICP
// ------------------------------------------------------------------------------------------------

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
    let (mut corr, mut quality) = correspondences(&moved, index, opts.max_distance);
    let mut iterations = 0;
    for _ in 0..opts.max_iterations {
        let update = match normals {
            None => point_to_point_update(&moved, target, &corr),
            Some(n) => point_to_plane_update(&moved, target, n, &corr),
        };
        transformation = update * transformation;
        moved = transform_points(&transformation, source);
        let previous = quality;
        (corr, quality) = correspondences(&moved, index, opts.max_distance);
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
/// `(source index, target index)` pairs in source order, and the matching quality.
fn correspondences(
    moved: &[Point3],
    index: &PointIndex,
    max_distance: f64,
) -> (Vec<(usize, usize)>, RegistrationQuality) {
    let max_d2 = max_distance * max_distance;
    let parts: Vec<(Vec<(usize, usize)>, f64)> = moved
        .par_chunks(CHUNK)
        .enumerate()
        .map(|(c, chunk)| {
            let mut pairs = Vec::with_capacity(chunk.len());
            let mut sum = 0.0;
            for (k, p) in chunk.iter().enumerate() {
                let (j, d2) = index.nearest(p);
                if d2 <= max_d2 {
                    pairs.push((c * CHUNK + k, j));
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

// ------------------------------------------------------------------------------------------------
// RANSAC over correspondences
// ------------------------------------------------------------------------------------------------

/// RANSAC settings (Open3D `registration_ransac_based_on_correspondence`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RansacOptions {
    /// A pair is an inlier when `‖T p − m‖ < max_distance` (strict). Default 0.1 (2 × the 3DMatch
    /// voxel).
    pub max_distance: f64,
    /// Pairs per minimal sample (Open3D `ransac_n`), ≥ 3. Default 4.
    pub sample_size: usize,
    /// Maximum number of samples. Default 100 000.
    pub max_iterations: usize,
    /// Early exit once `iterations ≥ log(1 − confidence) / log(1 − fitness^sample_size)`.
    /// Default 0.999.
    pub confidence: f64,
    /// Seed of the sample generator.
    pub seed: u64,
}

impl Default for RansacOptions {
    fn default() -> Self {
        RansacOptions {
            max_distance: 0.1,
            sample_size: 4,
            max_iterations: 100_000,
            confidence: 0.999,
            seed: 0,
        }
    }
}

/// Outcome of [`ransac_correspondences`].
#[derive(Clone, Copy, Debug)]
pub struct RansacResult {
    pub target_from_source: Isometry3<f64>,
    pub num_inliers: usize,
    /// Inliers divided by the number of pairs.
    pub fitness: f64,
    /// RMS residual over the inliers.
    pub inlier_rmse: f64,
    /// Samples drawn (degenerate ones included).
    pub iterations: usize,
}

/// Samples drawn and scored together; the early-exit test runs between batches, so the result
/// is the same whatever the thread count.
const RANSAC_BATCH: usize = 256;

/// RANSAC over the pairs `source[i] ↔ matched[i]`: seeded minimal samples, Kabsch fit, inlier
/// count `‖T p − m‖ < max_distance`; the best sample (most inliers, then lowest rmse) wins,
/// and a final Kabsch refit on its inliers replaces it unless that loses inliers. Collinear
/// samples are skipped.
pub fn ransac_correspondences(
    source: &[Point3],
    matched: &[Point3],
    opts: &RansacOptions,
) -> Result<RansacResult> {
    check_max_distance(opts.max_distance)?;
    if source.len() != matched.len() {
        return Err(PcamError::InvalidOption {
            name: "matched",
            reason: format!(
                "{} source points but {} matched points",
                source.len(),
                matched.len()
            ),
        });
    }
    if opts.sample_size < 3 {
        return Err(PcamError::InvalidOption {
            name: "sample_size",
            reason: format!(
                "a rigid fit needs at least 3 pairs per sample, got {}",
                opts.sample_size
            ),
        });
    }
    if !(opts.confidence > 0.0 && opts.confidence < 1.0) {
        return Err(PcamError::InvalidOption {
            name: "confidence",
            reason: format!("must lie in (0, 1), got {}", opts.confidence),
        });
    }
    let n = source.len();
    if n < opts.sample_size {
        return Err(PcamError::DegenerateGeometry {
            reason: format!(
                "RANSAC needs at least {} correspondences, got {n}",
                opts.sample_size
            ),
        });
    }
    let max_d2 = opts.max_distance * opts.max_distance;
    let mut rng = rand_pcg::Pcg64::seed_from_u64(opts.seed);
    let mut best: Option<(Isometry3<f64>, RegistrationQuality)> = None;
    let mut est_k = f64::INFINITY;
    let mut done = 0usize;
    let ln_fail = (1.0 - opts.confidence).ln();
    while done < opts.max_iterations && (done as f64) < est_k {
        let batch = RANSAC_BATCH.min(opts.max_iterations - done);
        let samples: Vec<Vec<usize>> = (0..batch)
            .map(|_| rand::seq::index::sample(&mut rng, n, opts.sample_size).into_vec())
            .collect();
        let scored: Vec<Option<(Isometry3<f64>, RegistrationQuality)>> = samples
            .par_iter()
            .map(|s| {
                let x: Vec<Point3> = s.iter().map(|&i| source[i]).collect();
                let y: Vec<Point3> = s.iter().map(|&i| matched[i]).collect();
                let fit = weighted_procrustes(&x, &y, &vec![1.0; s.len()]).ok()?;
                let t = fit.isometry();
                Some((t, score_pairs(source, matched, &t, max_d2)))
            })
            .collect();
        done += batch;
        for (t, q) in scored.into_iter().flatten() {
            if is_better(&q, best.as_ref().map(|b| &b.1)) {
                best = Some((t, q));
                let w = q.fitness.powi(opts.sample_size as i32);
                est_k = if w >= 1.0 {
                    0.0
                } else if w > 0.0 {
                    ln_fail / (-w).ln_1p()
                } else {
                    f64::INFINITY
                };
            }
        }
    }
    let Some((mut t, mut q)) = best else {
        return Err(PcamError::DegenerateGeometry {
            reason: format!(
                "every one of the {done} RANSAC samples was degenerate (collinear or coincident points)"
            ),
        });
    };
    // Refit on the inliers.
    let inliers: Vec<usize> = (0..n)
        .filter(|&i| residual2(&t, &source[i], &matched[i]) < max_d2)
        .collect();
    if inliers.len() >= 3 {
        let x: Vec<Point3> = inliers.iter().map(|&i| source[i]).collect();
        let y: Vec<Point3> = inliers.iter().map(|&i| matched[i]).collect();
        if let Ok(fit) = weighted_procrustes(&x, &y, &vec![1.0; x.len()]) {
            let t2 = fit.isometry();
            let q2 = score_pairs(source, matched, &t2, max_d2);
            if q2.num_inliers >= q.num_inliers {
                t = t2;
                q = q2;
            }
        }
    }
    Ok(RansacResult {
        target_from_source: t,
        num_inliers: q.num_inliers,
        fitness: q.fitness,
        inlier_rmse: q.inlier_rmse,
        iterations: done,
    })
}

fn is_better(q: &RegistrationQuality, best: Option<&RegistrationQuality>) -> bool {
    match best {
        None => true,
        Some(b) => {
            q.num_inliers > b.num_inliers
                || (q.num_inliers == b.num_inliers && q.inlier_rmse < b.inlier_rmse)
        }
    }
}

fn residual2(t: &Isometry3<f64>, p: &Point3, m: &Point3) -> f64 {
    let q = transform_point(t, p);
    (q[0] - m[0]).powi(2) + (q[1] - m[1]).powi(2) + (q[2] - m[2]).powi(2)
}

fn score_pairs(
    source: &[Point3],
    matched: &[Point3],
    t: &Isometry3<f64>,
    max_d2: f64,
) -> RegistrationQuality {
    let mut count = 0usize;
    let mut sum = 0.0;
    for (p, m) in source.iter().zip(matched) {
        let d2 = residual2(t, p, m);
        if d2 < max_d2 {
            count += 1;
            sum += d2;
        }
    }
    quality_from_sums(count, sum, source.len())
}

// ------------------------------------------------------------------------------------------------
// DGR "opt." refinement
// ------------------------------------------------------------------------------------------------

/// Settings of [`dgr_optimize`]; the defaults are DGR's as PCAM calls it (spec §12.6).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DgrOptions {
    /// Maximum number of Adam steps. Default 1000.
    pub max_steps: usize,
    /// Initial learning rate. Default 0.1.
    pub lr: f64,
    /// Learning-rate decay per step (ExponentialLR). Default 0.999.
    pub gamma: f64,
    /// Stop as soon as the loss is below this. Default 1e-7.
    pub loss_tolerance: f64,
    /// A step is "flat" when |Δloss| < `break_ratio` × previous loss. Default 1e-4.
    pub break_ratio: f64,
    /// Stop when the (never reset) count of flat steps reaches this. Default 20.
    pub max_break_count: usize,
    /// Adam β₁. Default 0.9.
    pub beta1: f64,
    /// Adam β₂. Default 0.999.
    pub beta2: f64,
    /// Adam ε. Default 1e-8.
    pub eps: f64,
}

impl Default for DgrOptions {
    fn default() -> Self {
        DgrOptions {
            max_steps: 1000,
            lr: 0.1,
            gamma: 0.999,
            loss_tolerance: 1e-7,
            break_ratio: 1e-4,
            max_break_count: 20,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// Outcome of [`dgr_optimize_detailed`].
#[derive(Clone, Copy, Debug)]
pub struct DgrResult {
    pub target_from_source: Isometry3<f64>,
    /// Loss at the initial pose.
    pub initial_loss: f64,
    /// Last loss evaluated (at the parameters before the last Adam step).
    pub final_loss: f64,
    /// Adam steps taken.
    pub steps: usize,
    /// Flat steps counted.
    pub break_count: usize,
}

/// DGR's pose refinement (spec §12.6); returns the refined `target_from_source`.
pub fn dgr_optimize(
    source: &[Point3],
    matched: &[Point3],
    weights: &[f64],
    init: &Isometry3<f64>,
    voxel: f64,
    opts: &DgrOptions,
) -> Result<Isometry3<f64>> {
    Ok(dgr_optimize_detailed(source, matched, weights, init, voxel, opts)?.target_from_source)
}

/// [`dgr_optimize`] with the loss trace summary.
///
/// Parameters: the 6-D rotation (first two columns of R, Gram–Schmidt with norms clamped at
/// 1e-8, third column = cross product) and t. Per pair `r² = ‖(R p + t − m) / (2·voxel)‖²`, loss
/// `0.5 r²` if r² < 1 else `0.5 (sqrt(r² + ε_f32) − 0.5)`, weighted mean with `weights`. Adam with
/// the learning rate decayed by γ after each step.
pub fn dgr_optimize_detailed(
    source: &[Point3],
    matched: &[Point3],
    weights: &[f64],
    init: &Isometry3<f64>,
    voxel: f64,
    opts: &DgrOptions,
) -> Result<DgrResult> {
    if source.len() != matched.len() || source.len() != weights.len() {
        return Err(PcamError::InvalidOption {
            name: "weights",
            reason: format!(
                "{} source points, {} matched points and {} weights",
                source.len(),
                matched.len(),
                weights.len()
            ),
        });
    }
    if !(voxel.is_finite() && voxel > 0.0) {
        return Err(PcamError::InvalidOption {
            name: "voxel",
            reason: format!("must be finite and > 0, got {voxel}"),
        });
    }
    if let Some(i) = weights.iter().position(|w| !(w.is_finite() && *w >= 0.0)) {
        return Err(PcamError::InvalidOption {
            name: "weights",
            reason: format!("weight {i} is {}, not a finite value ≥ 0", weights[i]),
        });
    }
    let problem = DgrProblem {
        source,
        matched,
        weights,
        wsum: weights.iter().sum(),
        scale: 1.0 / (2.0 * voxel),
    };
    if problem.wsum <= 0.0 || !problem.wsum.is_finite() {
        return Err(PcamError::DegenerateGeometry {
            reason: "the correspondence weights sum to zero".into(),
        });
    }
    let r0 = init.rotation.to_rotation_matrix();
    let r0 = r0.matrix();
    let t0 = init.translation.vector;
    // θ = (a1, a2, t): a1, a2 the first two columns of R.
    let mut theta = [
        r0[(0, 0)],
        r0[(1, 0)],
        r0[(2, 0)],
        r0[(0, 1)],
        r0[(1, 1)],
        r0[(2, 1)],
        t0[0],
        t0[1],
        t0[2],
    ];
    let mut m = [0.0f64; 9];
    let mut v = [0.0f64; 9];
    let initial_loss = problem.loss(&theta);
    let mut loss_prev = initial_loss;
    let mut final_loss = initial_loss;
    let mut break_count = 0usize;
    let mut steps = 0usize;
    let mut lr = opts.lr;
    for step in 0..opts.max_steps {
        let (loss, grad) = problem.loss_grad(&theta);
        final_loss = loss;
        if !loss.is_finite() || loss < opts.loss_tolerance {
            break;
        }
        // torch.optim.Adam (no weight decay, no amsgrad).
        let k = (step + 1) as i32;
        let bc1 = 1.0 - opts.beta1.powi(k);
        let bc2 = 1.0 - opts.beta2.powi(k);
        for i in 0..9 {
            m[i] = opts.beta1 * m[i] + (1.0 - opts.beta1) * grad[i];
            v[i] = opts.beta2 * v[i] + (1.0 - opts.beta2) * grad[i] * grad[i];
            let denom = v[i].sqrt() / bc2.sqrt() + opts.eps;
            theta[i] -= lr / bc1 * m[i] / denom;
        }
        lr *= opts.gamma;
        steps += 1;
        if (loss_prev - loss).abs() < loss_prev * opts.break_ratio {
            break_count += 1;
            if break_count >= opts.max_break_count {
                break;
            }
        }
        loss_prev = loss;
    }
    let (r, _) = ortho6d_to_rotation(&theta);
    Ok(DgrResult {
        target_from_source: isometry_from_parts(&r, &Vector3::new(theta[6], theta[7], theta[8])),
        initial_loss,
        final_loss,
        steps,
        break_count,
    })
}

/// float32 machine epsilon, as DGR's `HighDimSmoothL1Loss`.
const F32_EPS: f64 = 1.1920929e-7;

/// Intermediate values of the 6-D → rotation map, kept for the backward pass.
struct Ortho6d {
    a2: Vector3<f64>,
    x: Vector3<f64>,
    y: Vector3<f64>,
    n1: f64,
    c1: f64,
    f: f64,
    m: f64,
    d: f64,
    n2: f64,
    c2: f64,
}

const NORM_CLAMP: f64 = 1e-8;

/// DGR's `ortho2rotation`: x = a1/max(|a1|, 1e-8); y = normalise(a2 − (x·a2)/max(|x|², 1e-8) x);
/// z = x × y; R = [x y z] (columns).
fn ortho6d_to_rotation(theta: &[f64; 9]) -> (Matrix3<f64>, Ortho6d) {
    let a1 = Vector3::new(theta[0], theta[1], theta[2]);
    let a2 = Vector3::new(theta[3], theta[4], theta[5]);
    let n1 = a1.norm();
    let c1 = n1.max(NORM_CLAMP);
    let x = a1 / c1;
    let d = x.dot(&a2);
    let m = x.norm_squared().max(NORM_CLAMP);
    let f = d / m;
    let u = a2 - x * f;
    let n2 = u.norm();
    let c2 = n2.max(NORM_CLAMP);
    let y = u / c2;
    let z = x.cross(&y);
    let r = Matrix3::from_columns(&[x, y, z]);
    (
        r,
        Ortho6d {
            a2,
            x,
            y,
            n1,
            c1,
            f,
            m,
            d,
            n2,
            c2,
        },
    )
}

/// Backward pass of [`ortho6d_to_rotation`]: ∂L/∂(a1, a2) from ∂L/∂R.
fn ortho6d_backward(o: &Ortho6d, g_r: &Matrix3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let gz: Vector3<f64> = g_r.column(2).into_owned();
    let mut gx: Vector3<f64> = g_r.column(0).into_owned();
    let mut gy: Vector3<f64> = g_r.column(1).into_owned();
    // z = x × y
    gx += o.y.cross(&gz);
    gy += gz.cross(&o.x);
    // y = u / max(|u|, clamp)
    let gu = if o.n2 > NORM_CLAMP {
        (gy - o.y * o.y.dot(&gy)) / o.n2
    } else {
        gy / o.c2
    };
    // u = a2 − f x, f = d / m, d = x·a2, m = max(|x|², clamp)
    let mut ga2 = gu;
    gx -= gu * o.f;
    let gf = -o.x.dot(&gu);
    let gd = gf / o.m;
    if o.x.norm_squared() > NORM_CLAMP {
        let gm = -gf * o.d / (o.m * o.m);
        gx += o.x * (2.0 * gm);
    }
    gx += o.a2 * gd;
    ga2 += o.x * gd;
    // x = a1 / max(|a1|, clamp)
    let ga1 = if o.n1 > NORM_CLAMP {
        (gx - o.x * o.x.dot(&gx)) / o.n1
    } else {
        gx / o.c1
    };
    (ga1, ga2)
}

struct DgrProblem<'a> {
    source: &'a [Point3],
    matched: &'a [Point3],
    weights: &'a [f64],
    wsum: f64,
    scale: f64,
}

impl DgrProblem<'_> {
    /// Weighted mean HighDimSmoothL1 loss at θ.
    fn loss(&self, theta: &[f64; 9]) -> f64 {
        let (r, _) = ortho6d_to_rotation(theta);
        let t = Vector3::new(theta[6], theta[7], theta[8]);
        let parts: Vec<f64> = self
            .source
            .par_chunks(CHUNK)
            .zip(self.matched.par_chunks(CHUNK))
            .zip(self.weights.par_chunks(CHUNK))
            .map(|((ps, ms), ws)| {
                let mut s = 0.0;
                for ((p, q), w) in ps.iter().zip(ms).zip(ws) {
                    let e = (r * Vector3::from(*p) + t - Vector3::from(*q)) * self.scale;
                    s += w * pair_loss(e.norm_squared()).0;
                }
                s
            })
            .collect();
        parts.iter().sum::<f64>() / self.wsum
    }

    /// Loss and its gradient with respect to θ = (a1, a2, t).
    fn loss_grad(&self, theta: &[f64; 9]) -> (f64, [f64; 9]) {
        let (r, o) = ortho6d_to_rotation(theta);
        let t = Vector3::new(theta[6], theta[7], theta[8]);
        let parts: Vec<(f64, Matrix3<f64>, Vector3<f64>)> = self
            .source
            .par_chunks(CHUNK)
            .zip(self.matched.par_chunks(CHUNK))
            .zip(self.weights.par_chunks(CHUNK))
            .map(|((ps, ms), ws)| {
                let mut s = 0.0;
                let mut g_r = Matrix3::zeros();
                let mut g_t = Vector3::zeros();
                for ((p, q), w) in ps.iter().zip(ms).zip(ws) {
                    let p = Vector3::from(*p);
                    let e = (r * p + t - Vector3::from(*q)) * self.scale;
                    let (l, dl) = pair_loss(e.norm_squared());
                    s += w * l;
                    // ∂(w l)/∂(R p + t) = w · dl/dr² · 2e · scale
                    let g = e * (2.0 * w * dl * self.scale);
                    g_r += g * p.transpose();
                    g_t += g;
                }
                (s, g_r, g_t)
            })
            .collect();
        let (mut s, mut g_r, mut g_t) = (0.0, Matrix3::zeros(), Vector3::zeros());
        for (a, b, c) in parts {
            s += a;
            g_r += b;
            g_t += c;
        }
        let inv = 1.0 / self.wsum;
        let (ga1, ga2) = ortho6d_backward(&o, &(g_r * inv));
        let g_t = g_t * inv;
        (
            s * inv,
            [
                ga1[0], ga1[1], ga1[2], ga2[0], ga2[1], ga2[2], g_t[0], g_t[1], g_t[2],
            ],
        )
    }
}

/// DGR's HighDimSmoothL1 on a squared distance: (loss, d loss / d r²).
fn pair_loss(r2: f64) -> (f64, f64) {
    if r2 < 1.0 {
        (0.5 * r2, 0.5)
    } else {
        let s = (r2 + F32_EPS).sqrt();
        (0.5 * (s - 0.5), 0.25 / s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::{rotation_error_deg, translation_error};
    use rand::Rng;

    fn motion(deg: f64, axis: [f64; 3], t: [f64; 3]) -> Isometry3<f64> {
        let r = Rotation3::from_axis_angle(
            &nalgebra::Unit::new_normalize(Vector3::from(axis)),
            deg.to_radians(),
        );
        isometry_from_parts(r.matrix(), &Vector3::from(t))
    }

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

    fn pose_errors(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
        let ra = a.rotation.to_rotation_matrix();
        let rb = b.rotation.to_rotation_matrix();
        (
            rotation_error_deg(ra.matrix(), rb.matrix()),
            translation_error(&a.translation.vector, &b.translation.vector),
        )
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
            assert!((res.fitness - 1.0).abs() < 1e-12);
            assert!(res.inlier_rmse < 1e-5);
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

    fn noisy_pairs(
        n: usize,
        outlier_ratio: f64,
        noise: f64,
        gt: &Isometry3<f64>,
        seed: u64,
    ) -> (Vec<Point3>, Vec<Point3>) {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let src: Vec<Point3> = (0..n)
            .map(|_| {
                [
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-0.5..0.5),
                ]
            })
            .collect();
        let matched = src
            .iter()
            .map(|p| {
                if rng.random::<f64>() < outlier_ratio {
                    [
                        rng.random_range(-1.5..1.5),
                        rng.random_range(-1.5..1.5),
                        rng.random_range(-1.0..1.0),
                    ]
                } else {
                    let q = transform_point(gt, p);
                    [
                        q[0] + noise * (rng.random::<f64>() - 0.5),
                        q[1] + noise * (rng.random::<f64>() - 0.5),
                        q[2] + noise * (rng.random::<f64>() - 0.5),
                    ]
                }
            })
            .collect();
        (src, matched)
    }

    #[test]
    fn ransac_recovers_motion_with_half_outliers() {
        let gt = motion(30.0, [0.2, 1.0, -0.3], [0.5, -0.2, 0.3]);
        let (src, matched) = noisy_pairs(1000, 0.5, 0.01, &gt, 11);
        let opts = RansacOptions {
            max_distance: 0.05,
            seed: 3,
            ..RansacOptions::default()
        };
        let res = ransac_correspondences(&src, &matched, &opts).unwrap();
        let (re, te) = pose_errors(&res.target_from_source, &gt);
        assert!(re < 0.5 && te < 0.01, "{re} deg, {te}");
        assert!(res.fitness > 0.45 && res.fitness < 0.56, "{}", res.fitness);
        assert!(res.iterations < 10_000, "early exit: {}", res.iterations);
        // Deterministic for a seed.
        let again = ransac_correspondences(&src, &matched, &opts).unwrap();
        assert_eq!(again.target_from_source, res.target_from_source);
        assert_eq!(again.iterations, res.iterations);
    }

    #[test]
    fn ransac_errors() {
        let opts = RansacOptions::default();
        let pts = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        assert!(
            ransac_correspondences(&pts, &pts, &opts).is_err(),
            "fewer pairs than sample_size"
        );
        assert!(ransac_correspondences(&pts, &pts[..2], &opts).is_err());
        // All collinear: every sample is degenerate.
        let line: Vec<Point3> = (0..20).map(|i| [i as f64, 0.0, 0.0]).collect();
        let res = ransac_correspondences(
            &line,
            &line,
            &RansacOptions {
                max_iterations: 50,
                ..opts
            },
        );
        assert!(matches!(res, Err(PcamError::DegenerateGeometry { .. })));
    }

    fn problem<'a>(src: &'a [Point3], m: &'a [Point3], w: &'a [f64], voxel: f64) -> DgrProblem<'a> {
        DgrProblem {
            source: src,
            matched: m,
            weights: w,
            wsum: w.iter().sum(),
            scale: 1.0 / (2.0 * voxel),
        }
    }

    #[test]
    fn dgr_gradient_matches_finite_differences() {
        let gt = motion(20.0, [0.3, 0.4, 1.0], [0.2, -0.1, 0.05]);
        // Mix of pairs inside and outside the quadratic zone.
        let (src, matched) = noisy_pairs(200, 0.3, 0.02, &gt, 5);
        let mut rng = rand_pcg::Pcg64::seed_from_u64(8);
        let w: Vec<f64> = (0..src.len()).map(|_| rng.random::<f64>()).collect();
        let prob = problem(&src, &matched, &w, 0.05);
        // A non-orthonormal, unnormalised θ exercises the whole Gram–Schmidt chain.
        let theta = [0.9, 0.3, -0.2, -0.1, 1.3, 0.4, 0.1, 0.2, -0.3];
        let (l, g) = prob.loss_grad(&theta);
        assert!((l - prob.loss(&theta)).abs() < 1e-12);
        for i in 0..9 {
            let h = 1e-6;
            let mut tp = theta;
            let mut tm = theta;
            tp[i] += h;
            tm[i] -= h;
            let fd = (prob.loss(&tp) - prob.loss(&tm)) / (2.0 * h);
            assert!(
                (fd - g[i]).abs() < 1e-5 * (1.0 + fd.abs()),
                "θ[{i}]: analytic {} vs fd {fd}",
                g[i]
            );
        }
    }

    #[test]
    fn ortho6d_reproduces_a_rotation() {
        let gt = motion(70.0, [1.0, -2.0, 0.5], [0.0; 3]);
        let r = gt.rotation.to_rotation_matrix();
        let r = r.matrix();
        let theta = [
            r[(0, 0)] * 2.0,
            r[(1, 0)] * 2.0,
            r[(2, 0)] * 2.0,
            r[(0, 1)] + 0.3 * r[(0, 0)],
            r[(1, 1)] + 0.3 * r[(1, 0)],
            r[(2, 1)] + 0.3 * r[(2, 0)],
            0.0,
            0.0,
            0.0,
        ];
        let (back, _) = ortho6d_to_rotation(&theta);
        assert!((back - r).abs().max() < 1e-12);
    }

    #[test]
    fn dgr_improves_a_perturbed_pose() {
        let gt = motion(25.0, [0.1, 0.9, 0.4], [0.3, 0.1, -0.2]);
        let voxel = 0.05;
        let (src, matched) = noisy_pairs(2000, 0.2, 0.02, &gt, 21);
        let w = vec![1.0 / src.len() as f64; src.len()];
        let init = motion(3.0, [1.0, 0.0, 0.0], [0.02, -0.03, 0.01]) * gt;
        let (re0, te0) = pose_errors(&init, &gt);
        let res = dgr_optimize_detailed(&src, &matched, &w, &init, voxel, &DgrOptions::default())
            .unwrap();
        let (re, te) = pose_errors(&res.target_from_source, &gt);
        assert!(res.final_loss < res.initial_loss);
        assert!(
            re < 0.3 * re0 && te < 0.3 * te0,
            "{re0} -> {re} deg, {te0} -> {te}; {} steps",
            res.steps
        );
        assert!(re < 0.5 && te < 0.01, "{re} deg, {te}");
        // Result is a proper rotation.
        let r = res.target_from_source.rotation.to_rotation_matrix();
        assert!((r.matrix().determinant() - 1.0).abs() < 1e-12);
        // Errors.
        assert!(
            dgr_optimize(
                &src,
                &matched,
                &w[..10],
                &init,
                voxel,
                &DgrOptions::default()
            )
            .is_err()
        );
        assert!(dgr_optimize(&src, &matched, &w, &init, 0.0, &DgrOptions::default()).is_err());
        let zeros = vec![0.0; src.len()];
        assert!(
            dgr_optimize(&src, &matched, &zeros, &init, voxel, &DgrOptions::default()).is_err()
        );
    }

    #[test]
    fn dgr_stops_immediately_at_the_optimum() {
        let gt = motion(10.0, [0.0, 0.0, 1.0], [0.1, 0.0, 0.0]);
        let (src, matched) = noisy_pairs(100, 0.0, 0.0, &gt, 2);
        let w = vec![1.0; 100];
        let res =
            dgr_optimize_detailed(&src, &matched, &w, &gt, 0.05, &DgrOptions::default()).unwrap();
        assert_eq!(res.steps, 0);
        assert!(res.final_loss < 1e-7);
        let (re, te) = pose_errors(&res.target_from_source, &gt);
        assert!(re < 1e-5 && te < 1e-12);
    }
}
