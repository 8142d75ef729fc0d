//! The translation stage: for the best candidate's rotation, and for the best one's at a rotation
//! distinct from it, the translations that the FFT correlation of the clouds finds best over
//! every shift become candidates too. A candidate whose rotation is right can sit a wall's length
//! off on low-overlap scans, where ICP cannot leave its basin (BENCHMARKS.md, "Translations from
//! the correlation"); and a wrong rotation can outscore the right one while that one's
//! translation is off (a street turned 90°: BENCHMARKS.md, "Hypotheses from compatible matches").

use nalgebra::{Isometry3, Point3 as NPoint3, Translation3};
use rayon::prelude::*;

use super::candidates::{Candidate, Estimator, by_descending_score, score_pose};
use super::prepare::SearchInput;
use super::score::{DISTINCT_TRANSLATION_SPACINGS, SCORE_SPACINGS};
use crate::Point3;
use crate::correlation::{TranslationSearchOptions, best_translations};
use crate::error::Result;

/// The correlation grid's cell, in spacings: the short ICP of the score closes the rest.
const CELL_SPACINGS: f64 = 2.0;
/// Translations tried per rotation.
const TRANSLATIONS: usize = 5;
/// Rotations whose translations are searched: the best candidate's, then the best of those at
/// least [`MIN_ROTATION_APART_DEG`] from the ones before.
const ROTATIONS: usize = 2;
/// The least angle between two searched rotations.
const MIN_ROTATION_APART_DEG: f64 = 15.0;

/// The candidates whose rotations the stage searches: the best-scoring one, then the best at a
/// rotation distinct from those before (the first on ties), [`ROTATIONS`] at most.
pub(crate) fn searched_rotations(candidates: &[Candidate]) -> Vec<usize> {
    let order = by_descending_score(candidates);
    let min_angle = MIN_ROTATION_APART_DEG.to_radians();
    let mut chosen: Vec<usize> = Vec::new();
    for i in order {
        if chosen.len() == ROTATIONS {
            break;
        }
        let r = candidates[i].refined.rotation;
        if chosen
            .iter()
            .all(|&k| candidates[k].refined.rotation.angle_to(&r) > min_angle)
        {
            chosen.push(i);
        }
    }
    chosen
}

/// The candidates at `best`'s rotation and the best translations of the correlation, scored
/// like every other candidate and credited to `best`'s pass; none where the data has no spacing
/// (duplicate points only), which the grid cannot take.
pub(crate) fn translation_candidates(
    input: &SearchInput,
    best: &Candidate,
) -> Result<Vec<Candidate>> {
    if !(input.spacing > 0.0 && input.spacing.is_finite()) {
        return Ok(Vec::new());
    }
    let rotation = best.refined.rotation;
    let turned: Vec<Point3> = input
        .full_s
        .iter()
        .map(|p| (rotation * NPoint3::from(*p)).coords.into())
        .collect();
    let peaks = best_translations(
        &turned,
        &input.full_t,
        &TranslationSearchOptions {
            cell: CELL_SPACINGS * input.spacing,
            distance: SCORE_SPACINGS * input.spacing,
            num_peaks: TRANSLATIONS,
            min_separation: DISTINCT_TRANSLATION_SPACINGS * input.spacing,
        },
    )?;
    Ok(peaks
        .par_iter()
        .map(|peak| {
            let pose = Isometry3::from_parts(Translation3::from(peak.translation), rotation);
            let (refined, score, rmse) = score_pose(input, &pose);
            Candidate {
                hypothesis: best.hypothesis,
                pass: best.pass,
                estimator: Estimator::Correlation,
                pose,
                refined,
                score,
                rmse,
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::search::candidates::tests::candidate;
    use nalgebra::{Translation3, UnitQuaternion};

    fn turned(deg: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 0.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, deg.to_radians()),
        )
    }

    #[test]
    fn the_searched_rotations_are_the_best_and_the_best_distinct_one() {
        // 0.6 at 0°, 0.58 at 5° (the same rotation), 0.5 at 90°, 0.4 at 180°.
        let candidates = [
            candidate(0, 0.5, 0.01, turned(90.0)),
            candidate(1, 0.6, 0.01, turned(0.0)),
            candidate(2, 0.58, 0.01, turned(5.0)),
            candidate(3, 0.4, 0.01, turned(180.0)),
        ];
        assert_eq!(searched_rotations(&candidates), vec![1, 0]);
        assert_eq!(searched_rotations(&candidates[1..3]), vec![0]);
        assert!(searched_rotations(&[]).is_empty());
    }
}
