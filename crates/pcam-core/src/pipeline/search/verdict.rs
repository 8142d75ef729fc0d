//! The verdict: whether the final pose can be trusted (its fitness and inlier RMSE at the data's
//! scale, and a rival at a different pose that fits almost as well), and why not.

use nalgebra::Isometry3;

use super::candidates::Candidate;
use super::finalists::Finalist;
use super::report::{PassedOver, ReasonCode, Reliability, ReverseCheck};
use super::score::distinct;
use crate::Point3;
use crate::metrics::matrix_from_isometry;

/// Fitness (at the data-derived distance) below which a pose is flagged whatever its fit: fewer
/// than one source point in ten lies on the target.
pub const MIN_RELIABLE_FITNESS: f64 = 0.10;
/// Fitness below which the points that fit must lie tight on the target
/// ([`MAX_LOW_FITNESS_RMSE_RATIO`]). A right pose of a pair that overlaps little has a low fitness,
/// but its inliers lie on the surface; a wrong pose that touches the target by chance has as few,
/// spread through the distance band. Right poses of low overlap on the tuning lists measured
/// 0.33–0.40, wrong ones of low fitness 0.41–0.59 but one (BENCHMARKS.md, "The verdict at low
/// overlap").
pub const LOW_FITNESS: f64 = 0.40;
/// [`LOW_FITNESS`] when the free space is judged (the sensors declared): there the free space
/// catches the wrong poses of low overlap, and right ones of real scans are looser than the
/// simulated rooms the rule was set on. Between 0.30 and 0.40 the rule alone flagged, on nine
/// tuning lists, 2 wrong poses and 3 right ones (real NYU depth frames), and on the real sets 6
/// right 3DMatch poses and no wrong one (BENCHMARKS.md, "Tightness where the free space is
/// judged").
pub const LOW_FITNESS_FREE_SPACE_JUDGED: f64 = 0.30;
/// Inlier RMSE above this share of the fitness distance flags a pose of fitness below
/// [`LOW_FITNESS`].
pub const MAX_LOW_FITNESS_RMSE_RATIO: f64 = 0.40;
/// Inlier RMSE above this share of the fitness distance: the points that fit lie spread through
/// the distance band (surfaces near each other, not on each other) rather than on the surface.
/// Residuals spread evenly over the band give 1/√3 ≈ 0.58; right poses measured 0.31–0.50 on the
/// tuning lists, wrong ones 0.36–0.59. At 0.49 two more right tuning poses passed, and two wrong
/// held-out streets (0.477, 0.485) with them (BENCHMARKS.md, "The verdict at low overlap").
/// The rule stands down when the free space is judged: then every wrong pose it flagged on
/// seven lists was flagged by another rule too, and it alone flagged right ones (sparse streets
/// at 0.47–0.51; BENCHMARKS.md, "The loose fit yields to the free space").
pub const MAX_RELIABLE_RMSE_RATIO: f64 = 0.47;
/// A runner-up candidate at a different pose scoring within this ratio of the best: ambiguous.
/// Right BALM street poses won by 5–7 % (rivals at 0.935–0.946, sweeps turned 90°); the wrong
/// poses of the tuning lists that only this rule could flag had rivals at 0.962 and 0.988
/// (BENCHMARKS.md, "The verdict at low overlap").
pub const AMBIGUOUS_SCORE_RATIO: f64 = 0.95;
/// With the sensors at the clouds' origins, a pose is flagged when more than this share of the
/// points a sensor could judge lie in the free space it saw (the larger of the two clouds'). On
/// the tuning lists right poses measured at most 0.10 and the wrong ones that passed every other
/// test 0.14–0.34 but one; 0.10 to 0.14 flagged the same poses (BENCHMARKS.md, "Free space").
pub const MAX_FREE_SPACE_VIOLATION: f64 = 0.12;
/// A point lies in a sensor's free space when it is nearer than the sensor's nearest return in
/// its direction by more than this many fitness distances (the returns' noise and the voxel
/// stay within it).
pub const FREE_SPACE_MARGIN_RATIO: f64 = 3.0;
/// With the reverse check, a pose is flagged when the pose found the other way round (the
/// pose's own inverse among that search's candidates), applied after it, turns the source by
/// more than this angle (degrees)... On five tuning lists (seeds 777, 2026, 3030, 4040, 5050, no
/// option), right poses whose reverse search also found the truth came back within 1.73° and 0.4
/// fitness distances, and 13 of the 17 wrong poses that passed the other rules 1.9–180° or
/// 2.4–33 fitness distances away (BENCHMARKS.md, "The other way round").
pub const MAX_REVERSE_ROTATION_DEG: f64 = 3.0;
/// ... or moves the source's centroid by more than this many fitness distances.
pub const MAX_REVERSE_SHIFT_RATIO: f64 = 5.0;

