//! The finalists: the best-scoring distinct candidates, each refined by the full ICP between
//! the input-frame clouds; the one that fits closest at the data's scale wins (the short ICP of
//! the score can stop short of a basin that the full one reaches).

use nalgebra::Isometry3;
use rayon::prelude::*;

use super::candidates::{Candidate, Estimator, by_descending_score};
use super::prepare::SearchInput;
use super::score::{distinct, truncated_quadratic_score};
use crate::error::Result;
use crate::metrics::qualities_and_normal_agreement;
use crate::refine::{self, IcpMethod, IcpOptions};
use crate::sampling;

/// Distinct candidates refined by the full ICP (three and the correlation's best gave the
/// successes that four and it did, at one ICP less: BENCHMARKS.md, "Translations from the
/// correlation") ...
const FINALISTS: usize = 3;
/// ... and of the correlation's candidates, besides them.
const CORRELATION_FINALISTS: usize = 1;

/// A candidate after the full ICP.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Finalist {
    /// Index of its candidate.
    pub candidate: usize,
    /// The pose after the full ICP (after the fine stage, for the winner when it ran).
    pub pose: Isometry3<f64>,
    /// Fitness of the voxelised clouds at the fitness distance.
    pub fitness: f64,
    /// Inlier RMSE at the fitness distance, input units.
    pub rmse: f64,
    /// The truncated quadratic score at [`CHOICE_DISTANCE_RATIO`] of the fitness distance: how
    /// closely the points fit (the verdict's ambiguity compares it).
    pub close_score: f64,
    /// `close_score` times the inliers' normal agreement to the power
    /// [`NORMAL_AGREEMENT_POWER`]: what chooses the winner.
    pub choice_score: f64,
}

/// The finalists are compared at this share of the fitness distance: a pose slid along a wall
/// gains inliers loosely spread through the distance, the right one keeps its surfaces on each
/// other (BENCHMARKS.md, "Translations from the correlation").
const CHOICE_DISTANCE_RATIO: f64 = 0.5;

/// The close score is weighed by the mean `|n_s · n_t|` of the inliers to this power: surfaces
/// that truly coincide share their orientation, and a room slid or turned onto itself gains
/// inliers where its walls cross the target's. At 2 the seed-2026 rooms got 9 right poses
/// instead of 7, at no loss on any list; at 4 BALM lost two (BENCHMARKS.md, "Normals that agree").
const NORMAL_AGREEMENT_POWER: i32 = 2;

/// Up to [`FINALISTS`] candidates by descending score (the first on ties), each at a pose
/// distinct from those before it, then the best [`Estimator::Correlation`] candidate at a pose
/// distinct from theirs. The correlation's candidates share one or two rotations: among the
/// others they could crowd out every other rotation.
pub(crate) fn distinct_best(candidates: &[Candidate], spacing: f64) -> Vec<usize> {
    let order = by_descending_score(candidates);
    let mut finalists: Vec<usize> = Vec::new();
    for (shifted, count) in [(false, FINALISTS), (true, CORRELATION_FINALISTS)] {
        let limit = finalists.len() + count;
        for &i in &order {
            if finalists.len() == limit {
                break;
            }
            let c = &candidates[i];
            if (c.estimator == Estimator::Correlation) == shifted
                && finalists
                    .iter()
                    .all(|&f| distinct(&candidates[f].refined, &c.refined, spacing))
            {
                finalists.push(i);
            }
        }
    }
    finalists
}

