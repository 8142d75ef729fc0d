//! Registration metrics (spec §12 "Metrics") and 4×4 matrix helpers.
//!
//! Conventions: a transform is `target_from_source`, `p_tgt = R p_src + t`; 4×4 matrices are
//! row-major `[R t; 0 0 0 1]`.

use nalgebra::{
    Isometry3, Matrix3, Point3 as NPoint3, Rotation3, Translation3, UnitQuaternion, Vector3,
};
use rayon::prelude::*;

use crate::error::{PcamError, Result};
use crate::geometry::Point3;
use crate::geometry::sampling::PointIndex;

/// What Open3D's `evaluate_registration` reports.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RegistrationQuality {
    /// Inliers divided by the number of source points (0 for an empty source).
    pub fitness: f64,
    /// RMS distance over the inliers (0 without inliers).
    pub inlier_rmse: f64,
    /// Source points whose nearest target point lies within `max_distance` (inclusive).
    pub num_inliers: usize,
}

/// Open3D `evaluate_registration`: each transformed source point is matched to its nearest target
/// point and counts as an inlier when that distance is ≤ `max_distance`.
pub fn evaluate_registration(
    source: &[Point3],
    target: &[Point3],
    target_from_source: &Isometry3<f64>,
    max_distance: f64,
) -> Result<RegistrationQuality> {
    check_max_distance(max_distance)?;
    if target.is_empty() {
        return Err(PcamError::EmptyCloud { which: "target" });
    }
    if source.is_empty() {
        return Ok(RegistrationQuality {
            fitness: 0.0,
            inlier_rmse: 0.0,
            num_inliers: 0,
        });
    }
    let index = PointIndex::new(target)?;
    Ok(quality_with_index(
        source,
        &index,
        target_from_source,
        max_distance,
    ))
}

/// [`evaluate_registration`] against a prebuilt target index.
pub(crate) fn quality_with_index(
    source: &[Point3],
    index: &PointIndex,
    target_from_source: &Isometry3<f64>,
    max_distance: f64,
) -> RegistrationQuality {
    let [q] = qualities_with_index(source, index, target_from_source, [max_distance]);
    q
}

/// [`quality_with_index`] at several distances from one nearest-neighbour query per point.
pub(crate) fn qualities_with_index<const K: usize>(
    source: &[Point3],
    index: &PointIndex,
    target_from_source: &Isometry3<f64>,
    distances: [f64; K],
) -> [RegistrationQuality; K] {
    fit_sums(source, index, target_from_source, distances, None).0
}

/// [`qualities_with_index`], and from the same queries the mean `|n_s · n_t|` of the inliers at
/// the largest distance (0 without inliers): surfaces that truly coincide share their
/// orientation, a pose slid across them crosses some at an angle.
pub(crate) fn qualities_and_normal_agreement<const K: usize>(
    source: &[Point3],
    source_normals: &[[f64; 3]],
    index: &PointIndex,
    target_normals: &[[f64; 3]],
    target_from_source: &Isometry3<f64>,
    distances: [f64; K],
) -> ([RegistrationQuality; K], f64) {
    fit_sums(
        source,
        index,
        target_from_source,
        distances,
        Some((source_normals, target_normals)),
    )
}

/// The source's normals and the target's.
type Normals<'a> = (&'a [[f64; 3]], &'a [[f64; 3]]);

/// Inlier counts and squared residuals at each distance and, with normals, the agreement of the
/// inliers at the largest one.
fn fit_sums<const K: usize>(
    source: &[Point3],
    index: &PointIndex,
    target_from_source: &Isometry3<f64>,
    distances: [f64; K],
    normals: Option<Normals<'_>>,
) -> ([RegistrationQuality; K], f64) {
    let d2s = distances.map(|d| d * d);
    let max_d2 = d2s.iter().copied().fold(0.0, f64::max);
    let zero = ([(0usize, 0.0f64); K], 0.0f64);
    // Fixed chunks summed in order: the result does not depend on the thread count.
    let (sums, agreement) = source
        .par_chunks(1024)
        .enumerate()
        .map(|(c, chunk)| {
            chunk
                .iter()
                .enumerate()
                .fold(zero, |(mut acc, mut agree), (k, p)| {
                    let q = transform_point(target_from_source, p);
                    if let Some((j, d2)) = index.nearest_within(&q, max_d2) {
                        for (a, &limit) in acc.iter_mut().zip(&d2s) {
                            if d2 <= limit {
                                *a = (a.0 + 1, a.1 + d2);
                            }
                        }
                        if let Some((ns, nt)) = normals {
                            let n = target_from_source.rotation * Vector3::from(ns[c * 1024 + k]);
                            agree += n.dot(&Vector3::from(nt[j])).abs();
                        }
                    }
                    (acc, agree)
                })
        })
        .collect::<Vec<_>>()
        .into_iter()
        .fold(zero, |(mut a, agree_a), (b, agree_b)| {
            for (x, y) in a.iter_mut().zip(b) {
                *x = (x.0 + y.0, x.1 + y.1);
            }
            (a, agree_a + agree_b)
        });
    let widest = d2s
        .iter()
        .position(|&d2| d2 == max_d2)
        .map_or(0, |i| sums[i].0);
    let agreement = if widest == 0 {
        0.0
    } else {
        agreement / widest as f64
    };
    (
        sums.map(|(n, sum_d2)| quality_from_sums(n, sum_d2, source.len())),
        agreement,
    )
}