/// The reverse check of `forward` (`target_from_source`) against the reverse search's pose
/// (`source_from_target`, or why it found none): the rotation and the shift of the source's
/// `centroid` that applying one after the other leaves, and whether they stay within
/// [`MAX_REVERSE_ROTATION_DEG`] and [`MAX_REVERSE_SHIFT_RATIO`] fitness distances.
pub(crate) fn reverse_check(
    forward: &Isometry3<f64>,
    reverse: std::result::Result<&Isometry3<f64>, String>,
    centroid: &Point3,
    fitness_distance: f64,
) -> ReverseCheck {
    match reverse {
        Ok(reverse) => {
            let round_trip = reverse * forward;
            let c = nalgebra::Point3::from(*centroid);
            let rotation_deg = round_trip.rotation.angle().to_degrees();
            let shift = (round_trip * c - c).norm();
            ReverseCheck {
                source_from_target: Some(matrix_from_isometry(reverse)),
                rotation_difference_deg: Some(rotation_deg),
                centroid_shift: Some(shift),
                consistent: rotation_deg <= MAX_REVERSE_ROTATION_DEG
                    && shift <= MAX_REVERSE_SHIFT_RATIO * fitness_distance,
                failure: None,
            }
        }
        Err(why) => ReverseCheck {
            source_from_target: None,
            rotation_difference_deg: None,
            centroid_shift: None,
            consistent: false,
            failure: Some(why),
        },
    }
}

/// Why the verdict flags a pose its reverse check disagrees with (`None`: it agrees).
pub(crate) fn reverse_reason(check: &ReverseCheck, fitness_distance: f64) -> Option<String> {
    if check.consistent {
        return None;
    }
    Some(
        match (check.rotation_difference_deg, check.centroid_shift) {
            (Some(angle), Some(shift)) => format!(
                "not the same the other way round: the target registered onto the source lands {angle:.1}° and {shift:.3} ({:.1} fitness distances) from this pose's inverse (above {MAX_REVERSE_ROTATION_DEG}° or {MAX_REVERSE_SHIFT_RATIO})",
                shift / fitness_distance
            ),
            _ => format!(
                "not found the other way round: registering the target onto the source failed: {}",
                check.failure.as_deref().unwrap_or("no pose")
            ),
        },
    )
}

