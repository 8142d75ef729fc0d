//! Golden-pair tests of the bundled model (`models/pcam-default.safetensors`) on the demo pair,
//! two real Stanford bunny range scans 34° apart with scanner ground truth (sub-millimetre).
//! Thresholds are set from what the shipped model measured (see `models/pcam-default.md`), with
//! margin: they catch a regression of the engine or of the model file, not noise.

use nalgebra::Matrix4;
use pcam_core::metrics::{rotation_error_deg, translation_error};
use pcam_core::refine::IcpMethod;
use pcam_core::search::{
    LOW_FITNESS_FREE_SPACE_JUDGED, MAX_FREE_SPACE_VIOLATION, MAX_LOW_FITNESS_RMSE_RATIO,
    MAX_RELIABLE_RMSE_RATIO,
};
use pcam_core::{Model, Point3, Refinement, RegisterOptions};

fn bundled() -> Model {
    Model::load(&pcam_suite::repo_root().join("models/pcam-default.safetensors"))
        .expect("bundled model")
}

fn demo() -> (Vec<Point3>, Vec<Point3>, Matrix4<f64>) {
    let (source, target, gt) = pcam_suite::demo_pair();
    (source, target, Matrix4::from_row_slice(&gt))
}

fn errors(r: &pcam_core::Registration, gt: &Matrix4<f64>) -> (f64, f64) {
    pose_errors(&r.target_from_source, gt)
}

fn pose_errors(pose: &nalgebra::Isometry3<f64>, gt: &Matrix4<f64>) -> (f64, f64) {
    let m = pose.to_homogeneous();
    let re = rotation_error_deg(
        &m.fixed_view::<3, 3>(0, 0).into(),
        &gt.fixed_view::<3, 3>(0, 0).into(),
    );
    let te = translation_error(
        &m.fixed_view::<3, 1>(0, 3).into(),
        &gt.fixed_view::<3, 1>(0, 3).into(),
    );
    (re, te)
}

fn icp() -> Refinement {
    Refinement::Icp {
        method: IcpMethod::PointToPoint,
        max_distance: 0.01,
    }
}

#[test]
fn bundled_model_registers_the_demo_pair() {
    let model = bundled();
    let (s, t, gt) = demo();
    let net = model.register(&s, &t, &RegisterOptions::default()).unwrap();
    let (re, te) = errors(&net, &gt);
    eprintln!(
        "network only: RE {re:.2}°, TE {te:.4} m, fitness {:.3}",
        net.fitness
    );
    assert!(
        re < 15.0 && te < 0.05,
        "network only: RE {re:.2}°, TE {te:.4} m"
    );

    let refined = model
        .register(
            &s,
            &t,
            &RegisterOptions {
                refinement: icp(),
                ..RegisterOptions::default()
            },
        )
        .unwrap();
    let (re, te) = errors(&refined, &gt);
    eprintln!(
        "with ICP (1 cm): RE {re:.2}°, TE {te:.4} m, fitness {:.3}",
        refined.fitness
    );
    assert!(
        re < 2.0 && te < 0.005,
        "with ICP: RE {re:.2}°, TE {te:.4} m"
    );
    assert!(refined.fitness > 0.8);
}

#[test]
fn swapping_source_and_target_gives_the_inverse() {
    let model = bundled();
    let (s, t, _) = demo();
    let opts = RegisterOptions {
        refinement: icp(),
        ..RegisterOptions::default()
    };
    let forward = model.register(&s, &t, &opts).unwrap().target_from_source;
    let backward = model.register(&t, &s, &opts).unwrap().target_from_source;
    let round_trip = backward * forward;
    let angle = round_trip.rotation.angle().to_degrees();
    let shift = round_trip.translation.vector.norm();
    eprintln!("round trip: {angle:.3}°, {shift:.5} m");
    assert!(
        angle < 2.0 && shift < 0.005,
        "round trip {angle:.3}°, {shift:.5} m"
    );
}

/// The options a user gets with no flag at all: the model file's convention resolved by the core.
fn default_pipeline(model: &Model, s: &[Point3], t: &[Point3]) -> RegisterOptions {
    let conv = model.convention().unwrap();
    assert!(
        conv.is_some(),
        "the bundled model carries its input convention"
    );
    pcam_core::PipelineSettings::default()
        .resolve(conv.as_ref(), s, t, "--icp-distance")
        .options
}

