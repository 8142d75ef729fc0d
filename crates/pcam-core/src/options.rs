//! The user-facing options of one registration, shared by every front end (the `pcam` command,
//! the Python package): validated here once, then turned into [`RegisterOptions`] against the
//! target cloud (the default ICP distance depends on it).

use std::str::FromStr;

use crate::Point3;
use crate::attention::MatchMap;
use crate::error::{PcamError, Result};
use crate::refine::IcpMethod;
use crate::register::{Refinement, RegisterOptions, default_icp_distance};

/// Refinement as users name it: `none`, `icp`, `icp-plane` or `opt`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum RefineMethod {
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
    pub fn name(self) -> &'static str {
        match self {
            RefineMethod::None => "none",
            RefineMethod::Icp => "icp",
            RefineMethod::IcpPlane => "icp-plane",
            RefineMethod::Opt => "opt",
        }
    }

    pub fn runs_icp(self) -> bool {
        matches!(self, RefineMethod::Icp | RefineMethod::IcpPlane)
    }
}

impl FromStr for RefineMethod {
    type Err = PcamError;

    /// Case-insensitive; `icp_plane` is accepted for `icp-plane`.
    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "none" => Ok(RefineMethod::None),
            "icp" => Ok(RefineMethod::Icp),
            "icp-plane" | "icp_plane" => Ok(RefineMethod::IcpPlane),
            "opt" => Ok(RefineMethod::Opt),
            other => Err(PcamError::InvalidOption {
                name: "refine",
                reason: format!(
                    "unknown method '{other}' (expected 'none', 'icp', 'icp-plane' or 'opt')"
                ),
            }),
        }
    }
}

/// The released configurations (spec §13), by the names of the authors' config files.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Preset {
    ThreeDMatchSoft,
    ThreeDMatchSoftFilter,
    ThreeDMatchSoftRefinement,
    ThreeDMatchSoftSafeguard,
    ThreeDMatchSparse,
    ThreeDMatchSparseFilter,
    ThreeDMatchSparseRefinement,
    ThreeDMatchSparseSafeguard,
    KittiSoft,
    KittiSparse,
    KittiSoftIcp,
    KittiSparseIcp,
    ModelnetSoft,
    ModelnetSparse,
}

/// What a preset sets; `None` (and `center: false`) leaves the front end's default.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PresetValues {
    pub map: Option<MatchMap>,
    pub threshold: Option<f64>,
    pub voxel: Option<f64>,
    pub num_points: Option<usize>,
    pub center: bool,
    pub refine: Option<RefineMethod>,
    pub icp_distance: Option<f64>,
    pub safeguard: Option<f64>,
}

impl Preset {
    pub const ALL: [Preset; 14] = [
        Preset::ThreeDMatchSoft,
        Preset::ThreeDMatchSoftFilter,
        Preset::ThreeDMatchSoftRefinement,
        Preset::ThreeDMatchSoftSafeguard,
        Preset::ThreeDMatchSparse,
        Preset::ThreeDMatchSparseFilter,
        Preset::ThreeDMatchSparseRefinement,
        Preset::ThreeDMatchSparseSafeguard,
        Preset::KittiSoft,
        Preset::KittiSparse,
        Preset::KittiSoftIcp,
        Preset::KittiSparseIcp,
        Preset::ModelnetSoft,
        Preset::ModelnetSparse,
    ];

