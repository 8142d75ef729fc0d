//! Free space seen by a sensor at a cloud's origin: a range image of the nearest return per
//! direction, and the share of another cloud's points that sit in front of those returns (where
//! the sensor saw through them).
//!
//! A scan taken from its sensor's frame (a LiDAR sweep, a depth frame, a fragment fused in its
//! first camera's frame, as in 3DMatch) records empty space between the sensor and every return.
//! A wrong pose that lays a symmetric room onto itself can fit the surfaces better than the
//! truth, but it puts the other scan's furniture and walls into that empty space.

use nalgebra::Isometry3;

use super::Point3;
use super::metrics::transform_points;

/// Width of a range-image bin in azimuth and elevation, degrees.
pub const BIN_DEGREES: f64 = 2.0;

/// The nearest range per direction, seen from the origin.
pub struct RangeImage {
    bin: f64,
    columns: usize,
    rows: usize,
    nearest: Vec<f64>,
}

impl RangeImage {
    /// The range image of `points` (sensor at the origin) with bins of `bin_degrees`.
    pub fn new(points: &[Point3], bin_degrees: f64) -> Self {
        let bin = bin_degrees.to_radians();
        let columns = (std::f64::consts::TAU / bin).ceil() as usize + 1;
        let rows = (std::f64::consts::PI / bin).ceil() as usize + 1;
        let mut image = RangeImage {
            bin,
            columns,
            rows,
            nearest: vec![f64::INFINITY; columns * rows],
        };
        for p in points {
            if let Some((cell, range)) = image.cell(p) {
                let slot = &mut image.nearest[cell];
                *slot = slot.min(range);
            }
        }
        image
    }

    /// The bin of `p` and its range; `None` at the origin or for a non-finite point.
    fn cell(&self, p: &Point3) -> Option<(usize, f64)> {
        let range = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        if !(range > 0.0 && range.is_finite()) {
            return None;
        }
        let azimuth = p[1].atan2(p[0]) + std::f64::consts::PI;
        let elevation = (p[2] / range).clamp(-1.0, 1.0).asin() + std::f64::consts::FRAC_PI_2;
        let column = ((azimuth / self.bin) as usize).min(self.columns - 1);
        let row = ((elevation / self.bin) as usize).min(self.rows - 1);
        Some((row * self.columns + column, range))
    }

    /// The nearest return in the direction of `p`, if the sensor saw one there.
    pub fn nearest_return(&self, p: &Point3) -> Option<f64> {
        self.nearest_return_and_range(p).map(|(nearest, _)| nearest)
    }

    /// The nearest return in the direction of `p` and the range of `p`.
    fn nearest_return_and_range(&self, p: &Point3) -> Option<(f64, f64)> {
        let (cell, range) = self.cell(p)?;
        let r = self.nearest[cell];
        r.is_finite().then_some((r, range))
    }
}

/// What a sensor's free space says of another cloud's points.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FreeSpaceCounts {
    /// Points more than the margin in front of the sensor's nearest return in their direction.
    pub violations: usize,
    /// Points within the margin of that return.
    pub consistent: usize,
}

impl FreeSpaceCounts {
    /// Violations over the points the sensor could judge (violations and consistent ones; a point
    /// behind the return is hidden from it and says nothing). 0 when none could be judged.
    pub fn share(&self) -> f64 {
        let judged = self.violations + self.consistent;
        if judged == 0 {
            0.0
        } else {
            self.violations as f64 / judged as f64
        }
    }
}

/// `others` (already in the sensor's frame) against `image`, with `margin` the range tolerance.
pub fn free_space_counts(image: &RangeImage, others: &[Point3], margin: f64) -> FreeSpaceCounts {
    let mut counts = FreeSpaceCounts::default();
    for p in others {
        let Some((nearest, range)) = image.nearest_return_and_range(p) else {
            continue;
        };
        if range < nearest - margin {
            counts.violations += 1;
        } else if range <= nearest + margin {
            counts.consistent += 1;
        }
    }
    counts
}