fn turned(
    points: &[Point3],
    axis: [f64; 3],
    degrees: f64,
) -> (Vec<Point3>, nalgebra::Isometry3<f64>) {
    let r = nalgebra::Rotation3::from_axis_angle(
        &nalgebra::Unit::new_normalize(nalgebra::Vector3::from(axis)),
        degrees.to_radians(),
    );
    let iso = nalgebra::Isometry3::from_parts(
        nalgebra::Translation3::identity(),
        nalgebra::UnitQuaternion::from_rotation_matrix(&r),
    );
    (pcam_core::metrics::transform_points(&iso, points), iso)
}

#[test]
fn the_default_pipeline_registers_the_demo_pair_reliably_even_turned_far() {
    let model = bundled();
    let (s, t, gt) = demo();
    let opts = default_pipeline(&model, &s, &t);
    assert_eq!(opts.rotation_search, pcam_core::RotationSearch::Data);
    let r = model.register(&s, &t, &opts).unwrap();
    let (re, te) = errors(&r, &gt);
    eprintln!(
        "defaults: RE {re:.2}°, TE {te:.4} m, fitness {:.3} at {:.4}",
        r.fitness, r.fitness_distance
    );
    assert!(
        re < 2.0 && te < 0.005,
        "defaults: RE {re:.2}°, TE {te:.4} m"
    );
    assert_eq!(
        r.reliability.as_ref().map(|x| x.reliable),
        Some(true),
        "{:?}",
        r.reliability
    );
    // fitness at the data's own scale: a few millimetres on the bunny, not 1 % of a diagonal
    assert!(r.fitness_distance < 0.01 && r.fitness > 0.6);

    // the source turned by 150° about an oblique axis: far outside the trained ±45°
    let (s2, turn) = turned(&s, [1.0, 2.0, -0.5], 150.0);
    let r2 = model.register(&s2, &t, &opts).unwrap();
    let gt2 = gt * turn.inverse().to_homogeneous();
    let (re, te) = errors(&r2, &gt2);
    eprintln!("turned 150°: RE {re:.2}°, TE {te:.4} m");
    assert!(
        re < 2.0 && te < 0.005,
        "turned 150°: RE {re:.2}°, TE {te:.4} m"
    );
    let report = r2.search.as_ref().expect("a search report");
    assert_eq!(
        (report.hypotheses, report.stopped_early),
        (1, false),
        "data: the descriptors' hypothesis alone"
    );
    // data-then-full stops there too, the verdict having passed that pose
    let then_full = model
        .register(
            &s2,
            &t,
            &RegisterOptions {
                rotation_search: pcam_core::RotationSearch::DataThenFull,
                ..opts.clone()
            },
        )
        .unwrap();
    let report = then_full.search.as_ref().expect("a search report");
    assert_eq!(
        (report.hypotheses, report.stopped_early),
        (1, true),
        "data-then-full"
    );
    assert_eq!(then_full.target_from_source, r2.target_from_source);
    // the fixed 24 stay one flag away, and find it too
    let full = model
        .register(
            &s2,
            &t,
            &RegisterOptions {
                rotation_search: pcam_core::RotationSearch::Full,
                ..opts.clone()
            },
        )
        .unwrap();
    let (re, te) = errors(&full, &gt2);
    assert!(re < 2.0 && te < 0.005, "full: RE {re:.2}°, TE {te:.4} m");
    let report = full.search.as_ref().expect("a search report");
    assert_eq!((report.hypotheses, report.stopped_early), (24, false));
    // without the search the network alone cannot undo 150°
    let alone = model
        .register(
            &s2,
            &t,
            &RegisterOptions {
                rotation_search: pcam_core::RotationSearch::None,
                refinement: Refinement::None,
                ..opts.clone()
            },
        )
        .unwrap();
    assert!(errors(&alone, &gt2).0 > 30.0);
}