pub(crate) fn quality_from_sums(
    num_inliers: usize,
    sum_d2: f64,
    total: usize,
) -> RegistrationQuality {
    RegistrationQuality {
        fitness: if total > 0 {
            num_inliers as f64 / total as f64
        } else {
            0.0
        },
        inlier_rmse: if num_inliers > 0 {
            (sum_d2 / num_inliers as f64).sqrt()
        } else {
            0.0
        },
        num_inliers,
    }
}

pub(crate) fn check_max_distance(max_distance: f64) -> Result<()> {
    if !(max_distance.is_finite() && max_distance > 0.0) {
        return Err(PcamError::InvalidOption {
            name: "max_distance",
            reason: format!("must be finite and > 0, got {max_distance}"),
        });
    }
    Ok(())
}

/// `T p` for a plain point.
pub fn transform_point(t: &Isometry3<f64>, p: &Point3) -> Point3 {
    let q = t.transform_point(&NPoint3::new(p[0], p[1], p[2]));
    [q.x, q.y, q.z]
}

/// Applies `t` to every point (in parallel).
pub fn transform_points(t: &Isometry3<f64>, points: &[Point3]) -> Vec<Point3> {
    points.par_iter().map(|p| transform_point(t, p)).collect()
}

/// Relative rotation error in degrees:
/// `arccos(clip((tr(R_estᵀ R_gt) − 1) / 2, −1 + 1e-16, 1 − 1e-16))`.
///
/// The clip bounds are the released code's; in f64 `1 − 1e-16` rounds to `1 − 2⁻⁵³`, so identical
/// rotations give about 8.5e-7° rather than 0.
pub fn rotation_error_deg(r_est: &Matrix3<f64>, r_gt: &Matrix3<f64>) -> f64 {
    let c = ((r_est.transpose() * r_gt).trace() - 1.0) / 2.0;
    let c = c.clamp(-1.0 + 1e-16, 1.0 - 1e-16);
    c.acos().to_degrees()
}

/// Translation error `‖t_gt − t_est‖₂`.
pub fn translation_error(t_est: &Vector3<f64>, t_gt: &Vector3<f64>) -> f64 {
    (t_gt - t_est).norm()
}

/// The rotation error (degrees, [`rotation_error_deg`]) and the translation error
/// ([`translation_error`]) of an estimated pose against the true one.
pub fn pose_errors(estimate: &Isometry3<f64>, truth: &Isometry3<f64>) -> (f64, f64) {
    (
        rotation_error_deg(
            estimate.rotation.to_rotation_matrix().matrix(),
            truth.rotation.to_rotation_matrix().matrix(),
        ),
        translation_error(&estimate.translation.vector, &truth.translation.vector),
    )
}

