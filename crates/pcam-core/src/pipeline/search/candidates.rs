//! Candidate poses: from each pass's confident matches, the weighted Procrustes pose and
//! RANSAC's, each also with the translation most matches agree on; every candidate brought to
//! the input frames, polished by a short ICP and scored without ground truth.

use nalgebra::{Isometry3, Translation3, Vector3};
use rayon::prelude::*;

use super::passes::Pass;
use super::prepare::SearchInput;
use super::score::SCORE_SPACINGS;
use crate::Point3;
use crate::metrics::quality_with_index;
use crate::pipeline::rotations::Hypothesis;
use crate::refine::{self, IcpMethod, IcpOptions, RansacOptions};

/// Iterations of the short ICP before a candidate is scored.
const SCORE_ICP_ITERATIONS: usize = 10;
/// RANSAC on each pass's confident matches: samples of three pairs (a sample of four is all
/// inliers 10× less often at 10 % inliers), at most this many.
const RANSAC_ITERATIONS: usize = 10_000;
/// The edge-length check of those samples. Soft matches are weighted means of target points and
/// shorten distances, so the check is looser than Open3D's customary 0.9 (which lost successes:
/// BENCHMARKS.md, "The final choice and RANSAC").
const RANSAC_EDGE_RATIO: f64 = 0.75;
/// RANSAC runs on a pass with at least this many confident matches.
const MIN_RANSAC_MATCHES: usize = 8;

/// How a candidate pose was estimated from a pass's matches.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Estimator {
    /// The weighted Procrustes fit of the confident matches.
    Network,
    /// Its rotation, with the translation most matches agree on.
    NetworkVote,
    /// RANSAC on the confident matches.
    Ransac,
    /// RANSAC's rotation, with the translation most matches agree on.
    RansacVote,
    /// The pose FPFH descriptor matches vote for (RANSAC on them), before any network pass.
    Fpfh,
    /// The best candidate's rotation, with a translation the FFT correlation of the clouds
    /// finds best over every shift.
    Correlation,
    /// In the reverse check's search, the inverse of the pose the search of the source onto the
    /// target found.
    Inverse,
}

impl Estimator {
    /// The name in the record: `network`, `network+vote`, `ransac`, `ransac+vote`, `fpfh`,
    /// `correlation` or `inverse`.
    pub fn name(self) -> &'static str {
        match self {
            Estimator::Network => "network",
            Estimator::NetworkVote => "network+vote",
            Estimator::Ransac => "ransac",
            Estimator::RansacVote => "ransac+vote",
            Estimator::Fpfh => "fpfh",
            Estimator::Correlation => "correlation",
            Estimator::Inverse => "inverse",
        }
    }
}

/// One scored candidate pose.
#[derive(Clone, Debug)]
pub(crate) struct Candidate {
    /// Index of the rotation hypothesis.
    pub hypothesis: usize,
    /// Index of its pass.
    pub pass: usize,
    /// How it was estimated.
    pub estimator: Estimator,
    /// Input-frame pose before the short ICP.
    pub pose: Isometry3<f64>,
    /// After the short ICP.
    pub refined: Isometry3<f64>,
    /// Share of the scoring points within the score distance after the short ICP.
    pub score: f64,
    /// Their inlier RMSE, input units.
    pub rmse: f64,
}

/// The pose's rotation with the translation most matches agree on: every pair proposes
/// `t_i = m_i − R x_i`; the proposal with the most others within `radius` wins (the first on
/// ties), and the mean of those is the translation. A soft map's Procrustes pulls the
/// translation towards the overlap's centroid on partial scans; this does not.
pub(crate) fn voted_translation(
    xs: &[Point3],
    ys: &[Point3],
    pose: &Isometry3<f64>,
    radius: f64,
) -> Option<Isometry3<f64>> {
    if xs.len() < 3 {
        return None;
    }
    let r = pose.rotation;
    let ts: Vec<Vector3<f64>> = xs
        .iter()
        .zip(ys)
        .map(|(x, y)| Vector3::from(*y) - r * Vector3::from(*x))
        .collect();
    let r2 = radius * radius;
    let counts: Vec<usize> = ts
        .par_iter()
        .map(|a| ts.iter().filter(|b| (*a - *b).norm_squared() < r2).count())
        .collect();
    let best = (0..ts.len()).max_by(|&a, &b| counts[a].cmp(&counts[b]).then(b.cmp(&a)))?;
    let inliers: Vec<&Vector3<f64>> = ts
        .iter()
        .filter(|b| (ts[best] - *b).norm_squared() < r2)
        .collect();
    let t = inliers.iter().fold(Vector3::zeros(), |acc, v| acc + *v) / inliers.len() as f64;
    Some(Isometry3::from_parts(Translation3::from(t), r))
}

