//! The registration pipeline: preprocessing, network, weighted Procrustes, safeguard and
//! refinement, as named stages. [`Model::register`] is the one public entry point.

use crate::Point3;
use crate::attention::MatchMap;
use crate::convention::{InputConvention, Units};
use crate::error::{PcamError, Result};
use crate::fkaconv::Neighborhood;
use crate::gemm::Precision;
use crate::knn::{NUM_NEIGHBORS, NeighborTable, neighbor_table};
use crate::metrics::evaluate_registration;
use crate::network::{Network, NetworkOutput};
use crate::procrustes::{FilteredWeights, WeightFilter, filter_weights, weighted_procrustes};
use crate::refine::{self, DgrOptions, IcpMethod, IcpOptions, RansacOptions};
use crate::sampling;
use crate::search::{Reliability, RotationSearch, SearchReport};
use crate::weights::Weights;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use std::path::Path;
use std::time::Instant;

/// Refinement after the network's pose.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub enum Refinement {
    /// No refinement: the network's pose as is.
    #[default]
    None,
    /// ICP between the (voxelised) full clouds.
    Icp {
        /// Point-to-point or point-to-plane.
        method: IcpMethod,
        /// Maximum correspondence distance, input units.
        max_distance: f64,
    },
    /// DGR's robust pose optimisation on the weighted pairs (spec §12.6).
    Opt,
}

/// Options of [`Model::register`]; the defaults are those of the released 3DMatch soft config
/// without voxelisation (spec §13).
#[derive(Clone, Debug)]
pub struct RegisterOptions {
    /// Soft or sparse map; `None` uses the model's own (from its metadata, soft otherwise).
    pub map: Option<MatchMap>,
    /// The confidence threshold φ (strict).
    pub threshold: Option<f64>,
    /// Keep only the `top_n` most confident pairs.
    pub top_n: Option<usize>,
    /// Voxel size for downsampling (one point kept per voxel), before sampling.
    pub voxel: Option<f64>,
    /// Random sample size after voxelisation; 0 keeps every point.
    pub num_points: usize,
    /// Centre each cloud on its own mean first (3DMatch test protocol), undone on the result.
    pub center: bool,
    /// Seed of the random sampling and of RANSAC.
    pub seed: u64,
    /// Refinement after the network's pose.
    pub refinement: Refinement,
    /// Fall back to RANSAC on the matched pairs when the confidence mass Σw (thresholded, before
    /// normalisation) is below this value.
    pub safeguard: Option<f64>,
    /// Distance for the reported fitness / inlier RMSE; default: ICP distance, else 2·voxel,
    /// else 1 % of the target's bounding-box diagonal.
    pub fitness_distance: Option<f64>,
    /// Refuse clouds larger than this before voxelisation (memory guard).
    pub max_input_points: usize,
    /// `Metric`: sizes in the input's units (the exact PCAM path). `ScaleFree`: the model's
    /// scale-free convention ([`crate::convention`]), `voxel` a fraction of the robust radius.
    pub units: Units,
    /// Rotation hypotheses; `Auto` resolves against the model's trained range.
    pub rotation_search: RotationSearch,
    /// Arithmetic of the network's large products ([`Precision::Bf16`] needs AMX or
    /// AVX512-BF16).
    pub precision: Precision,
    /// After the search's ICP, the fine stage (`refine::fine`, [`crate::search::FineReport`]): ICP on the input
    /// clouds down to their own point spacing, and the pose's uncertainty. The search path only.
    pub fine: bool,
}

impl RegisterOptions {
    /// Check every option's domain (also done by [`Model::register`]).
    pub fn validate(&self) -> Result<()> {
        validate_options(self)
    }
}

impl Default for RegisterOptions {
    fn default() -> Self {
        RegisterOptions {
            map: None,
            threshold: None,
            top_n: None,
            voxel: None,
            num_points: crate::options::DEFAULT_NUM_POINTS,
            center: false,
            seed: 0,
            refinement: Refinement::None,
            safeguard: None,
            fitness_distance: None,
            max_input_points: 50_000_000,
            units: Units::Metric,
            rotation_search: RotationSearch::None,
            precision: Precision::F32,
            fine: false,
        }
    }
}