#[test]
fn unrelated_clouds_are_flagged_unreliable() {
    let model = bundled();
    let (s, _, _) = demo();
    // a helix: nothing of the bunny in it
    let helix: Vec<Point3> = (0..6000)
        .map(|i| {
            let a = i as f64 * 0.01;
            [0.05 * a.cos(), 0.05 * a.sin(), 0.002 * a]
        })
        .collect();
    let opts = default_pipeline(&model, &s, &helix);
    let r = model.register(&s, &helix, &opts).unwrap();
    let rel = r.reliability.unwrap();
    eprintln!(
        "unrelated: fitness {:.3}, {:?} {:?}",
        r.fitness, rel.codes, rel.reasons
    );
    assert!(!rel.reliable && !rel.reasons.is_empty());
    assert_eq!(rel.codes.len(), rel.reasons.len());
}

#[test]
fn the_search_is_bitwise_the_same_at_any_thread_count() {
    let model = bundled();
    let (s, t, _) = demo();
    let opts = default_pipeline(&model, &s, &t);
    let run = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| model.register(&s, &t, &opts).unwrap())
    };
    let (a, b) = (run(1), run(2));
    assert_eq!(a.target_from_source, b.target_from_source);
    assert_eq!(a.fitness, b.fitness);
    assert_eq!(
        a.search.as_ref().unwrap().best,
        b.search.as_ref().unwrap().best
    );
}

#[test]
fn explicit_flags_give_the_exact_path_bit_for_bit() {
    // `--units metric --rotation-search none --refine none` on a model with a convention runs
    // exactly what RegisterOptions::default() runs (the parity tests' path).
    let model = bundled();
    let (s, t, _) = demo();
    let settings = pcam_core::PipelineSettings {
        units: Some(pcam_core::Units::Metric),
        rotation_search: Some(pcam_core::RotationSearch::None),
        refine: Some(pcam_core::RefineMethod::None),
        ..Default::default()
    };
    let conv = model.convention().unwrap();
    let opts = settings.resolve(conv.as_ref(), &s, &t, "x").options;
    let a = model.register(&s, &t, &opts).unwrap();
    let b = model.register(&s, &t, &RegisterOptions::default()).unwrap();
    assert_eq!(a.target_from_source, b.target_from_source);
    assert!(a.search.is_none() && a.reliability.is_none());
}

/// A real LiDAR pair (BALM, `shared/data/train_real`, scan 164 onto scan 096) whose candidates
/// all had the right rotation and sat 6.5 m along the street from the truth (12-24, before the
/// translation stage): the correlation's shifts find the translation.
#[test]
fn the_correlation_finds_the_translation_along_a_street() {
    let Some(data) = pcam_suite::shared_data() else {
        pcam_core::absent::absent("shared-data", "../shared/data is missing: the BALM pair");
        return;
    };
    let dir = data.join("train_real/outdoor_lidar/balm_realworld");
    let read = |name: &str| pcam_core::io::read_point_cloud(&dir.join(name)).unwrap();
    let (s, t) = (read("scan_164.ply"), read("scan_096.ply"));
    // target_from_source from the trajectory's per-scan poses, as scripts/check_pairs.py
    // writes it.
    let gt = Matrix4::from_row_slice(&[
        -0.547085832,
        -0.808043392,
        0.218549685,
        10.1822979,
        0.655637805,
        -0.575961163,
        -0.488269951,
        -2.33993814,
        0.520419246,
        -0.123835699,
        0.844883912,
        -3.15677935,
        0.0,
        0.0,
        0.0,
        1.0,
    ]);
    let model = bundled();
    let r = model
        .register(&s, &t, &default_pipeline(&model, &s, &t))
        .unwrap();
    let (re, te) = errors(&r, &gt);
    // Measured: 0.21° and 0.09 m (the afternoon's default: 0.11° and 6.45 m).
    assert!(re < 1.0 && te < 0.3, "{re}° {te} m");
    let search = r.search.as_ref().expect("the search ran");
    assert!(
        search
            .candidates
            .iter()
            .any(|c| c.estimator == "correlation"),
        "no correlation candidate in the record"
    );
}