/// The estimates of one pass, in its network coordinates: Procrustes and RANSAC on the
/// confident matches, each with its voted translation. RANSAC is seeded by `seed`.
pub(crate) fn pass_estimates(
    pass: &Pass,
    ransac_distance: f64,
    seed: u64,
) -> Vec<(Estimator, Isometry3<f64>)> {
    let (rotated, matched) = (&pass.rotated64, &pass.matched64);
    let mut out = Vec::new();
    let kept: Vec<usize> = (0..rotated.len())
        .filter(|&i| pass.filtered.thresholded[i] > 0.0)
        .collect();
    let xs: Vec<Point3> = kept.iter().map(|&i| rotated[i]).collect();
    let ys: Vec<Point3> = kept.iter().map(|&i| matched[i]).collect();
    if let Some(fit) = &pass.network_fit {
        let net = fit.isometry();
        out.push((Estimator::Network, net));
        if let Some(v) = voted_translation(&xs, &ys, &net, ransac_distance) {
            out.push((Estimator::NetworkVote, v));
        }
    }
    if kept.len() >= MIN_RANSAC_MATCHES
        && let Ok(r) = refine::ransac_correspondences(
            &xs,
            &ys,
            &RansacOptions {
                max_distance: ransac_distance,
                max_iterations: RANSAC_ITERATIONS,
                sample_size: 3,
                edge_length_ratio: Some(RANSAC_EDGE_RATIO),
                seed,
                ..RansacOptions::default()
            },
        )
    {
        out.push((Estimator::Ransac, r.target_from_source));
        if let Some(v) = voted_translation(&xs, &ys, &r.target_from_source, ransac_distance) {
            out.push((Estimator::RansacVote, v));
        }
    }
    out
}

/// The scored candidates of `passes` (whose first is pass number `first_pass`), in pass order
/// then estimator order, then `extra` (input-frame poses credited to the first of `passes`).
/// RANSAC of hypothesis `h` is seeded by `seed + h`.
pub(crate) fn candidates(
    passes: &[Pass],
    first_pass: usize,
    input: &SearchInput,
    hypotheses: &[Hypothesis],
    seed: u64,
    extra: &[(Estimator, Isometry3<f64>)],
) -> Vec<Candidate> {
    let ransac_distance = 2.0 * input.spacing * input.scale;
    let mut estimates: Vec<(usize, Estimator, Isometry3<f64>)> = passes
        .par_iter()
        .enumerate()
        .map(|(k, pass)| {
            let h = pass.hypothesis;
            pass_estimates(pass, ransac_distance, seed.wrapping_add(h as u64))
                .into_iter()
                .map(|(estimator, net)| {
                    let pose = input.to_input(&net, &hypotheses[h].rotation);
                    (first_pass + k, estimator, pose)
                })
                .collect::<Vec<_>>()
        })
        .flatten()
        .collect();
    if !passes.is_empty() {
        estimates.extend(extra.iter().map(|&(e, pose)| (first_pass, e, pose)));
    }
    estimates
        .into_par_iter()
        .map(|(pass, estimator, pose)| {
            let (refined, score, rmse) = score_pose(input, &pose);
            Candidate {
                hypothesis: passes[pass - first_pass].hypothesis,
                pass,
                estimator,
                pose,
                refined,
                score,
                rmse,
            }
        })
        .collect()
}

/// A pose polished by the short ICP and scored: (polished pose, share of the scoring points
/// within the score distance, their inlier RMSE).
pub(crate) fn score_pose(input: &SearchInput, pose: &Isometry3<f64>) -> (Isometry3<f64>, f64, f64) {
    let score_distance = SCORE_SPACINGS * input.spacing;
    let short_icp = IcpOptions {
        max_distance: 2.0 * score_distance,
        max_iterations: SCORE_ICP_ITERATIONS,
        method: IcpMethod::PointToPoint,
        ..IcpOptions::default()
    };
    let refined = refine::icp_with_index(
        &input.score_s,
        &input.full_t,
        &input.index_t,
        None,
        pose,
        &short_icp,
    )
    .map(|r| r.target_from_source)
    .unwrap_or(*pose);
    let q = quality_with_index(&input.score_s, &input.index_t, &refined, score_distance);
    (refined, q.fitness, q.inlier_rmse)
}

/// The candidate with the highest score, then the lowest rmse, then the first: the same at any
/// thread count.
pub(crate) fn best_candidate(candidates: &[Candidate]) -> Option<usize> {
    (0..candidates.len()).reduce(|a, b| {
        let (ca, cb) = (&candidates[a], &candidates[b]);
        if cb.score > ca.score || (cb.score == ca.score && cb.rmse < ca.rmse) {
            b
        } else {
            a
        }
    })
}

/// The candidates' indices by descending score, the lower index first on ties.
pub(crate) fn by_descending_score(candidates: &[Candidate]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..candidates.len()).collect();
    order.sort_by(|&a, &b| {
        candidates[b]
            .score
            .total_cmp(&candidates[a].score)
            .then(a.cmp(&b))
    });
    order
}