/// The ICP correspondence distance used when none is given, and the rule that gave it: 2·voxel
/// with a voxel size, else 2 % of the target's bounding-box diagonal. Shared by the CLI and the
/// Python bindings so that both record the same rule.
pub fn default_icp_distance(voxel: Option<f64>, target: &[Point3]) -> (f64, &'static str) {
    match voxel {
        Some(v) => (2.0 * v, "2·voxel"),
        None => (
            0.02 * sampling::bounding_extent(target),
            "2 % of the target's bounding-box diagonal",
        ),
    }
}

/// Point counts after each preprocessing step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct PointCounts {
    /// Points read from the input.
    pub input: usize,
    /// Points left after voxelisation.
    pub voxelized: usize,
    /// Points sampled for the network.
    pub sampled: usize,
}

/// The result of one registration.
#[derive(Clone, Debug)]
pub struct Registration {
    /// The rigid motion mapping source coordinates into the target frame: `p_tgt = R p_src + t`.
    pub target_from_source: Isometry3<f64>,
    /// The pose from the weighted Procrustes alone, before safeguard and refinement.
    pub network_target_from_source: Isometry3<f64>,
    /// The sampled source points that went through the network (input frame).
    pub source_points: Vec<Point3>,
    /// Their matched target points `m_Q(p_i)` (input frame of the target).
    pub matched_points: Vec<Point3>,
    /// For the sparse map, the index of each match among [`Registration::target_points`].
    pub matched_indices: Option<Vec<u32>>,
    /// The sampled target points that went through the network (input frame).
    pub target_points: Vec<Point3>,
    /// Raw confidences `w_P` (sigmoid outputs).
    pub weights_raw: Vec<f32>,
    /// Confidences after top-N, φ and L1 normalisation: the weights of the Procrustes fit.
    pub weights: Vec<f64>,
    /// Σ of the thresholded confidences before normalisation.
    pub confidence_mass: f64,
    /// Number of pairs kept by top-N and φ.
    pub num_confident: usize,
    /// The map that was used (soft or sparse).
    pub map: MatchMap,
    /// Whether the safeguard fired (the confidence mass fell below its threshold).
    pub safeguard_fired: bool,
    /// The refinement that was asked for.
    pub refinement: Refinement,
    /// The weighted points are (nearly) planar: the rotation is less well determined.
    pub planar_warning: bool,
    /// Point counts of the source cloud.
    pub source_counts: PointCounts,
    /// Point counts of the target cloud.
    pub target_counts: PointCounts,
    /// Open3D-style fitness and inlier RMSE between the (voxelised) clouds at `fitness_distance`.
    pub fitness: f64,
    /// Inlier RMSE at `fitness_distance`, input units.
    pub inlier_rmse: f64,
    /// Distance of `fitness` and `inlier_rmse`, input units.
    pub fitness_distance: f64,
    /// Seconds per stage, in pipeline order.
    pub timings: Vec<(&'static str, f64)>,
    /// The native matcher stage in detail, seconds: `encoder N` (FKAConv blocks of both clouds)
    /// and `attention N` (cross-attention and feature exchange) for each of the six encoders.
    /// Empty with the ONNX backend and the rotation search.
    pub matcher_timings: Vec<(&'static str, f64)>,
    /// The rotation search and convention applied (`None` on the exact PCAM path).
    pub search: Option<SearchReport>,
    /// Whether the pose can be trusted (`None`: not assessed, the exact PCAM path).
    pub reliability: Option<Reliability>,
    /// The fine stage at the input's resolution (`None`: not run).
    pub fine: Option<crate::search::FineReport>,
}

impl Registration {
    /// `target_from_source` as a row-major 4×4 matrix.
    pub fn matrix(&self) -> [[f64; 4]; 4] {
        isometry_matrix(&self.target_from_source)
    }
}

/// Row-major 4×4 matrix of an isometry.
pub fn isometry_matrix(t: &Isometry3<f64>) -> [[f64; 4]; 4] {
    let m = t.to_homogeneous();
    let mut out = [[0.0; 4]; 4];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = m[(i, j)];
        }
    }
    out
}