/// The reliability verdict of a final pose: its fitness and inlier RMSE at `fitness_distance`,
/// the best rival at a different pose, if any, as (hypothesis, its score, the pose's own; `rival`
/// says how it is judged),
/// the free-space violation when the sensors sit at the origins ([`MAX_FREE_SPACE_VIOLATION`]),
/// and why the fine stage refused the pose, if it did, and the closest fit `passed_over` for
/// crossing the free space, if one was (a choice against the fit is flagged: of the 18 tuning
/// pairs where it moved the pose, 5 came right and 3 became wrong poses that would pass
/// otherwise: BENCHMARKS.md, "Free space among the finalists"). A pose the fine stage refuses (it ran
/// off, or the geometry leaves a direction free) was wrong on every pair of the accuracy runs
/// where that happened (BENCHMARKS.md, "Translations from the correlation").
pub fn verdict(
    fitness: f64,
    inlier_rmse: f64,
    fitness_distance: f64,
    rival: Option<(usize, f64, f64)>,
    free_space_violation: Option<f64>,
    fine_refusal: Option<&str>,
    passed_over: Option<&PassedOver>,
) -> Reliability {
    let mut v = Reliability::trusted();
    if let Some(why) = fine_refusal {
        v.flag(
            ReasonCode::FineRefused,
            format!("not held at the input's resolution: {why}"),
        );
    }
    let rmse_ratio = inlier_rmse / fitness_distance;
    let low_fitness = if free_space_violation.is_some() {
        LOW_FITNESS_FREE_SPACE_JUDGED
    } else {
        LOW_FITNESS
    };
    if fitness < MIN_RELIABLE_FITNESS {
        v.flag(ReasonCode::LowFitness, format!(
            "low fitness: {fitness:.2} of the source points lie within {fitness_distance:.3} of the target (below {MIN_RELIABLE_FITNESS})"
        ));
    } else if fitness < low_fitness && rmse_ratio > MAX_LOW_FITNESS_RMSE_RATIO {
        v.flag(ReasonCode::LowFitnessNotTight, format!(
            "low fitness, not tight: {fitness:.2} of the source points lie within {fitness_distance:.3} of the target (below {low_fitness}) with an inlier RMSE {rmse_ratio:.2} of that distance (above {MAX_LOW_FITNESS_RMSE_RATIO})"
        ));
    }
    if rmse_ratio > MAX_RELIABLE_RMSE_RATIO && free_space_violation.is_none() {
        v.flag(ReasonCode::LooseFit, format!(
            "loose fit: the inlier RMSE {inlier_rmse:.3} is {rmse_ratio:.2} of the fitness distance (above {MAX_RELIABLE_RMSE_RATIO}): the surfaces lie near each other, not on each other"
        ));
    }
    if let Some((h, rival_score, own)) = rival
        && own > 0.0
        && rival_score >= AMBIGUOUS_SCORE_RATIO * own
    {
        v.flag(ReasonCode::Ambiguous, format!(
            "ambiguous: hypothesis {h} scores {rival_score:.3} against the best's {own:.3} at a different pose"
        ));
    }
    if let Some(share) = free_space_violation
        && share > MAX_FREE_SPACE_VIOLATION
    {
        v.flag(ReasonCode::FreeSpaceCrossed, format!(
            "free space crossed: {share:.2} of the points a sensor could see lie in front of what it saw there (above {MAX_FREE_SPACE_VIOLATION}): the other cloud stands where this sensor saw through"
        ));
    }
    if let Some(p) = passed_over {
        v.flag(ReasonCode::ChosenOverCloserFit, format!(
            "chosen over a closer fit that crosses the free space: hypothesis {}'s pose fits closer (choice score {:.3} against {:.3}) but {:.2} of the points a sensor could see lie where it saw through (above {MAX_FREE_SPACE_VIOLATION}); the two disagree",
            p.hypothesis, p.choice_score, p.chosen_choice_score, p.free_space_violation
        ));
    }
    v
}

