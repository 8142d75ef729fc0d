//! The finalists: the best-scoring distinct candidates, each refined by the full ICP between
//! the input-frame clouds; the one that fits closest at the data's scale wins (the short ICP of
//! the score can stop short of a basin that the full one reaches).

use std::f64::consts::FRAC_PI_2;

use nalgebra::{Isometry3, Matrix3, SymmetricEigen, Translation3, Unit, UnitQuaternion, Vector3};
use rayon::prelude::*;

use super::candidates::{Candidate, Estimator, by_descending_score};
use super::prepare::SearchInput;
use super::score::{distinct, truncated_quadratic_score};
use crate::Point3;
use crate::error::Result;
use crate::metrics::{qualities_and_normal_agreement, quality_with_index, transform_point};
use crate::refine::{self, IcpMethod, IcpOptions};
use crate::sampling::{self, PointIndex};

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

/// The winner is also tried turned by a quarter, a half and three quarters about each of the
/// target's own axes (the eigenvectors of its normals' scatter: a room's walls and floor, a
/// street's ground and façades), through the centre of its inliers, each refined on the scoring
/// sample by the ICP at these multiples of its distance, the closest fit of them then as a
/// finalist. A sweep turned 90° onto its own street, and a fragment turned
/// onto its room, fit almost as well as the truth: on the tuning lists the truth was such a turn of
/// the wrong BALM sweeps and 3DLoMatch pairs that no hypothesis reached, and fit better than them
/// (BENCHMARKS.md, "Turns about the target's axes").
const TURN_START_DISTANCES: [f64; 3] = [3.0, 1.5, 1.0];
/// ICP updates per level of a turn's descent.
const TURN_ICP_ITERATIONS: usize = 10;

/// The full ICP (`method`, `max_distance`) from each finalist's short-ICP pose, and its fit at
/// `fitness_distance` and its normals' agreement; then the best of the winner's turns about the
/// target's axes ([`TURN_START_DISTANCES`]), the finalist it came from as its candidate; the
/// closest fit first.
pub(crate) fn refine_finalists(
    input: &SearchInput,
    candidates: &[Candidate],
    finalists: &[usize],
    (method, max_distance): (IcpMethod, f64),
    fitness_distance: f64,
) -> Result<Vec<Finalist>> {
    let (source_normals, target_normals) = rayon::join(
        || sampling::estimate_normals(&input.full_s, refine::ICP_NORMAL_NEIGHBORS),
        || {
            sampling::estimate_normals_with_index(
                &input.full_t,
                &input.index_t,
                refine::ICP_NORMAL_NEIGHBORS,
            )
        },
    );
    let icp_normals = (method == IcpMethod::PointToPlane).then_some(target_normals.as_slice());
    let icp_opts = IcpOptions {
        max_distance,
        method,
        ..IcpOptions::default()
    };
    let close_distance = CHOICE_DISTANCE_RATIO * fitness_distance;
    // The full ICP from `start`, then the fit and the normals' agreement.
    let finalist = |candidate: usize, start: &Isometry3<f64>| -> Result<Finalist> {
        let pose = refine::icp_with_index(
            &input.full_s,
            &input.full_t,
            &input.index_t,
            icp_normals,
            start,
            &icp_opts,
        )?
        .target_from_source;
        let ([q, close], agreement) = qualities_and_normal_agreement(
            &input.full_s,
            &source_normals,
            &input.index_t,
            &target_normals,
            &pose,
            [fitness_distance, close_distance],
        );
        let close_score =
            truncated_quadratic_score(close.fitness, close.inlier_rmse, close_distance);
        Ok(Finalist {
            candidate,
            pose,
            fitness: q.fitness,
            rmse: q.inlier_rmse,
            close_score,
            choice_score: close_score * agreement.powi(NORMAL_AGREEMENT_POWER),
        })
    };
    let mut finals = finalists
        .par_iter()
        .map(|&i| finalist(i, &candidates[i].refined))
        .collect::<Result<Vec<_>>>()?;
    let top = closest_fit(&finals).expect("at least one finalist");
    finals.swap(0, top);
    let turns = turns_about_target_axes(
        &finals[0].pose,
        &input.full_s,
        &input.index_t,
        &target_normals,
        fitness_distance,
    );
    // Each turn descends on the scoring sample; the closest fit of them becomes a finalist.
    let turned = turns
        .par_iter()
        .map(|start| -> Result<(f64, Isometry3<f64>)> {
            let mut pose = *start;
            for &scale in &TURN_START_DISTANCES {
                let opts = IcpOptions {
                    max_distance: scale * max_distance,
                    max_iterations: TURN_ICP_ITERATIONS,
                    ..icp_opts
                };
                pose = refine::icp_with_index(
                    &input.score_s,
                    &input.full_t,
                    &input.index_t,
                    icp_normals,
                    &pose,
                    &opts,
                )?
                .target_from_source;
            }
            let close = quality_with_index(&input.score_s, &input.index_t, &pose, close_distance);
            let score = truncated_quadratic_score(close.fitness, close.inlier_rmse, close_distance);
            Ok((score, pose))
        })
        .collect::<Result<Vec<_>>>()?;
    if let Some((_, start)) = turned.iter().max_by(|a, b| a.0.total_cmp(&b.0)) {
        finals.push(finalist(finals[0].candidate, start)?);
    }
    let top = closest_fit(&finals).expect("at least one finalist");
    finals.swap(0, top);
    Ok(finals)
}