/// A 3DMatch or 3DLoMatch pair of `shared/data` (source, target, target_from_source), or `None`
/// with the absence said; a pair its table lacks is a failure.
fn fragment_pair(benchmark: &str, src: &str, tgt: &str) -> Option<Pair> {
    let Some(data) = pcam_suite::shared_data() else {
        pcam_core::absent::absent(
            "shared-data",
            &format!("../shared/data is missing: the {benchmark} pair {src} -> {tgt}"),
        );
        return None;
    };
    let root = data.join("3dmatch");
    let table = std::fs::read_to_string(root.join("pairs.tsv")).unwrap();
    let row: Vec<&str> = table
        .lines()
        .map(|l| l.split('\t').collect::<Vec<_>>())
        .find(|f| f[0] == benchmark && f[2] == src && f[3] == tgt)
        .unwrap_or_else(|| panic!("{benchmark} {src} -> {tgt} is not in 3dmatch/pairs.tsv"));
    let values: Vec<f64> = row[8]
        .split_whitespace()
        .map(|v| v.parse().unwrap())
        .collect();
    let frag = root.join("fragments").join(row[1]);
    let read = |n: &str| pcam_core::io::read_point_cloud(&frag.join(format!("{n}.ply"))).unwrap();
    Some((read(src), read(tgt), Matrix4::from_row_slice(&values)))
}

type Pair = (Vec<Point3>, Vec<Point3>, Matrix4<f64>);

/// Two 3DLoMatch pairs (source, target names), or `None` with the absence said.
fn lomatch_pairs(first: (&str, &str), second: (&str, &str)) -> Option<(Pair, Pair)> {
    let first = fragment_pair("3DLoMatch", first.0, first.1)?;
    Some((first, fragment_pair("3DLoMatch", second.0, second.1)?))
}

#[test]
fn a_low_overlap_pair_is_registered_and_a_hopeless_one_flagged() {
    let Some((right, wrong)) = lomatch_pairs(
        ("cloud_bin_59", "cloud_bin_5"),
        ("cloud_bin_34", "cloud_bin_6"),
    ) else {
        return;
    };
    let model = bundled();
    let run = |(s, t, gt): &Pair| {
        let r = model
            .register(s, t, &default_pipeline(&model, s, t))
            .unwrap();
        let (re, te) = errors(&r, gt);
        let verdict = r.reliability.clone().unwrap();
        eprintln!(
            "RE {re:.2}° TE {te:.3} m, fitness {:.2}: {verdict:?}",
            r.fitness
        );
        (re < 15.0 && te < 0.3, verdict)
    };
    // 25 % overlap: measured RE 1.98°, TE 0.04 m, fitness 0.38 and called reliable (its inlier
    // RMSE at 0.398 of the distance and its rival at 0.94 of its score sit too near the verdict's
    // thresholds, 0.40 and 0.95, for a test that must hold on every CPU; BENCHMARKS.md, "The
    // verdict at low overlap", measures the rule).
    let (ok, _) = run(&right);
    assert!(ok);
    // 16 % overlap: every pose the search finds is wrong (measured 157° off, fitness 0.27 with the
    // RMSE at 0.50 of the distance), and the verdict must say so.
    let (ok, verdict) = run(&wrong);
    assert!(ok || !verdict.reliable, "{verdict:?}");
}

#[test]
fn with_the_sensors_at_the_origins_a_closest_fit_through_seen_free_space_yields_and_is_flagged() {
    // cloud_bin_59 → cloud_bin_0 (3DLoMatch): the closest fit is wrong (measured 96° off) and
    // fits better than the truth (fitness 0.48 against 0.21), so it passes every test of fit;
    // it stands in the free space the fragments' first cameras saw (measured 0.185 of the points
    // they could judge). Another finalist crosses none (0.091) and is right (measured 1.69°,
    // 0.13 m): it is chosen, and flagged, since the fit and the free space disagree.
    // cloud_bin_59 → cloud_bin_5 is right, measured at 0.083, and nothing is passed over.
    let Some((crossing, right)) = lomatch_pairs(
        ("cloud_bin_59", "cloud_bin_0"),
        ("cloud_bin_59", "cloud_bin_5"),
    ) else {
        return;
    };
    let model = bundled();
    let reasons = |r: &pcam_core::Registration, start: &str| {
        r.reliability
            .as_ref()
            .unwrap()
            .reasons
            .iter()
            .any(|m| m.starts_with(start))
    };
    let (ok, r) = register_declared(&model, &crossing, true);
    assert!(ok, "the finalist within the free space is the right pose");
    let passed_over = r.search.as_ref().unwrap().passed_over.clone();
    let passed_over = passed_over.expect("the closest fit was passed over");
    assert!(passed_over.free_space_violation > MAX_FREE_SPACE_VIOLATION);
    assert!(passed_over.choice_score > passed_over.chosen_choice_score);
    assert!(r.free_space_violation.unwrap() <= MAX_FREE_SPACE_VIOLATION);
    assert!(reasons(
        &r,
        "chosen over a closer fit that crosses the free space"
    ));
    assert!(!r.reliability.as_ref().unwrap().reliable);
    let (ok, r) = register_declared(&model, &right, true);
    assert!(ok);
    assert!(r.free_space_violation.unwrap() < MAX_FREE_SPACE_VIOLATION);
    assert!(r.search.as_ref().unwrap().passed_over.is_none());
    assert!(!reasons(&r, "free space crossed"));
    // Not declared: not assessed, and the closest fit stays.
    let (_, r) = register_declared(&model, &right, false);
    assert_eq!(r.free_space_violation, None);
    let (ok, r) = register_declared(&model, &crossing, false);
    assert!(!ok, "the closest fit is the wrong pose");
    assert!(r.search.as_ref().unwrap().passed_over.is_none());
}

