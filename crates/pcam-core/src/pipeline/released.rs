//! The released configurations (spec §13), in one table: each row is one of the authors'
//! config files, as a `--config` preset ([`Preset`], [`PresetValues`]); the row marked as the
//! paper's best for its data set and map is also that data set's input convention
//! ([`released`]), as the model files of `pcam-models` carry it.

use std::str::FromStr;

use super::convention::{FORMAT_VERSION, InputConvention};
use super::types::{RefineMethod, Units};
use crate::attention::MatchMap;
use crate::error::{PcamError, Result, parse_named};

/// The released configurations (spec §13), by the names of the authors' config files.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Preset {
    /// `3dmatch-soft`: 3DMatch, 4096 points, voxel 0.05, soft map, centring.
    ThreeDMatchSoft,
    /// `3dmatch-soft-filter`: `3dmatch-soft` with φ 0.6.
    ThreeDMatchSoftFilter,
    /// `3dmatch-soft-refinement`: `3dmatch-soft` with φ 0.6 and `opt`.
    ThreeDMatchSoftRefinement,
    /// `3dmatch-soft-safeguard`: `3dmatch-soft` with φ 0.6, `opt` and safeguard 930.
    ThreeDMatchSoftSafeguard,
    /// `3dmatch-sparse`: 3DMatch, 4096 points, voxel 0.05, sparse map, centring.
    ThreeDMatchSparse,
    /// `3dmatch-sparse-filter`: `3dmatch-sparse` with φ 0.5.
    ThreeDMatchSparseFilter,
    /// `3dmatch-sparse-refinement`: `3dmatch-sparse` with φ 0.5 and `opt`.
    ThreeDMatchSparseRefinement,
    /// `3dmatch-sparse-safeguard`: `3dmatch-sparse` with φ 0.5, `opt` and safeguard 930.
    ThreeDMatchSparseSafeguard,
    /// `kitti-soft`: KITTI, 2048 points, voxel 0.3, soft map.
    KittiSoft,
    /// `kitti-sparse`: KITTI, 2048 points, voxel 0.3, sparse map.
    KittiSparse,
    /// `kitti-soft-icp`: `kitti-soft` with point-to-point ICP at 0.6.
    KittiSoftIcp,
    /// `kitti-sparse-icp`: `kitti-sparse` with point-to-point ICP at 0.6.
    KittiSparseIcp,
    /// `modelnet-soft`: ModelNet40 crops, all points, soft map.
    ModelnetSoft,
    /// `modelnet-sparse`: ModelNet40 crops, all points, sparse map.
    ModelnetSparse,
}

/// What a preset sets; `None` (and `center: false`) leaves the front end's default.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PresetValues {
    /// Soft or sparse map.
    pub map: Option<MatchMap>,
    /// Confidence threshold φ.
    pub threshold: Option<f64>,
    /// Voxel size, input units.
    pub voxel: Option<f64>,
    /// Sample size per cloud; 0 keeps every point.
    pub num_points: Option<usize>,
    /// Centre each cloud on its own mean.
    pub center: bool,
    /// Refinement after the network's pose.
    pub refine: Option<RefineMethod>,
    /// ICP's maximum correspondence distance, input units.
    pub icp_distance: Option<f64>,
    /// Safeguard threshold on the confidence mass Σw.
    pub safeguard: Option<f64>,
}

/// A data set's input protocol beyond what a preset sets.
#[derive(Debug)]
struct Protocol {
    /// The data set's name, as [`released`] takes it.
    dataset: &'static str,
    /// Units of its sizes.
    units: Units,
    /// The largest rotation per axis of its training pairs, degrees.
    max_rotation_deg: f64,
}

/// Trained on rotations of any size (spec §11.1).
const THREEDMATCH: Protocol = Protocol {
    dataset: "3dmatch",
    units: Units::Metric,
    max_rotation_deg: 180.0,
};
/// Small relative rotations between sweeps.
const KITTI: Protocol = Protocol {
    dataset: "kitti",
    units: Units::Metric,
    max_rotation_deg: 10.0,
};
/// Rotations up to 45° per axis, clouds in the unit sphere.
const MODELNET: Protocol = Protocol {
    dataset: "modelnet",
    units: Units::ScaleFree,
    max_rotation_deg: 45.0,
};

/// One released configuration.
#[derive(Debug)]
struct Row {
    preset: Preset,
    name: &'static str,
    description: &'static str,
    protocol: &'static Protocol,
    values: PresetValues,
    /// The paper's best row for its data set and map (Tables 1 and 2): its convention.
    best: bool,
}

/// 3DMatch: 5 cm voxel, 4096 points, centring; φ, DGR's optimisation and its safeguard by row.
const fn threedmatch(
    map: MatchMap,
    threshold: Option<f64>,
    opt: bool,
    safeguard: Option<f64>,
) -> PresetValues {
    PresetValues {
        map: Some(map),
        threshold,
        voxel: Some(0.05),
        num_points: Some(4096),
        center: true,
        refine: if opt { Some(RefineMethod::Opt) } else { None },
        icp_distance: None,
        safeguard,
    }
}

