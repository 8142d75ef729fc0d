//! The user-facing options of one registration, shared by every front end (the `pcam` command,
//! the Python package): validated here once, then turned into [`RegisterOptions`] against the
//! target cloud (the default ICP distance depends on it).

use crate::Point3;
use crate::attention::MatchMap;
use crate::error::{PcamError, Result};
use crate::gemm::Precision;
use crate::knn::NUM_NEIGHBORS;
use crate::pipeline::convention::{InputConvention, RobustRadii};
use crate::pipeline::rotations::RotationSearch;
use crate::pipeline::search::score::ICP_SPACINGS;
use crate::pipeline::types::{Refinement, RegisterOptions, Units, default_icp_distance};
use crate::refine::IcpMethod;

pub use crate::pipeline::released::{Preset, PresetValues};
pub use crate::pipeline::types::{DEFAULT_NUM_POINTS, RefineMethod};

/// Where a resolved setting came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Origin {
    /// Given by the user (flag, keyword).
    Explicit,
    /// From the `--config` preset.
    Preset,
    /// From the model file's input convention.
    Model,
    /// Derived from the data (sampling density, extent).
    Data,
    /// Implied by the input files' format (KITTI scans are in their sensor's frame).
    InputFormat,
    /// The engine's default.
    Default,
}

/// One resolved setting, for the record: its name, value and origin.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Applied {
    /// The option's name.
    pub name: &'static str,
    /// The value applied, as JSON.
    pub value: serde_json::Value,
    /// Where the value came from.
    pub origin: Origin,
}

/// The options of one registration as a user gives them: `None` means "not given" (the preset,
/// then the model's convention, then the default decides). Option names in errors are these
/// field names.
#[derive(Clone, Debug, PartialEq)]
pub struct PipelineSettings {
    /// A released configuration whose values fill what is not given.
    pub preset: Option<Preset>,
    /// Soft or sparse map; `None`: the model's own.
    pub map: Option<MatchMap>,
    /// The confidence threshold φ. Here and for `voxel` and `safeguard`: `None` not given,
    /// `Some(None)` given as "none" (it clears a preset's or the model's value).
    pub threshold: Option<Option<f64>>,
    /// Keep only the `top_n` most confident pairs; `None`: not given.
    pub top_n: Option<usize>,
    /// Voxel size: input units, or a fraction of the robust radius with `units = scale-free`.
    pub voxel: Option<Option<f64>>,
    /// Random sample size after voxelisation; 0 keeps every point.
    pub num_points: Option<usize>,
    /// Centre each cloud on its own mean; `None`: not given.
    pub center: Option<bool>,
    /// Refinement after the network's pose; `None`: not given.
    pub refine: Option<RefineMethod>,
    /// ICP's maximum correspondence distance; `None`: from the data.
    pub icp_distance: Option<f64>,
    /// Distance for the reported fitness / inlier RMSE, input units; `None`: from the data.
    pub fitness_distance: Option<f64>,
    /// Safeguard threshold on the confidence mass Σw (`None` not given, `Some(None)` none).
    pub safeguard: Option<Option<f64>>,
    /// Seed of the random sampling and of RANSAC.
    pub seed: u64,
    /// Memory guard: the largest cloud accepted.
    pub max_points: usize,
    /// `None`: `auto` (from the model's trained rotation range).
    pub rotation_search: Option<RotationSearch>,
    /// `None`: the model's convention (input units without one).
    pub units: Option<Units>,
    /// Arithmetic of the network's large products; `None`: f32.
    pub precision: Option<Precision>,
    /// The fine stage after the search's ICP (at the input's own point spacing, with the pose's
    /// uncertainty); `None`: on. It runs on the search path with ICP only.
    pub fine: Option<bool>,
    /// Each cloud's sensor sits at its origin (a LiDAR sweep, a depth frame or a fragment in its
    /// first camera's frame; PCL's default viewpoint): the verdict then also checks that neither
    /// cloud lies in the free space the other's sensor saw. `None`: off (object scans in a
    /// shared frame, and centred clouds, have no sensor there).
    pub sensors_at_origin: Option<bool>,
    /// Register the pair the other way round too (the target onto the source, without the fine
    /// stage) and flag a pose the two directions disagree on ([`crate::ReverseCheck`]): it
    /// catches wrong poses that fit well, such as a room laid onto itself turned 90°, on clouds
    /// whatever their frame, for a second search's time; when the two agree, an ambiguity stands
    /// down. `None`: off.
    pub reverse_check: Option<bool>,
    /// Both clouds are files of a format that places the sensor at the origin
    /// ([`crate::io::PointCloudFormat::in_sensor_frame`]: KITTI `.bin`): `sensors_at_origin`
    /// left unset is then on (origin `input-format`). Set by [`crate::session::run_pair`] from
    /// the paths; false for clouds given in memory.
    pub inputs_in_sensor_frames: bool,
}

