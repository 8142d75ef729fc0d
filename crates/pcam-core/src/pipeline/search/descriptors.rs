//! Hypotheses from the data: the poses that FPFH descriptor matches vote for (RANSAC's and the
//! matches' spatial compatibility's), on the search's clouds voxelised a little coarser. The
//! best one's rotation becomes the first hypothesis the network tries, and the poses themselves
//! candidates.

use nalgebra::Isometry3;

use super::prepare::SearchInput;
use crate::error::Result;
use crate::geometry::fpfh::{DescribedCloud, FpfhOptions, poses_between};
use crate::sampling;

/// The descriptors' voxel, in search spacings: at 1.4 the real pairs of `shared/data` gave 38 of
/// 53 right poses from FPFH alone, at 2.0 33 (BENCHMARKS.md, "Hypotheses from the data").
pub(crate) const DESCRIPTOR_VOXEL_SPACINGS: f64 = 1.4;
/// RANSAC samples over the descriptor matches. Low-overlap pairs need many: at 20 000 the tuning
/// pairs gave 0 of 13 3DLoMatch poses, at 100 000 3 (BENCHMARKS.md, "Hypotheses from the data,
/// without the 24").
const DESCRIPTOR_RANSAC_ITERATIONS: usize = 100_000;
/// Source points matched by descriptor (a seeded sample; 8000 found fewer right poses).
const DESCRIPTOR_SOURCE_POINTS: usize = 2000;
/// RANSAC's best poses kept, with rotations at least [`DESCRIPTOR_MIN_ANGLE_DEG`] apart: the
/// runners-up become candidates too (a symmetric room votes for two or more).
const DESCRIPTOR_POSES: usize = 3;
/// Poses from the matches' spatial compatibility, beside RANSAC's: at 1 % right matches its
/// seeds find poses that RANSAC's samples miss (3DLoMatch 1 → 3 of 13 right, the seed-901 rooms
/// 13 → 15 of 24: BENCHMARKS.md, "Hypotheses from compatible matches").
const COMPATIBLE_POSES: usize = 3;
/// The least angle between two kept descriptor poses.
const DESCRIPTOR_MIN_ANGLE_DEG: f64 = 15.0;

/// The clouds' descriptors kept between the two directions of the reverse check: (the
/// search's source, its target).
#[derive(Default)]
pub(crate) struct DescriptorMemo(Option<(DescribedCloud, DescribedCloud)>);

impl DescriptorMemo {
    /// The memo of the search the other way round: the two clouds swapped.
    pub fn swapped(self) -> Self {
        DescriptorMemo(self.0.map(|(s, t)| (t, s)))
    }
}

