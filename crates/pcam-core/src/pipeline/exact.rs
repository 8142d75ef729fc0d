//! The exact PCAM path, in five stages: [`prepare`] (centring, voxels, samples), infer (kNN
//! tables and the network), `estimate` (φ / top-N, weighted Procrustes, safeguard),
//! `refine_estimate` (DGR or ICP) and `evaluate` (fitness); `finish` maps the result back to the
//! input frames.

use nalgebra::{Isometry3, Translation3, Vector3};

use super::checks::{
    check_distinct_f32, check_float32_range, check_sample_size, precision_offset, rename,
};
use super::laps::Laps;
use super::matcher::Matcher;
use super::prepare::{downsample, to_f32, to_f64};
use super::types::{PointCounts, Refinement, RegisterOptions, Registration};
use crate::Point3;
use crate::attention::MatchMap;
use crate::error::{PcamError, Result};
use crate::knn::{NUM_NEIGHBORS, neighbor_table};
use crate::metrics::evaluate_registration;
use crate::network::NetworkOutput;
use crate::procrustes::{FilteredWeights, WeightFilter, filter_weights, weighted_procrustes};
use crate::refine::{self, DgrOptions, IcpOptions, RansacOptions};
use crate::sampling;

/// The exact path on checked inputs and options; `default_map`: the model's own map.
pub(crate) fn register_exact(
    matcher: Matcher<'_>,
    default_map: MatchMap,
    source: &[Point3],
    target: &[Point3],
    opts: &RegisterOptions,
) -> Result<Registration> {
    let mut laps = Laps::new();
    let prepared = prepare(source, target, opts)?;
    laps.lap("preprocess");
    let map = opts.map.unwrap_or(default_map);
    let mut matcher_timings = Vec::new();
    let network = infer(
        matcher,
        &prepared,
        map,
        opts,
        &mut laps,
        &mut matcher_timings,
    )?;
    let estimate = estimate(&prepared, network, opts, &mut laps)?;
    let pose = refine_estimate(&prepared, &estimate, opts, &mut laps)?;
    let (quality, fitness_distance) = evaluate(&prepared, &pose, opts)?;
    laps.lap("evaluate");
    Ok(finish(
        prepared,
        estimate,
        Evaluated {
            pose,
            quality,
            fitness_distance,
            map,
        },
        opts,
        laps.timings,
        matcher_timings,
    ))
}

/// The clouds as the network takes them, and what it takes to map the result back.
pub(crate) struct Prepared {
    /// Offsets subtracted from each cloud (its centroid, or the float32 precision offset).
    mu_s: [f64; 3],
    mu_t: [f64; 3],
    shifted: bool,
    /// The voxelised clouds (ICP and fitness run on them).
    full_s: Vec<Point3>,
    full_t: Vec<Point3>,
    /// The target's sample, in float64.
    sample_t: Vec<Point3>,
    /// The network's samples.
    src32: Vec<[f32; 3]>,
    tgt32: Vec<[f32; 3]>,
    source_counts: PointCounts,
    target_counts: PointCounts,
}

/// Stage 1, prepare: in float64, centring (or the precision offset), voxels, sampling; then the
/// checks the network needs (enough points, float32 range, distinct points).
pub(crate) fn prepare(
    source: &[Point3],
    target: &[Point3],
    opts: &RegisterOptions,
) -> Result<Prepared> {
    let zero = [0.0; 3];
    let (mu_s, mu_t) = if opts.center {
        (sampling::centroid(source), sampling::centroid(target))
    } else {
        let offset = precision_offset(source, target);
        (offset, offset)
    };
    let shifted = mu_s != zero || mu_t != zero;
    let centre = |pts: &[Point3], mu: [f64; 3]| -> Vec<Point3> {
        if mu != zero {
            pts.iter()
                .map(|p| [p[0] - mu[0], p[1] - mu[1], p[2] - mu[2]])
                .collect()
        } else {
            pts.to_vec()
        }
    };
    let (voxel, n) = (opts.voxel, opts.num_points);
    let s = downsample(centre(source, mu_s), source.len(), voxel, n, opts.seed)?;
    let t = downsample(
        centre(target, mu_t),
        target.len(),
        voxel,
        n,
        opts.seed.wrapping_add(1),
    )?;
    check_sample_size("source", &s.counts, source)?;
    check_sample_size("target", &t.counts, target)?;
    check_float32_range(&s.full, "source")?;
    check_float32_range(&t.full, "target")?;
    let src32 = to_f32(&s.sample);
    let tgt32 = to_f32(&t.sample);
    check_distinct_f32(&src32, "source")?;
    check_distinct_f32(&tgt32, "target")?;
    Ok(Prepared {
        mu_s,
        mu_t,
        shifted,
        full_s: s.full,
        full_t: t.full,
        sample_t: t.sample,
        src32,
        tgt32,
        source_counts: s.counts,
        target_counts: t.counts,
    })
}

