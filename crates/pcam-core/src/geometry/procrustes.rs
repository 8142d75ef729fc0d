//! Weighted Procrustes (spec §8): the rigid motion that best maps `x` onto `y` in the weighted
//! least-squares sense, `y ≈ R x + t`.

use crate::error::{PcamError, Result};
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Optional filtering of the confidence weights before the fit, as in the released `PoseEstimator`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct WeightFilter {
    /// Keep the `top_n` largest weights and zero the rest.
    pub top_n: Option<usize>,
    /// Zero every weight that is not strictly above `threshold` (the paper's φ).
    pub threshold: Option<f64>,
}

/// The weights after top-N, φ and L1 normalisation (spec §8 steps 1–3).
#[derive(Clone, Debug)]
pub struct FilteredWeights {
    /// Thresholded weights before normalisation.
    pub thresholded: Vec<f64>,
    /// Thresholded weights divided by `max(Σ|w|, 1e-12)`: the weights the fit uses.
    pub normalized: Vec<f64>,
    /// Σ of the thresholded weights before normalisation (the DGR "confidence mass").
    pub mass: f64,
    /// Number of weights left positive.
    pub num_kept: usize,
}

/// Apply top-N and φ, then L1-normalise with the released 1e-12 floor.
pub fn filter_weights(raw: &[f64], filter: &WeightFilter) -> FilteredWeights {
    let mut w: Vec<f64> = raw.to_vec();
    if let Some(n) = filter.top_n
        && n < w.len()
    {
        let mut order: Vec<usize> = (0..w.len()).collect();
        // Descending by weight; ties keep the lower index (stable sort).
        order.sort_by(|&a, &b| w[b].total_cmp(&w[a]));
        for &i in &order[n..] {
            w[i] = 0.0;
        }
    }
    if let Some(phi) = filter.threshold {
        for v in w.iter_mut() {
            if !(*v > phi) {
                *v = 0.0;
            }
        }
    }
    let mass: f64 = w.iter().map(|v| v.abs()).sum();
    let denom = mass.max(1e-12);
    let normalized = w.iter().map(|v| v / denom).collect();
    let num_kept = w.iter().filter(|v| **v > 0.0).count();
    FilteredWeights {
        thresholded: w,
        normalized,
        mass,
        num_kept,
    }
}

/// Result of a weighted Procrustes fit.
#[derive(Clone, Debug)]
pub struct RigidFit {
    /// `R` of `y ≈ R x + t`.
    pub rotation: Matrix3<f64>,
    /// `t` of `y ≈ R x + t`.
    pub translation: Vector3<f64>,
    /// Singular values of the weighted cross-covariance, descending.
    pub singular_values: [f64; 3],
    /// True when the smallest singular value is negligible: the points are (nearly) planar and the
    /// rotation is fixed only through the reflection correction. Still a valid result.
    pub planar: bool,
}

impl RigidFit {
    /// The fit as an isometry (`target_from_source` when `x` is the source).
    pub fn isometry(&self) -> Isometry3<f64> {
        let rot = Rotation3::from_matrix_unchecked(self.rotation);
        Isometry3::from_parts(
            Translation3::from(self.translation),
            UnitQuaternion::from_rotation_matrix(&rot),
        )
    }

