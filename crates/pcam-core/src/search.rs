//! The real-scan pipeline: the model's input convention, a search over rotation hypotheses
//! (one network pass each, the kNN tables shared), RANSAC on each pass's confident matches, a
//! ground-truth-free score for every candidate pose, ICP at a distance derived from the sampling
//! density, and a reliability verdict.

use std::str::FromStr;
use std::time::Instant;

use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rayon::prelude::*;
use serde::Serialize;

use crate::Point3;
use crate::convention::{self, Units};
use crate::error::{PcamError, Result};
use crate::fkaconv::Neighborhood;
use crate::knn::{NUM_NEIGHBORS, neighbor_table};
use crate::metrics::quality_with_index;
use crate::network::NetworkOutput;
use crate::procrustes::{
    FilteredWeights, RigidFit, WeightFilter, filter_weights, weighted_procrustes,
};
use crate::refine::{
    self, DgrOptions, FINE_END_SPACINGS, FINE_SOURCE_POINTS, FineLevel, FineResult, IcpMethod,
    IcpOptions, RansacOptions,
};
use crate::register::{Model, PointCounts, Refinement, RegisterOptions, Registration};
use crate::sampling::{self, PointIndex};

/// Which rotations of the source are tried.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum RotationSearch {
    /// One pass, the source as given (the exact PCAM path).
    None,
    /// Turns about the z axis (gravity-aligned data such as LiDAR): [`YAW_HYPOTHESES`].
    Yaw,
    /// The 24 rotations of the cube, covering SO(3).
    Full,
    /// `full` when the model was trained on a limited rotation range, else `none`.
    #[default]
    Auto,
}

/// Number of yaw hypotheses (45° apart).
pub const YAW_HYPOTHESES: usize = 8;

impl RotationSearch {
    /// The name users give: `none`, `yaw`, `full` or `auto`.
    pub fn name(self) -> &'static str {
        match self {
            RotationSearch::None => "none",
            RotationSearch::Yaw => "yaw",
            RotationSearch::Full => "full",
            RotationSearch::Auto => "auto",
        }
    }

    /// `auto` resolved against the model's trained range (degrees per axis).
    pub fn resolve(self, max_rotation_deg: Option<f64>) -> RotationSearch {
        match self {
            RotationSearch::Auto => match max_rotation_deg {
                Some(a) if a < 180.0 => RotationSearch::Full,
                _ => RotationSearch::None,
            },
            other => other,
        }
    }

    /// The hypotheses, identity first.
    pub fn rotations(self) -> Vec<Rotation3<f64>> {
        match self {
            RotationSearch::None | RotationSearch::Auto => vec![Rotation3::identity()],
            RotationSearch::Yaw => (0..YAW_HYPOTHESES)
                .map(|k| {
                    let a = k as f64 * std::f64::consts::TAU / YAW_HYPOTHESES as f64;
                    Rotation3::from_axis_angle(&Vector3::z_axis(), a)
                })
                .collect(),
            RotationSearch::Full => cube_rotations(),
        }
    }
}

impl FromStr for RotationSearch {
    type Err = PcamError;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "none" => Ok(RotationSearch::None),
            "yaw" => Ok(RotationSearch::Yaw),
            "full" => Ok(RotationSearch::Full),
            "auto" => Ok(RotationSearch::Auto),
            other => Err(PcamError::InvalidOption {
                name: "rotation_search",
                reason: format!(
                    "unknown mode '{other}' (expected 'none', 'yaw', 'full' or 'auto')"
                ),
            }),
        }
    }
}

/// The 24 proper rotations that map the coordinate axes onto themselves (signed permutation
/// matrices of determinant +1), identity first. Every rotation lies within 62.8° of one of them.
pub fn cube_rotations() -> Vec<Rotation3<f64>> {
    let perms = [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ];
    let mut out = Vec::with_capacity(24);
    for p in perms {
        for signs in 0..8u32 {
            let mut m = nalgebra::Matrix3::<f64>::zeros();
            for (row, &col) in p.iter().enumerate() {
                m[(row, col)] = if signs & (1 << row) != 0 { -1.0 } else { 1.0 };
            }
            if m.determinant() > 0.0 {
                out.push(Rotation3::from_matrix_unchecked(m));
            }
        }
    }
    out
}

/// How one candidate pose scored.
#[derive(Clone, Debug, Serialize)]
pub struct HypothesisScore {
    /// Index of the rotation hypothesis.
    pub hypothesis: usize,
    /// `network` (weighted Procrustes), `ransac` (RANSAC on the confident matches), and each
    /// with `+vote` (its rotation, the translation most matches agree on).
    pub estimator: &'static str,
    /// Share of the scoring points within the score distance after a short ICP.
    pub score: f64,
    /// Inlier RMSE of the scoring points after the short ICP, input units.
    pub rmse: f64,
    /// Σ of the thresholded confidences of that pass.
    pub confidence_mass: f64,
    /// The candidate after the short ICP (row-major 4×4 `target_from_source`).
    pub target_from_source: [[f64; 4]; 4],
}

/// What the search did (recorded in the JSON record).
#[derive(Clone, Debug, Serialize)]
pub struct SearchReport {
    /// The rotation search that ran.
    pub mode: RotationSearch,
    /// Number of rotation hypotheses tried.
    pub hypotheses: usize,
    /// The winning candidate, an index into `candidates`.
    pub best: usize,
    /// Every candidate pose and its score.
    pub candidates: Vec<HypothesisScore>,
    /// The robust radius of the inputs (scale-free convention), input units.
    pub radius: Option<f64>,
    /// Network coordinates = (input − mean) · scale.
    pub scale: f64,
    /// The voxel in input units (`None`: no voxelisation).
    pub voxel: Option<f64>,
    /// Sampling density of the (voxelised) target, input units: the voxel, else the median
    /// nearest-neighbour spacing. Score, ICP and fitness distances are multiples of it.
    pub spacing: f64,
    /// Score distance, input units ([`SCORE_SPACINGS`] spacings).
    pub score_distance: f64,
}

