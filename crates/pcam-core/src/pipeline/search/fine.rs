//! The fine stage: ICP on the input clouds down to their own point spacing from the winning
//! finalist, and the pose's uncertainty; a close rival at a different pose is refined the same
//! way, and the better of the two at the input's resolution is kept.

use nalgebra::Isometry3;

use super::finalists::Finalist;
use super::report::FineReport;
use super::score::{FITNESS_SPACINGS, distinct, spacing_quantile, truncated_quadratic_score};
use super::verdict::AMBIGUOUS_SCORE_RATIO;
use crate::Point3;
use crate::error::Result;
use crate::refine::{self, FINE_END_SPACINGS, FINE_SOURCE_POINTS, FineResult};
use crate::sampling::{self, PointIndex};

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
pub(crate) struct FineInputs<'a> {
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

/// The finalist (after the winner) that rivals it: the best fit at a pose distinct from the
/// winner's, when it fitted almost as well ([`AMBIGUOUS_SCORE_RATIO`]) at the search's
/// resolution; the earlier on ties.
pub(crate) fn close_rival(finals: &[Finalist], spacing: f64) -> Option<usize> {
    (1..finals.len())
        .filter(|&k| distinct(&finals[k].pose, &finals[0].pose, spacing))
        .max_by(|&a, &b| {
            finals[a]
                .fitness
                .total_cmp(&finals[b].fitness)
                .then(b.cmp(&a))
        })
        .filter(|&k| finals[k].fitness >= AMBIGUOUS_SCORE_RATIO * finals[0].fitness)
}

/// Stage fine: the winner (`finals[0]`) refined at the input's resolution, starting at half the
/// coarse ICP distance `icp_distance`; its close rival too, and the rival takes first place
/// when it scores higher there at a pose still distinct. `finals[0].pose` becomes the fine pose.
pub(crate) fn fine_stage(
    finals: &mut [Finalist],
    (source, target): (&[Point3], &[Point3]),
    seed: u64,
    icp_distance: f64,
    spacing: f64,
) -> Result<FineReport> {
    let inputs = FineInputs::new(source, target, seed)?;
    let mut chosen = inputs.refine(&finals[0].pose, icp_distance);
    if let Some(k) = close_rival(finals, spacing) {
        let (rival_pose, rival_report) = inputs.refine(&finals[k].pose, icp_distance);
        let (own, theirs) = (fine_score(&chosen.1), fine_score(&rival_report));
        let apart = distinct(&rival_pose, &chosen.0, spacing);
        if apart && theirs > own {
            finals.swap(0, k);
            chosen = (rival_pose, rival_report);
        }
    }
    finals[0].pose = chosen.0;
    Ok(chosen.1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    fn at(x: f64) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::new(x, 0.0, 0.0), UnitQuaternion::identity())
    }

    fn finalist(candidate: usize, pose: Isometry3<f64>, fitness: f64) -> Finalist {
        Finalist {
            candidate,
            pose,
            fitness,
            rmse: 0.01,
            close_score: fitness,
        }
    }

    #[test]
    fn the_close_rival_is_distinct_and_nearly_as_fit() {
        let f = [
            finalist(0, at(0.0), 0.60),
            finalist(1, at(0.2), 0.59),
            finalist(2, at(3.0), 0.56),
            finalist(3, at(6.0), 0.57),
        ];
        // 0.2 is the same pose at spacing 0.1; 3 fits better than 2; 0.57 ≥ 0.92 · 0.6.
        assert_eq!(close_rival(&f, 0.1), Some(3));
        let far = [finalist(0, at(0.0), 0.60), finalist(1, at(3.0), 0.50)];
        assert_eq!(close_rival(&far, 0.1), None);
        assert_eq!(close_rival(&f[..1], 0.1), None);
    }

    /// A wavy surface sampled on a grid of spacing `h`.
    fn surface(n: usize, h: f64) -> Vec<Point3> {
        (0..n * n)
            .map(|i| {
                let (x, y) = ((i % n) as f64 * h, (i / n) as f64 * h);
                [x, y, 0.3 * (x * 2.0).sin() * (y * 1.5).cos()]
            })
            .collect()
    }

    #[test]
    fn the_fine_stage_closes_a_small_offset() {
        let target = surface(60, 0.05);
        let truth = Isometry3::from_parts(
            Translation3::new(0.01, -0.02, 0.01),
            UnitQuaternion::from_euler_angles(0.01, 0.0, -0.01),
        );
        // source = truth⁻¹ · target, so that target_from_source = truth.
        let source: Vec<Point3> = target
            .iter()
            .map(|p| (truth.inverse() * nalgebra::Point3::from(*p)).coords.into())
            .collect();
        let mut finals = [finalist(0, Isometry3::identity(), 0.5)];
        let report = fine_stage(&mut finals, (&source, &target), 0, 0.2, 0.05).unwrap();
        assert!(report.input_spacing > 0.0 && !report.levels.is_empty());
        let moved = finals[0].pose.translation.vector - truth.translation.vector;
        assert!(moved.norm() < 2e-3, "{moved:?} {:?}", report.warnings);
        assert!(fine_score(&report) > 0.5, "{}", fine_score(&report));
    }
}