impl Default for PipelineSettings {
    fn default() -> Self {
        PipelineSettings {
            preset: None,
            map: None,
            threshold: None,
            top_n: None,
            voxel: None,
            num_points: None,
            center: None,
            refine: None,
            icp_distance: None,
            fitness_distance: None,
            safeguard: None,
            seed: 0,
            max_points: RegisterOptions::default().max_input_points,
            rotation_search: None,
            units: None,
            precision: None,
            fine: None,
            sensors_at_origin: None,
            reverse_check: None,
            inputs_in_sensor_frames: false,
        }
    }
}

/// What [`PipelineSettings::resolve`] tells the user; the front ends print or raise them (the
/// message is the `Display`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Warning {
    /// The model file carries no input convention: the clouds go to the network as given.
    NoConvention,
    /// `icp_distance` was set with a refinement that runs no ICP (known before any file is read:
    /// [`PipelineSettings::unused_icp_distance`], which the front ends check first).
    UnusedIcpDistance {
        /// The refinement that was set.
        refine: RefineMethod,
    },
    /// A safeguard was set off the exact path.
    UnusedSafeguard,
    /// The sensors were declared at the origins on the exact path, which gives no verdict.
    UnusedSensorsAtOrigin,
    /// The reverse check was asked for on the exact path, which gives no verdict.
    UnusedReverseCheck,
    /// The sensors were declared with a refinement that runs no ICP: the search judges the free
    /// space on its ICP finalists only.
    SensorsAtOriginWithoutIcp {
        /// The refinement that was set.
        refine: RefineMethod,
    },
    /// One cloud is [`SIZE_MISMATCH_RATIO`] times the other's size or more (robust radii): most
    /// often two units (millimetres and metres), else a small part of a large scene.
    SizeMismatch {
        /// The larger cloud: `source` or `target`.
        larger: &'static str,
        /// How many times the smaller one's robust radius, rounded.
        ratio: u32,
    },
}

/// The ratio of the clouds' robust radii from which [`Warning::SizeMismatch`] is said. Scans of
/// one scene in one unit lie within a few times each other's size; millimetres against metres
/// give 1000, centimetres 100, inches 39.
pub const SIZE_MISMATCH_RATIO: f64 = 10.0;

impl std::fmt::Display for Warning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Warning::NoConvention => f.write_str(
                "the model file carries no input convention (pcam_convention): the clouds go to the network as given, in their own units",
            ),
            Warning::UnusedIcpDistance { refine } => {
                write!(f, "the ICP distance has no effect with refine {}", refine.name())
            }
            Warning::UnusedSafeguard => f.write_str(
                "the safeguard has no effect with the rotation search or scale-free units (the search already runs RANSAC on every pass's matches); it applies with rotation search none and metric units",
            ),
            Warning::UnusedSensorsAtOrigin => f.write_str(
                "the sensors at the origins have no effect on the exact PCAM path (rotation search none, metric units): the free space is a test of the search's verdict",
            ),
            Warning::UnusedReverseCheck => f.write_str(
                "the reverse check has no effect on the exact PCAM path (rotation search none, metric units): it is a test of the search's verdict",
            ),
            Warning::SensorsAtOriginWithoutIcp { refine } => write!(
                f,
                "the sensors at the origins have no effect with refine {}: the free space is judged on the ICP's finalists (refine icp or icp-plane)",
                refine.name()
            ),
            Warning::SizeMismatch { larger, ratio } => {
                let smaller = if *larger == "source" { "target" } else { "source" };
                write!(
                    f,
                    "the {larger} cloud is {ratio}x the size of the {smaller} (95th-percentile distance to the centroid): are both in the same units?"
                )
            }
        }
    }
}

/// The settings resolved against a model and a pair of clouds: what the engine runs, and what
/// the record says about it.
#[derive(Clone, Debug)]
pub struct Resolved {
    /// The options [`crate::Model::register`] runs with.
    pub options: RegisterOptions,
    /// The refinement as the user named it.
    pub refine: RefineMethod,
    /// The ICP distance and the rule that gave it, when ICP runs.
    pub icp: Option<(f64, String)>,
    /// Every value applied, with its origin.
    pub applied: Vec<Applied>,
    /// Things the user should know (a model without a convention, an unused option).
    pub warnings: Vec<Warning>,
}