/// Which implementation runs the network (matcher, map, confidences). Everything around it
/// (preprocessing, kNN, Procrustes, safeguard, refinement, fitness) is the same for both.
#[derive(Clone, Debug, Default)]
pub enum Backend {
    /// pcam's own engine.
    #[default]
    Native,
    /// An ONNX graph exported from the same weights, run by ONNX Runtime (feature `onnx`).
    #[cfg(feature = "onnx")]
    Onnx(std::sync::Arc<crate::onnx::OnnxNetwork>),
}

impl Backend {
    /// The backend's name: `native` or `onnx`.
    pub fn name(&self) -> &'static str {
        match self {
            Backend::Native => "native",
            #[cfg(feature = "onnx")]
            Backend::Onnx(_) => "onnx",
        }
    }
}

/// A loaded PCAM model.
#[derive(Clone, Debug)]
pub struct Model {
    network: Network,
    backend: Backend,
    /// Name from the file's metadata, or the file name.
    pub name: String,
    /// The map the model was trained for (metadata `pcam_map`), soft by default.
    pub default_map: MatchMap,
    /// The safetensors file's metadata.
    pub metadata: std::collections::HashMap<String, String>,
}

impl Model {
    /// A model from loaded weights (name and map from their metadata).
    pub fn from_weights(weights: &Weights) -> Self {
        let default_map = weights
            .metadata
            .get("pcam_map")
            .and_then(|m| m.parse().ok())
            .unwrap_or_default();
        let name = weights
            .metadata
            .get("pcam_name")
            .cloned()
            .unwrap_or_else(|| weights.source_name.clone());
        Model {
            network: Network::from_weights(weights),
            backend: Backend::Native,
            name,
            default_map,
            metadata: weights.metadata.clone(),
        }
    }

    /// Load a safetensors file in the released state_dict layout.
    pub fn load(path: &Path) -> Result<Self> {
        Ok(Self::from_weights(&Weights::from_file(path)?))
    }

    /// Load safetensors bytes (e.g. an embedded model).
    pub fn from_bytes(bytes: &[u8], source_name: &str) -> Result<Self> {
        Ok(Self::from_weights(&Weights::from_bytes(
            bytes,
            source_name,
        )?))
    }

    /// The input convention of the model file (`pcam_convention`), if it carries one.
    pub fn convention(&self) -> Result<Option<InputConvention>> {
        self.metadata
            .get(crate::convention::METADATA_KEY)
            .map(|text| InputConvention::from_json(text))
            .transpose()
    }

    /// The native network.
    pub fn network(&self) -> &Network {
        &self.network
    }

    /// This model with its network run by `backend`.
    pub fn with_backend(mut self, backend: Backend) -> Self {
        self.backend = backend;
        self
    }

    /// The implementation that runs the network.
    pub fn backend(&self) -> &Backend {
        &self.backend
    }