/// Both clouds' range images, each from its sensor at its origin: built once, they judge any
/// number of poses of the pair.
pub struct PairViews {
    source: RangeImage,
    target: RangeImage,
}

impl PairViews {
    /// The range images of `source` and `target` (each sensor at its cloud's origin).
    pub fn new(source: &[Point3], target: &[Point3]) -> Self {
        let (source, target) = rayon::join(
            || RangeImage::new(source, BIN_DEGREES),
            || RangeImage::new(target, BIN_DEGREES),
        );
        PairViews { source, target }
    }

    /// The free-space violation of `target_from_source`: the larger of the two shares (the
    /// source moved into the target's view, the target moved back into the source's).
    pub fn violation(
        &self,
        source: &[Point3],
        target: &[Point3],
        target_from_source: &Isometry3<f64>,
        margin: f64,
    ) -> f64 {
        let (in_target, in_source) = rayon::join(
            || {
                free_space_counts(
                    &self.target,
                    &transform_points(target_from_source, source),
                    margin,
                )
                .share()
            },
            || {
                free_space_counts(
                    &self.source,
                    &transform_points(&target_from_source.inverse(), target),
                    margin,
                )
                .share()
            },
        );
        in_target.max(in_source)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    /// A wall at x = `x`, 2 × 2 wide, seen from the origin.
    fn wall(x: f64) -> Vec<Point3> {
        (0..41)
            .flat_map(|i| (0..41).map(move |j| [x, -1.0 + 0.05 * i as f64, -1.0 + 0.05 * j as f64]))
            .collect()
    }

    #[test]
    fn points_in_front_of_the_returns_violate_behind_are_hidden() {
        let image = RangeImage::new(&wall(3.0), BIN_DEGREES);
        // Straight ahead the wall is 3 away.
        assert!((image.nearest_return(&[5.0, 0.0, 0.0]).unwrap() - 3.0).abs() < 0.01);
        // Behind the sensor nothing was seen.
        assert_eq!(image.nearest_return(&[-1.0, 0.0, 0.0]), None);
        let on = free_space_counts(&image, &wall(3.02), 0.1);
        assert_eq!(on.violations, 0);
        assert!(on.consistent > 1000);
        // Nearer, the wall spans more directions than the sensor saw: only those it saw count.
        let in_front = free_space_counts(&image, &wall(2.0), 0.1);
        assert_eq!(in_front.consistent, 0);
        assert!(in_front.violations > 500);
        assert_eq!(in_front.share(), 1.0);
        let behind = free_space_counts(&image, &wall(4.0), 0.1);
        assert_eq!(behind, FreeSpaceCounts::default());
        assert_eq!(behind.share(), 0.0);
        // The origin and non-finite points fall in no bin.
        assert_eq!(
            free_space_counts(&image, &[[0.0; 3], [f64::NAN, 0.0, 0.0]], 0.1),
            FreeSpaceCounts::default()
        );
    }

    #[test]
    fn a_pose_that_moves_a_wall_into_the_other_view_violates_both_ways() {
        // Two sensors 1 apart along y, both facing the same wall at x = 3 in the target frame.
        let target = wall(3.0);
        let source_from_target = Isometry3::from_parts(
            Translation3::new(0.0, -1.0, 0.0),
            UnitQuaternion::identity(),
        );
        let source = transform_points(&source_from_target, &target);
        let truth = source_from_target.inverse();
        // One pair of range images judges every pose.
        let views = PairViews::new(&source, &target);
        let violation = |pose: &Isometry3<f64>| views.violation(&source, &target, pose, 0.1);
        assert!(violation(&truth) < 0.01);
        // Turned 180° about z around the target's sensor: the wall lands behind it, out of view
        // (nothing to judge); shifted 1.5 towards the sensor, it stands in the seen free space.
        let shifted = Isometry3::from_parts(
            Translation3::new(-1.5, 0.0, 0.0),
            UnitQuaternion::identity(),
        ) * truth;
        assert!(violation(&shifted) > 0.9);
        let turned = Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI),
        ) * truth;
        assert_eq!(violation(&turned), 0.0);
    }
}