/// The fine stage at the input's own resolution (recorded in the JSON record).
#[derive(Clone, Debug, Serialize)]
pub struct FineReport {
    /// Whether the refined pose was kept (else the coarse pose is, and `warnings` says why).
    pub applied: bool,
    /// The input's point spacing: the larger of the two clouds' [`FINE_SPACING_QUANTILE`]
    /// quantiles of the nearest-neighbour distances, input units.
    pub input_spacing: f64,
    /// Source points that took part (a seeded sample of the input).
    pub source_points: usize,
    /// The ICP levels run, coarse to fine.
    pub levels: Vec<FineLevel>,
    /// Open3D's `evaluate_registration` of the input clouds at `fitness_distance`
    /// ([`FITNESS_SPACINGS`] input spacings).
    pub fitness_distance: f64,
    /// Fitness of the input clouds at `fitness_distance`.
    pub fitness: f64,
    /// Inlier RMSE of the input clouds at `fitness_distance`, input units.
    pub inlier_rmse: f64,
    /// Open3D's `get_information_matrix_from_point_clouds` of the input clouds at
    /// `fitness_distance`: order (ωx, ωy, ωz, tx, ty, tz), rotation first.
    pub information_matrix: [[f64; 6]; 6],
    /// `σ² (JᵀJ)⁻¹` of the last level's point-to-plane residuals, same order (`null`: refused or
    /// singular). It measures the noise of the residuals only; it says nothing of a wrong basin.
    pub covariance: Option<[[f64; 6]; 6]>,
    /// Standard deviations from `covariance`: the rotation about x, y, z (degrees), and the
    /// translation vector of `target_from_source`.
    pub rotation_std_deg: Option<[f64; 3]>,
    /// Standard deviations of the translation along x, y, z, input units.
    pub translation_std: Option<[f64; 3]>,
    /// σ of the last level's point-to-plane residuals, and their number.
    pub residual_std: f64,
    /// Number of point-to-plane residuals behind `residual_std`.
    pub num_residuals: usize,
    /// The smallest over the largest eigenvalue of the normalised point-to-plane Hessian: near 0
    /// when a direction is free (a plane, a corridor).
    pub constraint_ratio: f64,
    /// Why the refined pose was not kept, or what to be careful of.
    pub warnings: Vec<String>,
}

fn matrix6(m: &nalgebra::Matrix6<f64>) -> [[f64; 6]; 6] {
    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
}

/// The quantile of the nearest-neighbour distances that is the input's spacing for the fine
/// stage: nine points in ten have a neighbour that near. The median would do on even scans, but
/// a LiDAR sweep's median is its dense near field's (a quarter of the 90 % figure on the
/// rotating-LiDAR pair), and a fine stage that fine keeps only the near field.
pub const FINE_SPACING_QUANTILE: f64 = 0.9;

/// What every fine stage of one pair shares: the target's index, the input's spacing and the
/// source sample.
struct FineInputs<'a> {
    source: &'a [Point3],
    target: &'a [Point3],
    index_t: PointIndex,
    input_spacing: f64,
    sample: Vec<Point3>,
}

impl<'a> FineInputs<'a> {
    fn new(source: &'a [Point3], target: &'a [Point3], seed: u64) -> Result<Self> {
        let index_t = PointIndex::new(target)?;
        let index_s = PointIndex::new(source)?;
        let input_spacing = spacing_quantile(target, &index_t, seed, FINE_SPACING_QUANTILE).max(
            spacing_quantile(source, &index_s, seed, FINE_SPACING_QUANTILE),
        );
        let sample = sampling::random_sample(source, FINE_SOURCE_POINTS, seed.wrapping_add(3));
        Ok(FineInputs {
            source,
            target,
            index_t,
            input_spacing,
            sample,
        })
    }

    /// The fine stage from `coarse`, starting at half the coarse ICP distance (where that ICP
    /// converged), and its report.
    fn refine(&self, coarse: &Isometry3<f64>, start_distance: f64) -> (Isometry3<f64>, FineReport) {
        let spacing = self.input_spacing;
        let result = if spacing > 0.0 && spacing.is_finite() {
            refine::fine_icp(
                &self.sample,
                self.target,
                &self.index_t,
                coarse,
                start_distance / 2.0,
                FINE_END_SPACINGS * spacing,
            )
        } else {
            FineResult {
                target_from_source: *coarse,
                applied: false,
                levels: Vec::new(),
                covariance: None,
                residual_std: 0.0,
                num_residuals: 0,
                constraint_ratio: 0.0,
                warnings: vec![
                    "fine refinement skipped: the input points have no spacing (duplicates only); the coarse pose is kept".into(),
                ],
            }
        };
        let pose = result.target_from_source;
        let fitness_distance = FITNESS_SPACINGS * spacing;
        let (quality, information) = if fitness_distance > 0.0 && fitness_distance.is_finite() {
            refine::quality_and_information(
                self.source,
                self.target,
                &self.index_t,
                &pose,
                fitness_distance,
            )
        } else {
            (
                crate::metrics::RegistrationQuality {
                    fitness: 0.0,
                    inlier_rmse: 0.0,
                    num_inliers: 0,
                },
                nalgebra::Matrix6::zeros(),
            )
        };
        let stds = result
            .covariance
            .as_ref()
            .map(|c| refine::pose_std(c, &pose));
        (
            pose,
            FineReport {
                applied: result.applied,
                input_spacing: spacing,
                source_points: self.sample.len(),
                levels: result.levels,
                fitness_distance,
                fitness: quality.fitness,
                inlier_rmse: quality.inlier_rmse,
                information_matrix: matrix6(&information),
                covariance: result.covariance.as_ref().map(matrix6),
                rotation_std_deg: stds.map(|s| s.0),
                translation_std: stds.map(|s| s.1),
                residual_std: result.residual_std,
                num_residuals: result.num_residuals,
                constraint_ratio: result.constraint_ratio,
                warnings: result.warnings,
            },
        )
    }
}

