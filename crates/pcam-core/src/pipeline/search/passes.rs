//! The network passes: one per rotation hypothesis, the normalised source turned about its
//! centre, the target and the kNN tables shared (distances, hence the tables, do not change
//! under rotation). With many hypotheses a first stage runs every one of them on half of each
//! sample (a prefix of the seeded permutation, so itself a seeded sample), and only the best few
//! run again on the whole sample.

use nalgebra::Vector3;
use rayon::prelude::*;

use super::prepare::SearchInput;
use crate::Point3;
use crate::attention::MatchMap;
use crate::error::Result;
use crate::fkaconv::Neighborhood;
use crate::gemm::Precision;
use crate::knn::{NUM_NEIGHBORS, NeighborTable, neighbor_table};
use crate::network::NetworkOutput;
use crate::pipeline::matcher::{Backend, Matcher};
use crate::pipeline::prepare::to_f64;
use crate::pipeline::rotations::Hypothesis;
use crate::procrustes::{
    FilteredWeights, RigidFit, WeightFilter, filter_weights, weighted_procrustes,
};

/// With more hypotheses than this, a first stage on half the points picks this many for the
/// second stage on all of them.
pub const SECOND_STAGE_HYPOTHESES: usize = 4;
/// The first stage needs at least this many points per cloud.
const MIN_FIRST_STAGE_POINTS: usize = 128;

/// Whether the passes run in two stages, and the sample sizes of the first.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct StagePlan {
    /// A first stage on half the samples, then the best hypotheses on the whole.
    pub two_stage: bool,
    /// Source points of the first stage.
    pub first_source: usize,
    /// Target points of the first stage.
    pub first_target: usize,
}

/// Two stages with more than [`SECOND_STAGE_HYPOTHESES`] hypotheses, when half of each sample
/// keeps enough points.
pub(crate) fn plan(hypotheses: usize, source: usize, target: usize) -> StagePlan {
    let two_stage = hypotheses > SECOND_STAGE_HYPOTHESES
        && source / 2 >= MIN_FIRST_STAGE_POINTS
        && target / 2 >= MIN_FIRST_STAGE_POINTS;
    let (first_source, first_target) = if two_stage {
        (source / 2, target / 2)
    } else {
        (source, target)
    };
    StagePlan {
        two_stage,
        first_source,
        first_target,
    }
}

/// The kNN tables of the whole samples, and of the first stage's halves when it runs.
pub(crate) struct Tables {
    /// Source and target tables of the whole samples.
    pub full: (NeighborTable, NeighborTable),
    /// Source and target tables of the first stage.
    pub first: Option<(NeighborTable, NeighborTable)>,
}

/// One kNN table per cloud (and per stage).
pub(crate) fn tables(input: &SearchInput, plan: &StagePlan) -> Result<Tables> {
    let full = (
        neighbor_table(&input.src32, NUM_NEIGHBORS)?,
        neighbor_table(&input.tgt32, NUM_NEIGHBORS)?,
    );
    let first = if plan.two_stage {
        Some((
            neighbor_table(&input.src32[..plan.first_source], NUM_NEIGHBORS)?,
            neighbor_table(&input.tgt32[..plan.first_target], NUM_NEIGHBORS)?,
        ))
    } else {
        None
    };
    Ok(Tables { full, first })
}

/// One network pass: the turned source, its matches and their confidences.
pub(crate) struct Pass {
    /// Index of the hypothesis.
    pub hypothesis: usize,
    /// `rotated` and the matched points in float64, for Procrustes, RANSAC and DGR.
    pub rotated64: Vec<Point3>,
    /// The matched points in float64.
    pub matched64: Vec<Point3>,
    /// What the network gave.
    pub output: NetworkOutput,
    /// The confidences after top-N and φ.
    pub filtered: FilteredWeights,
    /// The turned source sample, float32, network coordinates.
    pub rotated: Vec<[f32; 3]>,
    /// Weighted Procrustes on the confident matches (`None` without any, or degenerate).
    pub network_fit: Option<RigidFit>,
}

/// What every pass shares besides the clouds.
pub(crate) struct PassSettings {
    /// Soft or sparse map.
    pub map: MatchMap,
    /// Arithmetic of the network's large products.
    pub precision: Precision,
    /// Top-N and φ.
    pub filter: WeightFilter,
}