/// The full ICP (`method`, `max_distance`) from each finalist's short-ICP pose, and its fit at
/// `fitness_distance` and its normals' agreement; the closest fit first.
pub(crate) fn refine_finalists(
    input: &SearchInput,
    candidates: &[Candidate],
    finalists: &[usize],
    (method, max_distance): (IcpMethod, f64),
    fitness_distance: f64,
) -> Result<Vec<Finalist>> {
    let (source_normals, target_normals) = rayon::join(
        || sampling::estimate_normals(&input.full_s, refine::ICP_NORMAL_NEIGHBORS),
        || sampling::estimate_normals(&input.full_t, refine::ICP_NORMAL_NEIGHBORS),
    );
    let icp_normals = (method == IcpMethod::PointToPlane).then_some(target_normals.as_slice());
    let icp_opts = IcpOptions {
        max_distance,
        method,
        ..IcpOptions::default()
    };
    let mut finals = finalists
        .par_iter()
        .map(|&i| -> Result<Finalist> {
            let r = refine::icp_with_index(
                &input.full_s,
                &input.full_t,
                &input.index_t,
                icp_normals,
                &candidates[i].refined,
                &icp_opts,
            )?;
            let close_distance = CHOICE_DISTANCE_RATIO * fitness_distance;
            let ([q, close], agreement) = qualities_and_normal_agreement(
                &input.full_s,
                &source_normals,
                &input.index_t,
                &target_normals,
                &r.target_from_source,
                [fitness_distance, close_distance],
            );
            let close_score =
                truncated_quadratic_score(close.fitness, close.inlier_rmse, close_distance);
            Ok(Finalist {
                candidate: i,
                pose: r.target_from_source,
                fitness: q.fitness,
                rmse: q.inlier_rmse,
                close_score,
                choice_score: close_score * agreement.powi(NORMAL_AGREEMENT_POWER),
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let top = closest_fit(&finals).expect("at least one finalist");
    finals.swap(0, top);
    Ok(finals)
}

/// The finalist that fits closest, not the one with most points merely within the distance: a
/// pose slid along a wall can gain a few inliers at twice the residual (BENCHMARKS.md, "The
/// final choice and RANSAC"), with normals that agree. The choice score, then the lower rmse,
/// then the first.
pub(crate) fn closest_fit(finals: &[Finalist]) -> Option<usize> {
    (0..finals.len()).reduce(|a, b| {
        let (fa, fb) = (&finals[a], &finals[b]);
        if fb.choice_score > fa.choice_score
            || (fb.choice_score == fa.choice_score && fb.rmse < fa.rmse)
        {
            b
        } else {
            a
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::search::candidates::tests::candidate;
    use nalgebra::{Translation3, Vector3};

    fn at(x: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(Vector3::new(x, 0.0, 0.0)),
            Default::default(),
        )
    }

    #[test]
    fn finalists_are_the_best_distinct_candidates() {
        // Spacing 0.1: poses 0.5 apart or less are the same pose.
        let c = vec![
            candidate(0, 0.4, 0.1, at(0.0)),
            candidate(1, 0.9, 0.1, at(0.0)),
            candidate(2, 0.8, 0.1, at(0.3)),
            candidate(3, 0.7, 0.1, at(2.0)),
            candidate(4, 0.7, 0.1, at(4.0)),
            candidate(5, 0.6, 0.1, at(6.0)),
            candidate(6, 0.5, 0.1, at(8.0)),
        ];
        assert_eq!(distinct_best(&c, 0.1), [1, 3, 4]);
        assert_eq!(distinct_best(&c[..3], 0.1), [1]);
        // The correlation's candidates, however high they score, take one place besides, at a
        // pose distinct from the others'.
        let mut with = c.clone();
        let shifted = |score, x| Candidate {
            estimator: Estimator::Correlation,
            ..candidate(0, score, 0.1, at(x))
        };
        with.extend([shifted(0.99, 0.1), shifted(0.97, 10.0), shifted(0.95, 12.0)]);
        assert_eq!(distinct_best(&with, 0.1), [1, 3, 4, 8]);
        assert!(distinct_best(&[], 0.1).is_empty());
    }

    #[test]
    fn the_closest_fit_wins_over_more_inliers() {
        let f = |candidate, fitness, rmse| Finalist {
            candidate,
            pose: at(0.0),
            fitness,
            rmse,
            close_score: truncated_quadratic_score(fitness, rmse, 1.0),
            choice_score: truncated_quadratic_score(fitness, rmse, 1.0),
        };
        // 0.507 at 0.52 scores below 0.483 at 0.42 (distance 1); ties go to the lower rmse.
        let finals = [
            f(0, 0.507, 0.52),
            f(1, 0.483, 0.42),
            f(2, 0.483, 0.42),
            Finalist {
                rmse: 0.40,
                ..f(3, 0.483, 0.42)
            },
        ];
        assert_eq!(closest_fit(&finals[..3]), Some(1));
        assert_eq!(closest_fit(&finals), Some(3));
        assert_eq!(closest_fit(&finals[..1]), Some(0));
        assert_eq!(closest_fit(&[]), None);
        // The choice score decides: a closer fit whose normals cross the target's loses.
        let crossing = Finalist {
            choice_score: finals[1].close_score * 0.8f64.powi(NORMAL_AGREEMENT_POWER),
            ..finals[1].clone()
        };
        assert_eq!(closest_fit(&[crossing, finals[0].clone()]), Some(1));
    }
}
