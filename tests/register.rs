//! `Model::register` end to end on the demo pair, and its errors on bad input.

use pcam_core::weights::Weights;
use pcam_core::{MatchMap, Model, PcamError, Point3, RegisterOptions};

fn model() -> Model {
    Model::from_weights(&Weights::synthetic(1234))
}

fn demo() -> (Vec<Point3>, Vec<Point3>) {
    let dir = pcam_suite::repo_root().join("data/demo");
    (
        pcam_core::io::read_point_cloud(&dir.join("bun000.ply")).unwrap(),
        pcam_core::io::read_point_cloud(&dir.join("bun045.ply")).unwrap(),
    )
}

fn small_opts() -> RegisterOptions {
    RegisterOptions {
        num_points: 512,
        ..RegisterOptions::default()
    }
}

#[test]
fn demo_pair_gives_a_rigid_transform_and_consistent_outputs() {
    let (s, t) = demo();
    let r = model().register(&s, &t, &small_opts()).unwrap();
    let m = r.target_from_source.rotation.to_rotation_matrix();
    assert!((m.matrix().determinant() - 1.0).abs() < 1e-9);
    assert_eq!(r.source_points.len(), 512);
    assert_eq!(r.matched_points.len(), 512);
    assert_eq!(r.weights_raw.len(), 512);
    assert_eq!(r.source_counts.input, s.len());
    assert_eq!(r.source_counts.sampled, 512);
    let wsum: f64 = r.weights.iter().sum();
    assert!((wsum - 1.0).abs() < 1e-9);
    assert!(r.weights_raw.iter().all(|w| (0.0..=1.0).contains(w)));
    assert!((0.0..=1.0).contains(&r.fitness));
    // The matched points are convex combinations of target points, scaled towards the origin on
    // rows whose attention mass falls below the released 1e-12 floor: inside the bounding box
    // of the target and the origin.
    let (mut lo, mut hi) = bbox(&t);
    for d in 0..3 {
        lo[d] = lo[d].min(0.0);
        hi[d] = hi[d].max(0.0);
    }
    for (i, p) in r.matched_points.iter().enumerate() {
        for d in 0..3 {
            assert!(
                p[d] >= lo[d] - 1e-6 && p[d] <= hi[d] + 1e-6,
                "matched point {i} coordinate {d}: {} outside [{}, {}]",
                p[d],
                lo[d],
                hi[d]
            );
        }
    }
    let mat = r.matrix();
    assert_eq!(mat[3], [0.0, 0.0, 0.0, 1.0]);
    // The matcher's detail: encoder 1, attention 1, ..., attention 6, within the matcher stage.
    let names: Vec<&str> = r.matcher_timings.iter().map(|(s, _)| *s).collect();
    let expected: Vec<String> = (1..=6)
        .flat_map(|l| [format!("encoder {l}"), format!("attention {l}")])
        .collect();
    assert_eq!(names, expected);
    let matcher = r.timings.iter().find(|(s, _)| *s == "matcher").unwrap().1;
    let detail: f64 = r.matcher_timings.iter().map(|(_, t)| t).sum();
    assert!(
        detail > 0.0 && detail <= matcher + 1e-9,
        "{detail} vs {matcher}"
    );
}

#[test]
fn same_seed_same_result_and_sparse_matches_are_target_points() {
    let (s, t) = demo();
    let model = model();
    let a = model.register(&s, &t, &small_opts()).unwrap();
    let b = model.register(&s, &t, &small_opts()).unwrap();
    assert_eq!(a.matrix(), b.matrix());
    let sparse = model
        .register(
            &s,
            &t,
            &RegisterOptions {
                map: Some(MatchMap::Sparse),
                ..small_opts()
            },
        )
        .unwrap();
    let idx = sparse.matched_indices.as_ref().unwrap();
    for (m, &j) in sparse.matched_points.iter().zip(idx) {
        assert_eq!(*m, sparse.target_points[j as usize], "target point {j}");
    }
}

