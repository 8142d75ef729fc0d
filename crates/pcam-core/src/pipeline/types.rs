//! The types every stage of the pipeline shares: the options of one registration, its result,
//! and the refinement as users name it and as the engine runs it.

use std::str::FromStr;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use super::rotations::RotationSearch;
use super::search::report::{FineReport, Reliability, SearchReport};
use crate::Point3;
use crate::attention::MatchMap;
use crate::error::{PcamError, Result, parse_named};
use crate::gemm::Precision;
use crate::refine::IcpMethod;
use crate::sampling;
use serde::{Deserialize, Serialize};

/// Units of the convention's sizes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Units {
    /// Sizes are fractions of the robust radius; the input's units do not matter.
    ScaleFree,
    /// Sizes are in the input's units (metres for the released 3DMatch and KITTI models).
    Metric,
}

impl Units {
    /// Both units, in the order of the help.
    pub const ALL: [Units; 2] = [Units::ScaleFree, Units::Metric];

    /// The name as written in the metadata: `scale-free` or `metric`.
    pub fn name(self) -> &'static str {
        match self {
            Units::ScaleFree => "scale-free",
            Units::Metric => "metric",
        }
    }

    /// What the sizes given to the network are, in a line (the command's help).
    pub fn description(self) -> &'static str {
        match self {
            Units::ScaleFree => {
                "normalised by the clouds' robust radius (the voxel size is then a fraction of it)"
            }
            Units::Metric => "the input's own units, as given",
        }
    }
}

impl FromStr for Units {
    type Err = PcamError;

    /// Case-insensitive; `scale_free` is accepted for `scale-free`.
    fn from_str(s: &str) -> Result<Self> {
        parse_named("units", "units", s, &Units::ALL, Units::name)
    }
}

/// The default sample size when neither a preset nor the model says.
pub const DEFAULT_NUM_POINTS: usize = 4096;

/// Refinement as users name it: `none`, `icp`, `icp-plane` or `opt`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum RefineMethod {
    /// No refinement: the network's pose as is.
    #[default]
    None,
    /// Point-to-point ICP.
    Icp,
    /// Point-to-plane ICP.
    IcpPlane,
    /// DGR's pose optimisation on the weighted pairs.
    Opt,
}

impl RefineMethod {
    /// Every method, in the order of the help.
    pub const ALL: [RefineMethod; 4] = [
        RefineMethod::None,
        RefineMethod::Icp,
        RefineMethod::IcpPlane,
        RefineMethod::Opt,
    ];

    /// The name users give: `none`, `icp`, `icp-plane` or `opt`.
    pub fn name(self) -> &'static str {
        match self {
            RefineMethod::None => "none",
            RefineMethod::Icp => "icp",
            RefineMethod::IcpPlane => "icp-plane",
            RefineMethod::Opt => "opt",
        }
    }

    /// What the method does, in a line (the command's help).
    pub fn description(self) -> &'static str {
        match self {
            RefineMethod::None => "the network's pose as is",
            RefineMethod::Icp => "point-to-point ICP between the voxelised full clouds",
            RefineMethod::IcpPlane => "point-to-plane ICP between the voxelised full clouds",
            RefineMethod::Opt => {
                "DGR's robust pose optimisation on the weighted matches (skipped when the safeguard fires)"
            }
        }
    }

    /// Whether this refinement runs ICP (point-to-point or point-to-plane).
    pub fn runs_icp(self) -> bool {
        matches!(self, RefineMethod::Icp | RefineMethod::IcpPlane)
    }
}

impl FromStr for RefineMethod {
    type Err = PcamError;

    /// Case-insensitive; `icp_plane` is accepted for `icp-plane`.
    fn from_str(s: &str) -> Result<Self> {
        parse_named(
            "refine",
            "method",
            s,
            &RefineMethod::ALL,
            RefineMethod::name,
        )
    }
}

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
    /// scale-free convention ([`super::convention`]), `voxel` a fraction of the robust radius.
    pub units: Units,
    /// Rotation hypotheses; `Auto` resolves against the model's trained range.
    pub rotation_search: RotationSearch,
    /// Arithmetic of the network's large products ([`Precision::Bf16`] needs AMX or
    /// AVX512-BF16).
    pub precision: Precision,
    /// After the search's ICP, the fine stage (`refine::fine`, [`FineReport`]): ICP on the input
    /// clouds down to their own point spacing, and the pose's uncertainty. The search path only.
    pub fine: bool,
    /// Each cloud's sensor sits at its origin: the verdict checks the pose against the free space
    /// each sensor saw ([`crate::geometry::visibility`]). The search path only.
    pub sensors_at_origin: bool,
    /// The pair registered the other way round too, and a pose the two directions disagree on
    /// flagged ([`crate::ReverseCheck`]). The search path only.
    pub reverse_check: bool,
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
            num_points: DEFAULT_NUM_POINTS,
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
            sensors_at_origin: false,
            reverse_check: false,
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
    pub fine: Option<FineReport>,
    /// The share of the points one sensor could judge that lie in the free space it saw, the
    /// larger of the two clouds' (`None`: not assessed: sensors not declared at the origins, or
    /// the exact PCAM path).
    pub free_space_violation: Option<f64>,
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Each setting's names, as the CLI offers them, parse back to the value they name.
    #[test]
    fn every_setting_name_parses_back() {
        for u in Units::ALL {
            assert_eq!(u.name().parse::<Units>().unwrap(), u);
            assert!(!u.description().is_empty());
        }
        for r in RefineMethod::ALL {
            assert_eq!(r.name().parse::<RefineMethod>().unwrap(), r);
            assert!(!r.description().is_empty());
        }
        for p in Precision::ALL {
            assert_eq!(p.name().parse::<Precision>().unwrap(), p);
            assert!(!p.description().is_empty());
        }
        for m in MatchMap::ALL {
            assert_eq!(m.name().parse::<MatchMap>().unwrap(), m);
            assert_eq!(m.to_string(), m.name());
            assert!(!m.description().is_empty());
        }
        assert!("furlongs".parse::<Units>().is_err());
        assert_eq!("Scale-Free".parse::<Units>().unwrap(), Units::ScaleFree);
        assert_eq!("scale_free".parse::<Units>().unwrap(), Units::ScaleFree);
        assert_eq!(
            " X ".parse::<RefineMethod>().unwrap_err().to_string(),
            "invalid option refine: unknown method 'X' (expected 'none', 'icp', 'icp-plane' or 'opt')"
        );
        assert_eq!(
            "f16".parse::<MatchMap>().unwrap_err().to_string(),
            "invalid option map: unknown map 'f16' (expected 'soft' or 'sparse')"
        );
    }
}