/// KITTI: 0.3 m voxel, 2048 points; point-to-point ICP at 0.6 m by row.
const fn kitti(map: MatchMap, icp: bool) -> PresetValues {
    PresetValues {
        map: Some(map),
        threshold: None,
        voxel: Some(0.3),
        num_points: Some(2048),
        center: false,
        refine: if icp { Some(RefineMethod::Icp) } else { None },
        icp_distance: if icp { Some(0.6) } else { None },
        safeguard: None,
    }
}

/// ModelNet40 crops: every point, no post-processing.
const fn modelnet(map: MatchMap) -> PresetValues {
    PresetValues {
        map: Some(map),
        threshold: None,
        voxel: None,
        num_points: Some(0),
        center: false,
        refine: None,
        icp_distance: None,
        safeguard: None,
    }
}

const fn row(
    preset: Preset,
    name: &'static str,
    description: &'static str,
    protocol: &'static Protocol,
    values: PresetValues,
    best: bool,
) -> Row {
    Row {
        preset,
        name,
        description,
        protocol,
        values,
        best,
    }
}

use MatchMap::{Soft, Sparse};
use Preset::*;

/// The table, in the order of [`Preset::ALL`].
const RELEASED: [Row; 14] = [
    row(
        ThreeDMatchSoft,
        "3dmatch-soft",
        "3DMatch: 4096 points, voxel 0.05, soft map, centring",
        &THREEDMATCH,
        threedmatch(Soft, None, false, None),
        false,
    ),
    row(
        ThreeDMatchSoftFilter,
        "3dmatch-soft-filter",
        "3dmatch-soft + φ 0.6",
        &THREEDMATCH,
        threedmatch(Soft, Some(0.6), false, None),
        false,
    ),
    row(
        ThreeDMatchSoftRefinement,
        "3dmatch-soft-refinement",
        "3dmatch-soft + φ 0.6, opt",
        &THREEDMATCH,
        threedmatch(Soft, Some(0.6), true, None),
        false,
    ),
    row(
        ThreeDMatchSoftSafeguard,
        "3dmatch-soft-safeguard",
        "3dmatch-soft + φ 0.6, opt, safeguard 930",
        &THREEDMATCH,
        threedmatch(Soft, Some(0.6), true, Some(930.0)),
        true,
    ),
    row(
        ThreeDMatchSparse,
        "3dmatch-sparse",
        "3DMatch: 4096 points, voxel 0.05, sparse map, centring",
        &THREEDMATCH,
        threedmatch(Sparse, None, false, None),
        false,
    ),
    row(
        ThreeDMatchSparseFilter,
        "3dmatch-sparse-filter",
        "3dmatch-sparse + φ 0.5",
        &THREEDMATCH,
        threedmatch(Sparse, Some(0.5), false, None),
        false,
    ),
    row(
        ThreeDMatchSparseRefinement,
        "3dmatch-sparse-refinement",
        "3dmatch-sparse + φ 0.5, opt",
        &THREEDMATCH,
        threedmatch(Sparse, Some(0.5), true, None),
        false,
    ),
    row(
        ThreeDMatchSparseSafeguard,
        "3dmatch-sparse-safeguard",
        "3dmatch-sparse + φ 0.5, opt, safeguard 930",
        &THREEDMATCH,
        threedmatch(Sparse, Some(0.5), true, Some(930.0)),
        true,
    ),
    row(
        KittiSoft,
        "kitti-soft",
        "KITTI: 2048 points, voxel 0.3, soft map",
        &KITTI,
        kitti(Soft, false),
        false,
    ),
    row(
        KittiSparse,
        "kitti-sparse",
        "KITTI: 2048 points, voxel 0.3, sparse map",
        &KITTI,
        kitti(Sparse, false),
        false,
    ),
    row(
        KittiSoftIcp,
        "kitti-soft-icp",
        "kitti-soft + point-to-point ICP at 0.6",
        &KITTI,
        kitti(Soft, true),
        true,
    ),
    row(
        KittiSparseIcp,
        "kitti-sparse-icp",
        "kitti-sparse + point-to-point ICP at 0.6",
        &KITTI,
        kitti(Sparse, true),
        true,
    ),
    row(
        ModelnetSoft,
        "modelnet-soft",
        "ModelNet40 crops: all points, soft map",
        &MODELNET,
        modelnet(Soft),
        true,
    ),
    row(
        ModelnetSparse,
        "modelnet-sparse",
        "ModelNet40 crops: all points, sparse map",
        &MODELNET,
        modelnet(Sparse),
        true,
    ),
];

impl Preset {
    /// Every released configuration, in the table's order.
    pub const ALL: [Preset; 14] = {
        let mut all = [ThreeDMatchSoft; 14];
        let mut k = 0;
        while k < 14 {
            all[k] = RELEASED[k].preset;
            k += 1;
        }
        all
    };