/// The truncated quadratic score of a fine stage's pose at the input's resolution.
fn fine_score(report: &FineReport) -> f64 {
    if report.fitness_distance > 0.0 {
        truncated_quadratic_score(report.fitness, report.inlier_rmse, report.fitness_distance)
    } else {
        0.0
    }
}

/// Whether the result can be trusted, and why not.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Reliability {
    /// Whether the pose can be trusted.
    pub reliable: bool,
    /// Why not, when `reliable` is false.
    pub reasons: Vec<String>,
}

/// Fitness (at the data-derived distance) below which a pose is flagged.
pub const MIN_RELIABLE_FITNESS: f64 = 0.35;
/// Inlier RMSE above this share of the fitness distance: the points that fit lie spread through
/// the distance band (surfaces near each other, not on each other) rather than on the surface.
/// Residuals spread evenly over the band give 1/√3 ≈ 0.58; right poses measured 0.32–0.51 on the
/// real sets of the accuracy report, wrong ones 0.43–0.61 (BENCHMARKS.md, "Reliability flag").
pub const MAX_RELIABLE_RMSE_RATIO: f64 = 0.47;
/// A runner-up candidate at a different pose scoring within this ratio of the best: ambiguous.
pub const AMBIGUOUS_SCORE_RATIO: f64 = 0.92;
/// Two candidates are "different poses" beyond this rotation (degrees) ...
const DISTINCT_ROTATION_DEG: f64 = 10.0;
/// ... or this translation, in multiples of the spacing.
const DISTINCT_TRANSLATION_SPACINGS: f64 = 5.0;

/// Score distance, ICP distance and fitness distance in multiples of the spacing.
pub const SCORE_SPACINGS: f64 = 1.5;
/// ICP distance in multiples of the spacing.
pub const ICP_SPACINGS: f64 = 2.0;
/// Fitness distance in multiples of the spacing.
pub const FITNESS_SPACINGS: f64 = 1.5;
/// At most this many source points score a candidate.
const SCORE_POINTS: usize = 1000;
const SCORE_ICP_ITERATIONS: usize = 10;
/// Distinct candidates refined by the full ICP.
const FINALISTS: usize = 4;
/// RANSAC on each pass's confident matches: samples of three pairs (a sample of four is all
/// inliers 10× less often at 10 % inliers), at most this many.
const RANSAC_ITERATIONS: usize = 10_000;
/// The edge-length check of those samples. Soft matches are weighted means of target points and
/// shorten distances, so the check is looser than Open3D's customary 0.9 (which lost successes:
/// BENCHMARKS.md, "The final choice and RANSAC").
const RANSAC_EDGE_RATIO: f64 = 0.75;
/// With more hypotheses than this, a first stage on half the points picks this many for the
/// second stage on all of them.
pub const SECOND_STAGE_HYPOTHESES: usize = 4;
/// The first stage needs at least this many points per cloud.
const MIN_FIRST_STAGE_POINTS: usize = 128;

/// The reliability verdict of a final pose: its fitness and inlier RMSE at `fitness_distance`,
/// and the best rival at a different pose, if any, as (hypothesis, its fitness, the pose's own).
pub fn verdict(
    fitness: f64,
    inlier_rmse: f64,
    fitness_distance: f64,
    rival: Option<(usize, f64, f64)>,
) -> Reliability {
    let mut reasons = Vec::new();
    if fitness < MIN_RELIABLE_FITNESS {
        reasons.push(format!(
            "low fitness: {fitness:.2} of the source points lie within {fitness_distance:.3} of the target (below {MIN_RELIABLE_FITNESS})"
        ));
    }
    if inlier_rmse > MAX_RELIABLE_RMSE_RATIO * fitness_distance {
        reasons.push(format!(
            "loose fit: the inlier RMSE {inlier_rmse:.3} is {:.2} of the fitness distance (above {MAX_RELIABLE_RMSE_RATIO}): the surfaces lie near each other, not on each other",
            inlier_rmse / fitness_distance
        ));
    }
    if let Some((h, rival_fitness, own)) = rival
        && own > 0.0
        && rival_fitness >= AMBIGUOUS_SCORE_RATIO * own
    {
        reasons.push(format!(
            "ambiguous: hypothesis {h} fits {rival_fitness:.2} against the best's {own:.2} at a different pose"
        ));
    }
    Reliability {
        reliable: reasons.is_empty(),
        reasons,
    }
}

/// `Σ max(0, 1 − r²/d²) / N` over the source points, from Open3D's fitness and inlier RMSE at
/// the distance `d` (`fitness − fitness · rmse² / d²`): a truncated quadratic that counts an
/// inlier by how close it lies.
fn truncated_quadratic_score(fitness: f64, inlier_rmse: f64, max_distance: f64) -> f64 {
    fitness * (1.0 - (inlier_rmse / max_distance).powi(2))
}

/// Median nearest-neighbour spacing of up to 1000 seeded points of `points`.
fn median_spacing(points: &[Point3], index: &PointIndex, seed: u64) -> f64 {
    spacing_quantile(points, index, seed, 0.5)
}

