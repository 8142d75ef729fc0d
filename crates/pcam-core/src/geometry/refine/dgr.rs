//! DGR's gradient-based "opt." pose refinement (spec §12.6): the rotation as DGR's 6-D
//! parameterisation (Gram–Schmidt on two columns) plus the translation, a weighted
//! HighDimSmoothL1 loss over the correspondences with its analytic gradient, and Adam with an
//! exponentially decayed learning rate.

use nalgebra::{Isometry3, Matrix3, Vector3};
use rayon::prelude::*;

use super::parallel::CHUNK;
use crate::error::{PcamError, Result};
use crate::geometry::Point3;
use crate::geometry::metrics::isometry_from_parts;

/// Settings of [`dgr_optimize`]; the defaults are DGR's as PCAM calls it (spec §12.6).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DgrOptions {
    /// Maximum number of Adam steps. Default 1000.
    pub max_steps: usize,
    /// Initial learning rate. Default 0.1.
    pub lr: f64,
    /// Learning-rate decay per step (ExponentialLR). Default 0.999.
    pub gamma: f64,
    /// Stop as soon as the loss is below this. Default 1e-7.
    pub loss_tolerance: f64,
    /// A step is "flat" when |Δloss| < `break_ratio` × previous loss. Default 1e-4.
    pub break_ratio: f64,
    /// Stop when the (never reset) count of flat steps reaches this. Default 20.
    pub max_break_count: usize,
    /// Adam β₁. Default 0.9.
    pub beta1: f64,
    /// Adam β₂. Default 0.999.
    pub beta2: f64,
    /// Adam ε. Default 1e-8.
    pub eps: f64,
}

