//! Property tests (proptest): the weighted Procrustes fit recovers rigid motions of noise-free
//! data to 1e-9 in float64 and is exactly inverted by swapping its inputs; the kNN table is a
//! brute-force k-nearest set, ties included.
//!
//! The tie rule of [`neighbor_table`]: each row holds the point itself and its k − 1 nearest
//! other points, in ascending float32 squared distance. Its distances are exactly the k smallest
//! of a brute-force search. When several points share the k-th distance, which of them fill the
//! last slots is the KD-tree's choice: fixed for a given input and thread count independent, but
//! not "lowest index first". A point with exact duplicates may be listed after a twin (all at
//! distance 0); when more than k duplicates coincide, the point itself replaces the last one and
//! moves to the front.

use nalgebra::{Matrix3, Rotation3, Unit, Vector3};
use pcam_core::knn::neighbor_table;
use pcam_core::procrustes::weighted_procrustes;
use proptest::prelude::*;

fn config(cases: u32) -> ProptestConfig {
    ProptestConfig {
        cases,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

/// A rotation from an axis (rejected when too short to normalise) and an angle in [-π, π].
fn rotation() -> impl Strategy<Value = Matrix3<f64>> {
    (
        prop::array::uniform3(-1.0f64..1.0),
        -std::f64::consts::PI..std::f64::consts::PI,
    )
        .prop_filter("axis too short", |(a, _)| Vector3::from(*a).norm() > 1e-3)
        .prop_map(|(a, angle)| {
            *Rotation3::from_axis_angle(&Unit::new_normalize(Vector3::from(a)), angle).matrix()
        })
}

fn translation() -> impl Strategy<Value = Vector3<f64>> {
    prop::array::uniform3(-10.0f64..10.0).prop_map(Vector3::from)
}

/// 3 to 60 points in [-5, 5]³, well spread in all three directions (the fit is only defined up
/// to the rotation about a line for collinear points, and its accuracy degrades as the second
/// principal variance goes to zero).
fn spread_points() -> impl Strategy<Value = Vec<[f64; 3]>> {
    prop::collection::vec(prop::array::uniform3(-5.0f64..5.0), 3..60).prop_filter(
        "points nearly collinear",
        |pts| {
            let n = pts.len() as f64;
            let c = pts
                .iter()
                .fold(Vector3::zeros(), |a, p| a + Vector3::from(*p))
                / n;
            let cov = pts.iter().fold(Matrix3::zeros(), |a, p| {
                let d = Vector3::from(*p) - c;
                a + d * d.transpose()
            }) / n;
            let mut e: Vec<f64> = cov.symmetric_eigenvalues().iter().copied().collect();
            e.sort_by(|a, b| b.total_cmp(a));
            e[1] > 1e-2
        },
    )
}

fn apply(r: &Matrix3<f64>, t: &Vector3<f64>, p: &[f64; 3]) -> [f64; 3] {
    (r * Vector3::from(*p) + t).into()
}

proptest! {
    #![proptest_config(config(256))]

    #[test]
    fn procrustes_recovers_rigid_motions_to_1e_9(
        r in rotation(),
        t in translation(),
        x in spread_points(),
        seed in any::<u64>(),
    ) {
        let y: Vec<[f64; 3]> = x.iter().map(|p| apply(&r, &t, p)).collect();
        // Positive weights in [0.1, 1.1), not normalised.
        let w: Vec<f64> = (0..x.len() as u64)
            .map(|i| 0.1 + ((seed ^ i.wrapping_mul(0x9E37_79B9_7F4A_7C15)) % 1000) as f64 / 1000.0)
            .collect();
        let fit = weighted_procrustes(&x, &y, &w).unwrap();
        let dr = (fit.rotation - r).abs().max();
        let dt = (fit.translation - t).abs().max();
        prop_assert!(dr < 1e-9, "rotation error {dr:e}");
        prop_assert!(dt < 1e-9, "translation error {dt:e}");
        prop_assert!((fit.rotation.determinant() - 1.0).abs() < 1e-12);
    }

    /// The weighted least-squares objective is the same for (x → y) under (R, t) and for
    /// (y → x) under (Rᵀ, −Rᵀt), so the swapped fit is exactly the inverse, noise or not.
    #[test]
    fn swapping_source_and_target_inverts_the_fit(
        r in rotation(),
        t in translation(),
        x in spread_points(),
        noise in prop::collection::vec(prop::array::uniform3(-0.2f64..0.2), 60),
        weights in prop::collection::vec(0.05f64..1.0, 60),
    ) {
        let y: Vec<[f64; 3]> = x
            .iter()
            .zip(&noise)
            .map(|(p, e)| {
                let q = apply(&r, &t, p);
                [q[0] + e[0], q[1] + e[1], q[2] + e[2]]
            })
            .collect();
        let w = &weights[..x.len()];
        let forward = weighted_procrustes(&x, &y, w).unwrap();
        let backward = weighted_procrustes(&y, &x, w).unwrap();
        let dr = (backward.rotation - forward.rotation.transpose()).abs().max();
        let inv_t = -(forward.rotation.transpose() * forward.translation);
        let dt = (backward.translation - inv_t).abs().max();
        prop_assert!(dr < 1e-9, "rotation of the swapped fit is off the inverse by {dr:e}");
        prop_assert!(dt < 1e-9, "translation of the swapped fit is off the inverse by {dt:e}");
    }
}

fn squared_distance(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

/// Checks one table against a brute-force search (see the module docs for the rule).
fn check_against_brute_force(points: &[[f32; 3]], k: usize) -> Result<(), TestCaseError> {
    let table = neighbor_table(points, k).unwrap();
    prop_assert_eq!(table.num_points(), points.len());
    for (i, p) in points.iter().enumerate() {
        let row = table.row(i);
        let mut brute: Vec<f32> = points.iter().map(|q| squared_distance(p, q)).collect();
        brute.sort_by(f32::total_cmp);
        let dists: Vec<f32> = row
            .iter()
            .map(|&j| squared_distance(p, &points[j as usize]))
            .collect();
        prop_assert!(
            row.contains(&(i as u32)),
            "row {} lacks the point itself",
            i
        );
        let mut unique = row.to_vec();
        unique.sort_unstable();
        unique.dedup();
        prop_assert_eq!(unique.len(), k, "row {} repeats an index", i);
        prop_assert!(
            dists.windows(2).all(|w| w[0] <= w[1]),
            "row {} is not in ascending distance: {:?}",
            i,
            dists
        );
        prop_assert_eq!(
            &dists[..],
            &brute[..k],
            "row {} distances differ from brute force",
            i
        );
        // Every point left out is at least as far as every point kept.
        let kth = dists[k - 1];
        for (j, q) in points.iter().enumerate() {
            if !row.contains(&(j as u32)) {
                prop_assert!(
                    squared_distance(p, q) >= kth,
                    "row {} leaves out nearer point {}",
                    i,
                    j
                );
            }
        }
    }
    // The same table with one and with two threads.
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let two = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    prop_assert_eq!(
        one.install(|| neighbor_table(points, k).unwrap()),
        two.install(|| neighbor_table(points, k).unwrap())
    );
    Ok(())
}

proptest! {
    #![proptest_config(config(64))]

    /// Random float points: ties are rare.
    #[test]
    fn knn_equals_brute_force(
        points in prop::collection::vec(prop::array::uniform3(-1.0f32..1.0), 32..300),
        k in prop::sample::select(vec![1usize, 4, 16, 32]),
    ) {
        check_against_brute_force(&points, k)?;
    }

    /// Points on a 4×4×4 integer grid, with repeats: distances are exact small integers, so ties
    /// at the k-th distance and exact duplicates (more than k of them at times) are the rule.
    #[test]
    fn knn_equals_brute_force_with_ties_and_duplicates(
        cells in prop::collection::vec(prop::array::uniform3(0u8..4), 33..200),
        k in prop::sample::select(vec![1usize, 8, 32]),
    ) {
        let points: Vec<[f32; 3]> = cells.iter().map(|c| c.map(|v| v as f32)).collect();
        check_against_brute_force(&points, k)?;
    }
}