    pub fn name(self) -> &'static str {
        use Preset::*;
        match self {
            ThreeDMatchSoft => "3dmatch-soft",
            ThreeDMatchSoftFilter => "3dmatch-soft-filter",
            ThreeDMatchSoftRefinement => "3dmatch-soft-refinement",
            ThreeDMatchSoftSafeguard => "3dmatch-soft-safeguard",
            ThreeDMatchSparse => "3dmatch-sparse",
            ThreeDMatchSparseFilter => "3dmatch-sparse-filter",
            ThreeDMatchSparseRefinement => "3dmatch-sparse-refinement",
            ThreeDMatchSparseSafeguard => "3dmatch-sparse-safeguard",
            KittiSoft => "kitti-soft",
            KittiSparse => "kitti-sparse",
            KittiSoftIcp => "kitti-soft-icp",
            KittiSparseIcp => "kitti-sparse-icp",
            ModelnetSoft => "modelnet-soft",
            ModelnetSparse => "modelnet-sparse",
        }
    }

    /// One line for help texts.
    pub fn description(self) -> &'static str {
        use Preset::*;
        match self {
            ThreeDMatchSoft => "3DMatch: 4096 points, voxel 0.05, soft map, centring",
            ThreeDMatchSoftFilter => "3dmatch-soft + φ 0.6",
            ThreeDMatchSoftRefinement => "3dmatch-soft + φ 0.6, opt",
            ThreeDMatchSoftSafeguard => "3dmatch-soft + φ 0.6, opt, safeguard 930",
            ThreeDMatchSparse => "3DMatch: 4096 points, voxel 0.05, sparse map, centring",
            ThreeDMatchSparseFilter => "3dmatch-sparse + φ 0.5",
            ThreeDMatchSparseRefinement => "3dmatch-sparse + φ 0.5, opt",
            ThreeDMatchSparseSafeguard => "3dmatch-sparse + φ 0.5, opt, safeguard 930",
            KittiSoft => "KITTI: 2048 points, voxel 0.3, soft map",
            KittiSparse => "KITTI: 2048 points, voxel 0.3, sparse map",
            KittiSoftIcp => "kitti-soft + point-to-point ICP at 0.6",
            KittiSparseIcp => "kitti-sparse + point-to-point ICP at 0.6",
            ModelnetSoft => "ModelNet40 crops: all points, soft map",
            ModelnetSparse => "ModelNet40 crops: all points, sparse map",
        }
    }

    pub fn values(self) -> PresetValues {
        use MatchMap::{Soft, Sparse};
        use Preset::*;
        let threedmatch =
            |map: MatchMap, threshold: Option<f64>, opt: bool, safeguard: Option<f64>| {
                PresetValues {
                    map: Some(map),
                    threshold,
                    voxel: Some(0.05),
                    num_points: Some(4096),
                    center: true,
                    refine: opt.then_some(RefineMethod::Opt),
                    icp_distance: None,
                    safeguard,
                }
            };
        let kitti = |map: MatchMap, icp: bool| PresetValues {
            map: Some(map),
            voxel: Some(0.3),
            num_points: Some(2048),
            refine: icp.then_some(RefineMethod::Icp),
            icp_distance: icp.then_some(0.6),
            ..PresetValues::default()
        };
        let modelnet = |map: MatchMap| PresetValues {
            map: Some(map),
            num_points: Some(0),
            ..PresetValues::default()
        };
        match self {
            ThreeDMatchSoft => threedmatch(Soft, None, false, None),
            ThreeDMatchSoftFilter => threedmatch(Soft, Some(0.6), false, None),
            ThreeDMatchSoftRefinement => threedmatch(Soft, Some(0.6), true, None),
            ThreeDMatchSoftSafeguard => threedmatch(Soft, Some(0.6), true, Some(930.0)),
            ThreeDMatchSparse => threedmatch(Sparse, None, false, None),
            ThreeDMatchSparseFilter => threedmatch(Sparse, Some(0.5), false, None),
            ThreeDMatchSparseRefinement => threedmatch(Sparse, Some(0.5), true, None),
            ThreeDMatchSparseSafeguard => threedmatch(Sparse, Some(0.5), true, Some(930.0)),
            KittiSoft => kitti(Soft, false),
            KittiSparse => kitti(Sparse, false),
            KittiSoftIcp => kitti(Soft, true),
            KittiSparseIcp => kitti(Sparse, true),
            ModelnetSoft => modelnet(Soft),
            ModelnetSparse => modelnet(Sparse),
        }
    }
}

impl FromStr for Preset {
    type Err = PcamError;

    fn from_str(s: &str) -> Result<Self> {
        let key = s.trim().to_ascii_lowercase();
        Preset::ALL
            .into_iter()
            .find(|p| p.name() == key)
            .ok_or_else(|| PcamError::InvalidOption {
                name: "config",
                reason: format!(
                    "unknown configuration '{}' (expected one of: {})",
                    s.trim(),
                    Preset::ALL.map(Preset::name).join(", ")
                ),
            })
    }
}

/// The options of one registration as a user gives them (before the ICP distance is resolved).
/// Option names in errors are these field names.
#[derive(Clone, Debug, PartialEq)]
pub struct PipelineSettings {
    /// Soft or sparse map; `None`: the model's own.
    pub map: Option<MatchMap>,
    pub threshold: Option<f64>,
    pub top_n: Option<usize>,
    pub voxel: Option<f64>,
    /// Random sample size after voxelisation; 0 keeps every point.
    pub num_points: usize,
    pub center: bool,
    pub refine: RefineMethod,
    /// ICP's maximum correspondence distance; `None`: [`default_icp_distance`].
    pub icp_distance: Option<f64>,
    pub fitness_distance: Option<f64>,
    pub safeguard: Option<f64>,
    pub seed: u64,
    /// Memory guard: the largest cloud accepted.
    pub max_points: usize,
}

