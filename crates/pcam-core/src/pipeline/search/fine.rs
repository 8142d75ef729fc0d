//! The fine stage: ICP on the input clouds down to their own point spacing from the winning
//! finalist, and the pose's uncertainty.

use nalgebra::Isometry3;

use super::finalists::Finalist;
use super::report::FineReport;
use super::score::{FITNESS_SPACINGS, spacing_quantile};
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

/// Stage fine: the winner (`finals[0]`) refined at the input's resolution, starting at half the
/// coarse ICP distance `icp_distance`; `finals[0].pose` becomes the fine pose. The finalists are
/// not compared again there: at the input's resolution a LiDAR sweep turned about its sensor
/// keeps its scan rings on the other's, and a street turned 90° outscored the right pose on every
/// BALM pair where the two met (BENCHMARKS.md, "Hypotheses from compatible matches").
pub(crate) fn fine_stage(
    finals: &mut [Finalist],
    (source, target): (&[Point3], &[Point3]),
    seed: u64,
    icp_distance: f64,
) -> Result<FineReport> {
    let inputs = FineInputs::new(source, target, seed)?;
    let (pose, report) = inputs.refine(&finals[0].pose, icp_distance);
    finals[0].pose = pose;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    fn finalist(candidate: usize, pose: Isometry3<f64>, fitness: f64) -> Finalist {
        Finalist {
            candidate,
            pose,
            fitness,
            rmse: 0.01,
            close_score: fitness,
            choice_score: fitness,
        }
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
        let report = fine_stage(&mut finals, (&source, &target), 0, 0.2).unwrap();
        assert!(report.input_spacing > 0.0 && !report.levels.is_empty());
        let moved = finals[0].pose.translation.vector - truth.translation.vector;
        assert!(moved.norm() < 2e-3, "{moved:?} {:?}", report.warnings);
        assert!(report.fitness > 0.9, "{}", report.fitness);
    }
}
