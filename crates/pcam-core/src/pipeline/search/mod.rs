//! The real-scan pipeline, as named stages: `prepare` the clouds by the model's
//! convention, run the network `passes` (one per rotation hypothesis), turn each pass's
//! matches into scored `candidates`, add the best `translations` at the best one's rotation,
//! refine the distinct best `finalists` by ICP, the `fine` stage at the input's own resolution,
//! and the reliability `verdict`. The hypotheses are the passes' input ([`Hypothesis`]): a new
//! source of them plugs in without touching the stages after.

pub(crate) mod candidates;
pub(crate) mod descriptors;
pub(crate) mod finalists;
pub(crate) mod fine;
pub(crate) mod passes;
pub(crate) mod prepare;
pub mod report;
pub(crate) mod score;
pub(crate) mod translations;
pub(crate) mod verdict;

pub use self::verdict::{
    MAX_FREE_SPACE_VIOLATION, MAX_REVERSE_ROTATION_DEG, MAX_REVERSE_SHIFT_RATIO,
};

use nalgebra::Isometry3;

use self::candidates::{Candidate, best_candidate, best_hypotheses, candidates};
use self::descriptors::{DescriptorMemo, descriptor_poses};
use self::finalists::{Finalist, best_in_free_space, distinct_best, refine_finalists};
use self::passes::{
    Pass, PassSettings, SECOND_STAGE_HYPOTHESES, StagePlan, Tables, plan, run_passes, tables,
};
use self::prepare::{SearchInput, prepare};
use self::report::{FineReport, HypothesisScore, PassedOver, SearchReport};
use self::score::{FITNESS_SPACINGS, SCORE_SPACINGS};
use self::translations::{searched_rotations, translation_candidates};
use crate::Point3;
use crate::attention::MatchMap;
use crate::error::{PcamError, Result};
use crate::geometry::sampling::centroid;
use crate::geometry::visibility::PairViews;
use crate::metrics::{matrix_from_isometry, quality_with_index};
use crate::pipeline::laps::Laps;
use crate::pipeline::matcher::Matcher;
use crate::pipeline::rotations::{Hypothesis, RotationSearch};
use crate::pipeline::types::{Refinement, RegisterOptions, Registration};
use crate::procrustes::WeightFilter;
use crate::refine::{self, DgrOptions};

pub use self::candidates::Estimator;

/// The search on checked inputs and options ([`search_one_way`]), and with `reverse_check`, on a
/// pose the verdict passed or flagged as ambiguous only, the same search the other way round (the
/// target onto the source, without the fine stage or the free space), with the pose's inverse
/// among its candidates: a pose whose inverse loses there to another pose is flagged. Without
/// that candidate a reverse search that merely missed the truth flagged right poses: on six
/// tuning lists 23 of 191 instead of 17, for 80 of 84 wrong ones instead of 76 (BENCHMARKS.md,
/// "The other way round"). A reverse search that chooses the inverse settles an ambiguity: seen
/// from the other cloud too, this pose beats its rival (BENCHMARKS.md, "An ambiguity settled the
/// other way round").
pub(crate) fn register_search(
    matcher: Matcher<'_>,
    default_map: MatchMap,
    source: &[Point3],
    target: &[Point3],
    opts: &RegisterOptions,
    mode: RotationSearch,
) -> Result<Registration> {
    let mut descriptors = DescriptorMemo::default();
    let mut registration = search_one_way(
        matcher,
        default_map,
        (source, target),
        opts,
        (mode, None),
        &mut descriptors,
    )?;
    let open = registration
        .reliability
        .as_ref()
        .is_some_and(|v| v.reliable || v.flagged_only_by(report::ReasonCode::Ambiguous));
    if !opts.reverse_check || !open {
        return Ok(registration);
    }
    let mut laps = Laps::new();
    let reverse_opts = RegisterOptions {
        fine: false,
        sensors_at_origin: false,
        reverse_check: false,
        ..opts.clone()
    };
    let inverse = registration.target_from_source.inverse();
    let reverse = search_one_way(
        matcher,
        default_map,
        (target, source),
        &reverse_opts,
        (mode, Some(inverse)),
        &mut descriptors.swapped(),
    );
    let check = verdict::reverse_check(
        &registration.target_from_source,
        reverse
            .as_ref()
            .map(|r| &r.target_from_source)
            .map_err(ToString::to_string),
        &centroid(source),
        registration.fitness_distance,
    );
    if let Some(v) = registration.reliability.as_mut() {
        match verdict::reverse_reason(&check, registration.fitness_distance) {
            Some(reason) => v.flag(report::ReasonCode::ReverseDisagrees, reason),
            None => v.withdraw(report::ReasonCode::Ambiguous),
        }
    }
    if let Some(report) = registration.search.as_mut() {
        report.reverse_check = Some(check);
    }
    laps.lap("reverse check");
    registration.timings.extend(laps.timings);
    Ok(registration)
}