/// The best rival of the final `pose` at a different pose, as (hypothesis, its fit, the pose's
/// own): among the finalists after the full ICP when it ran, judged by the close score, the fit
/// alone (since the rival test of the fine stage went, fitness flagged 15 of 55 right held-out
/// poses, the close score 11: BENCHMARKS.md, "Hypotheses from compatible matches"; and when the
/// normals' agreement picked a winner that fits less closely, that is ambiguous too: judged by
/// the choice score, 2 more wrong poses of 17 passed on a fresh list: "Normals that agree");
/// else among the scored candidates against the chosen one, by their score. The verdict's rival
/// stays the search's: judged at the input's resolution instead, a rival that lost was
/// dismissed on too many wrong poses (BENCHMARKS.md, "Precision: the fine stage"). With the
/// sensors declared, a finalist whose `violations` (by index) exceed
/// [`MAX_FREE_SPACE_VIOLATION`] is no rival: a sensor saw through it. On nine tuning lists that
/// took the right poses flagged from 14 to 8 of 270 and passed no wrong one (BENCHMARKS.md, "Free
/// space among the finalists").
pub(crate) fn rival(
    candidates: &[Candidate],
    finals: &[Finalist],
    chosen: usize,
    pose: &Isometry3<f64>,
    spacing: f64,
    violations: &[f64],
) -> Option<(usize, f64, f64)> {
    if finals.is_empty() {
        let chosen = &candidates[chosen];
        candidates
            .iter()
            .filter(|c| distinct(&c.refined, &chosen.refined, spacing))
            .map(|c| (c.hypothesis, c.score))
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(h, sc)| (h, sc, chosen.score))
    } else {
        finals
            .iter()
            .enumerate()
            .skip(1)
            .filter(|(i, _)| {
                violations
                    .get(*i)
                    .is_none_or(|&v| v <= MAX_FREE_SPACE_VIOLATION)
            })
            .map(|(_, f)| f)
            .filter(|f| distinct(&f.pose, pose, spacing))
            .map(|f| (candidates[f.candidate].hypothesis, f.close_score))
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(h, close)| (h, close, finals[0].close_score))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::search::candidates::tests::candidate;
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn verdict_flags_low_fitness_loose_fits_and_rivals() {
        let d = 0.06;
        assert!(verdict(0.6, 0.4 * d, d, None, None, None, None).reliable);
        assert!(verdict(0.6, 0.4 * d, d, Some((3, 0.55, 0.6)), None, None, None).reliable);
        let low = verdict(0.05, 0.3 * d, d, None, None, None, None);
        assert!(!low.reliable && low.reasons[0].starts_with("low fitness:"));
        // A low fitness passes when the points that fit lie tight (a right pose of little
        // overlap), and is flagged when they spread through the band.
        assert!(verdict(0.2, 0.35 * d, d, None, None, None, None).reliable);
        let spread = verdict(0.2, 0.45 * d, d, None, None, None, None);
        assert!(!spread.reliable && spread.reasons[0].starts_with("low fitness, not tight"));
        let loose = verdict(0.6, 0.55 * d, d, None, None, None, None);
        assert!(!loose.reliable && loose.reasons[0].starts_with("loose fit"));
        assert_eq!(loose.codes, [ReasonCode::LooseFit]);
        // With the free space judged, a loose fit that crosses none passes, one that does not
        // is flagged for the free space.
        assert!(verdict(0.6, 0.55 * d, d, None, Some(0.05), None, None).reliable);
        let loose_crossed = verdict(0.6, 0.55 * d, d, None, Some(0.3), None, None);
        assert_eq!(loose_crossed.reasons.len(), 1);
        assert!(loose_crossed.reasons[0].starts_with("free space crossed"));
        // With the free space judged, the low-fitness rule holds below 0.30 only.
        assert!(!verdict(0.35, 0.45 * d, d, None, None, None, None).reliable);
        assert!(verdict(0.35, 0.45 * d, d, None, Some(0.05), None, None).reliable);
        let judged_low = verdict(0.25, 0.45 * d, d, None, Some(0.05), None, None);
        assert_eq!(judged_low.reasons.len(), 1);
        assert!(judged_low.reasons[0].contains("(below 0.3)"));
        let rival = verdict(0.6, 0.4 * d, d, Some((3, 0.59, 0.6)), None, None, None);
        assert!(!rival.reliable && rival.reasons[0].contains("hypothesis 3"));
        let refused = verdict(
            0.6,
            0.4 * d,
            d,
            None,
            None,
            Some("it moved the points 0.1"),
            None,
        );
        assert!(!refused.reliable && refused.reasons[0].ends_with("it moved the points 0.1"));
        // The free space: flagged above the share, silent at it or when not assessed.
        assert!(
            verdict(
                0.6,
                0.4 * d,
                d,
                None,
                Some(MAX_FREE_SPACE_VIOLATION),
                None,
                None
            )
            .reliable
        );
        let crossed = verdict(0.6, 0.4 * d, d, None, Some(0.3), None, None);
        assert!(!crossed.reliable && crossed.reasons[0].starts_with("free space crossed: 0.30"));
        assert_eq!(crossed.codes, [ReasonCode::FreeSpaceCrossed]);
        let all = verdict(0.1, 0.6 * d, d, Some((1, 0.1, 0.1)), None, Some("x"), None);
        assert_eq!(all.reasons.len(), 4);
        // One code per reason, in the same order.
        assert_eq!(
            all.codes,
            [
                ReasonCode::FineRefused,
                ReasonCode::LowFitnessNotTight,
                ReasonCode::LooseFit,
                ReasonCode::Ambiguous
            ]
        );
        assert!(all.reasons[1].starts_with("low fitness, not tight"));
        assert_eq!(
            verdict(0.05, 0.3 * d, d, None, None, None, None).codes,
            [ReasonCode::LowFitness]
        );
        assert!(
            verdict(0.6, 0.4 * d, d, None, None, None, None)
                .codes
                .is_empty()
        );
        assert_eq!(
            verdict(
                0.1,
                0.6 * d,
                d,
                Some((1, 0.1, 0.1)),
                Some(0.5),
                Some("x"),
                None
            )
            .reasons
            .len(),
            4
        );
    }

    #[test]
    fn a_pose_chosen_over_a_closer_fit_that_crosses_the_free_space_is_flagged() {
        let d = 0.06;
        let passed_over = PassedOver {
            hypothesis: 4,
            target_from_source: matrix_from_isometry(&Isometry3::identity()),
            free_space_violation: 0.31,
            choice_score: 0.52,
            chosen_choice_score: 0.40,
        };
        let v = verdict(0.6, 0.4 * d, d, None, Some(0.02), None, Some(&passed_over));
        assert!(!v.reliable);
        assert_eq!(v.reasons.len(), 1);
        assert_eq!(v.codes, [ReasonCode::ChosenOverCloserFit]);
        assert!(
            v.reasons[0].starts_with("chosen over a closer fit that crosses the free space: hypothesis 4's pose fits closer (choice score 0.520 against 0.400) but 0.31"),
            "{}",
            v.reasons[0]
        );
    }

    fn at(x: f64) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::new(x, 0.0, 0.0), UnitQuaternion::identity())
    }

    #[test]
    fn the_rival_comes_from_the_finalists_else_the_candidates() {
        let c = vec![
            candidate(0, 0.8, 0.1, at(0.0)),
            candidate(5, 0.7, 0.1, at(0.1)),
            candidate(7, 0.6, 0.1, at(3.0)),
            candidate(9, 0.5, 0.1, at(6.0)),
        ];
        // Without finalists: the best-scoring candidate at another pose than the chosen.
        assert_eq!(rival(&c, &[], 0, &at(0.0), 0.1, &[]), Some((7, 0.6, 0.8)));
        let f = |candidate, x, fitness, close_score| Finalist {
            candidate,
            pose: at(x),
            fitness,
            rmse: 0.01,
            close_score,
            choice_score: close_score,
        };
        // With finalists: their close scores against the winner's, not their fitness nor the
        // choice scores (the normals' agreement may have picked a winner that fits less
        // closely); the first finalist is the winner and never its own rival.
        let finals = [
            f(0, 0.0, 0.9, 0.62),
            f(3, 6.0, 0.6, 0.4),
            f(2, 3.0, 0.55, 0.5),
            f(1, 0.1, 0.85, 0.6),
        ];
        assert_eq!(
            rival(&c, &finals, 0, &at(0.0), 0.1, &[]),
            Some((7, 0.5, 0.62))
        );
        let by_normals = [
            Finalist {
                choice_score: 0.9,
                ..f(0, 0.0, 0.9, 0.45)
            },
            finals[2].clone(),
        ];
        assert_eq!(
            rival(&c, &by_normals, 0, &at(0.0), 0.1, &[]),
            Some((7, 0.5, 0.45))
        );
        assert_eq!(rival(&c, &finals[..1], 0, &at(0.0), 0.1, &[]), None);
        // With the sensors declared, a finalist a sensor saw through is no rival.
        let crossing = [0.0, 0.0, 0.3, 0.0];
        assert_eq!(
            rival(&c, &finals, 0, &at(0.0), 0.1, &crossing),
            Some((9, 0.4, 0.62))
        );
        let all_crossing = [0.0, 0.2, 0.3, 0.5];
        assert_eq!(rival(&c, &finals, 0, &at(0.0), 0.1, &all_crossing), None);
    }

    #[test]
    fn the_reverse_check_measures_the_round_trip_at_the_source_centroid() {
        let d = 0.05;
        let centroid = [10.0, 2.0, 0.0];
        let forward = Isometry3::from_parts(
            Translation3::new(1.0, -2.0, 0.5),
            UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3),
        );
        // The exact inverse: no rotation, no shift.
        let same = reverse_check(&forward, Ok(&forward.inverse()), &centroid, d);
        assert!(same.consistent);
        assert!(same.rotation_difference_deg.unwrap() < 1e-9);
        assert!(same.centroid_shift.unwrap() < 1e-9);
        assert_eq!(reverse_reason(&same, d), None);
        // Turned 2° about the origin, 10 units from the centroid: within the angle, but the
        // centroid moves 0.35, 7 fitness distances.
        let turn = |deg: f64| {
            Isometry3::from_parts(
                Translation3::identity(),
                UnitQuaternion::from_euler_angles(0.0, 0.0, deg.to_radians()),
            )
        };
        let turned = reverse_check(&forward, Ok(&(turn(2.0) * forward.inverse())), &centroid, d);
        assert!((turned.rotation_difference_deg.unwrap() - 2.0).abs() < 1e-9);
        let expected = 2.0 * (10.0f64.powi(2) + 2.0f64.powi(2)).sqrt() * 1f64.to_radians().sin();
        assert!((turned.centroid_shift.unwrap() - expected).abs() < 1e-9);
        assert!(!turned.consistent);
        let reason = reverse_reason(&turned, d).unwrap();
        assert!(
            reason.starts_with("not the same the other way round: "),
            "{reason}"
        );
        assert!(
            reason.contains("2.0°") && reason.contains("(7.1 fitness distances)"),
            "{reason}"
        );
        // About the centroid itself, the shift is nil and only the angle counts.
        let about_centroid = |deg: f64| {
            let c = Translation3::new(centroid[0], centroid[1], centroid[2]);
            Isometry3::from_parts(c, UnitQuaternion::identity())
                * turn(deg)
                * Isometry3::from_parts(c.inverse(), UnitQuaternion::identity())
        };
        let small = about_centroid(MAX_REVERSE_ROTATION_DEG - 0.5) * forward.inverse();
        assert!(reverse_check(&forward, Ok(&small), &centroid, d).consistent);
        let large = about_centroid(MAX_REVERSE_ROTATION_DEG + 0.5) * forward.inverse();
        assert!(!reverse_check(&forward, Ok(&large), &centroid, d).consistent);
        // A reverse search that found nothing flags the pose, and says why.
        let failed = reverse_check(&forward, Err("no confident matches".into()), &centroid, d);
        assert!(!failed.consistent && failed.source_from_target.is_none());
        assert!(
            reverse_reason(&failed, d)
                .unwrap()
                .ends_with("failed: no confident matches")
        );
    }
}