/// Euler angles in degrees as scipy's `Rotation.from_matrix(R).as_euler('zyx', degrees=True)`:
/// extrinsic z, then y, then x, i.e. `R = Rx(c) · Ry(b) · Rz(a)` returned as `[a, b, c]`.
/// At gimbal lock (|b| = 90°) the z angle is set to 0 (scipy's choice for extrinsic sequences, as
/// far as we know; only the sum a ± c is defined there).
pub fn euler_zyx_deg(r: &Matrix3<f64>) -> [f64; 3] {
    // R = Rx(c) Ry(b) Rz(a):
    //   R02 = sin b, R00 = cos b cos a, R01 = −cos b sin a, R12 = −sin c cos b, R22 = cos c cos b.
    let sb = r[(0, 2)].clamp(-1.0, 1.0);
    let b = sb.asin();
    let cb = (r[(0, 0)].powi(2) + r[(0, 1)].powi(2)).sqrt();
    let (a, c) = if cb > 1e-7 {
        ((-r[(0, 1)]).atan2(r[(0, 0)]), (-r[(1, 2)]).atan2(r[(2, 2)]))
    } else {
        // Gimbal lock: only a ± c is determined. scipy zeroes the third angle of the *intrinsic*
        // sequence it solves internally ('XYZ'), which is the z angle here after the reversal.
        // With a = 0, R = Rx(c) Ry(b): R10 = sin c sin b, R11 = cos c.
        (0.0, (r[(1, 0)] * sb.signum()).atan2(r[(1, 1)]))
    };
    [a.to_degrees(), b.to_degrees(), c.to_degrees()]
}

/// Converts a row-major 4×4 `[R t; 0 0 0 1]` into an isometry. The rotation block is snapped to the
/// nearest rotation (SVD) when it is one within 1e-3 (max |RᵀR − I| and |det R − 1|); anything else
/// (a reflection, a scaled or sheared block, a bad last row, a non-finite entry) is rejected.
pub fn isometry_from_matrix(m: &[[f64; 4]; 4]) -> Result<Isometry3<f64>> {
    let bad = |reason: String| PcamError::InvalidOption {
        name: "transform",
        reason,
    };
    if m.iter().flatten().any(|v| !v.is_finite()) {
        return Err(bad("the 4×4 matrix has a non-finite entry".into()));
    }
    let last = m[3];
    if (last[0].abs().max(last[1].abs()).max(last[2].abs())) > 1e-6 || (last[3] - 1.0).abs() > 1e-6
    {
        return Err(bad(format!("the last row is {last:?}, not [0, 0, 0, 1]")));
    }
    let r = Matrix3::from_fn(|i, j| m[i][j]);
    let orth = (r.transpose() * r - Matrix3::identity()).abs().max();
    let det = r.determinant();
    if orth > 1e-3 || (det - 1.0).abs() > 1e-3 {
        return Err(bad(format!(
            "the 3×3 block is not a rotation (max |RᵀR − I| = {orth:.3e}, det = {det:.6})"
        )));
    }
    let rot = nearest_rotation(&r);
    Ok(Isometry3::from_parts(
        Translation3::new(m[0][3], m[1][3], m[2][3]),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rot)),
    ))
}

/// Row-major 4×4 `[R t; 0 0 0 1]` of an isometry.
pub fn matrix_from_isometry(t: &Isometry3<f64>) -> [[f64; 4]; 4] {
    let r = t.rotation.to_rotation_matrix();
    let r = r.matrix();
    let v = &t.translation.vector;
    [
        [r[(0, 0)], r[(0, 1)], r[(0, 2)], v[0]],
        [r[(1, 0)], r[(1, 1)], r[(1, 2)], v[1]],
        [r[(2, 0)], r[(2, 1)], r[(2, 2)], v[2]],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

/// Isometry from a rotation matrix (assumed orthonormal) and a translation.
pub fn isometry_from_parts(r: &Matrix3<f64>, t: &Vector3<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(*t),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r)),
    )
}