/// The passes of the hypotheses `which` (indices into `hypotheses`) on the first `sizes`
/// points of each sample, with their `tables`, in the order of `which`.
pub(crate) fn run_passes(
    matcher: Matcher<'_>,
    input: &SearchInput,
    hypotheses: &[Hypothesis],
    which: &[usize],
    sizes: (usize, usize),
    tables: (&NeighborTable, &NeighborTable),
    settings: &PassSettings,
) -> Result<Vec<Pass>> {
    let (n_s, n_t) = sizes;
    let target = &input.tgt32[..n_t];
    // The target is the same in every pass: with many passes its neighbourhood, alignment
    // weights and first encoding are computed once (the alignment weights hold N × 32 × 16
    // floats per layer, 28 MB at 384 points; not worth it for the four passes of the second
    // stage).
    let nb_t = match matcher.backend {
        Backend::Native if which.len() > SECOND_STAGE_HYPOTHESES => {
            Some(Neighborhood::new_shared(target, tables.1.clone())?)
        }
        _ => None,
    };
    which
        .par_iter()
        .map(|&h| -> Result<Pass> {
            let r = &hypotheses[h].rotation;
            let rotated: Vec<[f32; 3]> = input.net_s[..n_s]
                .iter()
                .map(|p| {
                    let q = r * Vector3::from(*p);
                    [q.x as f32, q.y as f32, q.z as f32]
                })
                .collect();
            let output = matcher.run_plain(
                &rotated,
                target,
                tables,
                nb_t.as_ref(),
                settings.map,
                settings.precision,
            )?;
            let raw: Vec<f64> = output.weights.iter().map(|&w| w as f64).collect();
            let filtered = filter_weights(&raw, &settings.filter);
            let rotated64 = to_f64(&rotated);
            let matched64 = to_f64(&output.matched);
            let network_fit = (filtered.num_kept > 0)
                .then(|| weighted_procrustes(&rotated64, &matched64, &filtered.normalized))
                .and_then(|fit| fit.ok());
            Ok(Pass {
                hypothesis: h,
                rotated64,
                matched64,
                output,
                filtered,
                rotated,
                network_fit,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::network::Network;
    use crate::pipeline::rotations::RotationSearch;
    use crate::pipeline::search::prepare::prepare;
    use crate::pipeline::types::RegisterOptions;
    use crate::weights::Weights;

    #[test]
    fn two_stages_only_with_many_hypotheses_and_points() {
        assert_eq!(
            plan(24, 512, 300),
            StagePlan {
                two_stage: true,
                first_source: 256,
                first_target: 150
            }
        );
        assert!(!plan(4, 512, 512).two_stage);
        assert!(!plan(24, 255, 512).two_stage);
        assert_eq!(
            plan(8, 200, 512),
            StagePlan {
                two_stage: false,
                first_source: 200,
                first_target: 512
            }
        );
    }

    fn cloud(n: usize, phase: f64) -> Vec<Point3> {
        (0..n)
            .map(|i| {
                let a = i as f64 * 0.7 + phase;
                [a.cos() * (1.0 + 0.01 * i as f64), a.sin(), 0.02 * i as f64]
            })
            .collect()
    }

    #[test]
    fn each_pass_turns_the_source_by_its_hypothesis() {
        let network = Network::from_weights(&Weights::synthetic(7));
        let backend = Backend::Native;
        let matcher = Matcher {
            network: &network,
            backend: &backend,
        };
        let opts = RegisterOptions {
            num_points: 48,
            ..RegisterOptions::default()
        };
        let input = prepare(&cloud(60, 0.0), &cloud(50, 0.3), &opts).unwrap();
        let hypotheses = RotationSearch::Yaw.hypotheses();
        let p = plan(hypotheses.len(), input.src32.len(), input.tgt32.len());
        let t = tables(&input, &p).unwrap();
        assert!(t.first.is_none());
        let settings = PassSettings {
            map: MatchMap::Soft,
            precision: Precision::F32,
            filter: WeightFilter {
                top_n: Some(10),
                threshold: None,
            },
        };
        let sizes = (input.src32.len(), input.tgt32.len());
        let tabs = (&t.full.0, &t.full.1);
        // Five passes share the target's neighbourhood; one pass alone does not.
        let which = [6, 0, 2, 3, 5];
        let passes =
            run_passes(matcher, &input, &hypotheses, &which, sizes, tabs, &settings).unwrap();
        assert_eq!(
            passes.iter().map(|p| p.hypothesis).collect::<Vec<_>>(),
            which
        );
        for pass in &passes {
            let alone = run_passes(
                matcher,
                &input,
                &hypotheses,
                &[pass.hypothesis],
                sizes,
                tabs,
                &settings,
            )
            .unwrap();
            assert_eq!(
                alone[0].output.matched, pass.output.matched,
                "hypothesis {}",
                pass.hypothesis
            );
            assert_eq!(
                alone[0].output.weights, pass.output.weights,
                "hypothesis {}",
                pass.hypothesis
            );
            let turned = hypotheses[pass.hypothesis].rotation * Vector3::from(input.net_s[3]);
            assert!(
                (Vector3::from(pass.rotated64[3]) - turned).norm() < 1e-6,
                "hypothesis {}",
                pass.hypothesis
            );
            assert_eq!(pass.filtered.num_kept, 10, "hypothesis {}", pass.hypothesis);
            assert!(pass.network_fit.is_some(), "hypothesis {}", pass.hypothesis);
        }
        assert_ne!(passes[0].rotated, passes[1].rotated);
    }
}
