//! RANSAC over given correspondences (Open3D `registration_ransac_based_on_correspondence`, the
//! DGR safeguard): seeded minimal samples drawn in fixed-size batches, a Kabsch fit per sample
//! scored by its inlier count, and a final refit on the best sample's inliers.

use nalgebra::{Isometry3, Vector3};
use rand::SeedableRng;
use rayon::prelude::*;

use crate::error::{PcamError, Result};
use crate::geometry::Point3;
use crate::geometry::metrics::{
    RegistrationQuality, check_max_distance, quality_from_sums, transform_point,
};
use crate::geometry::procrustes::weighted_procrustes;

/// RANSAC settings (Open3D `registration_ransac_based_on_correspondence`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RansacOptions {
    /// A pair is an inlier when `‖T p − m‖ < max_distance` (strict). Default 0.1 (2 × the 3DMatch
    /// voxel).
    pub max_distance: f64,
    /// Pairs per minimal sample (Open3D `ransac_n`), ≥ 3. Default 4.
    pub sample_size: usize,
    /// Maximum number of samples. Default 100 000.
    pub max_iterations: usize,
    /// Early exit once `iterations ≥ log(1 − confidence) / log(1 − fitness^sample_size)`.
    /// Default 0.999.
    pub confidence: f64,
    /// Seed of the sample generator.
    pub seed: u64,
    /// Reject a sample before fitting unless, for every two of its pairs, the shorter of the
    /// source and matched distances is at least this share of the longer one (Open3D's
    /// edge-length checker; a rigid motion keeps distances). `None`: no check.
    pub edge_length_ratio: Option<f64>,
}

impl Default for RansacOptions {
    fn default() -> Self {
        RansacOptions {
            max_distance: 0.1,
            sample_size: 4,
            max_iterations: 100_000,
            confidence: 0.999,
            seed: 0,
            edge_length_ratio: None,
        }
    }
}

/// Outcome of [`ransac_correspondences`].
#[derive(Clone, Copy, Debug)]
pub struct RansacResult {
    /// The best pose found, refitted on its inliers.
    pub target_from_source: Isometry3<f64>,
    /// Number of pairs within the inlier distance of that pose.
    pub num_inliers: usize,
    /// Inliers divided by the number of pairs.
    pub fitness: f64,
    /// RMS residual over the inliers.
    pub inlier_rmse: f64,
    /// Samples drawn (degenerate ones included).
    pub iterations: usize,
}

/// Samples drawn and scored together; the early-exit test runs between batches, so the result
/// is the same whatever the thread count.
const RANSAC_BATCH: usize = 256;

/// RANSAC over the pairs `source[i] ↔ matched[i]`: seeded minimal samples, Kabsch fit, inlier
/// count `‖T p − m‖ < max_distance`; the best sample (most inliers, then lowest rmse) wins,
/// and a final Kabsch refit on its inliers replaces it unless that loses inliers. Collinear
/// samples are skipped.
pub fn ransac_correspondences(
    source: &[Point3],
    matched: &[Point3],
    opts: &RansacOptions,
) -> Result<RansacResult> {
    let mut found = ransac_distinct_poses(source, matched, opts, 1, 0.0)?;
    Ok(found.swap_remove(0))
}

/// [`ransac_correspondences`], keeping the `count` best samples whose rotations differ pairwise
/// by more than `min_angle_deg` (a sample close to a kept one replaces it when better), best
/// first, each refitted on its inliers (a runner-up whose refit lands within `min_angle_deg` of
/// a better pose is dropped). The early exit follows the best one. A pair list with
/// a symmetric scene (a corridor, a street) votes for several poses: the runners-up are the
/// hypotheses worth a second look.
pub fn ransac_distinct_poses(
    source: &[Point3],
    matched: &[Point3],
    opts: &RansacOptions,
    count: usize,
    min_angle_deg: f64,
) -> Result<Vec<RansacResult>> {
    check_inputs(source, matched, opts)?;
    let count = count.max(1);
    let min_angle = min_angle_deg.to_radians();
    let max_d2 = opts.max_distance * opts.max_distance;
    let mut rng = rand_pcg::Pcg64::seed_from_u64(opts.seed);
    let mut kept: Vec<(Isometry3<f64>, RegistrationQuality)> = Vec::new();
    let mut est_k = f64::INFINITY;
    let mut done = 0usize;
    let ln_fail = (1.0 - opts.confidence).ln();
    while done < opts.max_iterations && (done as f64) < est_k {
        let batch = RANSAC_BATCH.min(opts.max_iterations - done);
        let samples: Vec<Vec<usize>> = (0..batch)
            .map(|_| rand::seq::index::sample(&mut rng, source.len(), opts.sample_size).into_vec())
            .collect();
        let scored: Vec<Option<(Isometry3<f64>, RegistrationQuality)>> = samples
            .par_iter()
            .map(|s| score_sample(s, source, matched, opts, max_d2))
            .collect();
        done += batch;
        for (t, q) in scored.into_iter().flatten() {
            if keep_distinct(&mut kept, t, q, count, min_angle) {
                let w = kept[0].1.fitness.powi(opts.sample_size as i32);
                est_k = if w >= 1.0 {
                    0.0
                } else if w > 0.0 {
                    ln_fail / (-w).ln_1p()
                } else {
                    f64::INFINITY
                };
            }
        }
    }
    if kept.is_empty() {
        let why = match opts.edge_length_ratio {
            Some(_) => {
                "degenerate (collinear or coincident points) or failed the edge-length check"
            }
            None => "degenerate (collinear or coincident points)",
        };
        return Err(PcamError::DegenerateGeometry {
            reason: format!("every one of the {done} RANSAC samples was {why}"),
        });
    }
    Ok(refit_distinct(
        source, matched, kept, max_d2, min_angle, done,
    ))
}

