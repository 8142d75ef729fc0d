//! What every stage of the search measures by: the spacing of the data, the distances that are
//! multiples of it, when two poses are different, and the truncated quadratic score.

use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::Point3;
use crate::sampling::{self, PointIndex};

/// Score distance, ICP distance and fitness distance in multiples of the spacing.
pub const SCORE_SPACINGS: f64 = 1.5;
/// ICP distance in multiples of the spacing.
pub const ICP_SPACINGS: f64 = 2.0;
/// Fitness distance in multiples of the spacing.
pub const FITNESS_SPACINGS: f64 = 1.5;
/// Two candidates are "different poses" beyond this rotation (degrees) ...
const DISTINCT_ROTATION_DEG: f64 = 10.0;
/// ... or this translation, in multiples of the spacing.
pub(crate) const DISTINCT_TRANSLATION_SPACINGS: f64 = 5.0;

/// `Σ max(0, 1 − r²/d²) / N` over the source points, from Open3D's fitness and inlier RMSE at
/// the distance `d` (`fitness − fitness · rmse² / d²`): a truncated quadratic that counts an
/// inlier by how close it lies.
pub(crate) fn truncated_quadratic_score(fitness: f64, inlier_rmse: f64, max_distance: f64) -> f64 {
    fitness * (1.0 - (inlier_rmse / max_distance).powi(2))
}

/// Median nearest-neighbour spacing of up to 1000 seeded points of `points`.
pub(crate) fn median_spacing(points: &[Point3], index: &PointIndex, seed: u64) -> f64 {
    spacing_quantile(points, index, seed, 0.5)
}

/// The `quantile` of the nearest-neighbour distances of up to 1000 seeded points of `points`.
pub(crate) fn spacing_quantile(
    points: &[Point3],
    index: &PointIndex,
    seed: u64,
    quantile: f64,
) -> f64 {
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

/// The isometry of a rotation and a translation.
pub(crate) fn isometry(r: &Rotation3<f64>, t: Vector3<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_rotation_matrix(r),
    )
}

/// Whether two poses differ by more than [`DISTINCT_ROTATION_DEG`] or
/// [`DISTINCT_TRANSLATION_SPACINGS`] spacings.
pub(crate) fn distinct(a: &Isometry3<f64>, b: &Isometry3<f64>, spacing: f64) -> bool {
    a.rotation.angle_to(&b.rotation).to_degrees() > DISTINCT_ROTATION_DEG
        || (a.translation.vector - b.translation.vector).norm()
            > DISTINCT_TRANSLATION_SPACINGS * spacing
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
    fn poses_are_distinct_beyond_ten_degrees_or_five_spacings() {
        let id = Isometry3::identity();
        let turn = |deg: f64| {
            isometry(
                &Rotation3::from_axis_angle(&Vector3::z_axis(), deg.to_radians()),
                Vector3::zeros(),
            )
        };
        let shift = |d: f64| isometry(&Rotation3::identity(), Vector3::new(d, 0.0, 0.0));
        assert!(!distinct(&id, &turn(9.9), 0.1));
        assert!(distinct(&id, &turn(10.1), 0.1));
        assert!(!distinct(&id, &shift(0.49), 0.1));
        assert!(distinct(&id, &shift(0.51), 0.1));
        assert!(!distinct(&shift(0.51), &shift(0.51), 0.1));
    }

    #[test]
    fn spacing_is_the_nearest_neighbour_distance() {
        // A line of points 0.2 apart, one in ten with gaps of 0.5 on both sides: the median
        // spacing is 0.2, the largest 0.5.
        let mut x = 0.0;
        let pts: Vec<Point3> = (0..200)
            .map(|i| {
                x += if i % 10 == 9 || i % 10 == 0 { 0.5 } else { 0.2 };
                [x, 0.0, 0.0]
            })
            .collect();
        let index = PointIndex::new(&pts).unwrap();
        assert!((median_spacing(&pts, &index, 0) - 0.2).abs() < 1e-9);
        assert!((spacing_quantile(&pts, &index, 0, 1.0) - 0.5).abs() < 1e-9);
        assert_eq!(
            spacing_quantile(&pts[..1], &PointIndex::new(&pts[..1]).unwrap(), 0, 0.5),
            0.0
        );
    }
}