/// The `quantile` of the nearest-neighbour distances of up to 1000 seeded points of `points`.
fn spacing_quantile(points: &[Point3], index: &PointIndex, seed: u64, quantile: f64) -> f64 {
    let idx = sampling::random_sample_indices(points.len(), 1000, seed);
    let mut d: Vec<f64> = idx
        .iter()
        .filter_map(|&i| index.knn(&points[i], 2).get(1).map(|r| r.1.sqrt()))
        .collect();
    if d.is_empty() {
        return 0.0;
    }
    let k = ((d.len() - 1) as f64 * quantile).round() as usize;
    *d.select_nth_unstable_by(k, f64::total_cmp).1
}

fn to_f64(points: &[[f32; 3]]) -> Vec<Point3> {
    points.iter().map(|p| p.map(|v| v as f64)).collect()
}

fn isometry(r: &Rotation3<f64>, t: Vector3<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_rotation_matrix(r),
    )
}

fn distinct(a: &Isometry3<f64>, b: &Isometry3<f64>, spacing: f64) -> bool {
    a.rotation.angle_to(&b.rotation).to_degrees() > DISTINCT_ROTATION_DEG
        || (a.translation.vector - b.translation.vector).norm()
            > DISTINCT_TRANSLATION_SPACINGS * spacing
}

/// The pose's rotation with the translation most matches agree on: every pair proposes
/// `t_i = m_i − R x_i`; the proposal with the most others within `radius` wins (the first on
/// ties), and the mean of those is the translation. A soft map's Procrustes pulls the
/// translation towards the overlap's centroid on partial scans; this does not.
fn voted_translation(
    xs: &[Point3],
    ys: &[Point3],
    pose: &Isometry3<f64>,
    radius: f64,
) -> Option<Isometry3<f64>> {
    if xs.len() < 3 {
        return None;
    }
    let r = pose.rotation;
    let ts: Vec<Vector3<f64>> = xs
        .iter()
        .zip(ys)
        .map(|(x, y)| Vector3::from(*y) - r * Vector3::from(*x))
        .collect();
    let r2 = radius * radius;
    let counts: Vec<usize> = ts
        .par_iter()
        .map(|a| ts.iter().filter(|b| (*a - *b).norm_squared() < r2).count())
        .collect();
    let best = (0..ts.len()).max_by(|&a, &b| counts[a].cmp(&counts[b]).then(b.cmp(&a)))?;
    let inliers: Vec<&Vector3<f64>> = ts
        .iter()
        .filter(|b| (ts[best] - *b).norm_squared() < r2)
        .collect();
    let t = inliers.iter().fold(Vector3::zeros(), |acc, v| acc + *v) / inliers.len() as f64;
    Some(Isometry3::from_parts(Translation3::from(t), r))
}

struct Candidate {
    hypothesis: usize,
    /// Index of its pass.
    pass: usize,
    estimator: &'static str,
    /// Input-frame pose before the short ICP.
    pose: Isometry3<f64>,
    /// After the short ICP.
    refined: Isometry3<f64>,
    score: f64,
    rmse: f64,
}

struct Pass {
    hypothesis: usize,
    /// `rotated` and the matched points in float64, for Procrustes, RANSAC and DGR.
    rotated64: Vec<Point3>,
    matched64: Vec<Point3>,
    output: NetworkOutput,
    filtered: FilteredWeights,
    rotated: Vec<[f32; 3]>,
    /// Weighted Procrustes on the confident matches (`None` without any, or degenerate).
    network_fit: Option<RigidFit>,
}