/// The search of `source` onto `target`: `mode`'s hypotheses, `default_map` the model's.
/// With `data`, the poses FPFH descriptors vote for and one network pass on the best one's
/// rotation give the candidates (the 24 of `full` only when the descriptors find no pose);
/// `data-then-full` adds the 24 when the verdict rejects that conclusion; `full` and `yaw` run
/// their fixed hypotheses. The conclusion weighs every candidate. `inverse` joins the
/// candidates (the reverse check's), and `descriptors` keeps the clouds' FPFH descriptors for
/// the search the other way round.
fn search_one_way(
    matcher: Matcher<'_>,
    default_map: MatchMap,
    (source, target): (&[Point3], &[Point3]),
    opts: &RegisterOptions,
    (mode, inverse): (RotationSearch, Option<Isometry3<f64>>),
    descriptors: &mut DescriptorMemo,
) -> Result<Registration> {
    let inverse: Vec<(Estimator, Isometry3<f64>)> = inverse
        .map(|pose| (Estimator::Inverse, pose))
        .into_iter()
        .collect();
    let mut laps = Laps::new();
    let input = prepare(source, target, opts)?;
    laps.lap("preprocess");
    let mut hypotheses = mode.hypotheses();
    let map = opts.map.unwrap_or(default_map);
    // The descriptors' pass runs at the size of the 24's first stage: plan for the 24.
    let planned = match mode.uses_descriptors() {
        true => RotationSearch::Full.rotations().len(),
        false => hypotheses.len(),
    };
    let stages = plan(planned, input.src32.len(), input.tgt32.len());
    let tables = tables(&input, &stages)?;
    laps.lap("knn");
    let settings = PassSettings {
        map,
        precision: opts.precision,
        filter: WeightFilter {
            top_n: opts.top_n,
            threshold: opts.threshold,
        },
    };
    let context = Conclusion {
        input: &input,
        mode,
        map,
        opts,
        clouds: (source, target),
    };
    let mut from_data: Option<(Vec<Pass>, Vec<Candidate>)> = None;
    if mode.uses_descriptors() {
        let poses = descriptor_poses(&input, opts.seed, descriptors)?;
        laps.lap("descriptors");
        if let Some(&best) = poses.first() {
            let fixed = hypotheses.len();
            hypotheses.push(Hypothesis {
                rotation: best.rotation.to_rotation_matrix(),
                label: "fpfh descriptors".into(),
            });
            let stage = DataStage {
                matcher,
                stages: &stages,
                tables: &tables,
                settings: &settings,
            };
            let mut extra: Vec<(Estimator, Isometry3<f64>)> =
                poses.iter().map(|&pose| (Estimator::Fpfh, pose)).collect();
            extra.extend_from_slice(&inverse);
            let (passes, found) =
                stage.run(&input, &hypotheses, fixed, &extra, opts.seed, &mut laps)?;
            if mode == RotationSearch::Data {
                return context.conclude(&passes, &found, &hypotheses, &mut laps, false);
            }
            // `data-then-full`: a conclusion the verdict passes stops the search early.
            let mut trial = laps.clone();
            let concluded = context.conclude(&passes, &found, &hypotheses, &mut trial, true);
            if concluded
                .as_ref()
                .is_ok_and(|r| r.reliability.as_ref().is_some_and(|v| v.reliable))
            {
                return concluded;
            }
            laps.lap("verify (data)");
            from_data = Some((passes, found));
        } else if mode == RotationSearch::Data {
            hypotheses = RotationSearch::Full.hypotheses();
        }
    }
    let fixed = hypotheses.len() - usize::from(from_data.is_some());
    let (mut passes, mut found) = search(
        matcher,
        &input,
        (&hypotheses, fixed),
        (&stages, &tables),
        &settings,
        (opts.seed, &inverse),
        &mut laps,
    )?;
    if let Some((data_passes, data_candidates)) = from_data {
        let offset = passes.len();
        passes.extend(data_passes);
        found.extend(data_candidates.into_iter().map(|mut c| {
            c.pass += offset;
            c
        }));
    }
    context.conclude(&passes, &found, &hypotheses, &mut laps, false)
}