/// The rotation closest to `r` in the Frobenius norm (`U diag(1,1,±1) Vᵀ`).
fn nearest_rotation(r: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = r.svd(true, true);
    match (svd.u, svd.v_t) {
        (Some(u), Some(v_t)) => {
            let d = (u * v_t).determinant().signum();
            u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * v_t
        }
        _ => *r,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rx(a: f64) -> Matrix3<f64> {
        *Rotation3::from_axis_angle(&Vector3::x_axis(), a).matrix()
    }
    fn ry(a: f64) -> Matrix3<f64> {
        *Rotation3::from_axis_angle(&Vector3::y_axis(), a).matrix()
    }
    fn rz(a: f64) -> Matrix3<f64> {
        *Rotation3::from_axis_angle(&Vector3::z_axis(), a).matrix()
    }

    #[test]
    fn normal_agreement_counts_the_inliers_orientation() {
        let agreement = |s: &[Point3], ns: &[[f64; 3]], index: &PointIndex, nt: &[[f64; 3]], t| {
            qualities_and_normal_agreement(s, ns, index, nt, t, [0.1, 0.05]).1
        };
        // Target: the floor z = 0 on a 0.05 grid, normals +z.
        let floor: Vec<Point3> = (0..400)
            .map(|i| [(i % 20) as f64 * 0.05, (i / 20) as f64 * 0.05, 0.0])
            .collect();
        let up = vec![[0.0, 0.0, 1.0]; floor.len()];
        let index = PointIndex::new(&floor).unwrap();
        let id = Isometry3::identity();
        // The floor 1 mm above, normals facing down: the sign does not count.
        let above: Vec<Point3> = floor.iter().map(|p| [p[0], p[1], 0.001]).collect();
        let down = vec![[0.0, 0.0, -1.0]; above.len()];
        let agree = agreement(&above, &down, &index, &up, &id);
        assert!((agree - 1.0).abs() < 1e-12);
        // A wall standing on the floor: its foot lies within the distance, across the floor.
        let wall: Vec<Point3> = (0..40)
            .map(|i| [0.5, (i % 20) as f64 * 0.05, (i / 20) as f64 * 0.05])
            .collect();
        let across = vec![[1.0, 0.0, 0.0]; wall.len()];
        assert!(agreement(&wall, &across, &index, &up, &id).abs() < 1e-12);
        // The same wall laid onto the floor by the pose: normals turn with it.
        let lay = Isometry3::new(
            Vector3::new(0.5, 0.0, -0.5),
            Vector3::y() * (-std::f64::consts::FRAC_PI_2),
        );
        let laid = agreement(&wall, &across, &index, &up, &lay);
        assert!((laid - 1.0).abs() < 1e-9, "{laid}");
        // No inliers: 0.
        let far = Isometry3::translation(0.0, 0.0, 5.0);
        assert_eq!(agreement(&above, &down, &index, &up, &far), 0.0);
    }

    #[test]
    fn euler_zyx_inverts_the_modelnet_construction() {
        for &(az, ay, ax) in &[
            (10.0f64, 20.0f64, 30.0f64),
            (44.0, 1.0, 0.5),
            (-120.0, 60.0, 170.0),
            (0.0, 0.0, 0.0),
            (179.0, -89.0, -179.0),
        ] {
            let r = rx(ax.to_radians()) * ry(ay.to_radians()) * rz(az.to_radians());
            let e = euler_zyx_deg(&r);
            assert!((e[0] - az).abs() < 1e-6, "case ({ax}, {ay}, {az}): {e:?}");
            assert!((e[1] - ay).abs() < 1e-6, "case ({ax}, {ay}, {az}): {e:?}");
            assert!((e[2] - ax).abs() < 1e-6, "case ({ax}, {ay}, {az}): {e:?}");
        }
        // Gimbal lock: the angles must still reproduce the matrix.
        let r = rx(0.3) * ry(std::f64::consts::FRAC_PI_2) * rz(0.5);
        let e = euler_zyx_deg(&r);
        assert_eq!(e[0], 0.0);
        let back = rx(e[2].to_radians()) * ry(e[1].to_radians()) * rz(e[0].to_radians());
        assert!((back - r).abs().max() < 1e-9);
    }

    #[test]
    fn rotation_and_translation_errors() {
        let a = rz(0.1);
        assert!((rotation_error_deg(&a, &Matrix3::identity()) - 0.1f64.to_degrees()).abs() < 1e-9);
        let e0 = rotation_error_deg(&a, &a);
        assert!(e0 < 1e-5, "{e0}");
        let flip = rx(std::f64::consts::PI);
        assert!((rotation_error_deg(&flip, &Matrix3::identity()) - 180.0).abs() < 1e-5);
        let t = translation_error(&Vector3::new(1.0, 2.0, 3.0), &Vector3::new(1.0, 2.0, 5.0));
        assert_eq!(t, 2.0);
    }

    #[test]
    fn matrix_round_trip_and_rejections() {
        let iso = isometry_from_parts(&(rz(0.4) * rx(-0.2)), &Vector3::new(1.0, -2.0, 0.5));
        let m = matrix_from_isometry(&iso);
        let back = isometry_from_matrix(&m).unwrap();
        assert!((back.to_homogeneous() - iso.to_homogeneous()).abs().max() < 1e-12);
        // Slightly off rotation (as printed with 6 decimals) is snapped.
        let mut noisy = m;
        noisy[0][0] += 2e-4;
        let snapped = isometry_from_matrix(&noisy).unwrap();
        let r = snapped.rotation.to_rotation_matrix();
        assert!(
            (r.matrix().transpose() * r.matrix() - Matrix3::identity())
                .abs()
                .max()
                < 1e-12
        );
        // Scaled, reflected, bad last row, NaN.
        let mut scaled = m;
        for row in scaled.iter_mut().take(3) {
            for v in row.iter_mut().take(3) {
                *v *= 1.1;
            }
        }
        assert!(isometry_from_matrix(&scaled).is_err());
        let mut refl = m;
        for v in refl[2].iter_mut().take(3) {
            *v = -*v;
        }
        assert!(isometry_from_matrix(&refl).is_err());
        let mut last = m;
        last[3][0] = 0.5;
        assert!(isometry_from_matrix(&last).is_err());
        let mut nan = m;
        nan[1][3] = f64::NAN;
        assert!(isometry_from_matrix(&nan).is_err());
    }

    #[test]
    fn evaluate_matches_brute_force() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(9);
        let target: Vec<Point3> = (0..400)
            .map(|_| [rng.random(), rng.random(), rng.random()])
            .collect();
        let source: Vec<Point3> = (0..300)
            .map(|_| [rng.random(), rng.random(), rng.random()])
            .collect();
        let iso = isometry_from_parts(&rz(0.05), &Vector3::new(0.01, 0.0, -0.02));
        let q = evaluate_registration(&source, &target, &iso, 0.06).unwrap();
        let (mut n, mut s) = (0usize, 0.0f64);
        for p in &source {
            let tp = transform_point(&iso, p);
            let d2 = target
                .iter()
                .map(|t| (0..3).map(|k| (t[k] - tp[k]).powi(2)).sum::<f64>())
                .fold(f64::INFINITY, f64::min);
            if d2 <= 0.06 * 0.06 {
                n += 1;
                s += d2;
            }
        }
        assert_eq!(q.num_inliers, n);
        assert!((q.fitness - n as f64 / 300.0).abs() < 1e-15);
        assert!((q.inlier_rmse - (s / n as f64).sqrt()).abs() < 1e-12);
        // Boundary is inclusive.
        let q = evaluate_registration(&[[0.0; 3]], &[[0.5, 0.0, 0.0]], &Isometry3::identity(), 0.5)
            .unwrap();
        assert_eq!(q.num_inliers, 1);
        let empty = evaluate_registration(&[], &target, &iso, 0.1).unwrap();
        assert_eq!(empty.fitness, 0.0);
        assert!(evaluate_registration(&source, &[], &iso, 0.1).is_err());
        assert!(evaluate_registration(&source, &target, &iso, 0.0).is_err());
    }

    #[test]
    fn qualities_at_several_distances_are_each_distance_s_own() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(4);
        let mut cloud = |n| -> Vec<Point3> {
            (0..n)
                .map(|_| [rng.random(), rng.random(), rng.random()])
                .collect()
        };
        let (source, target) = (cloud(3000), cloud(2000));
        let index = PointIndex::new(&target).unwrap();
        let iso = isometry_from_parts(&ry(0.1), &Vector3::new(0.02, -0.01, 0.0));
        let distances = [0.06, 0.03, 0.015];
        let both = qualities_with_index(&source, &index, &iso, distances);
        // Brute force: every source point's nearest target distance.
        let nearest: Vec<f64> = source
            .iter()
            .map(|p| {
                let tp = transform_point(&iso, p);
                target
                    .iter()
                    .map(|t| (0..3).map(|k| (t[k] - tp[k]).powi(2)).sum::<f64>())
                    .fold(f64::INFINITY, f64::min)
            })
            .collect();
        for (q, d) in both.iter().zip(distances) {
            let inliers: Vec<f64> = nearest.iter().copied().filter(|&d2| d2 <= d * d).collect();
            let rmse = (inliers.iter().sum::<f64>() / inliers.len() as f64).sqrt();
            assert_eq!(q.num_inliers, inliers.len(), "distance {d}");
            assert!(q.num_inliers > 0, "distance {d}");
            assert!((q.inlier_rmse - rmse).abs() < 1e-12, "distance {d}");
            let one = quality_with_index(&source, &index, &iso, d);
            assert_eq!(
                (one.num_inliers, one.inlier_rmse),
                (q.num_inliers, q.inlier_rmse)
            );
        }
    }
}