impl Model {
    /// [`Model::register`] when a rotation search or the scale-free convention is asked for.
    pub(crate) fn register_search(
        &self,
        source: &[Point3],
        target: &[Point3],
        opts: &RegisterOptions,
        mode: RotationSearch,
    ) -> Result<Registration> {
        let mut timings: Vec<(&'static str, f64)> = Vec::new();
        let mut clock = Instant::now();
        let mut lap = |name: &'static str, timings: &mut Vec<(&'static str, f64)>| {
            timings.push((name, clock.elapsed().as_secs_f64()));
            clock = Instant::now();
        };

        // 1. The convention: one radius, outlier clip, voxel, sample, centre, one scale.
        let (radius, voxel, clipped_s, clipped_t) = match opts.units {
            Units::ScaleFree => {
                let r = convention::shared_radius(source, target);
                if !(r > 0.0 && r.is_finite()) {
                    return Err(PcamError::DegenerateGeometry {
                        reason: "the clouds have no extent (robust radius 0)".into(),
                    });
                }
                (
                    Some(r),
                    opts.voxel.map(|v| v * r),
                    convention::clip_outliers(source, r),
                    convention::clip_outliers(target, r),
                )
            }
            Units::Metric => (None, opts.voxel, source.to_vec(), target.to_vec()),
        };
        let voxelise = |pts: Vec<Point3>| -> Result<Vec<Point3>> {
            match voxel {
                Some(v) => sampling::voxel_downsample(&pts, v),
                None => Ok(pts),
            }
        };
        let full_s = voxelise(clipped_s)?;
        let full_t = voxelise(clipped_t)?;
        let sample_s = sampling::random_sample(&full_s, opts.num_points, opts.seed);
        let sample_t = sampling::random_sample(&full_t, opts.num_points, opts.seed.wrapping_add(1));
        let counts = |input: &[Point3], voxelized: &[Point3], sampled: &[Point3]| PointCounts {
            input: input.len(),
            voxelized: voxelized.len(),
            sampled: sampled.len(),
        };
        let source_counts = counts(source, &full_s, &sample_s);
        let target_counts = counts(target, &full_t, &sample_t);
        crate::register::check_sample_size("source", &source_counts)?;
        crate::register::check_sample_size("target", &target_counts)?;
        let mu_s = Vector3::from(sampling::centroid(&sample_s));
        let mu_t = Vector3::from(sampling::centroid(&sample_t));
        let max_radius = |pts: &[Point3], mu: &Vector3<f64>| {
            pts.iter()
                .map(|p| (Vector3::from(*p) - mu).norm())
                .fold(0.0f64, f64::max)
        };
        let scale = match opts.units {
            Units::ScaleFree => {
                1.0 / max_radius(&sample_s, &mu_s).max(max_radius(&sample_t, &mu_t))
            }
            Units::Metric => 1.0,
        };
        if !(scale.is_finite() && scale > 0.0) {
            return Err(PcamError::DegenerateGeometry {
                reason: "the sampled clouds have no extent".into(),
            });
        }
        let normalise = |pts: &[Point3], mu: &Vector3<f64>| -> Vec<Point3> {
            pts.iter()
                .map(|p| ((Vector3::from(*p) - mu) * scale).into())
                .collect()
        };
        let net_s = normalise(&sample_s, &mu_s);
        let net_t = normalise(&sample_t, &mu_t);
        let src32: Vec<[f32; 3]> = net_s.iter().map(|p| p.map(|v| v as f32)).collect();
        let tgt32: Vec<[f32; 3]> = net_t.iter().map(|p| p.map(|v| v as f32)).collect();
        let index_t = PointIndex::new(&full_t)?;
        let spacing = match voxel {
            Some(v) => v,
            None => median_spacing(&full_t, &index_t, opts.seed),
        };
        if !(spacing > 0.0 && spacing.is_finite()) {
            return Err(PcamError::DegenerateGeometry {
                reason: "the target's points have no spacing (duplicates only)".into(),
            });
        }
        let score_s = sampling::random_sample(&full_s, SCORE_POINTS, opts.seed.wrapping_add(2));
        lap("preprocess", &mut timings);

        // 2. One kNN table per cloud: distances, hence the tables, do not change under rotation.
        // With many hypotheses a first stage runs every one of them on half of each sample (a
        // prefix of the seeded permutation, so itself a seeded sample), and only the best few
        // run again on the whole sample.
        let rotations = mode.rotations();
        let two_stage = rotations.len() > SECOND_STAGE_HYPOTHESES
            && src32.len() / 2 >= MIN_FIRST_STAGE_POINTS
            && tgt32.len() / 2 >= MIN_FIRST_STAGE_POINTS;
        let (n_s1, n_t1) = if two_stage {
            (src32.len() / 2, tgt32.len() / 2)
        } else {
            (src32.len(), tgt32.len())
        };
        let table_s = neighbor_table(&src32, NUM_NEIGHBORS)?;
        let table_t = neighbor_table(&tgt32, NUM_NEIGHBORS)?;
        let coarse_tables = if two_stage {
            Some((
                neighbor_table(&src32[..n_s1], NUM_NEIGHBORS)?,
                neighbor_table(&tgt32[..n_t1], NUM_NEIGHBORS)?,
            ))
        } else {
            None
        };
        lap("knn", &mut timings);

        // 3. One pass per hypothesis: the normalised source turned about its centre.
        let map = opts.map.unwrap_or(self.default_map);
        let filter = WeightFilter {
            top_n: opts.top_n,
            threshold: opts.threshold,
        };
        let run_passes = |hyps: &[usize],
                          n_s: usize,
                          n_t: usize,
                          tables: (&crate::knn::NeighborTable, &crate::knn::NeighborTable)|
         -> Result<Vec<Pass>> {
            // The target is the same in every pass: with many passes its neighbourhood,
            // alignment weights and first encoding are computed once (the alignment weights
            // hold N × 32 × 16 floats per layer, 28 MB at 384 points; not worth it for the four
            // passes of the second stage).
            let nb_t = match self.backend() {
                crate::register::Backend::Native if hyps.len() > SECOND_STAGE_HYPOTHESES => {
                    Some(Neighborhood::new_shared(&tgt32[..n_t], tables.1.clone())?)
                }
                _ => None,
            };
            hyps.par_iter()
                .map(|&h| -> Result<Pass> {
                    let r = &rotations[h];
                    let rotated: Vec<[f32; 3]> = net_s[..n_s]
                        .iter()
                        .map(|p| {
                            let q = r * Vector3::from(*p);
                            [q.x as f32, q.y as f32, q.z as f32]
                        })
                        .collect();
                    let output = self.run_network_plain(
                        &rotated,
                        &tgt32[..n_t],
                        tables,
                        nb_t.as_ref(),
                        map,
                        opts.precision,
                    )?;
                    let raw: Vec<f64> = output.weights.iter().map(|&w| w as f64).collect();
                    let filtered = filter_weights(&raw, &filter);
                    let rotated64 = to_f64(&rotated);
                    let matched64 = to_f64(&output.matched);
                    let network_fit = (filtered.num_kept > 0)
                        .then(|| weighted_procrustes(&rotated64, &matched64, &filtered.normalized))
                        .and_then(|fit| fit.ok());
                    Ok(Pass {
                        hypothesis: h,
                        rotated64,
                        matched64,
                        output,
                        filtered,
                        rotated,
                        network_fit,
                    })
                })
                .collect()
        };

        // 4. Candidate poses (network and RANSAC), in input frames, scored without ground truth.
        let score_distance = SCORE_SPACINGS * spacing;
        let ransac_distance = 2.0 * spacing * scale;
        // q = R' (Rh (p − μs) s) + t' over s + μt  ⇒  R = R' Rh, t = t'/s + μt − R μs.
        let to_input = |net: &Isometry3<f64>, rh: &Rotation3<f64>| -> Isometry3<f64> {
            let r = net.rotation.to_rotation_matrix() * rh;
            let t = net.translation.vector / scale + mu_t - r * mu_s;
            isometry(&r, t)
        };
        let short_icp = IcpOptions {
            max_distance: 2.0 * score_distance,
            max_iterations: SCORE_ICP_ITERATIONS,
            method: IcpMethod::PointToPoint,
            ..IcpOptions::default()
        };
        let make_candidates = |passes: &[Pass], first_pass: usize| -> Vec<Candidate> {
            let estimates: Vec<(usize, &'static str, Isometry3<f64>)> = passes
                .par_iter()
                .enumerate()
                .map(|(k, pass)| {
                    let h = pass.hypothesis;
                    let (rotated, matched) = (&pass.rotated64, &pass.matched64);
                    let mut out = Vec::new();
                    let kept: Vec<usize> = (0..rotated.len())
                        .filter(|&i| pass.filtered.thresholded[i] > 0.0)
                        .collect();
                    let xs: Vec<Point3> = kept.iter().map(|&i| rotated[i]).collect();
                    let ys: Vec<Point3> = kept.iter().map(|&i| matched[i]).collect();
                    let mut push = |estimator: &'static str, net: Isometry3<f64>| {
                        out.push((first_pass + k, estimator, to_input(&net, &rotations[h])));
                    };
                    if let Some(fit) = &pass.network_fit {
                        let net = fit.isometry();
                        push("network", net);
                        if let Some(v) = voted_translation(&xs, &ys, &net, ransac_distance) {
                            push("network+vote", v);
                        }
                    }
                    if kept.len() >= 8
                        && let Ok(r) = refine::ransac_correspondences(
                            &xs,
                            &ys,
                            &RansacOptions {
                                max_distance: ransac_distance,
                                max_iterations: RANSAC_ITERATIONS,
                                sample_size: 3,
                                edge_length_ratio: Some(RANSAC_EDGE_RATIO),
                                seed: opts.seed.wrapping_add(h as u64),
                                ..RansacOptions::default()
                            },
                        )
                    {
                        push("ransac", r.target_from_source);
                        if let Some(v) =
                            voted_translation(&xs, &ys, &r.target_from_source, ransac_distance)
                        {
                            push("ransac+vote", v);
                        }
                    }
                    out
                })
                .flatten()
                .collect();
            estimates
                .into_par_iter()
                .map(|(pass, estimator, pose)| {
                    let refined = refine::icp_with_index(
                        &score_s, &full_t, &index_t, None, &pose, &short_icp,
                    )
                    .map(|r| r.target_from_source)
                    .unwrap_or(pose);
                    let q = quality_with_index(&score_s, &index_t, &refined, score_distance);
                    Candidate {
                        hypothesis: passes[pass - first_pass].hypothesis,
                        pass,
                        estimator,
                        pose,
                        refined,
                        score: q.fitness,
                        rmse: q.inlier_rmse,
                    }
                })
                .collect()
        };
        let all: Vec<usize> = (0..rotations.len()).collect();
        let (mut passes, mut candidates) = match &coarse_tables {
            None => {
                let passes = run_passes(&all, n_s1, n_t1, (&table_s, &table_t))?;
                lap("network", &mut timings);
                let candidates = make_candidates(&passes, 0);
                (passes, candidates)
            }
            Some((cs, ct)) => {
                let passes = run_passes(&all, n_s1, n_t1, (cs, ct))?;
                lap("network (first stage)", &mut timings);
                let candidates = make_candidates(&passes, 0);
                lap("score (first stage)", &mut timings);
                (passes, candidates)
            }
        };
        if coarse_tables.is_some() {
            // The hypotheses whose best candidate scored highest, on the whole samples.
            let mut best_of = vec![f64::NEG_INFINITY; rotations.len()];
            for c in &candidates {
                best_of[c.hypothesis] = best_of[c.hypothesis].max(c.score);
            }
            let mut order: Vec<usize> = (0..rotations.len()).collect();
            order.sort_by(|&a, &b| best_of[b].total_cmp(&best_of[a]).then(a.cmp(&b)));
            order.truncate(SECOND_STAGE_HYPOTHESES);
            let second = run_passes(&order, src32.len(), tgt32.len(), (&table_s, &table_t))?;
            lap("network", &mut timings);
            let offset = passes.len();
            candidates.extend(make_candidates(&second, offset));
            passes.extend(second);
        }
        if candidates.is_empty() {
            return Err(PcamError::NoConfidentMatches {
                threshold: opts.threshold.map(|v| v as f32),
                top_n: opts.top_n,
            });
        }
        // Highest score, then lowest rmse, then the first: the same at any thread count.
        let best = (0..candidates.len())
            .reduce(|a, b| {
                let (ca, cb) = (&candidates[a], &candidates[b]);
                if cb.score > ca.score || (cb.score == ca.score && cb.rmse < ca.rmse) {
                    b
                } else {
                    a
                }
            })
            .expect("at least one candidate");
        lap("score", &mut timings);

        // 5. Refinement. With ICP, the best-scoring distinct candidates are all refined and the
        // one with the highest fitness at the data's scale wins: the short ICP of the score can
        // stop short of a basin that the full one reaches.
        let fitness_distance = opts.fitness_distance.unwrap_or(FITNESS_SPACINGS * spacing);
        let mut best = best;
        let mut finals: Vec<(usize, Isometry3<f64>, f64, f64)> = Vec::new();
        let mut fine: Option<FineReport> = None;
        if let Refinement::Icp {
            method,
            max_distance,
        } = opts.refinement
        {
            let mut order: Vec<usize> = (0..candidates.len()).collect();
            order.sort_by(|&a, &b| {
                candidates[b]
                    .score
                    .total_cmp(&candidates[a].score)
                    .then(a.cmp(&b))
            });
            let mut finalists: Vec<usize> = Vec::new();
            for i in order {
                if finalists
                    .iter()
                    .all(|&f| distinct(&candidates[f].refined, &candidates[i].refined, spacing))
                {
                    finalists.push(i);
                    if finalists.len() == FINALISTS {
                        break;
                    }
                }
            }
            let normals = (method == IcpMethod::PointToPlane)
                .then(|| sampling::estimate_normals(&full_t, refine::ICP_NORMAL_NEIGHBORS));
            let icp_opts = IcpOptions {
                max_distance,
                method,
                ..IcpOptions::default()
            };
            finals = finalists
                .par_iter()
                .map(|&i| -> Result<(usize, Isometry3<f64>, f64, f64)> {
                    let r = refine::icp_with_index(
                        &full_s,
                        &full_t,
                        &index_t,
                        normals.as_deref(),
                        &candidates[i].refined,
                        &icp_opts,
                    )?;
                    let q = quality_with_index(
                        &full_s,
                        &index_t,
                        &r.target_from_source,
                        fitness_distance,
                    );
                    Ok((i, r.target_from_source, q.fitness, q.inlier_rmse))
                })
                .collect::<Result<_>>()?;
            // The finalist that fits closest wins, not the one with most points merely within
            // the distance: a pose slid along a wall can gain a few inliers at twice the
            // residual (BENCHMARKS.md, "The final choice and RANSAC").
            let key = |f: &(usize, Isometry3<f64>, f64, f64)| {
                truncated_quadratic_score(f.2, f.3, fitness_distance)
            };
            let top = (0..finals.len())
                .reduce(|a, b| {
                    let (fa, fb) = (&finals[a], &finals[b]);
                    if key(fb) > key(fa) || (key(fb) == key(fa) && fb.3 < fa.3) {
                        b
                    } else {
                        a
                    }
                })
                .expect("at least one finalist");
            finals.swap(0, top);
            lap("icp", &mut timings);
            if opts.fine {
                let inputs = FineInputs::new(source, target, opts.seed)?;
                let (fine_pose, report) = inputs.refine(&finals[0].1, max_distance);
                // The closest rival at a different pose, when it fitted almost as well at the
                // search's resolution, is refined the same way: the input's resolution tells
                // the two apart, and the better one wins.
                let rival = (1..finals.len())
                    .filter(|&k| distinct(&finals[k].1, &finals[0].1, spacing))
                    .max_by(|&a, &b| finals[a].2.total_cmp(&finals[b].2).then(b.cmp(&a)))
                    .filter(|&k| finals[k].2 >= AMBIGUOUS_SCORE_RATIO * finals[0].2);
                let mut chosen_fine = (fine_pose, report);
                if let Some(k) = rival {
                    let (rival_pose, rival_report) = inputs.refine(&finals[k].1, max_distance);
                    let (own, theirs) = (fine_score(&chosen_fine.1), fine_score(&rival_report));
                    let apart = distinct(&rival_pose, &chosen_fine.0, spacing);
                    if apart && theirs > own {
                        finals.swap(0, k);
                        chosen_fine = (rival_pose, rival_report);
                    }
                }
                finals[0].1 = chosen_fine.0;
                fine = Some(chosen_fine.1);
                lap("fine", &mut timings);
            }
            best = finals[0].0;
        }
        let chosen = &candidates[best];
        let pass = &passes[chosen.pass];
        let mut pose = chosen.pose;
        match opts.refinement {
            Refinement::None => {}
            Refinement::Opt => {
                // The DGR step works in the network coordinates of the chosen pass.
                let start = {
                    let r =
                        pose.rotation.to_rotation_matrix() * rotations[chosen.hypothesis].inverse();
                    let t = (pose.translation.vector - mu_t + pose.rotation * mu_s) * scale;
                    isometry(&r, t)
                };
                let opt = refine::dgr_optimize(
                    &pass.rotated64,
                    &pass.matched64,
                    &pass.filtered.normalized,
                    &start,
                    voxel.map(|v| v * scale).unwrap_or(spacing * scale),
                    &DgrOptions::default(),
                )?;
                pose = to_input(&opt, &rotations[chosen.hypothesis]);
                lap("opt", &mut timings);
            }
            Refinement::Icp { .. } => pose = finals[0].1,
        }
        // 6. Fitness at the data's own scale, and the verdict.
        let quality = quality_with_index(&full_s, &index_t, &pose, fitness_distance);
        // A different pose that fits almost as well: after the full refinement when it ran,
        // else among the scored candidates.
        // The verdict's rival stays the search's: judged at the input's resolution instead, a
        // rival that lost was dismissed on too many wrong poses (BENCHMARKS.md, "Precision: the
        // fine stage").
        let rival = if finals.is_empty() {
            candidates
                .iter()
                .filter(|c| distinct(&c.refined, &chosen.refined, spacing))
                .map(|c| (c.hypothesis, c.score))
                .max_by(|a, b| a.1.total_cmp(&b.1))
                .map(|(h, sc)| (h, sc, chosen.score))
        } else {
            finals[1..]
                .iter()
                .filter(|f| distinct(&f.1, &pose, spacing))
                .map(|f| (candidates[f.0].hypothesis, f.2))
                .max_by(|a, b| a.1.total_cmp(&b.1))
                .map(|(h, fit)| (h, fit, quality.fitness))
        };
        let reliability = verdict(
            quality.fitness,
            quality.inlier_rmse,
            fitness_distance,
            rival,
        );
        lap("evaluate", &mut timings);

        let fit_mass = pass.filtered.mass;
        let network_pose = candidates
            .iter()
            .find(|c| c.pass == chosen.pass && c.estimator == "network")
            .map(|c| c.pose)
            .unwrap_or(chosen.pose);
        let unnormalise =
            |pts: &[[f32; 3]], mu: &Vector3<f64>, rot: Option<&Rotation3<f64>>| -> Vec<Point3> {
                pts.iter()
                    .map(|p| {
                        let mut v = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                        if let Some(r) = rot {
                            v = r.inverse() * v;
                        }
                        (v / scale + mu).into()
                    })
                    .collect()
            };
        let report = SearchReport {
            mode,
            hypotheses: rotations.len(),
            best,
            candidates: candidates
                .iter()
                .map(|c| HypothesisScore {
                    hypothesis: c.hypothesis,
                    estimator: c.estimator,
                    score: c.score,
                    rmse: c.rmse,
                    confidence_mass: passes[c.pass].filtered.mass,
                    target_from_source: crate::metrics::matrix_from_isometry(&c.refined),
                })
                .collect(),
            radius,
            scale,
            voxel,
            spacing,
            score_distance,
        };
        // As on the exact path: the chosen pass's weighted matches are (nearly) planar.
        let planar_warning = pass.network_fit.as_ref().is_some_and(|fit| fit.planar);
        Ok(Registration {
            target_from_source: pose,
            network_target_from_source: network_pose,
            source_points: unnormalise(&pass.rotated, &mu_s, Some(&rotations[chosen.hypothesis])),
            matched_points: unnormalise(&pass.output.matched, &mu_t, None),
            matched_indices: pass.output.argmax.clone(),
            target_points: sample_t,
            weights_raw: pass.output.weights.clone(),
            weights: pass.filtered.normalized.clone(),
            confidence_mass: fit_mass,
            num_confident: pass.filtered.num_kept,
            map,
            safeguard_fired: false,
            refinement: opts.refinement,
            planar_warning,
            source_counts,
            target_counts,
            fitness: quality.fitness,
            inlier_rmse: quality.inlier_rmse,
            fitness_distance,
            timings,
            matcher_timings: Vec::new(),
            search: Some(report),
            reliability: Some(reliability),
            fine,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truncated_quadratic_score_is_the_sum_over_the_points() {
        // Residuals of four points at d = 1: two inliers (0.3, 0.6), two outliers.
        let (d, r) = (1.0, [0.3f64, 0.6, 1.5, 2.0]);
        let direct: f64 = r
            .iter()
            .map(|x| (1.0 - x * x / (d * d)).max(0.0))
            .sum::<f64>()
            / 4.0;
        let fitness = 0.5;
        let rmse = ((0.3f64.powi(2) + 0.6f64.powi(2)) / 2.0).sqrt();
        assert!((truncated_quadratic_score(fitness, rmse, d) - direct).abs() < 1e-12);
        // A pose with more inliers at a larger residual scores below a closer one.
        assert!(
            truncated_quadratic_score(0.507, 0.52, 1.0)
                < truncated_quadratic_score(0.483, 0.42, 1.0)
        );
    }

    #[test]
    fn verdict_flags_low_fitness_loose_fits_and_rivals() {
        let d = 0.06;
        assert!(verdict(0.6, 0.4 * d, d, None).reliable);
        assert!(verdict(0.6, 0.4 * d, d, Some((3, 0.5, 0.6))).reliable);
        let low = verdict(0.2, 0.4 * d, d, None);
        assert!(!low.reliable && low.reasons[0].starts_with("low fitness"));
        let loose = verdict(0.6, 0.55 * d, d, None);
        assert!(!loose.reliable && loose.reasons[0].starts_with("loose fit"));
        let rival = verdict(0.6, 0.4 * d, d, Some((3, 0.58, 0.6)));
        assert!(!rival.reliable && rival.reasons[0].contains("hypothesis 3"));
        assert_eq!(
            verdict(0.1, 0.6 * d, d, Some((1, 0.1, 0.1))).reasons.len(),
            3
        );
    }

    #[test]
    fn cube_group_has_24_distinct_proper_rotations_covering_so3() {
        let g = cube_rotations();
        assert_eq!(g.len(), 24);
        assert!(g[0].angle().abs() < 1e-12);
        for (i, a) in g.iter().enumerate() {
            assert!((a.matrix().determinant() - 1.0).abs() < 1e-12);
            for b in &g[i + 1..] {
                assert!(a.angle_to(b) > 1.0);
            }
        }
        // covering radius: random rotations are within 62.8° of the group
        let mut worst = 0.0f64;
        for k in 0..2000 {
            let axis = Vector3::new(
                (k as f64 * 0.37).sin(),
                (k as f64 * 0.71).cos(),
                (k as f64 * 1.3).sin(),
            );
            let r = Rotation3::from_axis_angle(
                &nalgebra::Unit::new_normalize(axis),
                (k as f64 * 0.113) % std::f64::consts::PI,
            );
            let d = g
                .iter()
                .map(|h| h.angle_to(&r))
                .fold(f64::INFINITY, f64::min);
            worst = worst.max(d);
        }
        assert!(worst.to_degrees() < 62.9, "{}", worst.to_degrees());
    }

    #[test]
    fn modes_parse_and_resolve() {
        for m in [
            RotationSearch::None,
            RotationSearch::Yaw,
            RotationSearch::Full,
            RotationSearch::Auto,
        ] {
            assert_eq!(m.name().parse::<RotationSearch>().unwrap(), m);
        }
        assert!(" x ".parse::<RotationSearch>().is_err());
        assert_eq!(
            RotationSearch::Auto.resolve(Some(45.0)),
            RotationSearch::Full
        );
        assert_eq!(
            RotationSearch::Auto.resolve(Some(180.0)),
            RotationSearch::None
        );
        assert_eq!(RotationSearch::Auto.resolve(None), RotationSearch::None);
        assert_eq!(RotationSearch::Yaw.rotations().len(), YAW_HYPOTHESES);
        assert_eq!(RotationSearch::None.rotations().len(), 1);
    }
}