/// Each kept pose refitted on its inliers, best first; a refit can bring a runner-up next to a
/// better pose, and then it is dropped.
pub(super) fn refit_distinct(
    source: &[Point3],
    matched: &[Point3],
    kept: Vec<(Isometry3<f64>, RegistrationQuality)>,
    max_d2: f64,
    min_angle: f64,
    iterations: usize,
) -> Vec<RansacResult> {
    let mut out: Vec<RansacResult> = Vec::with_capacity(kept.len());
    for (t, q) in kept {
        let (t, q) = refit_on_inliers(source, matched, t, q, max_d2);
        let near_better = out
            .iter()
            .any(|r| r.target_from_source.rotation.angle_to(&t.rotation) <= min_angle);
        if !near_better {
            out.push(RansacResult {
                target_from_source: t,
                num_inliers: q.num_inliers,
                fitness: q.fitness,
                inlier_rmse: q.inlier_rmse,
                iterations,
            });
        }
    }
    out
}

/// One minimal sample's fit and score; `None` when it fails the edge check or is degenerate.
fn score_sample(
    sample: &[usize],
    source: &[Point3],
    matched: &[Point3],
    opts: &RansacOptions,
    max_d2: f64,
) -> Option<(Isometry3<f64>, RegistrationQuality)> {
    let x: Vec<Point3> = sample.iter().map(|&i| source[i]).collect();
    let y: Vec<Point3> = sample.iter().map(|&i| matched[i]).collect();
    if let Some(ratio) = opts.edge_length_ratio
        && !edges_agree(&x, &y, ratio)
    {
        return None;
    }
    let fit = weighted_procrustes(&x, &y, &vec![1.0; sample.len()]).ok()?;
    let t = fit.isometry();
    Some((t, score_pairs(source, matched, &t, max_d2)))
}

/// Puts a scored sample among the `count` best distinct ones (best first); whether the best
/// one changed.
pub(super) fn keep_distinct(
    kept: &mut Vec<(Isometry3<f64>, RegistrationQuality)>,
    t: Isometry3<f64>,
    q: RegistrationQuality,
    count: usize,
    min_angle: f64,
) -> bool {
    let near = kept
        .iter()
        .position(|(k, _)| k.rotation.angle_to(&t.rotation) <= min_angle);
    match near {
        Some(i) if !is_better(&q, Some(&kept[i].1)) => return false,
        Some(i) => {
            kept.remove(i);
        }
        None if kept.len() >= count && !is_better(&q, kept.last().map(|k| &k.1)) => return false,
        None => {}
    }
    let at = kept
        .iter()
        .position(|(_, k)| is_better(&q, Some(k)))
        .unwrap_or(kept.len());
    kept.insert(at, (t, q));
    kept.truncate(count);
    at == 0
}

/// The Kabsch refit on a pose's inliers, kept unless it loses inliers.
fn refit_on_inliers(
    source: &[Point3],
    matched: &[Point3],
    t: Isometry3<f64>,
    q: RegistrationQuality,
    max_d2: f64,
) -> (Isometry3<f64>, RegistrationQuality) {
    let inliers: Vec<usize> = (0..source.len())
        .filter(|&i| residual2(&t, &source[i], &matched[i]) < max_d2)
        .collect();
    if inliers.len() >= 3 {
        let x: Vec<Point3> = inliers.iter().map(|&i| source[i]).collect();
        let y: Vec<Point3> = inliers.iter().map(|&i| matched[i]).collect();
        if let Ok(fit) = weighted_procrustes(&x, &y, &vec![1.0; x.len()]) {
            let t2 = fit.isometry();
            let q2 = score_pairs(source, matched, &t2, max_d2);
            if q2.num_inliers >= q.num_inliers {
                return (t2, q2);
            }
        }
    }
    (t, q)
}