impl Default for PipelineSettings {
    fn default() -> Self {
        let d = RegisterOptions::default();
        PipelineSettings {
            map: d.map,
            threshold: d.threshold,
            top_n: d.top_n,
            voxel: d.voxel,
            num_points: d.num_points,
            center: d.center,
            refine: RefineMethod::None,
            icp_distance: None,
            fitness_distance: d.fitness_distance,
            safeguard: d.safeguard,
            seed: d.seed,
            max_points: d.max_input_points,
        }
    }
}

fn invalid(name: &'static str, reason: String) -> PcamError {
    PcamError::InvalidOption { name, reason }
}

impl PipelineSettings {
    /// Checks every option's domain; the error names the first bad option.
    pub fn validate(&self) -> Result<()> {
        for (name, value) in [
            ("voxel", self.voxel),
            ("icp_distance", self.icp_distance),
            ("fitness_distance", self.fitness_distance),
        ] {
            if let Some(v) = value
                && !(v > 0.0 && v.is_finite())
            {
                return Err(invalid(
                    name,
                    format!("must be a positive finite number, got {v}"),
                ));
            }
        }
        for (name, value) in [("threshold", self.threshold), ("safeguard", self.safeguard)] {
            if let Some(v) = value
                && !v.is_finite()
            {
                return Err(invalid(name, format!("must be finite, got {v}")));
            }
        }
        if self.top_n == Some(0) {
            return Err(invalid("top_n", "must be at least 1, got 0".into()));
        }
        if self.max_points == 0 {
            return Err(invalid("max_points", "must be at least 1, got 0".into()));
        }
        Ok(())
    }

    /// An ICP distance given without ICP refinement: harmless, but probably a mistake.
    pub fn unused_icp_distance(&self) -> bool {
        self.icp_distance.is_some() && !self.refine.runs_icp()
    }

    /// The ICP distance and the rule that gave it; `explicit` names the rule when the user set
    /// it (the front end's spelling of the option, e.g. `--icp-distance`).
    pub fn icp_distance_for(
        &self,
        target: &[Point3],
        explicit: &'static str,
    ) -> (f64, &'static str) {
        match self.icp_distance {
            Some(d) => (d, explicit),
            None => default_icp_distance(self.voxel, target),
        }
    }

    /// [`Self::icp_distance_for`] when ICP runs, else `None`.
    pub fn icp_for(
        &self,
        target: &[Point3],
        explicit: &'static str,
    ) -> Option<(f64, &'static str)> {
        self.refine
            .runs_icp()
            .then(|| self.icp_distance_for(target, explicit))
    }

    /// Whether the refinement changed the pose (`opt` is skipped when the safeguard fired).
    pub fn refinement_applied(&self, safeguard_fired: bool) -> bool {
        !(self.refine == RefineMethod::None
            || (self.refine == RefineMethod::Opt && safeguard_fired))
    }