/// Stage 2, infer: one kNN table per cloud, then the network (matcher, map, confidences).
fn infer(
    matcher: Matcher<'_>,
    p: &Prepared,
    map: MatchMap,
    opts: &RegisterOptions,
    laps: &mut Laps,
    matcher_timings: &mut Vec<(&'static str, f64)>,
) -> Result<NetworkOutput> {
    let table_s = neighbor_table(&p.src32, NUM_NEIGHBORS).map_err(rename("source"))?;
    let table_t = neighbor_table(&p.tgt32, NUM_NEIGHBORS).map_err(rename("target"))?;
    laps.lap("knn");
    matcher.run(
        &p.src32,
        &p.tgt32,
        (table_s, table_t),
        None,
        map,
        opts.precision,
        &mut |stage| laps.lap(stage),
        matcher_timings,
    )
}

/// The pose from the matches, and what the record reports of them.
struct Estimate {
    /// The source sample and its matches, in float64.
    src_net: Vec<Point3>,
    matched: Vec<Point3>,
    matched_indices: Option<Vec<u32>>,
    weights_raw: Vec<f32>,
    /// The weights after top-N and φ, L1-normalised.
    normalized: Vec<f64>,
    mass: f64,
    num_kept: usize,
    /// The weighted Procrustes pose (none when no weight survived).
    network_pose: Option<Isometry3<f64>>,
    /// That pose, or the safeguard's.
    pose: Isometry3<f64>,
    safeguard_fired: bool,
    planar_warning: bool,
    ransac_distance: f64,
}

/// Stage 3, estimate: top-N and φ, the weighted Procrustes, and the safeguard's RANSAC when the
/// confidence mass is below its threshold.
fn estimate(
    p: &Prepared,
    network: NetworkOutput,
    opts: &RegisterOptions,
    laps: &mut Laps,
) -> Result<Estimate> {
    let NetworkOutput {
        matched: matched32,
        weights: weights_raw,
        argmax: matched_indices,
    } = network;
    let matched = to_f64(&matched32);
    let src_net = to_f64(&p.src32);
    let raw64: Vec<f64> = weights_raw.iter().map(|&w| w as f64).collect();
    let FilteredWeights {
        normalized,
        mass,
        num_kept,
        ..
    } = filter_weights(
        &raw64,
        &WeightFilter {
            top_n: opts.top_n,
            threshold: opts.threshold,
        },
    );
    let fit = if num_kept == 0 {
        None
    } else {
        Some(weighted_procrustes(&src_net, &matched, &normalized)?)
    };
    laps.lap("procrustes");

    let ransac_distance = 2.0
        * opts
            .voxel
            .unwrap_or_else(|| 0.025 * sampling::bounding_extent(&p.sample_t));
    let safeguard_fired = match (opts.safeguard, &fit) {
        (_, None) => {
            if opts.safeguard.is_none() {
                return Err(PcamError::NoConfidentMatches {
                    threshold: opts.threshold.map(|v| v as f32),
                    top_n: opts.top_n,
                });
            }
            true
        }
        (Some(w), Some(_)) => mass < w,
        (None, Some(_)) => false,
    };
    let planar_warning = fit.as_ref().is_some_and(|f| f.planar);
    let network_pose = fit.as_ref().map(|f| f.isometry());
    let pose = if safeguard_fired {
        let r = refine::ransac_correspondences(
            &src_net,
            &matched,
            &RansacOptions {
                max_distance: ransac_distance,
                seed: opts.seed,
                ..RansacOptions::default()
            },
        )?;
        laps.lap("safeguard");
        r.target_from_source
    } else {
        network_pose.expect("fit exists when the safeguard did not fire")
    };
    Ok(Estimate {
        src_net,
        matched,
        matched_indices,
        weights_raw,
        normalized,
        mass,
        num_kept,
        network_pose,
        pose,
        safeguard_fired,
        planar_warning,
        ransac_distance,
    })
}

/// Stage 4, refine: DGR's optimisation on the weighted pairs (skipped when the safeguard fired)
/// or ICP between the voxelised clouds.
fn refine_estimate(
    p: &Prepared,
    e: &Estimate,
    opts: &RegisterOptions,
    laps: &mut Laps,
) -> Result<Isometry3<f64>> {
    let mut pose = e.pose;
    match opts.refinement {
        Refinement::None => {}
        Refinement::Opt => {
            if !e.safeguard_fired {
                let voxel = opts.voxel.unwrap_or(e.ransac_distance / 2.0);
                pose = refine::dgr_optimize(
                    &e.src_net,
                    &e.matched,
                    &e.normalized,
                    &pose,
                    voxel,
                    &DgrOptions::default(),
                )?;
                laps.lap("opt");
            }
        }
        Refinement::Icp {
            method,
            max_distance,
        } => {
            let r = refine::icp(
                &p.full_s,
                &p.full_t,
                &pose,
                &IcpOptions {
                    max_distance,
                    method,
                    ..IcpOptions::default()
                },
            )?;
            pose = r.target_from_source;
            laps.lap("icp");
        }
    }
    Ok(pose)
}

/// Stage 5, evaluate: Open3D's fitness and inlier RMSE between the voxelised clouds, at the
/// explicit distance, else the ICP distance, else 2·voxel, else 1 % of the target's extent.
fn evaluate(
    p: &Prepared,
    pose: &Isometry3<f64>,
    opts: &RegisterOptions,
) -> Result<(crate::metrics::RegistrationQuality, f64)> {
    let fitness_distance = opts
        .fitness_distance
        .or(match opts.refinement {
            Refinement::Icp { max_distance, .. } => Some(max_distance),
            _ => None,
        })
        .or(opts.voxel.map(|v| 2.0 * v))
        .unwrap_or_else(|| 0.01 * sampling::bounding_extent(&p.full_t));
    let quality = evaluate_registration(&p.full_s, &p.full_t, pose, fitness_distance)?;
    Ok((quality, fitness_distance))
}

/// The final pose and how it fits.
struct Evaluated {
    pose: Isometry3<f64>,
    quality: crate::metrics::RegistrationQuality,
    fitness_distance: f64,
    map: MatchMap,
}

/// The result in the input frames: p_t = R (p_s − μ_s) + t + μ_t.
fn finish(
    p: Prepared,
    e: Estimate,
    Evaluated {
        pose,
        quality,
        fitness_distance,
        map,
    }: Evaluated,
    opts: &RegisterOptions,
    timings: Vec<(&'static str, f64)>,
    matcher_timings: Vec<(&'static str, f64)>,
) -> Registration {
    let (mu_s, mu_t) = (p.mu_s, p.mu_t);
    let uncentre = |iso: &Isometry3<f64>| -> Isometry3<f64> {
        if !p.shifted {
            return *iso;
        }
        let t = iso.translation.vector + Vector3::from(mu_t) - iso.rotation * Vector3::from(mu_s);
        Isometry3::from_parts(Translation3::from(t), iso.rotation)
    };
    let shift = |pts: &[Point3], mu: [f64; 3]| -> Vec<Point3> {
        pts.iter()
            .map(|p| [p[0] + mu[0], p[1] + mu[1], p[2] + mu[2]])
            .collect()
    };
    let target_from_source = uncentre(&pose);
    let network_target_from_source = e
        .network_pose
        .map(|p| uncentre(&p))
        .unwrap_or(target_from_source);
    Registration {
        free_space_violation: None,
        target_from_source,
        network_target_from_source,
        source_points: shift(&e.src_net, mu_s),
        matched_points: shift(&e.matched, mu_t),
        matched_indices: e.matched_indices,
        target_points: shift(&p.sample_t, mu_t),
        weights_raw: e.weights_raw,
        weights: e.normalized,
        confidence_mass: e.mass,
        num_confident: e.num_kept,
        map,
        safeguard_fired: e.safeguard_fired,
        refinement: opts.refinement,
        planar_warning: e.planar_warning,
        source_counts: p.source_counts,
        target_counts: p.target_counts,
        fitness: quality.fitness,
        inlier_rmse: quality.inlier_rmse,
        fitness_distance,
        timings,
        matcher_timings,
        search: None,
        reliability: None,
        fine: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn helix(n: usize, at: [f64; 3]) -> Vec<Point3> {
        (0..n)
            .map(|i| {
                let a = i as f64 * 0.3;
                [at[0] + a.cos(), at[1] + a.sin(), at[2] + 0.05 * i as f64]
            })
            .collect()
    }

    #[test]
    fn prepare_centres_or_moves_far_clouds_near_the_origin() {
        let opts = RegisterOptions {
            num_points: 64,
            ..RegisterOptions::default()
        };
        // Near the origin nothing moves.
        let near = prepare(&helix(100, [0.0; 3]), &helix(90, [0.5, 0.0, 0.0]), &opts).unwrap();
        assert!(!near.shifted && near.mu_s == [0.0; 3]);
        assert_eq!((near.src32.len(), near.tgt32.len()), (64, 64));
        assert_eq!(near.target_counts.input, 90);
        // Far from it, one common offset for both clouds (a multiple of a power of two).
        let far = prepare(&helix(100, [1e7; 3]), &helix(90, [1e7; 3]), &opts).unwrap();
        assert!(far.shifted && far.mu_s == far.mu_t);
        assert!(far.full_s.iter().all(|p| p.iter().all(|v| v.abs() < 100.0)));
        // Centring: each cloud on its own mean.
        let centred = RegisterOptions {
            center: true,
            ..opts.clone()
        };
        let c = prepare(&helix(100, [3.0; 3]), &helix(90, [1.0; 3]), &centred).unwrap();
        assert!(c.shifted && c.mu_s != c.mu_t);
        let mean_x: f64 = c.full_s.iter().map(|p| p[0]).sum::<f64>() / c.full_s.len() as f64;
        assert!(mean_x.abs() < 1e-9, "{mean_x}");
        // Too few points for the network's neighbourhood.
        let few = RegisterOptions {
            num_points: 0,
            ..opts
        };
        assert!(matches!(
            prepare(&helix(20, [0.0; 3]), &helix(90, [0.0; 3]), &few),
            Err(PcamError::TooFewPoints {
                which: "source",
                ..
            })
        ));
    }
}
