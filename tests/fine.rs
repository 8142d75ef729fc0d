//! The fine stage and the pose's uncertainty on the demo pair (two real Stanford bunny range
//! scans with scanner ground truth): the information matrix and fitness against Open3D's on the
//! same files (`tests/data/open3d-information-demo.json`, made once with open3d), and the default
//! pipeline's pose with and without the stage.

use nalgebra::Matrix4;
use pcam_core::metrics::{isometry_from_parts, rotation_error_deg, translation_error};
use pcam_core::{Model, PipelineSettings, Point3};
use serde_json::Value;

fn demo() -> (Vec<Point3>, Vec<Point3>, Matrix4<f64>) {
    let (source, target, gt) = pcam_suite::demo_pair();
    (source, target, Matrix4::from_row_slice(&gt))
}

#[test]
fn information_matrix_and_fitness_match_open3d_on_the_demo_pair() {
    let (s, t, gt) = demo();
    let text = std::fs::read_to_string(
        pcam_suite::repo_root().join("tests/data/open3d-information-demo.json"),
    )
    .unwrap();
    let o3d: Value = serde_json::from_str(&text).unwrap();
    let d = o3d["max_distance"].as_f64().unwrap();
    let pose = isometry_from_parts(
        &gt.fixed_view::<3, 3>(0, 0).into_owned(),
        &gt.fixed_view::<3, 1>(0, 3).into_owned(),
    );
    let (q, info) = pcam_core::refine::information_matrix(&s, &t, &pose, d).unwrap();
    // The same correspondences: a point exactly at the distance could go either way in float32
    // files read as f64, so allow a handful.
    let n = o3d["num_correspondences"].as_u64().unwrap() as f64;
    assert!(
        (q.num_inliers as f64 - n).abs() <= 3.0,
        "{} vs {n}",
        q.num_inliers
    );
    assert!((q.fitness - o3d["fitness"].as_f64().unwrap()).abs() < 1e-4);
    assert!((q.inlier_rmse - o3d["inlier_rmse"].as_f64().unwrap()).abs() < 1e-3 * q.inlier_rmse);
    let expected = &o3d["information_matrix"];
    let scale = (0..6)
        .flat_map(|i| (0..6).map(move |j| (i, j)))
        .map(|(i, j)| expected[i][j].as_f64().unwrap().abs())
        .fold(0.0, f64::max);
    for i in 0..6 {
        for j in 0..6 {
            let e = expected[i][j].as_f64().unwrap();
            assert!(
                (info[(i, j)] - e).abs() <= 1e-3 * scale,
                "information[{i}][{j}]: {} against Open3D's {e}",
                info[(i, j)]
            );
        }
    }
}

#[test]
fn the_fine_stage_brings_the_default_pose_to_the_scanner_ground_truth() {
    let root = pcam_suite::repo_root();
    let model = Model::load(&root.join("models/pcam-default.safetensors")).unwrap();
    let conv = model.convention().unwrap();
    let (s, t, gt) = demo();
    let run = |fine: bool| {
        let settings = PipelineSettings {
            fine: Some(fine),
            ..PipelineSettings::default()
        };
        let resolved = settings.resolve(conv.as_ref(), &s, &t, "--icp-distance");
        let r = model.register(&s, &t, &resolved.options).unwrap();
        let m = r.target_from_source.to_homogeneous();
        let re = rotation_error_deg(
            &m.fixed_view::<3, 3>(0, 0).into_owned(),
            &gt.fixed_view::<3, 3>(0, 0).into_owned(),
        );
        let te = translation_error(
            &m.fixed_view::<3, 1>(0, 3).into_owned(),
            &gt.fixed_view::<3, 1>(0, 3).into_owned(),
        );
        (re, te, r)
    };
    let (re_coarse, te_coarse, coarse) = run(false);
    let (re_fine, te_fine, fine) = run(true);
    assert!(coarse.fine.is_none());
    let report = fine.fine.as_ref().expect("the fine stage ran");
    assert!(report.applied, "{:?}", report.warnings);
    // Measured: 0.16° / 0.30 mm coarse, 0.053° / 0.05 mm fine (0.065° / 0.06 mm when the last
    // level was at two spacings; the scanner's ground truth is good to well under a millimetre).
    assert!(
        re_fine < 0.1 && te_fine < 2e-4,
        "fine {re_fine}° {te_fine} (coarse {re_coarse}° {te_coarse})"
    );
    assert!(re_fine < re_coarse && te_fine < te_coarse);
    // The standard deviations are positive, and optimistic: the errors left are larger than one σ
    // (docs/uncertainty.md).
    let rot = report.rotation_std_deg.unwrap();
    let tra = report.translation_std.unwrap();
    assert!(rot.iter().all(|&v| v > 0.0 && v < 0.05), "{rot:?}");
    assert!(tra.iter().all(|&v| v > 0.0 && v < 1e-4), "{tra:?}");
    assert!(report.fitness > 0.8 && report.constraint_ratio > 0.01);
}