#[test]
fn centring_is_undone_on_the_result() {
    let (s, t) = demo();
    // Shift both clouds far away: with centring the network sees the same input, so the
    // transform must change exactly by the shifts.
    let shift_s = [10.0, -4.0, 3.0];
    let shift_t = [-2.0, 7.0, 1.0];
    let moved = |pts: &[Point3], d: [f64; 3]| -> Vec<Point3> {
        pts.iter()
            .map(|p| [p[0] + d[0], p[1] + d[1], p[2] + d[2]])
            .collect()
    };
    let opts = RegisterOptions {
        center: true,
        ..small_opts()
    };
    let model = model();
    let a = model.register(&s, &t, &opts).unwrap();
    let b = model
        .register(&moved(&s, shift_s), &moved(&t, shift_t), &opts)
        .unwrap();
    // b = T_t ∘ a ∘ T_s⁻¹
    let p = nalgebra::Point3::new(0.3, -0.2, 0.1);
    let expect = a.target_from_source * p + nalgebra::Vector3::from(shift_t);
    let got = b.target_from_source * (p + nalgebra::Vector3::from(shift_s));
    assert!((expect - got).norm() < 1e-4, "{expect} vs {got}");
}

#[test]
fn bad_inputs_are_typed_errors() {
    let model = model();
    let (s, t) = demo();
    let opts = small_opts();
    assert!(matches!(
        model.register(&[], &t, &opts),
        Err(PcamError::EmptyCloud { which: "source" })
    ));
    let mut nan = s.clone();
    nan[5][1] = f64::NAN;
    assert!(matches!(
        model.register(&nan, &t, &opts),
        Err(PcamError::NonFiniteCoordinate {
            which: "source",
            index: 5
        })
    ));
    let mut inf = t.clone();
    inf[2][0] = f64::INFINITY;
    assert!(matches!(
        model.register(&s, &inf, &opts),
        Err(PcamError::NonFiniteCoordinate {
            which: "target",
            ..
        })
    ));
    assert!(matches!(
        model.register(&s[..20], &t, &opts),
        Err(PcamError::TooFewPoints {
            which: "source",
            num_points: 20,
            ..
        })
    ));
    let same = vec![[1.0, 2.0, 3.0]; 100];
    assert!(matches!(
        model.register(&same, &t, &opts),
        Err(PcamError::DegenerateGeometry { .. })
    ));
    let line: Vec<Point3> = (0..200).map(|i| [i as f64 * 0.01, 0.0, 0.0]).collect();
    assert!(matches!(
        model.register(&line, &line, &opts),
        Err(PcamError::DegenerateGeometry { .. })
    ));
    let phi = RegisterOptions {
        threshold: Some(1.5),
        ..small_opts()
    };
    assert!(matches!(
        model.register(&s, &t, &phi),
        Err(PcamError::NoConfidentMatches { .. })
    ));
    let voxel = RegisterOptions {
        voxel: Some(-1.0),
        ..small_opts()
    };
    assert!(matches!(
        model.register(&s, &t, &voxel),
        Err(PcamError::InvalidOption { name: "voxel", .. })
    ));
    // Voxels so coarse that fewer than 32 points remain.
    let coarse = RegisterOptions {
        voxel: Some(0.05),
        ..small_opts()
    };
    assert!(matches!(
        model.register(&s, &t, &coarse),
        Err(PcamError::TooFewPoints { .. })
    ));
}

#[test]
fn planar_input_is_registered_with_a_warning() {
    let model = model();
    let plane: Vec<Point3> = (0..40)
        .flat_map(|i| {
            (0..40).map(move |j| {
                [
                    i as f64 * 0.01 + 0.001 * (j % 3) as f64,
                    j as f64 * 0.01,
                    0.0,
                ]
            })
        })
        .collect();
    let r = model.register(&plane, &plane, &small_opts()).unwrap();
    assert!(r.planar_warning);
}

fn bbox(p: &[Point3]) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for q in p {
        for d in 0..3 {
            lo[d] = lo[d].min(q[d]);
            hi[d] = hi[d].max(q[d]);
        }
    }
    (lo, hi)
}

#[test]
fn one_and_two_threads_give_bitwise_identical_results() {
    let (s, t) = demo();
    let model = model();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| model.register(&s, &t, &small_opts()).unwrap())
    };
    let one = run(1);
    let two = run(2);
    let three = run(3);
    assert_eq!(one.matrix(), two.matrix());
    assert_eq!(one.matrix(), three.matrix());
    assert_eq!(one.weights_raw, two.weights_raw);
    assert_eq!(one.matched_points, two.matched_points);
    assert_eq!(one.fitness.to_bits(), two.fitness.to_bits());
    assert_eq!(one.inlier_rmse.to_bits(), two.inlier_rmse.to_bits());
}