impl Default for DgrOptions {
    fn default() -> Self {
        DgrOptions {
            max_steps: 1000,
            lr: 0.1,
            gamma: 0.999,
            loss_tolerance: 1e-7,
            break_ratio: 1e-4,
            max_break_count: 20,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// Outcome of [`dgr_optimize_detailed`].
#[derive(Clone, Copy, Debug)]
pub struct DgrResult {
    /// The optimised pose.
    pub target_from_source: Isometry3<f64>,
    /// Loss at the initial pose.
    pub initial_loss: f64,
    /// Last loss evaluated (at the parameters before the last Adam step).
    pub final_loss: f64,
    /// Adam steps taken.
    pub steps: usize,
    /// Flat steps counted.
    pub break_count: usize,
}

/// DGR's pose refinement (spec §12.6); returns the refined `target_from_source`.
pub fn dgr_optimize(
    source: &[Point3],
    matched: &[Point3],
    weights: &[f64],
    init: &Isometry3<f64>,
    voxel: f64,
    opts: &DgrOptions,
) -> Result<Isometry3<f64>> {
    Ok(dgr_optimize_detailed(source, matched, weights, init, voxel, opts)?.target_from_source)
}

/// [`dgr_optimize`] with the loss trace summary.
///
/// Parameters: the 6-D rotation (first two columns of R, Gram–Schmidt with norms clamped at
/// 1e-8, third column = cross product) and t. Per pair `r² = ‖(R p + t − m) / (2·voxel)‖²`, loss
/// `0.5 r²` if r² < 1 else `0.5 (sqrt(r² + ε_f32) − 0.5)`, weighted mean with `weights`. Adam with
/// the learning rate decayed by γ after each step.
pub fn dgr_optimize_detailed(
    source: &[Point3],
    matched: &[Point3],
    weights: &[f64],
    init: &Isometry3<f64>,
    voxel: f64,
    opts: &DgrOptions,
) -> Result<DgrResult> {
    if source.len() != matched.len() || source.len() != weights.len() {
        return Err(PcamError::InvalidOption {
            name: "weights",
            reason: format!(
                "{} source points, {} matched points and {} weights",
                source.len(),
                matched.len(),
                weights.len()
            ),
        });
    }
    if !(voxel.is_finite() && voxel > 0.0) {
        return Err(PcamError::InvalidOption {
            name: "voxel",
            reason: format!("must be finite and > 0, got {voxel}"),
        });
    }
    if let Some(i) = weights.iter().position(|w| !(w.is_finite() && *w >= 0.0)) {
        return Err(PcamError::InvalidOption {
            name: "weights",
            reason: format!("weight {i} is {}, not a finite value ≥ 0", weights[i]),
        });
    }
    let problem = DgrProblem {
        source,
        matched,
        weights,
        wsum: weights.iter().sum(),
        scale: 1.0 / (2.0 * voxel),
    };
    if problem.wsum <= 0.0 || !problem.wsum.is_finite() {
        return Err(PcamError::DegenerateGeometry {
            reason: "the correspondence weights sum to zero".into(),
        });
    }
    let r0 = init.rotation.to_rotation_matrix();
    let r0 = r0.matrix();
    let t0 = init.translation.vector;
    // θ = (a1, a2, t): a1, a2 the first two columns of R.
    let mut theta = [
        r0[(0, 0)],
        r0[(1, 0)],
        r0[(2, 0)],
        r0[(0, 1)],
        r0[(1, 1)],
        r0[(2, 1)],
        t0[0],
        t0[1],
        t0[2],
    ];
    let mut m = [0.0f64; 9];
    let mut v = [0.0f64; 9];
    let initial_loss = problem.loss(&theta);
    let mut loss_prev = initial_loss;
    let mut final_loss = initial_loss;
    let mut break_count = 0usize;
    let mut steps = 0usize;
    let mut lr = opts.lr;
    for step in 0..opts.max_steps {
        let (loss, grad) = problem.loss_grad(&theta);
        final_loss = loss;
        if !loss.is_finite() || loss < opts.loss_tolerance {
            break;
        }
        // torch.optim.Adam (no weight decay, no amsgrad).
        let k = (step + 1) as i32;
        let bc1 = 1.0 - opts.beta1.powi(k);
        let bc2 = 1.0 - opts.beta2.powi(k);
        for i in 0..9 {
            m[i] = opts.beta1 * m[i] + (1.0 - opts.beta1) * grad[i];
            v[i] = opts.beta2 * v[i] + (1.0 - opts.beta2) * grad[i] * grad[i];
            let denom = v[i].sqrt() / bc2.sqrt() + opts.eps;
            theta[i] -= lr / bc1 * m[i] / denom;
        }
        lr *= opts.gamma;
        steps += 1;
        if (loss_prev - loss).abs() < loss_prev * opts.break_ratio {
            break_count += 1;
            if break_count >= opts.max_break_count {
                break;
            }
        }
        loss_prev = loss;
    }
    let (r, _) = ortho6d_to_rotation(&theta);
    Ok(DgrResult {
        target_from_source: isometry_from_parts(&r, &Vector3::new(theta[6], theta[7], theta[8])),
        initial_loss,
        final_loss,
        steps,
        break_count,
    })
}

/// float32 machine epsilon, as DGR's `HighDimSmoothL1Loss`.
const F32_EPS: f64 = 1.1920929e-7;

/// Intermediate values of the 6-D → rotation map, kept for the backward pass.
struct Ortho6d {
    a2: Vector3<f64>,
    x: Vector3<f64>,
    y: Vector3<f64>,
    n1: f64,
    c1: f64,
    f: f64,
    m: f64,
    d: f64,
    n2: f64,
    c2: f64,
}

const NORM_CLAMP: f64 = 1e-8;

/// DGR's `ortho2rotation`: x = a1/max(|a1|, 1e-8); y = normalise(a2 − (x·a2)/max(|x|², 1e-8) x);
/// z = x × y; R = [x y z] (columns).
fn ortho6d_to_rotation(theta: &[f64; 9]) -> (Matrix3<f64>, Ortho6d) {
    let a1 = Vector3::new(theta[0], theta[1], theta[2]);
    let a2 = Vector3::new(theta[3], theta[4], theta[5]);
    let n1 = a1.norm();
    let c1 = n1.max(NORM_CLAMP);
    let x = a1 / c1;
    let d = x.dot(&a2);
    let m = x.norm_squared().max(NORM_CLAMP);
    let f = d / m;
    let u = a2 - x * f;
    let n2 = u.norm();
    let c2 = n2.max(NORM_CLAMP);
    let y = u / c2;
    let z = x.cross(&y);
    let r = Matrix3::from_columns(&[x, y, z]);
    (
        r,
        Ortho6d {
            a2,
            x,
            y,
            n1,
            c1,
            f,
            m,
            d,
            n2,
            c2,
        },
    )
}

/// Backward pass of [`ortho6d_to_rotation`]: ∂L/∂(a1, a2) from ∂L/∂R.
fn ortho6d_backward(o: &Ortho6d, g_r: &Matrix3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let gz: Vector3<f64> = g_r.column(2).into_owned();
    let mut gx: Vector3<f64> = g_r.column(0).into_owned();
    let mut gy: Vector3<f64> = g_r.column(1).into_owned();
    // z = x × y
    gx += o.y.cross(&gz);
    gy += gz.cross(&o.x);
    // y = u / max(|u|, clamp)
    let gu = if o.n2 > NORM_CLAMP {
        (gy - o.y * o.y.dot(&gy)) / o.n2
    } else {
        gy / o.c2
    };
    // u = a2 − f x, f = d / m, d = x·a2, m = max(|x|², clamp)
    let mut ga2 = gu;
    gx -= gu * o.f;
    let gf = -o.x.dot(&gu);
    let gd = gf / o.m;
    if o.x.norm_squared() > NORM_CLAMP {
        let gm = -gf * o.d / (o.m * o.m);
        gx += o.x * (2.0 * gm);
    }
    gx += o.a2 * gd;
    ga2 += o.x * gd;
    // x = a1 / max(|a1|, clamp)
    let ga1 = if o.n1 > NORM_CLAMP {
        (gx - o.x * o.x.dot(&gx)) / o.n1
    } else {
        gx / o.c1
    };
    (ga1, ga2)
}

struct DgrProblem<'a> {
    source: &'a [Point3],
    matched: &'a [Point3],
    weights: &'a [f64],
    wsum: f64,
    scale: f64,
}

impl DgrProblem<'_> {
    /// Weighted mean HighDimSmoothL1 loss at θ.
    fn loss(&self, theta: &[f64; 9]) -> f64 {
        let (r, _) = ortho6d_to_rotation(theta);
        let t = Vector3::new(theta[6], theta[7], theta[8]);
        let parts: Vec<f64> = self
            .source
            .par_chunks(CHUNK)
            .zip(self.matched.par_chunks(CHUNK))
            .zip(self.weights.par_chunks(CHUNK))
            .map(|((ps, ms), ws)| {
                let mut s = 0.0;
                for ((p, q), w) in ps.iter().zip(ms).zip(ws) {
                    let e = (r * Vector3::from(*p) + t - Vector3::from(*q)) * self.scale;
                    s += w * pair_loss(e.norm_squared()).0;
                }
                s
            })
            .collect();
        parts.iter().sum::<f64>() / self.wsum
    }

    /// Loss and its gradient with respect to θ = (a1, a2, t).
    fn loss_grad(&self, theta: &[f64; 9]) -> (f64, [f64; 9]) {
        let (r, o) = ortho6d_to_rotation(theta);
        let t = Vector3::new(theta[6], theta[7], theta[8]);
        let parts: Vec<(f64, Matrix3<f64>, Vector3<f64>)> = self
            .source
            .par_chunks(CHUNK)
            .zip(self.matched.par_chunks(CHUNK))
            .zip(self.weights.par_chunks(CHUNK))
            .map(|((ps, ms), ws)| {
                let mut s = 0.0;
                let mut g_r = Matrix3::zeros();
                let mut g_t = Vector3::zeros();
                for ((p, q), w) in ps.iter().zip(ms).zip(ws) {
                    let p = Vector3::from(*p);
                    let e = (r * p + t - Vector3::from(*q)) * self.scale;
                    let (l, dl) = pair_loss(e.norm_squared());
                    s += w * l;
                    // ∂(w l)/∂(R p + t) = w · dl/dr² · 2e · scale
                    let g = e * (2.0 * w * dl * self.scale);
                    g_r += g * p.transpose();
                    g_t += g;
                }
                (s, g_r, g_t)
            })
            .collect();
        let (mut s, mut g_r, mut g_t) = (0.0, Matrix3::zeros(), Vector3::zeros());
        for (a, b, c) in parts {
            s += a;
            g_r += b;
            g_t += c;
        }
        let inv = 1.0 / self.wsum;
        let (ga1, ga2) = ortho6d_backward(&o, &(g_r * inv));
        let g_t = g_t * inv;
        (
            s * inv,
            [
                ga1[0], ga1[1], ga1[2], ga2[0], ga2[1], ga2[2], g_t[0], g_t[1], g_t[2],
            ],
        )
    }
}

/// DGR's HighDimSmoothL1 on a squared distance: (loss, d loss / d r²).
fn pair_loss(r2: f64) -> (f64, f64) {
    if r2 < 1.0 {
        (0.5 * r2, 0.5)
    } else {
        let s = (r2 + F32_EPS).sqrt();
        (0.5 * (s - 0.5), 0.25 / s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::refine::tests::{motion, noisy_pairs, pose_errors};
    use rand::{Rng, SeedableRng};

    fn problem<'a>(src: &'a [Point3], m: &'a [Point3], w: &'a [f64], voxel: f64) -> DgrProblem<'a> {
        DgrProblem {
            source: src,
            matched: m,
            weights: w,
            wsum: w.iter().sum(),
            scale: 1.0 / (2.0 * voxel),
        }
    }

    #[test]
    fn dgr_gradient_matches_finite_differences() {
        let gt = motion(20.0, [0.3, 0.4, 1.0], [0.2, -0.1, 0.05]);
        // Mix of pairs inside and outside the quadratic zone.
        let (src, matched) = noisy_pairs(200, 0.3, 0.02, &gt, 5);
        let mut rng = rand_pcg::Pcg64::seed_from_u64(8);
        let w: Vec<f64> = (0..src.len()).map(|_| rng.random::<f64>()).collect();
        let prob = problem(&src, &matched, &w, 0.05);
        // A non-orthonormal, unnormalised θ exercises the whole Gram–Schmidt chain.
        let theta = [0.9, 0.3, -0.2, -0.1, 1.3, 0.4, 0.1, 0.2, -0.3];
        let (l, g) = prob.loss_grad(&theta);
        assert!((l - prob.loss(&theta)).abs() < 1e-12);
        for i in 0..9 {
            let h = 1e-6;
            let mut tp = theta;
            let mut tm = theta;
            tp[i] += h;
            tm[i] -= h;
            let fd = (prob.loss(&tp) - prob.loss(&tm)) / (2.0 * h);
            assert!(
                (fd - g[i]).abs() < 1e-5 * (1.0 + fd.abs()),
                "θ[{i}]: analytic {} vs fd {fd}",
                g[i]
            );
        }
    }

    #[test]
    fn ortho6d_reproduces_a_rotation() {
        let gt = motion(70.0, [1.0, -2.0, 0.5], [0.0; 3]);
        let r = gt.rotation.to_rotation_matrix();
        let r = r.matrix();
        let theta = [
            r[(0, 0)] * 2.0,
            r[(1, 0)] * 2.0,
            r[(2, 0)] * 2.0,
            r[(0, 1)] + 0.3 * r[(0, 0)],
            r[(1, 1)] + 0.3 * r[(1, 0)],
            r[(2, 1)] + 0.3 * r[(2, 0)],
            0.0,
            0.0,
            0.0,
        ];
        let (back, _) = ortho6d_to_rotation(&theta);
        assert!((back - r).abs().max() < 1e-12);
    }

    #[test]
    fn dgr_improves_a_perturbed_pose() {
        let gt = motion(25.0, [0.1, 0.9, 0.4], [0.3, 0.1, -0.2]);
        let voxel = 0.05;
        let (src, matched) = noisy_pairs(2000, 0.2, 0.02, &gt, 21);
        let w = vec![1.0 / src.len() as f64; src.len()];
        let init = motion(3.0, [1.0, 0.0, 0.0], [0.02, -0.03, 0.01]) * gt;
        let (re0, te0) = pose_errors(&init, &gt);
        let res = dgr_optimize_detailed(&src, &matched, &w, &init, voxel, &DgrOptions::default())
            .unwrap();
        let (re, te) = pose_errors(&res.target_from_source, &gt);
        assert!(res.final_loss < res.initial_loss);
        assert!(
            re < 0.3 * re0 && te < 0.3 * te0,
            "{re0} -> {re} deg, {te0} -> {te}; {} steps",
            res.steps
        );
        assert!(re < 0.5 && te < 0.01, "{re} deg, {te}");
        // Result is a proper rotation.
        let r = res.target_from_source.rotation.to_rotation_matrix();
        assert!((r.matrix().determinant() - 1.0).abs() < 1e-12);
        // Errors.
        assert!(
            dgr_optimize(
                &src,
                &matched,
                &w[..10],
                &init,
                voxel,
                &DgrOptions::default()
            )
            .is_err()
        );
        assert!(dgr_optimize(&src, &matched, &w, &init, 0.0, &DgrOptions::default()).is_err());
        let zeros = vec![0.0; src.len()];
        assert!(
            dgr_optimize(&src, &matched, &zeros, &init, voxel, &DgrOptions::default()).is_err()
        );
    }

    #[test]
    fn dgr_stops_immediately_at_the_optimum() {
        let gt = motion(10.0, [0.0, 0.0, 1.0], [0.1, 0.0, 0.0]);
        let (src, matched) = noisy_pairs(100, 0.0, 0.0, &gt, 2);
        let w = vec![1.0; 100];
        let res =
            dgr_optimize_detailed(&src, &matched, &w, &gt, 0.05, &DgrOptions::default()).unwrap();
        assert_eq!(res.steps, 0);
        assert!(res.final_loss < 1e-7);
        let (re, te) = pose_errors(&res.target_from_source, &gt);
        assert!(re < 1e-5 && te < 1e-12);
    }
}