/// The options in range and enough pairs for one sample.
fn check_inputs(source: &[Point3], matched: &[Point3], opts: &RansacOptions) -> Result<()> {
    check_max_distance(opts.max_distance)?;
    if source.len() != matched.len() {
        return Err(PcamError::InvalidOption {
            name: "matched",
            reason: format!(
                "{} source points but {} matched points",
                source.len(),
                matched.len()
            ),
        });
    }
    if opts.sample_size < 3 {
        return Err(PcamError::InvalidOption {
            name: "sample_size",
            reason: format!(
                "a rigid fit needs at least 3 pairs per sample, got {}",
                opts.sample_size
            ),
        });
    }
    if let Some(r) = opts.edge_length_ratio
        && !(r > 0.0 && r < 1.0)
    {
        return Err(PcamError::InvalidOption {
            name: "edge_length_ratio",
            reason: format!("must lie in (0, 1), got {r}"),
        });
    }
    if !(opts.confidence > 0.0 && opts.confidence < 1.0) {
        return Err(PcamError::InvalidOption {
            name: "confidence",
            reason: format!("must lie in (0, 1), got {}", opts.confidence),
        });
    }
    if source.len() < opts.sample_size {
        return Err(PcamError::DegenerateGeometry {
            reason: format!(
                "RANSAC needs at least {} correspondences, got {}",
                opts.sample_size,
                source.len()
            ),
        });
    }
    Ok(())
}

/// Whether every pairwise distance of the sample is kept by the matches within `ratio`.
fn edges_agree(x: &[Point3], y: &[Point3], ratio: f64) -> bool {
    let dist = |a: &Point3, b: &Point3| (Vector3::from(*a) - Vector3::from(*b)).norm();
    (0..x.len()).all(|i| {
        (i + 1..x.len()).all(|j| {
            let (ds, dt) = (dist(&x[i], &x[j]), dist(&y[i], &y[j]));
            ds.min(dt) >= ratio * ds.max(dt)
        })
    })
}

fn is_better(q: &RegistrationQuality, best: Option<&RegistrationQuality>) -> bool {
    match best {
        None => true,
        Some(b) => {
            q.num_inliers > b.num_inliers
                || (q.num_inliers == b.num_inliers && q.inlier_rmse < b.inlier_rmse)
        }
    }
}

fn residual2(t: &Isometry3<f64>, p: &Point3, m: &Point3) -> f64 {
    let q = transform_point(t, p);
    (q[0] - m[0]).powi(2) + (q[1] - m[1]).powi(2) + (q[2] - m[2]).powi(2)
}

