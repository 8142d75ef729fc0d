//! The translation stage: for the best candidate's rotation, the translations that the FFT
//! correlation of the clouds finds best over every shift become candidates too. A candidate
//! whose rotation is right can sit a wall's length off on low-overlap scans, where ICP cannot
//! leave its basin (BENCHMARKS.md, "Translations from the correlation").

use nalgebra::{Isometry3, Point3 as NPoint3, Translation3};
use rayon::prelude::*;

use super::candidates::{Candidate, Estimator, score_pose};
use super::prepare::SearchInput;
use super::score::{DISTINCT_TRANSLATION_SPACINGS, SCORE_SPACINGS};
use crate::Point3;
use crate::correlation::{TranslationSearchOptions, best_translations};
use crate::error::Result;

/// The correlation grid's cell, in spacings: the short ICP of the score closes the rest.
const CELL_SPACINGS: f64 = 2.0;
/// Translations tried per rotation.
const TRANSLATIONS: usize = 5;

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