#[test]
fn with_the_sensors_declared_a_right_fragment_pose_of_loose_inliers_is_not_flagged_for_its_fitness()
{
    // cloud_bin_21 → cloud_bin_6 (3DMatch): right (measured 2.0°, 0.12 m) and fitting better
    // than the ground truth, but with few, loose inliers (fitness 0.38, inlier RMSE 0.50 of the
    // distance), as real fragments fit. With the free space judged, the low-fitness rule holds
    // below 0.30 only (BENCHMARKS.md, "Tightness where the free space is judged").
    let Some(pair) = fragment_pair("3DMatch", "cloud_bin_21", "cloud_bin_6") else {
        return;
    };
    let model = bundled();
    let (ok, r) = register_declared(&model, &pair, true);
    assert!(ok);
    let reasons = &r.reliability.as_ref().unwrap().reasons;
    eprintln!(
        "fitness {:.3}, inlier RMSE {:.3} of the distance, free space {:?}: {reasons:?}",
        r.fitness,
        r.inlier_rmse / r.fitness_distance,
        r.free_space_violation
    );
    assert!(r.fitness >= LOW_FITNESS_FREE_SPACE_JUDGED);
    assert!(r.inlier_rmse / r.fitness_distance > MAX_LOW_FITNESS_RMSE_RATIO);
    assert!(!reasons.iter().any(|m| m.starts_with("low fitness")));
    assert!(!reasons.iter().any(|m| m.starts_with("loose fit")));
}

/// The default pipeline with the sensors declared at the origins or not: whether the pose is
/// right (15° / 0.3 m), and the registration.
fn register_declared(
    model: &Model,
    (s, t, gt): &Pair,
    sensors: bool,
) -> (bool, pcam_core::Registration) {
    let conv = model.convention().unwrap();
    let settings = pcam_core::PipelineSettings {
        sensors_at_origin: Some(sensors),
        ..Default::default()
    };
    let opts = settings
        .resolve(conv.as_ref(), s, t, "icp_distance")
        .options;
    let r = model.register(s, t, &opts).unwrap();
    let (re, te) = errors(&r, gt);
    eprintln!(
        "RE {re:.2}° TE {te:.3} m, free space {:?}: {:?}",
        r.free_space_violation, r.reliability
    );
    (re < 15.0 && te < 0.3, r)
}

#[test]
fn with_the_sensors_at_the_origins_a_loose_fit_that_crosses_no_free_space_passes() {
    // cloud_bin_21 → cloud_bin_7 (3DMatch, 49 % overlap): right (measured 0.98°, 0.07 m), its
    // inlier RMSE at 0.486 of the fitness distance, above the loose-fit share, and 0.069 of the
    // points the first cameras could judge in their free space.
    let Some(pair) = fragment_pair("3DMatch", "cloud_bin_21", "cloud_bin_7") else {
        return;
    };
    let model = bundled();
    let loose = |r: &pcam_core::Registration| {
        let verdict = r.reliability.as_ref().unwrap();
        verdict.reasons.iter().any(|m| m.starts_with("loose fit"))
    };
    let (ok, undeclared) = register_declared(&model, &pair, false);
    assert!(ok);
    let ratio = undeclared.inlier_rmse / undeclared.fitness_distance;
    assert!(
        ratio > MAX_RELIABLE_RMSE_RATIO,
        "{ratio}: the case no longer arises"
    );
    assert!(loose(&undeclared));
    let (ok, declared) = register_declared(&model, &pair, true);
    assert!(ok);
    assert!(declared.free_space_violation.unwrap() < MAX_FREE_SPACE_VIOLATION);
    assert!(!loose(&declared));
    assert!(declared.reliability.unwrap().reliable);
}