    /// 4×4 homogeneous matrix, `[R t; 0 1]`.
    pub fn matrix(&self) -> [[f64; 4]; 4] {
        let r = &self.rotation;
        let t = &self.translation;
        [
            [r[(0, 0)], r[(0, 1)], r[(0, 2)], t[0]],
            [r[(1, 0)], r[(1, 1)], r[(1, 2)], t[1]],
            [r[(2, 0)], r[(2, 1)], r[(2, 2)], t[2]],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }
}

/// Relative size below which a singular value counts as zero.
const RANK_TOLERANCE: f64 = 1e-9;

/// Weighted Procrustes with normalised weights `w` (they need not sum to one; they are used as
/// given, like the released code after its L1 normalisation). Errors when the weights are all zero
/// or when the weighted points are collinear or coincident, where the rotation is undetermined.
pub fn weighted_procrustes(x: &[[f64; 3]], y: &[[f64; 3]], w: &[f64]) -> Result<RigidFit> {
    assert_eq!(x.len(), y.len());
    assert_eq!(x.len(), w.len());
    let wsum: f64 = w.iter().sum();
    if !(wsum > 0.0) || !wsum.is_finite() {
        return Err(PcamError::DegenerateGeometry {
            reason: "the weights of the correspondences sum to zero".into(),
        });
    }
    // The released code uses the L1-normalised weights directly (Σw = 1 there); dividing by Σw
    // here gives the same result for normalised input and a meaningful one otherwise.
    let mut xm = Vector3::zeros();
    let mut ym = Vector3::zeros();
    for i in 0..x.len() {
        xm += Vector3::from(x[i]) * w[i];
        ym += Vector3::from(y[i]) * w[i];
    }
    xm /= wsum;
    ym /= wsum;
    let mut h = Matrix3::<f64>::zeros();
    for i in 0..x.len() {
        if w[i] == 0.0 {
            continue;
        }
        let dx = Vector3::from(x[i]) - xm;
        let dy = Vector3::from(y[i]) - ym;
        h += (dy * w[i]) * dx.transpose();
    }
    h /= wsum;
    fit_from_cross_covariance(&h, &xm, &ym)
}

/// `R = U diag(1,1,det U det V) Vᵀ`, `t = ȳ − R x̄` from `H = Σ w (y−ȳ)(x−x̄)ᵀ`, with faer's SVD.
pub fn fit_from_cross_covariance(
    h: &Matrix3<f64>,
    x_mean: &Vector3<f64>,
    y_mean: &Vector3<f64>,
) -> Result<RigidFit> {
    if h.iter().any(|v| !v.is_finite()) {
        return Err(PcamError::DegenerateGeometry {
            reason: "non-finite cross-covariance".into(),
        });
    }
    let hm = faer::Mat::<f64>::from_fn(3, 3, |i, j| h[(i, j)]);
    let svd = hm.svd().map_err(|e| PcamError::DegenerateGeometry {
        reason: format!("SVD did not converge: {e:?}"),
    })?;
    let s = svd.S();
    let sv = [s[0], s[1], s[2]];
    let scale = sv[0];
    if !(scale > 0.0) {
        return Err(PcamError::DegenerateGeometry {
            reason: "all weighted points coincide (zero cross-covariance)".into(),
        });
    }
    if sv[1] <= RANK_TOLERANCE * scale {
        return Err(PcamError::DegenerateGeometry {
            reason: format!(
                "the weighted points are collinear (singular values {:.3e}, {:.3e}, {:.3e}): the rotation about their line is undetermined",
                sv[0], sv[1], sv[2]
            ),
        });
    }
    let u = Matrix3::from_fn(|i, j| svd.U()[(i, j)]);
    let v = Matrix3::from_fn(|i, j| svd.V()[(i, j)]);
    let d = det3(&u) * det3(&v);
    let correction = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d.signum()));
    let rotation = u * correction * v.transpose();
    let translation = y_mean - rotation * x_mean;
    Ok(RigidFit {
        rotation,
        translation,
        singular_values: sv,
        planar: sv[2] <= 1e-6 * scale,
    })
}