    /// Matched points, raw confidences and (sparse) matched indices, timed per stage (`lap`) and,
    /// natively, per encoder and attention (`matcher_timings`).
    #[allow(clippy::too_many_arguments)]
    fn run_network(
        &self,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        tables: (NeighborTable, NeighborTable),
        nb_target: Option<&Neighborhood>,
        map: MatchMap,
        precision: Precision,
        lap: &mut dyn FnMut(&'static str),
        matcher_timings: &mut Vec<(&'static str, f64)>,
    ) -> Result<NetworkOutput> {
        match &self.backend {
            Backend::Native => {
                let nb_s = Neighborhood::new(source, tables.0)?;
                let own_nb_t;
                let nb_t = match nb_target {
                    Some(nb) => nb,
                    None => {
                        own_nb_t = Neighborhood::new(target, tables.1)?;
                        &own_nb_t
                    }
                };
                let mut clock = Instant::now();
                let combined = self.network.match_features_timed(
                    source,
                    target,
                    &nb_s,
                    nb_t,
                    None,
                    precision,
                    &mut |stage| {
                        matcher_timings.push((stage, clock.elapsed().as_secs_f64()));
                        clock = Instant::now();
                    },
                );
                lap("matcher");
                let (matched, argmax) = combined.matches_with(target, map, precision);
                drop(combined);
                lap("map");
                let weights = self
                    .network
                    .confidence_with(source, &matched, &nb_s, precision);
                lap("confidence");
                Ok(NetworkOutput {
                    matched,
                    weights,
                    argmax,
                })
            }
            #[cfg(feature = "onnx")]
            Backend::Onnx(session) => {
                let out = session.run(source, target, &tables.0, &tables.1, map)?;
                lap("onnx");
                Ok(out)
            }
        }
    }

    /// The network on prepared float32 clouds with their tables (one rotation hypothesis);
    /// `nb_target`: the target's neighbourhood when several passes share it (native backend).
    pub(crate) fn run_network_plain(
        &self,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        tables: (&NeighborTable, &NeighborTable),
        nb_target: Option<&Neighborhood>,
        map: MatchMap,
        precision: Precision,
    ) -> Result<NetworkOutput> {
        self.run_network(
            source,
            target,
            (tables.0.clone(), tables.1.clone()),
            nb_target,
            map,
            precision,
            &mut |_| {},
            &mut Vec::new(),
        )
    }

    /// The network on prepared clouds (float32, at least 32 points each): kNN tables, matcher,
    /// map and confidences.
    pub fn infer(
        &self,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        map: MatchMap,
    ) -> Result<NetworkOutput> {
        check_cloud(source, "source")?;
        check_cloud(target, "target")?;
        let table_s = neighbor_table(source, NUM_NEIGHBORS).map_err(rename("source"))?;
        let table_t = neighbor_table(target, NUM_NEIGHBORS).map_err(rename("target"))?;
        self.run_network(
            source,
            target,
            (table_s, table_t),
            None,
            map,
            Precision::F32,
            &mut |_| {},
            &mut Vec::new(),
        )
    }

    /// Register `source` onto `target`. With a rotation search or scale-free units this is the
    /// search pipeline of [`crate::search`]; otherwise the exact PCAM path, in five stages:
    /// `prepare` (centring, voxels, samples), infer (kNN tables and the network), `estimate`
    /// (φ / top-N, weighted Procrustes, safeguard), `refine_estimate` (DGR or ICP) and
    /// `evaluate` (fitness), then `finish` maps the result back to the input frames.
    pub fn register(
        &self,
        source: &[Point3],
        target: &[Point3],
        opts: &RegisterOptions,
    ) -> Result<Registration> {
        // The clouds first: settings derived from degenerate clouds (a spacing of 0 from
        // identical points) would otherwise be reported as a bad option the user never set.
        check_input(source, "source", opts.max_input_points)?;
        check_input(target, "target", opts.max_input_points)?;
        validate_options(opts)?;
        let max_rotation = self.convention()?.map(|c| c.max_rotation_deg);
        let search = opts.rotation_search.resolve(max_rotation);
        if search != RotationSearch::None || opts.units == Units::ScaleFree {
            return self.register_search(source, target, opts, search);
        }
        let mut laps = Laps::new();
        let prepared = prepare(source, target, opts)?;
        laps.lap("preprocess");
        let map = opts.map.unwrap_or(self.default_map);
        let mut matcher_timings = Vec::new();
        let network = self.infer_prepared(
            &prepared,
            map,
            opts.precision,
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
            pose,
            quality,
            fitness_distance,
            map,
            opts,
            laps.timings,
            matcher_timings,
        ))
    }

    /// Stage 2, infer: one kNN table per cloud, then the network (matcher, map, confidences).
    fn infer_prepared(
        &self,
        p: &Prepared,
        map: MatchMap,
        precision: Precision,
        laps: &mut Laps,
        matcher_timings: &mut Vec<(&'static str, f64)>,
    ) -> Result<NetworkOutput> {
        let table_s = neighbor_table(&p.src32, NUM_NEIGHBORS).map_err(rename("source"))?;
        let table_t = neighbor_table(&p.tgt32, NUM_NEIGHBORS).map_err(rename("target"))?;
        laps.lap("knn");
        self.run_network(
            &p.src32,
            &p.tgt32,
            (table_s, table_t),
            None,
            map,
            precision,
            &mut |stage| laps.lap(stage),
            matcher_timings,
        )
    }
}

/// Wall time per stage.
struct Laps {
    clock: Instant,
    timings: Vec<(&'static str, f64)>,
}

impl Laps {
    fn new() -> Self {
        Laps {
            clock: Instant::now(),
            timings: Vec::new(),
        }
    }

    fn lap(&mut self, name: &'static str) {
        self.timings
            .push((name, self.clock.elapsed().as_secs_f64()));
        self.clock = Instant::now();
    }
}

/// The clouds as the network takes them, and what it takes to map the result back.
struct Prepared {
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
fn prepare(source: &[Point3], target: &[Point3], opts: &RegisterOptions) -> Result<Prepared> {
    let zero = [0.0; 3];
    let (mu_s, mu_t) = if opts.center {
        (sampling::centroid(source), sampling::centroid(target))
    } else {
        let offset = precision_offset(source, target);
        (offset, offset)
    };
    let shifted = mu_s != zero || mu_t != zero;
    let prep = |pts: &[Point3],
                mu: [f64; 3],
                seed: u64|
     -> Result<(Vec<Point3>, Vec<Point3>, PointCounts)> {
        let centred: Vec<Point3> = if mu != zero {
            pts.iter()
                .map(|p| [p[0] - mu[0], p[1] - mu[1], p[2] - mu[2]])
                .collect()
        } else {
            pts.to_vec()
        };
        let voxelized = match opts.voxel {
            Some(v) => sampling::voxel_downsample(&centred, v)?,
            None => centred,
        };
        let sampled = sampling::random_sample(&voxelized, opts.num_points, seed);
        let counts = PointCounts {
            input: pts.len(),
            voxelized: voxelized.len(),
            sampled: sampled.len(),
        };
        Ok((voxelized, sampled, counts))
    };
    let (full_s, sample_s, source_counts) = prep(source, mu_s, opts.seed)?;
    let (full_t, sample_t, target_counts) = prep(target, mu_t, opts.seed.wrapping_add(1))?;
    check_sample_size("source", &source_counts)?;
    check_sample_size("target", &target_counts)?;
    check_float32_range(&full_s, "source")?;
    check_float32_range(&full_t, "target")?;
    let src32: Vec<[f32; 3]> = sample_s.iter().map(|p| p.map(|v| v as f32)).collect();
    let tgt32: Vec<[f32; 3]> = sample_t.iter().map(|p| p.map(|v| v as f32)).collect();
    check_distinct_f32(&src32, "source")?;
    check_distinct_f32(&tgt32, "target")?;
    Ok(Prepared {
        mu_s,
        mu_t,
        shifted,
        full_s,
        full_t,
        sample_t,
        src32,
        tgt32,
        source_counts,
        target_counts,
    })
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
    let matched: Vec<Point3> = matched32.iter().map(|p| p.map(|v| v as f64)).collect();
    let src_net: Vec<Point3> = p.src32.iter().map(|p| p.map(|v| v as f64)).collect();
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

/// The result in the input frames: p_t = R (p_s − μ_s) + t + μ_t.
#[allow(clippy::too_many_arguments)]
fn finish(
    p: Prepared,
    e: Estimate,
    pose: Isometry3<f64>,
    quality: crate::metrics::RegistrationQuality,
    fitness_distance: f64,
    map: MatchMap,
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

/// A sample smaller than the network's neighbourhood is an error, which names the voxel where it
/// is what removed the points (the count before it in `before_voxel`).
pub(crate) fn check_sample_size(which: &'static str, counts: &PointCounts) -> Result<()> {
    if counts.sampled >= NUM_NEIGHBORS {
        return Ok(());
    }
    Err(PcamError::TooFewPoints {
        which,
        num_points: counts.sampled,
        num_neighbors: NUM_NEIGHBORS,
        before_voxel: (counts.voxelized < NUM_NEIGHBORS && counts.input > counts.voxelized)
            .then_some(counts.input),
    })
}

fn rename(which: &'static str) -> impl Fn(PcamError) -> PcamError {
    move |e| match e {
        PcamError::TooFewPoints {
            num_points,
            num_neighbors,
            before_voxel,
            ..
        } => PcamError::TooFewPoints {
            which,
            num_points,
            num_neighbors,
            before_voxel,
        },
        other => other,
    }
}

fn validate_options(opts: &RegisterOptions) -> Result<()> {
    opts.precision.check_supported()?;
    if let Some(v) = opts.voxel
        && !(v > 0.0 && v.is_finite())
    {
        return Err(PcamError::InvalidOption {
            name: "voxel",
            reason: format!("must be a positive finite size, got {v}"),
        });
    }
    if let Some(t) = opts.threshold
        && !t.is_finite()
    {
        return Err(PcamError::InvalidOption {
            name: "threshold",
            reason: format!("must be finite, got {t}"),
        });
    }
    if opts.top_n == Some(0) {
        return Err(PcamError::InvalidOption {
            name: "top_n",
            reason: "must be at least 1".into(),
        });
    }
    if let Refinement::Icp { max_distance, .. } = opts.refinement
        && !(max_distance > 0.0 && max_distance.is_finite())
    {
        return Err(PcamError::InvalidOption {
            name: "icp_distance",
            reason: format!("must be a positive finite distance, got {max_distance}"),
        });
    }
    if let Some(d) = opts.fitness_distance
        && !(d > 0.0 && d.is_finite())
    {
        return Err(PcamError::InvalidOption {
            name: "fitness_distance",
            reason: format!("must be a positive finite distance, got {d}"),
        });
    }
    Ok(())
}

fn check_input(points: &[Point3], which: &'static str, limit: usize) -> Result<()> {
    if points.is_empty() {
        return Err(PcamError::EmptyCloud { which });
    }
    if points.len() > limit {
        return Err(PcamError::TooManyPoints {
            which,
            num_points: points.len(),
            limit,
        });
    }
    if let Some(index) = points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
        return Err(PcamError::NonFiniteCoordinate { which, index });
    }
    let first = points[0];
    if points.iter().all(|p| *p == first) {
        return Err(PcamError::DegenerateGeometry {
            reason: format!("every point of the {which} cloud is identical"),
        });
    }
    if is_collinear(points) {
        return Err(PcamError::DegenerateGeometry {
            reason: format!(
                "the points of the {which} cloud are collinear: the rotation about their line is undetermined"
            ),
        });
    }
    Ok(())
}

/// Relative size of the second principal variance below which a cloud counts as collinear (the
/// same tolerance as the rank test of the Procrustes fit).
const COLLINEAR_TOLERANCE: f64 = 1e-9;

/// True when the covariance of the points (float64, about their centroid, in units of the
/// bounding-box diagonal so that tiny and huge clouds neither underflow nor overflow) has rank
/// ≤ 1. A planar cloud (rank 2) is valid input: its registration carries the planar warning.
fn is_collinear(points: &[Point3]) -> bool {
    let c = sampling::centroid(points);
    let extent = sampling::bounding_extent(points);
    if !(extent > 0.0 && extent.is_finite()) {
        return false; // identical points or out of range: reported by the other checks
    }
    let mut cov = nalgebra::Matrix3::<f64>::zeros();
    for p in points {
        let d = Vector3::new(p[0] - c[0], p[1] - c[1], p[2] - c[2]) / extent;
        cov += d * d.transpose();
    }
    if cov.iter().any(|v| !v.is_finite()) {
        return false; // out of range: check_float32_range reports it with a clearer message
    }
    let mut eig: Vec<f64> = cov.symmetric_eigenvalues().iter().copied().collect();
    eig.sort_by(|a, b| b.total_cmp(a));
    eig[1] <= COLLINEAR_TOLERANCE * eig[0]
}

/// Clouds whose centroid lies farther from the origin than this many times their bounding-box
/// diagonal are moved near it (in float64) before anything is rounded to float32.
const FAR_FROM_ORIGIN: f64 = 100.0;

/// The common translation subtracted from both clouds (in float64, and added back to the result)
/// when they lie far from the origin relative to their size, e.g. georeferenced scans near 1e7:
/// float32 keeps only about 1 m of resolution there. It is zero for clouds near the origin (the
/// network sees the input frame unchanged), and otherwise the midpoint of the two centroids
/// rounded to a multiple of a power of two at least as large as the clouds, so that the same
/// clouds moved by such a multiple are seen by the network exactly where they were. Per-cloud
/// centring ([`RegisterOptions::center`]) replaces it when asked for.
fn precision_offset(source: &[Point3], target: &[Point3]) -> [f64; 3] {
    let (cs, ct) = (sampling::centroid(source), sampling::centroid(target));
    let mid: [f64; 3] = std::array::from_fn(|k| 0.5 * cs[k] + 0.5 * ct[k]);
    let extent = sampling::bounding_extent(source).max(sampling::bounding_extent(target));
    let distance = mid.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if !(extent > 0.0 && extent.is_finite() && distance > FAR_FROM_ORIGIN * extent) {
        return [0.0; 3];
    }
    let period = 2f64.powi(extent.log2().ceil() as i32);
    mid.map(|m| (m / period).round() * period)
}

/// Largest coordinate magnitude (after centring) that the float32 network accepts: its squared
/// distances and moments must stay far from float32 overflow.
const MAX_NETWORK_COORDINATE: f64 = 1e15;

fn check_float32_range(points: &[Point3], which: &'static str) -> Result<()> {
    if let Some(p) = points
        .iter()
        .find(|p| p.iter().any(|v| v.abs() > MAX_NETWORK_COORDINATE))
    {
        return Err(PcamError::DegenerateGeometry {
            reason: format!(
                "the {which} cloud spans coordinates up to {:e} (after centring), beyond the {MAX_NETWORK_COORDINATE:e} the float32 network accepts; rescale it",
                p.iter().fold(0.0f64, |m, v| m.max(v.abs()))
            ),
        });
    }
    Ok(())
}

/// Distinct float64 points can round to a single float32 point (extents near 1e-40).
fn check_distinct_f32(points: &[[f32; 3]], which: &'static str) -> Result<()> {
    if let Some(first) = points.first()
        && points.iter().all(|p| p == first)
    {
        return Err(PcamError::DegenerateGeometry {
            reason: format!(
                "every point of the {which} cloud is identical at float32 precision (the cloud is too small; rescale it)"
            ),
        });
    }
    Ok(())
}

fn check_cloud(points: &[[f32; 3]], which: &'static str) -> Result<()> {
    if points.is_empty() {
        return Err(PcamError::EmptyCloud { which });
    }
    if let Some(index) = points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
        return Err(PcamError::NonFiniteCoordinate { which, index });
    }
    if points.len() < NUM_NEIGHBORS {
        return Err(PcamError::TooFewPoints {
            which,
            num_points: points.len(),
            num_neighbors: NUM_NEIGHBORS,
            before_voxel: None,
        });
    }
    Ok(())
}

/// Convenience: an isometry from a rotation matrix and translation.
pub fn isometry_from_parts(
    rotation: &nalgebra::Matrix3<f64>,
    translation: &Vector3<f64>,
) -> Isometry3<f64> {
    let r = nalgebra::Rotation3::from_matrix_unchecked(*rotation);
    Isometry3::from_parts(
        Translation3::from(*translation),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}