/// The network pass of the descriptors' hypothesis, at the size of the first stage.
struct DataStage<'a> {
    matcher: Matcher<'a>,
    stages: &'a StagePlan,
    tables: &'a Tables,
    settings: &'a PassSettings,
}

impl DataStage<'_> {
    /// The pass of hypothesis `index` and its candidates, with every `extra` pose (the
    /// descriptors', input frames) a candidate of that pass too.
    fn run(
        &self,
        input: &SearchInput,
        hypotheses: &[Hypothesis],
        index: usize,
        extra: &[(Estimator, Isometry3<f64>)],
        seed: u64,
        laps: &mut Laps,
    ) -> Result<(Vec<Pass>, Vec<Candidate>)> {
        let (sizes, pass_tables) = match &self.tables.first {
            Some((cs, ct)) => (
                (self.stages.first_source, self.stages.first_target),
                (cs, ct),
            ),
            None => (
                (input.src32.len(), input.tgt32.len()),
                (&self.tables.full.0, &self.tables.full.1),
            ),
        };
        let passes = run_passes(
            self.matcher,
            input,
            hypotheses,
            &[index],
            sizes,
            pass_tables,
            self.settings,
        )?;
        laps.lap("network (data)");
        let found = candidates(&passes, 0, input, hypotheses, seed, extra);
        laps.lap("score (data)");
        Ok((passes, found))
    }
}

/// What the conclusion of a search needs besides its passes and candidates.
struct Conclusion<'a> {
    input: &'a SearchInput,
    mode: RotationSearch,
    map: MatchMap,
    opts: &'a RegisterOptions,
    clouds: (&'a [Point3], &'a [Point3]),
}

impl Conclusion<'_> {
    /// The best candidate, the finalists' ICP and the fine stage, the chosen refinement, the
    /// fitness at the data's scale and the verdict: the registration.
    fn conclude(
        &self,
        passes: &[Pass],
        candidates: &[Candidate],
        hypotheses: &[Hypothesis],
        laps: &mut Laps,
        stopped_early: bool,
    ) -> Result<Registration> {
        let (input, opts) = (self.input, self.opts);
        let no_matches = || PcamError::NoConfidentMatches {
            threshold: opts.threshold.map(|v| v as f32),
            top_n: opts.top_n,
        };
        if candidates.is_empty() {
            return Err(no_matches());
        }
        laps.lap("score");
        let mut candidates = candidates.to_vec();
        for i in searched_rotations(&candidates) {
            let shifted = translation_candidates(input, &candidates[i])?;
            candidates.extend(shifted);
        }
        let mut best = best_candidate(&candidates).ok_or_else(no_matches)?;
        laps.lap("translations");
        let candidates = &candidates[..];
        let fitness_distance = opts
            .fitness_distance
            .unwrap_or(FITNESS_SPACINGS * input.spacing);
        let mut stage =
            finalists_and_fine(input, candidates, opts, fitness_distance, self.clouds, laps)?;
        let fine = stage.fine.take();
        let (finals, violations) = (&stage.finals, &stage.violations);
        if let Some(winner) = finals.first() {
            best = winner.candidate;
        }
        let chosen = &candidates[best];
        let pass = &passes[chosen.pass];
        let rotation = &hypotheses[chosen.hypothesis];
        let pose = match opts.refinement {
            Refinement::None => chosen.pose,
            Refinement::Opt => {
                let pose = dgr_pose(input, pass, rotation, &chosen.pose)?;
                laps.lap("opt");
                pose
            }
            Refinement::Icp { .. } => finals[0].pose,
        };
        // Fitness at the data's own scale, and the verdict.
        let quality = quality_with_index(&input.full_s, &input.index_t, &pose, fitness_distance);
        let rival = verdict::rival(candidates, finals, best, &pose, input.spacing, violations);
        let free_space_violation = stage.free_space(input, &pose, fitness_distance);
        let reliability = verdict::verdict(
            quality.fitness,
            quality.inlier_rmse,
            fitness_distance,
            rival,
            free_space_violation,
            fine.as_ref()
                .filter(|f| !f.applied)
                .and_then(|f| f.warnings.first())
                .map(String::as_str),
            stage.passed_over.as_ref(),
        );
        laps.lap("evaluate");
        let mut report = search_report(self.mode, input, hypotheses, passes, candidates, best);
        report.stopped_early = stopped_early;
        report.passed_over = stage.passed_over.clone();
        let network_pose = candidates
            .iter()
            .find(|c| c.pass == chosen.pass && c.estimator == Estimator::Network)
            .map(|c| c.pose)
            .unwrap_or(chosen.pose);
        // As on the exact path: the chosen pass's weighted matches are (nearly) planar.
        let planar_warning = pass.network_fit.as_ref().is_some_and(|fit| fit.planar);
        Ok(Registration {
            target_from_source: pose,
            network_target_from_source: network_pose,
            source_points: input.unnormalise(&pass.rotated, &input.mu_s, Some(&rotation.rotation)),
            matched_points: input.unnormalise(&pass.output.matched, &input.mu_t, None),
            matched_indices: pass.output.argmax.clone(),
            weights_raw: pass.output.weights.clone(),
            weights: pass.filtered.normalized.clone(),
            confidence_mass: pass.filtered.mass,
            num_confident: pass.filtered.num_kept,
            map: self.map,
            safeguard_fired: false,
            refinement: opts.refinement,
            planar_warning,
            source_counts: input.source_counts,
            target_counts: input.target_counts,
            fitness: quality.fitness,
            inlier_rmse: quality.inlier_rmse,
            fitness_distance,
            timings: laps.timings.clone(),
            matcher_timings: Vec::new(),
            search: Some(report),
            reliability: Some(reliability),
            fine,
            free_space_violation,
            target_points: input.sample_t.clone(),
        })
    }
}