/// Explicit cofactor determinant, as the released code computes it.
fn det3(m: &Matrix3<f64>) -> f64 {
    m[(0, 0)] * (m[(1, 1)] * m[(2, 2)] - m[(1, 2)] * m[(2, 1)])
        - m[(0, 1)] * (m[(1, 0)] * m[(2, 2)] - m[(1, 2)] * m[(2, 0)])
        + m[(0, 2)] * (m[(1, 0)] * m[(2, 1)] - m[(1, 1)] * m[(2, 0)])
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random_rotation(rng: &mut impl Rng) -> Matrix3<f64> {
        let axis = Vector3::new(
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
        );
        let angle = (rng.random::<f64>() - 0.5) * std::f64::consts::TAU;
        *Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle).matrix()
    }

    #[test]
    fn recovers_random_rigid_motions_exactly() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        for trial in 0..200 {
            let r = random_rotation(&mut rng);
            let t = Vector3::new(rng.random(), rng.random(), rng.random()) * 10.0;
            let x: Vec<[f64; 3]> = (0..50)
                .map(|_| [rng.random(), rng.random(), rng.random()])
                .collect();
            let y: Vec<[f64; 3]> = x
                .iter()
                .map(|p| (r * Vector3::from(*p) + t).into())
                .collect();
            let w: Vec<f64> = (0..50).map(|_| rng.random::<f64>() + 0.1).collect();
            let fit = weighted_procrustes(&x, &y, &w).unwrap();
            assert!((fit.rotation - r).abs().max() < 1e-9, "trial {trial}");
            assert!((fit.translation - t).abs().max() < 1e-9, "trial {trial}");
        }
    }

    #[test]
    fn reflection_is_corrected() {
        // A mirrored copy: the best proper rotation must still be a rotation.
        let x: Vec<[f64; 3]> = vec![
            [0., 0., 0.],
            [1., 0., 0.],
            [0., 1., 0.],
            [0., 0., 1.],
            [1., 1., 1.],
        ];
        let y: Vec<[f64; 3]> = x.iter().map(|p| [p[0], p[1], -p[2]]).collect();
        let fit = weighted_procrustes(&x, &y, &[1.0; 5]).unwrap();
        assert!((fit.rotation.determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn collinear_points_are_an_error() {
        let x: Vec<[f64; 3]> = (0..10).map(|i| [i as f64, 2.0 * i as f64, 0.0]).collect();
        let err = weighted_procrustes(&x, &x, &[1.0; 10]).unwrap_err();
        assert!(matches!(err, PcamError::DegenerateGeometry { .. }), "{err}");
    }

    #[test]
    fn zero_weights_are_an_error() {
        let x: Vec<[f64; 3]> = vec![[0., 0., 0.], [1., 0., 0.], [0., 1., 0.]];
        assert!(weighted_procrustes(&x, &x, &[0.0; 3]).is_err());
    }

    #[test]
    fn planar_points_are_valid() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        let r = random_rotation(&mut rng);
        let x: Vec<[f64; 3]> = (0..40).map(|_| [rng.random(), rng.random(), 0.0]).collect();
        let y: Vec<[f64; 3]> = x.iter().map(|p| (r * Vector3::from(*p)).into()).collect();
        let fit = weighted_procrustes(&x, &y, &[1.0; 40]).unwrap();
        assert!(fit.planar);
        assert!((fit.rotation - r).abs().max() < 1e-9);
    }

    #[test]
    fn threshold_is_strict_and_normalisation_floored() {
        let f = filter_weights(
            &[0.5, 0.6, 0.7],
            &WeightFilter {
                top_n: None,
                threshold: Some(0.6),
            },
        );
        assert_eq!(f.thresholded, vec![0.0, 0.0, 0.7]);
        assert_eq!(f.num_kept, 1);
        assert!((f.normalized[2] - 1.0).abs() < 1e-15);
        let none = filter_weights(
            &[0.1, 0.2],
            &WeightFilter {
                top_n: None,
                threshold: Some(0.9),
            },
        );
        assert_eq!(none.mass, 0.0);
        assert_eq!(none.normalized, vec![0.0, 0.0]);
        let top = filter_weights(
            &[0.3, 0.9, 0.5, 0.1],
            &WeightFilter {
                top_n: Some(2),
                threshold: None,
            },
        );
        assert_eq!(top.thresholded, vec![0.0, 0.9, 0.5, 0.0]);
    }
}