/// The poses FPFH matches vote for, in input frames, best first; empty when RANSAC finds none.
/// The clouds' descriptors come from `memo` when it holds those of the same points at the same
/// voxel (the reverse check's search), else they are computed and kept there.
pub(crate) fn descriptor_poses(
    input: &SearchInput,
    seed: u64,
    memo: &mut DescriptorMemo,
) -> Result<Vec<Isometry3<f64>>> {
    let voxel = DESCRIPTOR_VOXEL_SPACINGS * input.spacing;
    let (source, target) = rayon::join(
        || sampling::voxel_downsample(&input.full_s, voxel),
        || sampling::voxel_downsample(&input.full_t, voxel),
    );
    let (source, target) = (source?, target?);
    let known =
        |c: &DescribedCloud, points: &[crate::Point3]| c.voxel == voxel && c.points == points;
    let described = match memo.0.take() {
        Some((s, t)) if known(&s, &source) && known(&t, &target) => (s, t),
        _ => {
            let (s, t) = rayon::join(
                || DescribedCloud::new(source, voxel),
                || DescribedCloud::new(target, voxel),
            );
            (s?, t?)
        }
    };
    let poses = poses_between(
        &described.0,
        &described.1,
        &FpfhOptions {
            voxel,
            max_iterations: DESCRIPTOR_RANSAC_ITERATIONS,
            seed,
            max_source_points: DESCRIPTOR_SOURCE_POINTS,
            num_poses: DESCRIPTOR_POSES,
            compatible_poses: COMPATIBLE_POSES,
            min_angle_deg: DESCRIPTOR_MIN_ANGLE_DEG,
        },
    );
    memo.0 = Some(described);
    poses
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Point3;
    use crate::pipeline::search::prepare::prepare;
    use crate::pipeline::types::{RegisterOptions, Units};
    use nalgebra::{Rotation3, Translation3, UnitQuaternion};

    /// A bumpy patch of 4000 seeded random points, 2 units across, with no symmetry.
    fn surface() -> Vec<Point3> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(2);
        (0..4000)
            .map(|_| {
                let (x, y): (f64, f64) = (rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
                [
                    x,
                    y,
                    0.3 * (3.0 * x).sin() * (2.0 * y).cos() + 0.2 * x * y + 0.1 * x * x,
                ]
            })
            .collect()
    }

    /// The points of `target` that `keep` keeps, moved by the inverse of `truth` (so that
    /// `truth` registers them onto `target`), and the options of these tests.
    fn source_of(
        target: &[Point3],
        truth: &Isometry3<f64>,
        keep: impl Fn(&Point3) -> bool,
    ) -> (Vec<Point3>, RegisterOptions) {
        let source = target
            .iter()
            .filter(|p| keep(p))
            .map(|p| (truth.inverse() * nalgebra::Point3::from(*p)).coords.into())
            .collect();
        let opts = RegisterOptions {
            units: Units::ScaleFree,
            voxel: Some(0.025),
            ..RegisterOptions::default()
        };
        (source, opts)
    }

    #[test]
    fn the_descriptor_pose_of_a_turned_copy_is_the_turn() {
        let target = surface();
        let truth = Isometry3::from_parts(
            Translation3::new(0.2, -0.1, 0.3),
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_euler_angles(2.0, -0.6, 1.1)),
        );
        let (source, opts) = source_of(&target, &truth, |p| p[0] > -0.6);
        let input = prepare(&source, &target, &opts).unwrap();
        let poses = descriptor_poses(&input, 3, &mut DescriptorMemo::default()).unwrap();
        let pose = poses.first().expect("a pose");
        let (rotation_error, translation_error) = crate::metrics::pose_errors(pose, &truth);
        assert!(rotation_error < 5.0, "rotation off by {rotation_error}°");
        assert!(
            translation_error < 0.1,
            "translation off by {translation_error}"
        );
    }

    #[test]
    fn the_search_the_other_way_round_takes_the_descriptors_as_they_are() {
        let target = surface();
        let truth = Isometry3::from_parts(
            Translation3::new(0.1, 0.2, -0.1),
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_euler_angles(0.4, 1.2, -0.3)),
        );
        let (source, opts) = source_of(&target, &truth, |p| p[1] < 0.5);
        let forward = prepare(&source, &target, &opts).unwrap();
        let mut memo = DescriptorMemo::default();
        descriptor_poses(&forward, 3, &mut memo).unwrap();
        let (kept_s, kept_t) = memo.0.clone().expect("kept");
        // The clouds swapped: the same descriptors, swapped, and the poses found without them.
        let reverse = prepare(&target, &source, &opts).unwrap();
        let mut swapped = memo.swapped();
        let reused = descriptor_poses(&reverse, 3, &mut swapped).unwrap();
        let alone = descriptor_poses(&reverse, 3, &mut DescriptorMemo::default()).unwrap();
        assert!(!alone.is_empty());
        assert_eq!(reused, alone);
        assert_eq!(swapped.0, Some((kept_t, kept_s)));
        // Other clouds replace what the memo held.
        let mut stale = DescriptorMemo::default();
        descriptor_poses(&forward, 3, &mut stale).unwrap();
        let again = descriptor_poses(&reverse, 3, &mut stale).unwrap();
        assert_eq!(again, alone);
        assert_eq!(
            stale.0.unwrap().0.points.len(),
            swapped.0.unwrap().0.points.len()
        );
    }
}