    fn row(self) -> &'static Row {
        RELEASED
            .iter()
            .find(|r| r.preset == self)
            .expect("every preset has a row")
    }

    /// The configuration's name, as given to `--config`.
    pub fn name(self) -> &'static str {
        self.row().name
    }

    /// One line for help texts.
    pub fn description(self) -> &'static str {
        self.row().description
    }

    /// The values this configuration sets.
    pub fn values(self) -> PresetValues {
        self.row().values.clone()
    }
}

impl FromStr for Preset {
    type Err = PcamError;

    fn from_str(s: &str) -> Result<Self> {
        parse_named("config", "configuration", s, &Preset::ALL, Preset::name)
    }
}

impl Row {
    /// The row as an input convention: its data set's protocol and the row's post-processing.
    fn convention(&self) -> InputConvention {
        let v = &self.values;
        InputConvention {
            format_version: FORMAT_VERSION,
            units: self.protocol.units,
            voxel: v.voxel,
            num_points: v.num_points.unwrap_or(0),
            center: v.center,
            map: v.map.unwrap_or_default().to_string(),
            threshold: v.threshold,
            top_n: None,
            max_rotation_deg: self.protocol.max_rotation_deg,
            refine: Some(v.refine.unwrap_or(RefineMethod::None).name().to_string()),
            icp_distance: v.icp_distance,
            safeguard: v.safeguard,
        }
    }
}

/// The released configurations, as conventions: the input protocol of each data set and the
/// post-processing of the paper's best row for it (Tables 1 and 2; spec §13). 3DMatch: 5 cm voxel,
/// 4096 points, centring, φ = 0.6 (soft) or 0.5 (sparse), DGR's optimisation and its safeguard
/// (Σw < 930); KITTI: 0.3 m voxel, 2048 points, ICP at 0.6 m; ModelNet: unit sphere, every point,
/// no post-processing.
pub fn released(dataset: &str, map: MatchMap) -> Option<InputConvention> {
    RELEASED
        .iter()
        .find(|r| r.best && r.protocol.dataset == dataset && r.values.map == Some(map))
        .map(Row::convention)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The conventions as they were written before the table held them (convention.rs).
    fn written_out(dataset: &str, map: MatchMap) -> Option<InputConvention> {
        let base = |units, voxel, num_points, center, max_rotation_deg| InputConvention {
            format_version: FORMAT_VERSION,
            units,
            voxel,
            num_points,
            center,
            map: map.to_string(),
            threshold: None,
            top_n: None,
            max_rotation_deg,
            refine: Some(RefineMethod::None.name().to_string()),
            icp_distance: None,
            safeguard: None,
        };
        match dataset {
            // Trained on rotations of any size (spec §11.1).
            "3dmatch" => Some(InputConvention {
                threshold: Some(match map {
                    MatchMap::Soft => 0.6,
                    MatchMap::Sparse => 0.5,
                }),
                refine: Some(RefineMethod::Opt.name().to_string()),
                safeguard: Some(930.0),
                ..base(Units::Metric, Some(0.05), 4096, true, 180.0)
            }),
            // Small relative rotations between sweeps.
            "kitti" => Some(InputConvention {
                refine: Some(RefineMethod::Icp.name().to_string()),
                icp_distance: Some(0.6),
                ..base(Units::Metric, Some(0.3), 2048, false, 10.0)
            }),
            // Rotations up to 45° per axis.
            "modelnet" => Some(base(Units::ScaleFree, None, 0, false, 45.0)),
            _ => None,
        }
    }

    #[test]
    fn released_conventions_are_the_written_out_ones() {
        for dataset in ["3dmatch", "kitti", "modelnet"] {
            for map in [MatchMap::Soft, MatchMap::Sparse] {
                let c = released(dataset, map).unwrap();
                assert_eq!(
                    Some(&c),
                    written_out(dataset, map).as_ref(),
                    "{dataset} {map}"
                );
                assert_eq!(
                    c.to_json(),
                    written_out(dataset, map).unwrap().to_json(),
                    "{dataset} {map}"
                );
            }
        }
        assert!(released("scannet", MatchMap::Soft).is_none());
        // One best row per data set and map.
        for r in &RELEASED {
            let best = RELEASED
                .iter()
                .filter(|o| {
                    o.best
                        && o.protocol.dataset == r.protocol.dataset
                        && o.values.map == r.values.map
                })
                .count();
            assert_eq!(best, 1, "{}", r.name);
        }
    }

    #[test]
    fn every_preset_has_its_own_row() {
        for (k, p) in Preset::ALL.into_iter().enumerate() {
            assert_eq!(RELEASED[k].preset, p, "{}", p.name());
            assert_eq!(p.name(), RELEASED[k].name, "row {k}");
            assert_eq!(p.values(), RELEASED[k].values, "{}", p.name());
            let same_name = RELEASED.iter().filter(|r| r.name == p.name()).count();
            assert_eq!(same_name, 1, "{}", p.name());
        }
    }
}