/// `pose` turned by a quarter, a half and three quarters about each eigenvector of the target
/// normals' scatter `Σ n nᵀ`, about the centre of the source points that lie within
/// `fitness_distance` of the target at `pose` (nine poses; none without such points).
fn turns_about_target_axes(
    pose: &Isometry3<f64>,
    source: &[Point3],
    index_t: &PointIndex,
    target_normals: &[[f64; 3]],
    fitness_distance: f64,
) -> Vec<Isometry3<f64>> {
    let max_d2 = fitness_distance * fitness_distance;
    let (sum, count) = source
        .iter()
        .map(|p| transform_point(pose, p))
        .filter(|q| index_t.nearest_within(q, max_d2).is_some())
        .fold((Vector3::zeros(), 0usize), |(s, n), q| {
            (s + Vector3::from(q), n + 1)
        });
    if count == 0 || target_normals.is_empty() {
        return Vec::new();
    }
    let centre = Translation3::from(sum / count as f64);
    let scatter = target_normals
        .iter()
        .map(|n| Vector3::from(*n))
        .fold(Matrix3::zeros(), |m, n| m + n * n.transpose());
    let axes = SymmetricEigen::new(scatter).eigenvectors;
    let mut turns = Vec::with_capacity(9);
    for axis in axes.column_iter() {
        let Some(axis) = Unit::try_new(axis.into_owned(), 1e-9) else {
            continue;
        };
        for quarter in 1..=3 {
            let turn = UnitQuaternion::from_axis_angle(&axis, quarter as f64 * FRAC_PI_2);
            let about_centre =
                centre * Isometry3::from_parts(Translation3::identity(), turn) * centre.inverse();
            turns.push(about_centre * pose);
        }
    }
    turns
}

/// With the sensors declared: when the closest fit (`finals[0]`) puts more than `max_violation`
/// of the points a sensor could judge into the free space it saw, the best choice score among the
/// finalists that do not, if any (its index). A symmetric room laid onto itself can fit closer
/// than the truth but puts the other scan's walls where the sensor saw through: on nine tuning
/// lists this found the right pose of 5 of the 18 pairs where it moved the choice (BENCHMARKS.md,
/// "Free space among the finalists").
pub(crate) fn best_in_free_space(
    finals: &[Finalist],
    violations: &[f64],
    max_violation: f64,
) -> Option<usize> {
    if violations.first().is_none_or(|&v| v <= max_violation) {
        return None;
    }
    (1..finals.len().min(violations.len()))
        .filter(|&i| violations[i] <= max_violation)
        .reduce(|a, b| {
            if finals[b].choice_score > finals[a].choice_score {
                b
            } else {
                a
            }
        })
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
    fn the_winner_is_turned_about_the_targets_axes_through_its_inliers() {
        // A floor (normals along z) and a wall (along x) of a room corner, at x, y in 0..2.
        let mut target = Vec::new();
        let mut normals = Vec::new();
        for i in 0..21 {
            for j in 0..21 {
                let (u, v) = (0.1 * i as f64, 0.1 * j as f64);
                target.push([u, v, 0.0]);
                normals.push([0.0, 0.0, 1.0]);
                target.push([0.0, u, v]);
                normals.push([1.0, 0.0, 0.0]);
            }
        }
        let index = PointIndex::new(&target).unwrap();
        let pose = at(0.0);
        let turns = turns_about_target_axes(&pose, &target, &index, &normals, 0.05);
        assert_eq!(turns.len(), 9);
        let centre = Vector3::from(sampling::centroid(&target));
        let mut angles: Vec<f64> = turns
            .iter()
            .map(|t| {
                // Each turn keeps the inliers' centre where it was.
                let moved = t * nalgebra::Point3::from(centre);
                assert!((moved.coords - centre).norm() < 1e-9);
                t.rotation.angle().to_degrees().round()
            })
            .collect();
        angles.sort_by(f64::total_cmp);
        assert_eq!(
            angles,
            [90.0, 90.0, 90.0, 90.0, 90.0, 90.0, 180.0, 180.0, 180.0]
        );
        // The turns are about the floor's and the wall's normals, and the axis along both.
        for t in &turns {
            let axis = t.rotation.axis().unwrap();
            assert!(axis.iter().map(|c| c.abs()).fold(0.0, f64::max) > 1.0 - 1e-9);
        }
        // Nothing of the source on the target: no turns.
        assert!(turns_about_target_axes(&at(10.0), &target, &index, &normals, 0.05).is_empty());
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

    #[test]
    fn a_closest_fit_that_crosses_the_free_space_yields_to_the_best_that_does_not() {
        let f = |candidate, choice_score| Finalist {
            candidate,
            pose: at(candidate as f64),
            fitness: 0.5,
            rmse: 0.1,
            close_score: choice_score,
            choice_score,
        };
        let finals = [f(0, 0.9), f(1, 0.5), f(2, 0.7), f(3, 0.8)];
        // The closest fit within the free space stays.
        assert_eq!(
            best_in_free_space(&finals, &[0.12, 0.5, 0.0, 0.0], 0.12),
            None
        );
        // Crossing it, the best choice score among those that do not.
        assert_eq!(
            best_in_free_space(&finals, &[0.3, 0.0, 0.05, 0.2], 0.12),
            Some(2)
        );
        assert_eq!(
            best_in_free_space(&finals, &[0.3, 0.0, 0.05, 0.1], 0.12),
            Some(3)
        );
        // All cross (or there is no other): nothing to prefer.
        assert_eq!(
            best_in_free_space(&finals, &[0.3, 0.2, 0.5, 0.13], 0.12),
            None
        );
        assert_eq!(best_in_free_space(&finals[..1], &[0.3], 0.12), None);
        assert_eq!(best_in_free_space(&finals, &[], 0.12), None);
    }
}