impl Resolved {
    /// Whether the refinement changed the pose (`opt` is skipped when the safeguard fired).
    pub fn refinement_applied(&self, safeguard_fired: bool) -> bool {
        !(self.refine == RefineMethod::None
            || (self.refine == RefineMethod::Opt && safeguard_fired))
    }

    /// The value applied for `name`, if any.
    pub fn get(&self, name: &str) -> Option<&Applied> {
        self.applied.iter().find(|a| a.name == name)
    }
}

fn invalid(name: &'static str, reason: String) -> PcamError {
    PcamError::InvalidOption { name, reason }
}

/// Explicit value, else the preset's, else the model's, else the default; with its origin.
fn pick<T: Clone>(
    explicit: Option<T>,
    preset: Option<T>,
    model: Option<T>,
    default: T,
) -> (T, Origin) {
    if let Some(v) = explicit {
        (v, Origin::Explicit)
    } else if let Some(v) = preset {
        (v, Origin::Preset)
    } else if let Some(v) = model {
        (v, Origin::Model)
    } else {
        (default, Origin::Default)
    }
}

impl PipelineSettings {
    /// Checks every option's domain; the error names the first bad option.
    pub fn validate(&self) -> Result<()> {
        for (name, value) in [
            ("voxel", self.voxel.flatten()),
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
        for (name, value) in [
            ("threshold", self.threshold.flatten()),
            ("safeguard", self.safeguard.flatten()),
        ] {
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
        if let Some(n) = self.num_points
            && (1..NUM_NEIGHBORS).contains(&n)
        {
            return Err(invalid(
                "num_points",
                format!(
                    "must be 0 (every point) or at least {NUM_NEIGHBORS}, the neighbours the network needs; got {n}"
                ),
            ));
        }
        if let Some(p) = self.precision {
            p.check_supported()?;
        }
        Ok(())
    }

    /// An ICP distance given with a refinement other than ICP: harmless, but probably a mistake.
    pub fn unused_icp_distance(&self) -> bool {
        self.icp_distance.is_some() && self.refine.is_some_and(|r| !r.runs_icp())
    }

    /// The one resolution step: explicit values over the preset over the model's input
    /// convention (`convention`, from the model file) over the defaults, and the distances that
    /// depend on the data. `explicit_icp_rule` is the front end's spelling of the ICP-distance
    /// option, recorded as the rule when the user gave it.
    pub fn resolve(
        &self,
        convention: Option<&InputConvention>,
        source: &[Point3],
        target: &[Point3],
        explicit_icp_rule: &str,
    ) -> Resolved {
        let p = self.preset.map(Preset::values).unwrap_or_default();
        let mut notes = Notes::default();
        // A preset is a metric configuration: the model's convention steps aside for it.
        let conv = if self.preset.is_some() {
            None
        } else {
            convention
        };
        if convention.is_none() && self.preset.is_none() {
            notes.warnings.push(Warning::NoConvention);
        }
        // Both clouds' robust radii, once: the size check and the scale-free ICP distance.
        let radii = RobustRadii::of(source, target);
        if let Some(w) = size_mismatch(&radii) {
            notes.warnings.push(w);
        }
        let inputs = self.resolve_inputs(&p, conv, &mut notes);
        // The convention's sizes only mean something in its own units.
        let conv_sizes = conv.filter(|c| c.units == inputs.units);
        let (refine, o) = pick(
            self.refine,
            p.refine,
            // With a convention the default pipeline ends with point-to-plane ICP.
            conv.map(|c| c.refine_method().unwrap_or(RefineMethod::IcpPlane)),
            RefineMethod::None,
        );
        notes.note("refine", refine.name().into(), o);
        let icp = refine.runs_icp().then(|| {
            match (
                self.icp_distance,
                p.icp_distance,
                conv_sizes.and_then(|c| c.icp_distance),
            ) {
                (Some(d), _, _) => (d, explicit_icp_rule.to_string(), Origin::Explicit),
                (None, Some(d), _) => (d, "preset".to_string(), Origin::Preset),
                (None, None, Some(d)) => (d, "model".to_string(), Origin::Model),
                (None, None, None) => {
                    let (d, rule) =
                        data_icp_distance(inputs.units, inputs.voxel, radii.shared(), target);
                    (d, rule, Origin::Data)
                }
            }
        });
        if let Some((d, _, o)) = &icp {
            notes.note("icp_distance", (*d).into(), *o);
        }
        if self.unused_icp_distance() {
            notes.warnings.push(Warning::UnusedIcpDistance { refine });
        }
        let (safeguard, o) = pick(
            self.safeguard,
            p.safeguard.map(Some),
            conv.and_then(|c| c.safeguard).map(Some),
            None,
        );
        notes.note("safeguard", serde_json::json!(safeguard), o);
        // The search path (as `Model::register` chooses it) has RANSAC on every pass's matches
        // among its candidates; the safeguard is a step of the exact path only.
        if safeguard.is_some()
            && (inputs.search != RotationSearch::None || inputs.units == Units::ScaleFree)
        {
            notes.warnings.push(Warning::UnusedSafeguard);
        }
        // Asked for, not implied by the files' format: then it is worth a warning.
        if inputs.sensors_at_origin && self.sensors_at_origin.is_some() {
            if inputs.search == RotationSearch::None && inputs.units == Units::Metric {
                notes.warnings.push(Warning::UnusedSensorsAtOrigin);
            } else if !refine.runs_icp() {
                notes
                    .warnings
                    .push(Warning::SensorsAtOriginWithoutIcp { refine });
            }
        }
        if inputs.reverse_check
            && inputs.search == RotationSearch::None
            && inputs.units == Units::Metric
        {
            notes.warnings.push(Warning::UnusedReverseCheck);
        }
        if let Some(d) = self.fitness_distance {
            notes.note("fitness_distance", d.into(), Origin::Explicit);
        }
        let refinement = refinement(refine, icp.as_ref().map(|x| x.0));
        let options = RegisterOptions {
            map: inputs.map,
            threshold: inputs.threshold,
            top_n: inputs.top_n,
            voxel: inputs.voxel,
            num_points: inputs.num_points,
            center: inputs.center,
            seed: self.seed,
            refinement,
            safeguard,
            fitness_distance: self.fitness_distance,
            max_input_points: self.max_points,
            units: inputs.units,
            rotation_search: inputs.search,
            precision: inputs.precision,
            fine: inputs.fine,
            sensors_at_origin: inputs.sensors_at_origin,
            reverse_check: inputs.reverse_check,
        };
        Resolved {
            options,
            refine,
            icp: icp.map(|(d, rule, _)| (d, rule)),
            applied: notes.applied,
            warnings: notes.warnings,
        }
    }

    /// The settings of the clouds and the network, each noted with its origin.
    fn resolve_inputs(
        &self,
        p: &PresetValues,
        conv: Option<&InputConvention>,
        notes: &mut Notes,
    ) -> Inputs {
        let (units, o) = pick(
            self.units,
            self.preset.map(|_| Units::Metric),
            conv.map(|c| c.units),
            Units::Metric,
        );
        notes.note("units", units.name().into(), o);
        // The convention's sizes only mean something in its own units.
        let conv_sizes = conv.filter(|c| c.units == units);
        let (voxel, o) = pick(
            self.voxel,
            p.voxel.map(Some),
            conv_sizes.map(|c| c.voxel),
            None,
        );
        notes.note("voxel", serde_json::json!(voxel), o);
        let (num_points, o) = pick(
            self.num_points,
            p.num_points,
            conv_sizes.map(|c| c.num_points),
            DEFAULT_NUM_POINTS,
        );
        notes.note("num_points", num_points.into(), o);
        let (center, o) = pick(
            self.center,
            p.center.then_some(true),
            conv_sizes.map(|c| c.center || c.units == Units::ScaleFree),
            false,
        );
        notes.note("center", center.into(), o);
        let (map, o) = pick(
            self.map.map(Some),
            p.map.map(Some),
            conv.map(|c| Some(c.match_map())),
            None,
        );
        notes.note("map", serde_json::json!(map.map(|m| m.to_string())), o);
        let (threshold, o) = pick(
            self.threshold,
            p.threshold.map(Some),
            conv.map(|c| c.threshold),
            None,
        );
        notes.note("threshold", serde_json::json!(threshold), o);
        let (top_n, o) = pick(self.top_n.map(Some), None, conv.map(|c| c.top_n), None);
        notes.note("top_n", serde_json::json!(top_n), o);
        let (search, o) = pick(
            self.rotation_search,
            self.preset.map(|_| RotationSearch::None),
            conv.map(|c| RotationSearch::Auto.resolve(Some(c.max_rotation_deg))),
            RotationSearch::None,
        );
        let search = search.resolve(conv.map(|c| c.max_rotation_deg));
        notes.note("rotation_search", search.name().into(), o);
        let (precision, o) = pick(self.precision, None, None, Precision::F32);
        notes.note("precision", precision.name().into(), o);
        let (fine, o) = pick(self.fine, None, None, true);
        notes.note("fine", fine.into(), o);
        let (sensors_at_origin, o) = match self.sensors_at_origin {
            None if self.inputs_in_sensor_frames => (true, Origin::InputFormat),
            given => pick(given, None, None, false),
        };
        notes.note("sensors_at_origin", sensors_at_origin.into(), o);
        let (reverse_check, o) = pick(self.reverse_check, None, None, false);
        notes.note("reverse_check", reverse_check.into(), o);
        Inputs {
            units,
            voxel,
            num_points,
            center,
            map,
            threshold,
            top_n,
            search,
            precision,
            fine,
            sensors_at_origin,
            reverse_check,
        }
    }
}

/// What the record says of a resolution, as it goes: every value applied, and the warnings.
#[derive(Default)]
struct Notes {
    applied: Vec<Applied>,
    warnings: Vec<Warning>,
}

impl Notes {
    fn note(&mut self, name: &'static str, value: serde_json::Value, origin: Origin) {
        self.applied.push(Applied {
            name,
            value,
            origin,
        });
    }
}

/// The resolved settings of the clouds and the network.
struct Inputs {
    units: Units,
    voxel: Option<f64>,
    num_points: usize,
    center: bool,
    map: Option<MatchMap>,
    threshold: Option<f64>,
    top_n: Option<usize>,
    search: RotationSearch,
    precision: Precision,
    fine: bool,
    sensors_at_origin: bool,
    reverse_check: bool,
}

/// The refinement the engine runs for the one users named (ICP at `icp_distance`).
fn refinement(refine: RefineMethod, icp_distance: Option<f64>) -> Refinement {
    match refine {
        RefineMethod::None => Refinement::None,
        RefineMethod::Opt => Refinement::Opt,
        RefineMethod::Icp | RefineMethod::IcpPlane => Refinement::Icp {
            method: if refine == RefineMethod::Icp {
                IcpMethod::PointToPoint
            } else {
                IcpMethod::PointToPlane
            },
            max_distance: icp_distance.unwrap_or(1.0),
        },
    }
}

/// [`Warning::SizeMismatch`] when the clouds' robust radii differ by [`SIZE_MISMATCH_RATIO`] or
/// more (none when either has no extent: the run reports that itself).
fn size_mismatch(radii: &RobustRadii) -> Option<Warning> {
    let (rs, rt) = (radii.source, radii.target);
    if !(rs > 0.0 && rt > 0.0 && rs.is_finite() && rt.is_finite()) {
        return None;
    }
    let (larger, ratio) = if rs >= rt {
        ("source", rs / rt)
    } else {
        ("target", rt / rs)
    };
    (ratio >= SIZE_MISMATCH_RATIO).then(|| Warning::SizeMismatch {
        larger,
        ratio: ratio.round().min(u32::MAX as f64) as u32,
    })
}

/// The ICP distance derived from the data, and its rule: scale-free, `ICP_SPACINGS ×` the voxel
/// in input units (the voxel fraction times the clouds' shared robust radius `shared_radius`);
/// otherwise 2·voxel, else 2 % of the target's bounding-box diagonal (the exact path's rule).
pub fn data_icp_distance(
    units: Units,
    voxel: Option<f64>,
    shared_radius: f64,
    target: &[Point3],
) -> (f64, String) {
    match (units, voxel) {
        (Units::ScaleFree, Some(v)) => {
            let r = shared_radius;
            (
                ICP_SPACINGS * v * r,
                format!("{ICP_SPACINGS}·voxel (voxel {v} × robust radius {r:.4})"),
            )
        }
        _ => {
            let (d, rule) = default_icp_distance(voxel, target);
            (d, rule.to_string())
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
            assert_eq!(p.name().parse::<Preset>().unwrap(), p, "{}", p.name());
            assert!(!p.description().is_empty(), "{}", p.name());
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

    const TARGET: [Point3; 2] = [[0.0; 3], [3.0, 4.0, 0.0]];

    fn resolve(s: &PipelineSettings, conv: Option<&InputConvention>) -> Resolved {
        s.resolve(conv, &TARGET, &TARGET, "--icp-distance")
    }

    fn scan_convention() -> InputConvention {
        InputConvention {
            format_version: crate::pipeline::convention::FORMAT_VERSION,
            units: Units::ScaleFree,
            voxel: Some(0.025),
            num_points: 768,
            center: true,
            map: "soft".into(),
            threshold: None,
            top_n: None,
            max_rotation_deg: 45.0,
            refine: None,
            icp_distance: None,
            safeguard: None,
        }
    }

    #[test]
    fn none_given_explicitly_clears_the_preset_and_the_model() {
        let s = PipelineSettings {
            preset: Some(Preset::ThreeDMatchSoftSafeguard),
            voxel: Some(None),
            threshold: Some(None),
            safeguard: Some(None),
            ..PipelineSettings::default()
        };
        let r = resolve(&s, None);
        assert_eq!(
            (r.options.voxel, r.options.threshold, r.options.safeguard),
            (None, None, None)
        );
        for name in ["voxel", "threshold", "safeguard"] {
            let a = r.get(name).unwrap();
            assert_eq!(
                (a.origin, &a.value),
                (Origin::Explicit, &serde_json::Value::Null),
                "{name}"
            );
        }
        let c = crate::pipeline::released::released("3dmatch", MatchMap::Soft).unwrap();
        let s = PipelineSettings {
            threshold: Some(None),
            ..PipelineSettings::default()
        };
        assert_eq!(resolve(&s, Some(&c)).options.threshold, None);
        assert_eq!(
            resolve(&PipelineSettings::default(), Some(&c))
                .options
                .threshold,
            Some(0.6)
        );
    }

    #[test]
    fn clouds_of_different_units_are_said() {
        let metres: Vec<Point3> = (0..200)
            .map(|i| {
                let t = i as f64 * 0.1;
                [t.cos(), t.sin(), 0.01 * i as f64]
            })
            .collect();
        let millimetres: Vec<Point3> = metres.iter().map(|p| p.map(|v| v * 1000.0)).collect();
        let half: Vec<Point3> = metres.iter().map(|p| p.map(|v| v * 0.5)).collect();
        let s = PipelineSettings::default();
        let said = |a: &[Point3], b: &[Point3]| {
            s.resolve(None, a, b, "--icp-distance")
                .warnings
                .into_iter()
                .filter(|w| matches!(w, Warning::SizeMismatch { .. }))
                .collect::<Vec<_>>()
        };
        assert_eq!(
            said(&metres, &millimetres),
            [Warning::SizeMismatch {
                larger: "target",
                ratio: 1000
            }]
        );
        let w = said(&millimetres, &metres);
        assert_eq!(
            w,
            [Warning::SizeMismatch {
                larger: "source",
                ratio: 1000
            }]
        );
        let text = w[0].to_string();
        assert!(
            text.contains("1000x the size of the target") && text.contains("units"),
            "{text}"
        );
        assert!(said(&metres, &half).is_empty());
        assert!(said(&metres, &metres).is_empty());
        assert!(
            said(&metres, &[[1.0, 2.0, 3.0]]).is_empty(),
            "a cloud of no extent"
        );
    }

    #[test]
    fn a_released_convention_runs_the_papers_best_row() {
        let s = PipelineSettings::default();
        let c = crate::pipeline::released::released("3dmatch", MatchMap::Sparse).unwrap();
        let r = resolve(&s, Some(&c));
        assert_eq!(r.refine, RefineMethod::Opt);
        assert_eq!(r.options.threshold, Some(0.5));
        assert_eq!(r.options.safeguard, Some(930.0));
        assert_eq!(r.options.voxel, Some(0.05));
        assert_eq!(r.options.num_points, 4096);
        assert!(r.options.center);
        assert_eq!(r.options.rotation_search, RotationSearch::None);
        assert_eq!(r.get("safeguard").unwrap().origin, Origin::Model);
        let c = crate::pipeline::released::released("kitti", MatchMap::Soft).unwrap();
        let r = resolve(&s, Some(&c));
        assert_eq!(r.refine, RefineMethod::Icp);
        assert_eq!(r.icp.as_ref().unwrap().0, 0.6);
        assert_eq!(r.get("icp_distance").unwrap().origin, Origin::Model);
        // An explicit flag still wins over the model's row.
        let s = PipelineSettings {
            refine: Some(RefineMethod::None),
            ..PipelineSettings::default()
        };
        assert_eq!(resolve(&s, Some(&c)).refine, RefineMethod::None);
    }

    #[test]
    fn without_a_convention_the_defaults_are_the_exact_path() {
        let s = PipelineSettings::default();
        s.validate().unwrap();
        let r = resolve(&s, None);
        let o = &r.options;
        let d = RegisterOptions::default();
        assert_eq!(
            (o.num_points, o.max_input_points),
            (d.num_points, d.max_input_points)
        );
        assert_eq!(o.refinement, Refinement::None);
        assert_eq!(
            (o.units, o.rotation_search),
            (Units::Metric, RotationSearch::None)
        );
        assert_eq!(
            (o.map, o.threshold, o.top_n, o.voxel, o.center, o.seed),
            (None, None, None, None, false, 0)
        );
        assert!(r.warnings == [Warning::NoConvention], "{:?}", r.warnings);
        assert_eq!(r.get("num_points").unwrap().origin, Origin::Default);
    }

    #[test]
    fn a_safeguard_off_the_exact_path_is_reported_as_unused() {
        let conv = scan_convention();
        let with_safeguard = PipelineSettings {
            safeguard: Some(Some(930.0)),
            ..PipelineSettings::default()
        };
        let r = resolve(&with_safeguard, Some(&conv));
        assert!(
            r.warnings.contains(&Warning::UnusedSafeguard),
            "{:?}",
            r.warnings
        );
        // A preset is the exact path: the safeguard of 3dmatch-soft-safeguard applies there.
        let preset = PipelineSettings {
            preset: Some(Preset::ThreeDMatchSoftSafeguard),
            ..PipelineSettings::default()
        };
        let r = resolve(&preset, Some(&conv));
        assert_eq!(r.options.safeguard, Some(930.0));
        assert!(r.warnings.is_empty(), "{:?}", r.warnings);
    }

    #[test]
    fn files_in_their_sensors_frames_turn_the_free_space_on_unless_told_otherwise() {
        let conv = scan_convention();
        let origin = |r: &Resolved| {
            r.applied
                .iter()
                .find(|a| a.name == "sensors_at_origin")
                .map(|a| a.origin)
        };
        let kitti = |sensors_at_origin, rotation_search| PipelineSettings {
            sensors_at_origin,
            rotation_search,
            inputs_in_sensor_frames: true,
            ..PipelineSettings::default()
        };
        let r = resolve(&kitti(None, None), Some(&conv));
        assert!(r.options.sensors_at_origin);
        assert_eq!(origin(&r), Some(Origin::InputFormat));
        let r = resolve(&kitti(Some(false), None), Some(&conv));
        assert!(!r.options.sensors_at_origin);
        assert_eq!(origin(&r), Some(Origin::Explicit));
        // On the exact path it goes unused, and unasked, so without a warning.
        let r = resolve(&kitti(None, Some(RotationSearch::None)), Some(&conv));
        assert!(r.warnings.is_empty(), "{:?}", r.warnings);
        let r = resolve(&PipelineSettings::default(), Some(&conv));
        assert!(!r.options.sensors_at_origin);
        assert_eq!(origin(&r), Some(Origin::Default));
    }

    #[test]
    fn verdict_tests_on_the_exact_path_are_reported_as_unused() {
        let conv = scan_convention();
        let on_path = |rotation_search, sensors, reverse| PipelineSettings {
            sensors_at_origin: sensors,
            reverse_check: reverse,
            rotation_search,
            units: Some(Units::Metric),
            ..PipelineSettings::default()
        };
        for (sensors, reverse, warning) in [
            (Some(true), None, Warning::UnusedSensorsAtOrigin),
            (None, Some(true), Warning::UnusedReverseCheck),
        ] {
            let r = resolve(
                &on_path(Some(RotationSearch::None), sensors, reverse),
                Some(&conv),
            );
            assert_eq!(r.options.sensors_at_origin, sensors.is_some());
            assert_eq!(r.options.reverse_check, reverse.is_some());
            assert_eq!(r.warnings, [warning]);
            let r = resolve(
                &on_path(Some(RotationSearch::Data), sensors, reverse),
                Some(&conv),
            );
            assert!(r.warnings.is_empty(), "{:?}", r.warnings);
        }
    }

    #[test]
    fn declared_sensors_without_an_icp_are_reported_as_unused() {
        let conv = scan_convention();
        for (refine, warned) in [
            (RefineMethod::None, true),
            (RefineMethod::Opt, true),
            (RefineMethod::Icp, false),
            (RefineMethod::IcpPlane, false),
        ] {
            let settings = PipelineSettings {
                sensors_at_origin: Some(true),
                refine: Some(refine),
                ..PipelineSettings::default()
            };
            let r = resolve(&settings, Some(&conv));
            let expected = if warned {
                vec![Warning::SensorsAtOriginWithoutIcp { refine }]
            } else {
                Vec::new()
            };
            assert_eq!(r.warnings, expected, "{}", refine.name());
        }
        // Implied by the files' format, not asked for: no warning.
        let implied = PipelineSettings {
            refine: Some(RefineMethod::None),
            inputs_in_sensor_frames: true,
            ..PipelineSettings::default()
        };
        assert!(resolve(&implied, Some(&conv)).warnings.is_empty());
    }

    #[test]
    fn the_model_convention_fills_what_is_not_given() {
        let conv = scan_convention();
        let r = resolve(&PipelineSettings::default(), Some(&conv));
        let o = &r.options;
        assert!(r.warnings.is_empty());
        assert_eq!(
            (o.units, o.voxel, o.num_points, o.center),
            (Units::ScaleFree, Some(0.025), 768, true)
        );
        assert_eq!(o.rotation_search, RotationSearch::Data);
        assert_eq!(r.refine, RefineMethod::IcpPlane);
        assert_eq!(r.get("voxel").unwrap().origin, Origin::Model);
        // the ICP distance from the data: 2 × 0.025 × robust radius (2.5 for TARGET)
        let (d, rule) = r.icp.clone().unwrap();
        assert!((d - 2.0 * 0.025 * 2.5).abs() < 1e-12, "{d} {rule}");
        assert_eq!(r.get("icp_distance").unwrap().origin, Origin::Data);
        // explicit values win and say so
        let s = PipelineSettings {
            num_points: Some(4096),
            rotation_search: Some(RotationSearch::None),
            refine: Some(RefineMethod::None),
            ..Default::default()
        };
        let r = resolve(&s, Some(&conv));
        assert_eq!(
            (r.options.num_points, r.options.rotation_search),
            (4096, RotationSearch::None)
        );
        assert_eq!(r.options.refinement, Refinement::None);
        assert_eq!(r.get("num_points").unwrap().origin, Origin::Explicit);
        // a preset is metric and replaces the convention
        let s = PipelineSettings {
            preset: Some(Preset::ThreeDMatchSoft),
            ..Default::default()
        };
        let r = resolve(&s, Some(&conv));
        assert_eq!(
            (r.options.units, r.options.voxel, r.options.num_points),
            (Units::Metric, Some(0.05), 4096)
        );
        assert_eq!(r.options.rotation_search, RotationSearch::None);
        assert_eq!(r.get("voxel").unwrap().origin, Origin::Preset);
        // metric units forced on a scale-free model: its fractional voxel is not used
        let s = PipelineSettings {
            units: Some(Units::Metric),
            ..Default::default()
        };
        assert_eq!(resolve(&s, Some(&conv)).options.voxel, None);
    }

    #[test]
    fn icp_distance_rule() {
        let s = PipelineSettings {
            refine: Some(RefineMethod::IcpPlane),
            ..Default::default()
        };
        let r = resolve(&s, None);
        let (d, rule) = r.icp.clone().unwrap();
        assert!((d - 0.1).abs() < 1e-12 && rule.contains('%'), "{d} {rule}");
        assert!(matches!(
            r.options.refinement,
            Refinement::Icp {
                method: IcpMethod::PointToPlane,
                ..
            }
        ));
        let s = PipelineSettings {
            voxel: Some(Some(0.1)),
            refine: Some(RefineMethod::Icp),
            ..Default::default()
        };
        assert_eq!(resolve(&s, None).icp, Some((0.2, "2·voxel".to_string())));
        let s = PipelineSettings {
            icp_distance: Some(0.6),
            refine: Some(RefineMethod::None),
            ..Default::default()
        };
        assert!(s.unused_icp_distance());
        assert_eq!(resolve(&s, None).icp, None);
        let s = PipelineSettings {
            icp_distance: Some(0.6),
            refine: Some(RefineMethod::Icp),
            ..Default::default()
        };
        assert_eq!(
            resolve(&s, None).icp,
            Some((0.6, "--icp-distance".to_string()))
        );
    }

    #[test]
    fn invalid_options_are_named() {
        let d = PipelineSettings::default;
        assert_eq!(
            option_name(&PipelineSettings {
                voxel: Some(Some(0.0)),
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
        for n in [1, 31] {
            assert_eq!(
                option_name(&PipelineSettings {
                    num_points: Some(n),
                    ..d()
                }),
                "num_points",
                "num_points {n}"
            );
        }
        for n in [0, 32] {
            PipelineSettings {
                num_points: Some(n),
                ..d()
            }
            .validate()
            .unwrap();
        }
        assert_eq!(
            option_name(&PipelineSettings {
                fitness_distance: Some(-1.0),
                ..d()
            }),
            "fitness_distance"
        );
        assert_eq!(
            option_name(&PipelineSettings {
                threshold: Some(Some(f64::INFINITY)),
                ..d()
            }),
            "threshold"
        );
        assert_eq!(
            option_name(&PipelineSettings {
                safeguard: Some(Some(f64::NAN)),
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
            assert_eq!(m.name().parse::<RefineMethod>().unwrap(), m, "{}", m.name());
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
            refine: Some(RefineMethod::Opt),
            ..Default::default()
        };
        let r = resolve(&s, None);
        assert!(r.refinement_applied(false) && !r.refinement_applied(true));
    }
}