/// The `count` hypotheses (of `hypotheses`) whose best candidate scored highest, best first,
/// the lower index on ties: those the second stage runs again on the whole samples.
pub(crate) fn best_hypotheses(
    candidates: &[Candidate],
    hypotheses: usize,
    count: usize,
) -> Vec<usize> {
    let mut best_of = vec![f64::NEG_INFINITY; hypotheses];
    for c in candidates {
        best_of[c.hypothesis] = best_of[c.hypothesis].max(c.score);
    }
    let mut order: Vec<usize> = (0..hypotheses).collect();
    order.sort_by(|&a, &b| best_of[b].total_cmp(&best_of[a]).then(a.cmp(&b)));
    order.truncate(count);
    order
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::network::NetworkOutput;
    use crate::procrustes::{WeightFilter, filter_weights, weighted_procrustes};
    use nalgebra::UnitQuaternion;

    /// A candidate of `hypothesis` scoring `score` at `rmse`, at `pose`.
    pub(crate) fn candidate(
        hypothesis: usize,
        score: f64,
        rmse: f64,
        pose: Isometry3<f64>,
    ) -> Candidate {
        Candidate {
            hypothesis,
            pass: hypothesis,
            estimator: Estimator::Network,
            pose,
            refined: pose,
            score,
            rmse,
        }
    }

    #[test]
    fn estimators_keep_their_record_names() {
        let names = [
            Estimator::Network,
            Estimator::NetworkVote,
            Estimator::Ransac,
            Estimator::RansacVote,
            Estimator::Fpfh,
            Estimator::Correlation,
        ]
        .map(Estimator::name);
        assert_eq!(
            names,
            [
                "network",
                "network+vote",
                "ransac",
                "ransac+vote",
                "fpfh",
                "correlation"
            ]
        );
    }

    #[test]
    fn the_vote_finds_the_translation_most_matches_agree_on() {
        // 30 pairs moved by t, 10 outliers moved elsewhere.
        let xs: Vec<Point3> = (0..40)
            .map(|i| [i as f64 * 0.1, (i % 7) as f64, 0.0])
            .collect();
        let t = Vector3::new(1.0, -2.0, 0.5);
        let ys: Vec<Point3> = xs
            .iter()
            .enumerate()
            .map(|(i, x)| {
                let d = if i < 30 {
                    t
                } else {
                    Vector3::new(5.0, 5.0, i as f64)
                };
                (Vector3::from(*x) + d).into()
            })
            .collect();
        let v = voted_translation(&xs, &ys, &Isometry3::identity(), 0.1).unwrap();
        assert!((v.translation.vector - t).norm() < 1e-12);
        assert!(voted_translation(&xs[..2], &ys[..2], &Isometry3::identity(), 0.1).is_none());
    }

    #[test]
    fn a_pass_of_right_matches_gives_all_four_estimates_at_the_true_pose() {
        let truth = Isometry3::from_parts(
            Translation3::new(0.1, 0.2, -0.1),
            UnitQuaternion::from_euler_angles(0.2, -0.1, 0.4),
        );
        let rotated64: Vec<Point3> = (0..40)
            .map(|i| {
                let a = i as f64 * 0.9;
                [a.cos() * 0.5, a.sin() * 0.4, (i % 5) as f64 * 0.1]
            })
            .collect();
        let matched64: Vec<Point3> = rotated64
            .iter()
            .map(|p| (truth * nalgebra::Point3::from(*p)).coords.into())
            .collect();
        let raw: Vec<f64> = (0..40).map(|i| if i < 30 { 0.9 } else { 0.1 }).collect();
        let filtered = filter_weights(
            &raw,
            &WeightFilter {
                top_n: None,
                threshold: Some(0.5),
            },
        );
        let network_fit = weighted_procrustes(&rotated64, &matched64, &filtered.normalized).ok();
        let pass = Pass {
            hypothesis: 0,
            rotated: rotated64.iter().map(|p| p.map(|v| v as f32)).collect(),
            output: NetworkOutput {
                matched: matched64.iter().map(|p| p.map(|v| v as f32)).collect(),
                weights: raw.iter().map(|&w| w as f32).collect(),
                argmax: None,
            },
            rotated64,
            matched64,
            filtered,
            network_fit,
        };
        let estimates = pass_estimates(&pass, 0.05, 3);
        let names: Vec<_> = estimates.iter().map(|e| e.0).collect();
        assert_eq!(
            names,
            [
                Estimator::Network,
                Estimator::NetworkVote,
                Estimator::Ransac,
                Estimator::RansacVote
            ]
        );
        for (e, pose) in &estimates {
            let d = (pose.to_homogeneous() - truth.to_homogeneous()).norm();
            assert!(d < 1e-6, "{e:?} {d}");
        }
    }

    #[test]
    fn the_best_candidate_and_the_best_hypotheses() {
        let id = Isometry3::identity();
        let c = vec![
            candidate(0, 0.5, 0.2, id),
            candidate(1, 0.7, 0.3, id),
            candidate(2, 0.7, 0.2, id),
            candidate(2, 0.1, 0.1, id),
            candidate(3, 0.7, 0.2, id),
        ];
        assert_eq!(
            best_candidate(&c),
            Some(2),
            "the lower rmse, then the first"
        );
        assert_eq!(best_candidate(&[]), None);
        assert_eq!(best_hypotheses(&c, 5, 3), [1, 2, 3]);
        assert_eq!(best_hypotheses(&c, 5, 5), [1, 2, 3, 0, 4]);
    }
}