pub(super) fn score_pairs(
    source: &[Point3],
    matched: &[Point3],
    t: &Isometry3<f64>,
    max_d2: f64,
) -> RegistrationQuality {
    let mut count = 0usize;
    let mut sum = 0.0;
    for (p, m) in source.iter().zip(matched) {
        let d2 = residual2(t, p, m);
        if d2 < max_d2 {
            count += 1;
            sum += d2;
        }
    }
    quality_from_sums(count, sum, source.len())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::refine::tests::{motion, noisy_pairs, pose_errors};

    #[test]
    fn ransac_recovers_motion_with_half_outliers() {
        let gt = motion(30.0, [0.2, 1.0, -0.3], [0.5, -0.2, 0.3]);
        let (src, matched) = noisy_pairs(1000, 0.5, 0.01, &gt, 11);
        let opts = RansacOptions {
            max_distance: 0.05,
            seed: 3,
            ..RansacOptions::default()
        };
        let res = ransac_correspondences(&src, &matched, &opts).unwrap();
        let (re, te) = pose_errors(&res.target_from_source, &gt);
        assert!(re < 0.5 && te < 0.01, "{re} deg, {te}");
        assert!(res.fitness > 0.45 && res.fitness < 0.56, "{}", res.fitness);
        assert!(res.iterations < 10_000, "early exit: {}", res.iterations);
        // Deterministic for a seed.
        let again = ransac_correspondences(&src, &matched, &opts).unwrap();
        assert_eq!(again.target_from_source, res.target_from_source);
        assert_eq!(again.iterations, res.iterations);
    }

    #[test]
    fn distinct_poses_are_the_motions_the_pairs_vote_for() {
        // 60 % of the pairs follow one motion, 30 % another turned 90° from it.
        let first = motion(30.0, [0.2, 1.0, -0.3], [0.5, -0.2, 0.3]);
        let second = motion(120.0, [0.2, 1.0, -0.3], [-0.4, 0.1, 0.2]);
        let (src, a) = noisy_pairs(1000, 0.0, 0.005, &first, 21);
        let (_, b) = noisy_pairs(1000, 0.0, 0.005, &second, 21);
        let matched: Vec<Point3> = (0..src.len())
            .map(|i| match i % 10 {
                0..6 => a[i],
                6..9 => b[i],
                _ => [0.0, 0.0, 0.0],
            })
            .collect();
        let opts = RansacOptions {
            max_distance: 0.03,
            sample_size: 3,
            seed: 4,
            ..RansacOptions::default()
        };
        let found = ransac_distinct_poses(&src, &matched, &opts, 3, 15.0).unwrap();
        assert!(found.len() >= 2, "{} poses", found.len());
        for (k, (res, gt)) in found.iter().zip([&first, &second]).enumerate() {
            let (re, te) = pose_errors(&res.target_from_source, gt);
            assert!(re < 0.5 && te < 0.01, "pose {k}: {re} deg, {te}");
        }
        assert!(found[0].num_inliers > found[1].num_inliers);
        let single = ransac_correspondences(&src, &matched, &opts).unwrap();
        assert_eq!(single.target_from_source, found[0].target_from_source);
    }

    #[test]
    fn the_edge_check_rejects_samples_before_fitting() {
        let gt = motion(30.0, [0.2, 1.0, -0.3], [0.5, -0.2, 0.3]);
        let (src, matched) = noisy_pairs(1000, 0.8, 0.01, &gt, 5);
        let opts = RansacOptions {
            max_distance: 0.05,
            sample_size: 3,
            seed: 3,
            ..RansacOptions::default()
        };
        let plain = ransac_correspondences(&src, &matched, &opts).unwrap();
        let checked = ransac_correspondences(
            &src,
            &matched,
            &RansacOptions {
                edge_length_ratio: Some(0.75),
                ..opts
            },
        )
        .unwrap();
        for (name, res) in [("plain", &plain), ("edge-checked", &checked)] {
            let (re, te) = pose_errors(&res.target_from_source, &gt);
            assert!(re < 0.5 && te < 0.01, "{name}: {re} deg, {te}");
        }
        // A rigid motion keeps distances, a scaled copy does not: every sample fails the check.
        let scaled: Vec<Point3> = src.iter().map(|p| p.map(|v| 2.0 * v)).collect();
        let res = ransac_correspondences(
            &src,
            &scaled,
            &RansacOptions {
                edge_length_ratio: Some(0.75),
                max_iterations: 300,
                ..opts
            },
        );
        match res {
            Err(PcamError::DegenerateGeometry { reason }) => {
                assert!(reason.contains("edge-length"), "{reason}")
            }
            other => panic!("expected a refusal, got {other:?}"),
        }
        assert!(edges_agree(
            &[[0.0; 3], [1.0, 0.0, 0.0]],
            &[[0.0; 3], [0.0, 0.8, 0.0]],
            0.75
        ));
        assert!(!edges_agree(
            &[[0.0; 3], [1.0, 0.0, 0.0]],
            &[[0.0; 3], [0.0, 0.7, 0.0]],
            0.75
        ));
        let bad = RansacOptions {
            edge_length_ratio: Some(1.5),
            ..opts
        };
        assert!(matches!(
            ransac_correspondences(&src, &matched, &bad),
            Err(PcamError::InvalidOption {
                name: "edge_length_ratio",
                ..
            })
        ));
    }

    #[test]
    fn ransac_errors() {
        let opts = RansacOptions::default();
        let pts = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        assert!(
            ransac_correspondences(&pts, &pts, &opts).is_err(),
            "fewer pairs than sample_size"
        );
        assert!(ransac_correspondences(&pts, &pts[..2], &opts).is_err());
        // All collinear: every sample is degenerate.
        let line: Vec<Point3> = (0..20).map(|i| [i as f64, 0.0, 0.0]).collect();
        let res = ransac_correspondences(
            &line,
            &line,
            &RansacOptions {
                max_iterations: 50,
                ..opts
            },
        );
        assert!(matches!(res, Err(PcamError::DegenerateGeometry { .. })));
    }
}
