//! FPFH with RANSAC, and with the matches' spatial compatibility (`pcam_core::geometry::fpfh`), on
//! the bundled real bunny pair turned by a large rotation: the descriptors are rotation-invariant,
//! so each must still find the pose.
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use pcam_core::Point3;
use pcam_core::geometry::fpfh::{FpfhOptions, fpfh_poses};

#[test]
fn fpfh_finds_the_demo_pair_turned_by_150_degrees() {
    let (source, target, gt) = pcam_suite::demo_pair();
    let gt = Isometry3::from_parts(
        Translation3::new(gt[3], gt[7], gt[11]),
        UnitQuaternion::from_matrix(&Matrix3::new(
            gt[0], gt[1], gt[2], gt[4], gt[5], gt[6], gt[8], gt[9], gt[10],
        )),
    );
    let turn = Isometry3::from_parts(
        Translation3::new(0.05, -0.1, 0.02),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_axis_angle(
            &nalgebra::Unit::new_normalize(Vector3::new(1.0, 2.0, -0.5)),
            150f64.to_radians(),
        )),
    );
    let turned: Vec<Point3> = source
        .iter()
        .map(|p| (turn * nalgebra::Point3::from(*p)).coords.into())
        .collect();
    let truth = gt * turn.inverse();
    let voxel = 0.003;
    let down = |pts: &[Point3]| pcam_core::sampling::voxel_downsample(pts, voxel).unwrap();
    for (num_poses, compatible_poses) in [(1, 0), (0, 1)] {
        let case = if num_poses > 0 {
            "RANSAC"
        } else {
            "compatibility"
        };
        let poses = fpfh_poses(
            &down(&turned),
            &down(&target),
            &FpfhOptions {
                voxel,
                max_iterations: 20_000,
                seed: 1,
                max_source_points: 2000,
                num_poses,
                compatible_poses,
                min_angle_deg: 0.0,
            },
        )
        .unwrap();
        let pose = poses.first().unwrap_or_else(|| panic!("{case}: no pose"));
        let (rotation_error, translation_error) = pcam_core::metrics::pose_errors(pose, &truth);
        assert!(
            rotation_error < 3.0,
            "{case}: rotation off by {rotation_error}°"
        );
        assert!(
            translation_error < 0.005,
            "{case}: translation off by {translation_error} m"
        );
    }
}