/// Georeferenced scans lie 10⁵-10⁷ m from their origin; the search runs in a frame near the
/// clouds and the record comes back in the inputs' frame.
#[test]
fn a_pair_far_from_its_origin_is_registered_as_well_and_its_record_is_in_the_inputs_frame() {
    let model = bundled();
    let (s, t, gt) = demo();
    let offset = nalgebra::Vector3::new(4.5e5, 5.3e6, 120.0);
    let far = |cloud: &[Point3]| -> Vec<Point3> {
        cloud
            .iter()
            .map(|p| (nalgebra::Vector3::from(*p) + offset).into())
            .collect()
    };
    let (s_far, t_far) = (far(&s), far(&t));
    let opts = default_pipeline(&model, &s_far, &t_far);
    let r = model.register(&s_far, &t_far, &opts).unwrap();
    // Judged near the clouds: 0.05° about an origin 5300 km away is 4.6 km of the 4×4's
    // translation, whatever the fit.
    let shift = nalgebra::Translation3::from(offset);
    let (re, te) = pose_errors(&(shift.inverse() * r.target_from_source * shift), &gt);
    eprintln!("far: RE {re:.3}°, TE {te:.5} m, fitness {:.3}", r.fitness);
    assert!(re < 2.0 && te < 0.005, "far: RE {re:.2}°, TE {te:.4} m");
    assert_eq!(
        r.reliability.as_ref().map(|x| x.reliable),
        Some(true),
        "{:?}",
        r.reliability
    );
    // The points it reports lie where the inputs do.
    assert!((nalgebra::Vector3::from(r.source_points[0]) - offset).norm() < 1.0);
    assert!((nalgebra::Vector3::from(r.target_points[0]) - offset).norm() < 1.0);
    // The information matrix is Open3D's in the inputs' frame, as if computed there.
    let fine = r.fine.as_ref().expect("the fine stage");
    assert!(fine.applied, "{:?}", fine.warnings);
    let (quality, expected) = pcam_core::refine::information_matrix(
        &s_far,
        &t_far,
        &r.target_from_source,
        fine.fitness_distance,
    )
    .unwrap();
    let got = nalgebra::Matrix6::from_fn(|i, j| fine.information_matrix[i][j]);
    assert!(
        (got - expected).norm() <= 1e-6 * expected.norm(),
        "{got} against {expected}"
    );
    assert!((quality.fitness - fine.fitness).abs() < 1e-3);
    // Its deviations are those of the same pair registered near the origin, carried to the
    // inputs' frame: the rotation's alike, the 4×4 translation's grown by the lever of the
    // rotation about an origin 5300 km away (a twist (ω, v) there is (ω, v + offset × ω)).
    let near = model
        .register(&s, &t, &default_pipeline(&model, &s, &t))
        .unwrap();
    let near_fine = near.fine.as_ref().unwrap();
    let near_cov = nalgebra::Matrix6::from_fn(|i, j| near_fine.covariance.unwrap()[i][j]);
    let mut to_inputs = nalgebra::Matrix6::<f64>::identity();
    to_inputs
        .fixed_view_mut::<3, 3>(3, 0)
        .copy_from(&offset.cross_matrix());
    let carried = to_inputs * near_cov * to_inputs.transpose();
    let (rotation, translation) = pcam_core::refine::pose_std(&carried, &r.target_from_source);
    let (far_rotation, far_translation) = (
        fine.rotation_std_deg.unwrap(),
        fine.translation_std.unwrap(),
    );
    eprintln!(
        "std: near carried {rotation:?} {translation:?}, far {far_rotation:?} {far_translation:?}"
    );
    for k in 0..3 {
        assert!((far_rotation[k] / rotation[k] - 1.0).abs() < 0.25);
        assert!((far_translation[k] / translation[k] - 1.0).abs() < 0.25);
    }
}