/// The passes and their candidates over the first `count` of `hypotheses` (the fixed ones): one
/// stage, or with many hypotheses a first stage on half the samples and a second on the whole
/// for the [`SECOND_STAGE_HYPOTHESES`] best (the candidates of both kept). The `extra` poses are
/// candidates of the last stage's first pass: they do not choose the second stage's hypotheses.
fn search(
    matcher: Matcher<'_>,
    input: &SearchInput,
    (hypotheses, count): (&[Hypothesis], usize),
    (stages, tables): (&StagePlan, &Tables),
    settings: &PassSettings,
    (seed, extra): (u64, &[(Estimator, Isometry3<f64>)]),
    laps: &mut Laps,
) -> Result<(Vec<Pass>, Vec<Candidate>)> {
    let all: Vec<usize> = (0..count).collect();
    let first_sizes = (stages.first_source, stages.first_target);
    let full_tables = (&tables.full.0, &tables.full.1);
    let Some((cs, ct)) = &tables.first else {
        let passes = run_passes(
            matcher,
            input,
            hypotheses,
            &all,
            first_sizes,
            full_tables,
            settings,
        )?;
        laps.lap("network");
        let found = candidates(&passes, 0, input, hypotheses, seed, extra);
        return Ok((passes, found));
    };
    let mut passes = run_passes(
        matcher,
        input,
        hypotheses,
        &all,
        first_sizes,
        (cs, ct),
        settings,
    )?;
    laps.lap("network (first stage)");
    let mut found = candidates(&passes, 0, input, hypotheses, seed, &[]);
    laps.lap("score (first stage)");
    let order = best_hypotheses(&found, count, SECOND_STAGE_HYPOTHESES);
    let full_sizes = (input.src32.len(), input.tgt32.len());
    let second = run_passes(
        matcher,
        input,
        hypotheses,
        &order,
        full_sizes,
        full_tables,
        settings,
    )?;
    laps.lap("network");
    found.extend(candidates(
        &second,
        passes.len(),
        input,
        hypotheses,
        seed,
        extra,
    ));
    passes.extend(second);
    Ok((passes, found))
}

/// The finalists (the winner first), the fine stage's report, each finalist's free-space
/// violation when the sensors are declared (by index, the winner's before the fine stage), and
/// the closest fit passed over for crossing it.
#[derive(Default)]
struct FinalStage {
    finals: Vec<Finalist>,
    fine: Option<FineReport>,
    violations: Vec<f64>,
    passed_over: Option<PassedOver>,
    /// Both clouds' range images, when the sensors are declared.
    views: Option<PairViews>,
}

impl FinalStage {
    /// The free-space violation of `pose` (`None`: the sensors are not declared).
    fn free_space(
        &self,
        input: &SearchInput,
        pose: &Isometry3<f64>,
        fitness_distance: f64,
    ) -> Option<f64> {
        self.views
            .as_ref()
            .map(|views| free_space_violation(views, input, pose, fitness_distance))
    }
}