    pub fn register_options(&self, target: &[Point3]) -> RegisterOptions {
        let refinement = match self.refine {
            RefineMethod::None => Refinement::None,
            RefineMethod::Opt => Refinement::Opt,
            RefineMethod::Icp | RefineMethod::IcpPlane => Refinement::Icp {
                method: if self.refine == RefineMethod::Icp {
                    IcpMethod::PointToPoint
                } else {
                    IcpMethod::PointToPlane
                },
                max_distance: self.icp_distance_for(target, "icp_distance").0,
            },
        };
        RegisterOptions {
            map: self.map,
            threshold: self.threshold,
            top_n: self.top_n,
            voxel: self.voxel,
            num_points: self.num_points,
            center: self.center,
            seed: self.seed,
            refinement,
            safeguard: self.safeguard,
            fitness_distance: self.fitness_distance,
            max_input_points: self.max_points,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn option_name(s: &PipelineSettings) -> &'static str {
        match s.validate() {
            Err(PcamError::InvalidOption { name, .. }) => name,
            other => panic!("expected InvalidOption, got {other:?}"),
        }
    }

    #[test]
    fn preset_names_round_trip_and_values() {
        for p in Preset::ALL {
            assert_eq!(p.name().parse::<Preset>().unwrap(), p);
            assert!(!p.description().is_empty());
        }
        assert_eq!(
            " KITTI-Soft-ICP ".parse::<Preset>().unwrap(),
            Preset::KittiSoftIcp
        );
        let e = "3dmatch".parse::<Preset>().unwrap_err().to_string();
        assert!(
            e.contains("unknown configuration '3dmatch'") && e.contains("modelnet-sparse"),
            "{e}"
        );
        let v = Preset::ThreeDMatchSparseSafeguard.values();
        assert_eq!(v.map, Some(MatchMap::Sparse));
        assert_eq!(
            (v.threshold, v.voxel, v.num_points),
            (Some(0.5), Some(0.05), Some(4096))
        );
        assert_eq!(
            (v.refine, v.safeguard, v.center),
            (Some(RefineMethod::Opt), Some(930.0), true)
        );
        let v = Preset::KittiSoftIcp.values();
        assert_eq!(
            (v.refine, v.icp_distance, v.num_points),
            (Some(RefineMethod::Icp), Some(0.6), Some(2048))
        );
        assert!(!v.center);
        assert_eq!(Preset::ModelnetSoft.values().num_points, Some(0));
    }

    #[test]
    fn defaults_are_register_options_defaults() {
        let s = PipelineSettings::default();
        s.validate().unwrap();
        let o = s.register_options(&[[0.0; 3], [1.0, 0.0, 0.0]]);
        let d = RegisterOptions::default();
        assert_eq!(
            (o.num_points, o.max_input_points),
            (d.num_points, d.max_input_points)
        );
        assert_eq!(o.refinement, Refinement::None);
        assert_eq!(
            (o.map, o.threshold, o.top_n, o.voxel, o.center, o.seed),
            (None, None, None, None, false, 0)
        );
    }

    #[test]
    fn icp_distance_rule() {
        let target = [[0.0; 3], [3.0, 4.0, 0.0]];
        let s = PipelineSettings {
            refine: RefineMethod::IcpPlane,
            ..Default::default()
        };
        let (d, rule) = s.icp_distance_for(&target, "--icp-distance");
        assert!((d - 0.1).abs() < 1e-12 && rule.contains('%'), "{d} {rule}");
        assert!(matches!(
            s.register_options(&target).refinement,
            Refinement::Icp {
                method: IcpMethod::PointToPlane,
                ..
            }
        ));
        let s = PipelineSettings {
            voxel: Some(0.1),
            refine: RefineMethod::Icp,
            ..Default::default()
        };
        assert_eq!(s.icp_for(&target, "x"), Some((0.2, "2·voxel")));
        let s = PipelineSettings {
            icp_distance: Some(0.6),
            ..Default::default()
        };
        assert!(s.unused_icp_distance());
        assert_eq!(s.icp_for(&target, "x"), None);
        let s = PipelineSettings {
            icp_distance: Some(0.6),
            refine: RefineMethod::Icp,
            ..Default::default()
        };
        assert_eq!(
            s.icp_for(&target, "--icp-distance"),
            Some((0.6, "--icp-distance"))
        );
    }

    #[test]
    fn invalid_options_are_named() {
        let d = PipelineSettings::default;
        assert_eq!(
            option_name(&PipelineSettings {
                voxel: Some(0.0),
                ..d()
            }),
            "voxel"
        );
        assert_eq!(
            option_name(&PipelineSettings {
                icp_distance: Some(f64::NAN),
                ..d()
            }),
            "icp_distance"
        );
        assert_eq!(
            option_name(&PipelineSettings {
                fitness_distance: Some(-1.0),
                ..d()
            }),
            "fitness_distance"
        );
        assert_eq!(
            option_name(&PipelineSettings {
                threshold: Some(f64::INFINITY),
                ..d()
            }),
            "threshold"
        );
        assert_eq!(
            option_name(&PipelineSettings {
                safeguard: Some(f64::NAN),
                ..d()
            }),
            "safeguard"
        );
        assert_eq!(
            option_name(&PipelineSettings {
                top_n: Some(0),
                ..d()
            }),
            "top_n"
        );
        assert_eq!(
            option_name(&PipelineSettings {
                max_points: 0,
                ..d()
            }),
            "max_points"
        );
    }

    #[test]
    fn refine_names_round_trip() {
        for m in [
            RefineMethod::None,
            RefineMethod::Icp,
            RefineMethod::IcpPlane,
            RefineMethod::Opt,
        ] {
            assert_eq!(m.name().parse::<RefineMethod>().unwrap(), m);
        }
        assert_eq!(
            " ICP_plane ".parse::<RefineMethod>().unwrap(),
            RefineMethod::IcpPlane
        );
        assert!(matches!(
            "x".parse::<RefineMethod>(),
            Err(PcamError::InvalidOption { name: "refine", .. })
        ));
        let s = PipelineSettings {
            refine: RefineMethod::Opt,
            ..Default::default()
        };
        assert!(s.refinement_applied(false) && !s.refinement_applied(true));
    }
}