/// The free-space violation of `pose` between the search's clouds, with the margin the verdict
/// judges at `fitness_distance`.
fn free_space_violation(
    views: &PairViews,
    input: &SearchInput,
    pose: &Isometry3<f64>,
    fitness_distance: f64,
) -> f64 {
    let margin = verdict::FREE_SPACE_MARGIN_RATIO * fitness_distance;
    views.violation(&input.full_s, &input.full_t, pose, margin)
}

/// With ICP, the finalists refined (the closest fit first; with the sensors declared, the best
/// that crosses no free space when the closest fit does) and, when asked for, the fine
/// stage on the winner; none without ICP.
fn finalists_and_fine(
    input: &SearchInput,
    candidates: &[Candidate],
    opts: &RegisterOptions,
    fitness_distance: f64,
    clouds: (&[Point3], &[Point3]),
    laps: &mut Laps,
) -> Result<FinalStage> {
    let Refinement::Icp {
        method,
        max_distance,
    } = opts.refinement
    else {
        return Ok(FinalStage::default());
    };
    let chosen = distinct_best(candidates, input.spacing);
    let mut finals = refine_finalists(
        input,
        candidates,
        &chosen,
        (method, max_distance),
        fitness_distance,
    )?;
    laps.lap("icp");
    let views = opts
        .sensors_at_origin
        .then(|| PairViews::new(&input.full_s, &input.full_t));
    let mut violations: Vec<f64> = match &views {
        Some(views) => finals
            .iter()
            .map(|f| free_space_violation(views, input, &f.pose, fitness_distance))
            .collect(),
        None => Vec::new(),
    };
    let mut passed_over = None;
    if let Some(better) =
        best_in_free_space(&finals, &violations, verdict::MAX_FREE_SPACE_VIOLATION)
    {
        let closest = &finals[0];
        passed_over = Some(PassedOver {
            hypothesis: candidates[closest.candidate].hypothesis,
            target_from_source: matrix_from_isometry(&closest.pose),
            free_space_violation: violations[0],
            choice_score: closest.choice_score,
            chosen_choice_score: finals[better].choice_score,
        });
        finals.swap(0, better);
        violations.swap(0, better);
    }
    if views.is_some() {
        laps.lap("free space");
    }
    let mut fine = None;
    if opts.fine {
        fine = Some(fine::fine_stage(
            &mut finals,
            clouds,
            opts.seed,
            max_distance,
        )?);
        laps.lap("fine");
    }
    Ok(FinalStage {
        finals,
        fine,
        violations,
        passed_over,
        views,
    })
}

/// DGR's optimisation from `pose`, in the network coordinates of the chosen pass.
fn dgr_pose(
    input: &SearchInput,
    pass: &Pass,
    hypothesis: &Hypothesis,
    pose: &Isometry3<f64>,
) -> Result<Isometry3<f64>> {
    let start = input.to_network(pose, &hypothesis.rotation);
    let opt = refine::dgr_optimize(
        &pass.rotated64,
        &pass.matched64,
        &pass.filtered.normalized,
        &start,
        input
            .voxel
            .map(|v| v * input.scale)
            .unwrap_or(input.spacing * input.scale),
        &DgrOptions::default(),
    )?;
    Ok(input.to_input(&opt, &hypothesis.rotation))
}

/// What the record says of the search.
fn search_report(
    mode: RotationSearch,
    input: &SearchInput,
    hypotheses: &[Hypothesis],
    passes: &[Pass],
    candidates: &[Candidate],
    best: usize,
) -> SearchReport {
    let mut tried: Vec<usize> = passes.iter().map(|p| p.hypothesis).collect();
    tried.sort_unstable();
    tried.dedup();
    SearchReport {
        mode,
        hypotheses: tried.len(),
        hypothesis_labels: hypotheses.iter().map(|h| h.label.clone()).collect(),
        stopped_early: false,
        best,
        candidates: candidates
            .iter()
            .map(|c| HypothesisScore {
                hypothesis: c.hypothesis,
                estimator: c.estimator.name(),
                score: c.score,
                rmse: c.rmse,
                confidence_mass: passes[c.pass].filtered.mass,
                target_from_source: matrix_from_isometry(&c.refined),
            })
            .collect(),
        radius: input.radius,
        scale: input.scale,
        voxel: input.voxel,
        spacing: input.spacing,
        score_distance: SCORE_SPACINGS * input.spacing,
        reverse_check: None,
        passed_over: None,
    }
}
