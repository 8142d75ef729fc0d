//! The keyword options of `register` / `register_many`: converted from Python's integers and
//! strings, then validated by the core's [`PipelineSettings`], exactly as the Rust command does.

use pcam_core::{MatchMap, PcamError, PipelineSettings, RefineMethod};

/// The settings of one registration (the core's, shared with the command).
pub type Settings = PipelineSettings;

/// The ICP-distance rule recorded when the user gave the distance.
pub const ICP_DISTANCE_RULE: &str = "icp_distance";

/// The options as given to Python, before validation.
pub struct RawOptions<'a> {
    pub voxel: Option<f64>,
    pub num_points: Option<i64>,
    pub map: Option<&'a str>,
    pub threshold: Option<f64>,
    pub top_n: Option<i64>,
    pub refine: Option<&'a str>,
    pub icp_distance: Option<f64>,
    pub fitness_distance: Option<f64>,
    pub safeguard: Option<f64>,
    pub center: Option<bool>,
    pub rotation_search: Option<&'a str>,
    pub units: Option<&'a str>,
    pub seed: i128,
    pub max_points: i64,
}

fn invalid(name: &'static str, reason: impl Into<String>) -> PcamError {
    PcamError::InvalidOption {
        name,
        reason: reason.into(),
    }
}

/// Python's values into the core's settings: integer ranges and names here, every other
/// domain check in [`PipelineSettings::validate`].
pub fn settings_from_raw(r: &RawOptions<'_>) -> Result<Settings, PcamError> {
    let map = match r.map {
        None => None,
        Some(m) => Some(
            m.trim()
                .parse::<MatchMap>()
                .map_err(|e| invalid("map", e))?,
        ),
    };
    let refine = r.refine.map(str::parse::<RefineMethod>).transpose()?;
    let num_points = r
        .num_points
        .map(|n| {
            usize::try_from(n).map_err(|_| {
                invalid(
                    "num_points",
                    format!("must be >= 0 (0 keeps every point), got {n}"),
                )
            })
        })
        .transpose()?;
    let rotation_search = r
        .rotation_search
        .map(str::parse::<pcam_core::RotationSearch>)
        .transpose()?;
    let units = match r.units.map(|u| u.trim().to_ascii_lowercase()) {
        None => None,
        Some(u) if u == "scale-free" || u == "scale_free" => Some(pcam_core::Units::ScaleFree),
        Some(u) if u == "metric" => Some(pcam_core::Units::Metric),
        Some(u) => {
            return Err(invalid(
                "units",
                format!("unknown units '{u}' (expected 'scale-free' or 'metric')"),
            ));
        }
    };
    let top_n = match r.top_n {
        None => None,
        Some(n) if n < 1 => return Err(invalid("top_n", format!("must be at least 1, got {n}"))),
        Some(n) => Some(n as usize),
    };
    if r.max_points < 1 {
        return Err(invalid(
            "max_points",
            format!("must be at least 1, got {}", r.max_points),
        ));
    }
    let seed = u64::try_from(r.seed)
        .map_err(|_| invalid("seed", format!("must be in [0, 2**64), got {}", r.seed)))?;
    let s = PipelineSettings {
        preset: None,
        rotation_search,
        units,
        map,
        threshold: r.threshold.map(Some),
        top_n,
        voxel: r.voxel.map(Some),
        num_points,
        center: r.center,
        refine,
        icp_distance: r.icp_distance,
        fitness_distance: r.fitness_distance,
        safeguard: r.safeguard.map(Some),
        seed,
        max_points: r.max_points as usize,
    };
    s.validate()?;
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use pcam_core::refine::IcpMethod;
    use pcam_core::{Refinement, RegisterOptions};

    fn raw() -> RawOptions<'static> {
        RawOptions {
            voxel: None,
            num_points: None,
            map: None,
            threshold: None,
            top_n: None,
            refine: None,
            icp_distance: None,
            fitness_distance: None,
            safeguard: None,
            center: None,
            rotation_search: None,
            units: None,
            seed: 0,
            max_points: 50_000_000,
        }
    }

    fn option_name(r: &RawOptions<'_>) -> &'static str {
        match settings_from_raw(r) {
            Err(PcamError::InvalidOption { name, .. }) => name,
            other => panic!("expected InvalidOption, got {other:?}"),
        }
    }

    #[test]
    fn defaults_match_register_options_defaults() {
        let s = settings_from_raw(&raw()).unwrap();
        let t = [[0.0; 3], [1.0, 0.0, 0.0]];
        let o = s.resolve(None, &t, &t, ICP_DISTANCE_RULE).options;
        let d = RegisterOptions::default();
        assert_eq!(o.num_points, d.num_points);
        assert_eq!(o.max_input_points, d.max_input_points);
        assert_eq!(o.refinement, Refinement::None);
        assert_eq!(
            (o.map, o.threshold, o.top_n, o.voxel, o.center, o.seed),
            (None, None, None, None, false, 0)
        );
    }

    #[test]
    fn icp_distance_rule_is_the_commands() {
        let target = [[0.0; 3], [3.0, 4.0, 0.0]];
        let resolve = |r: &RawOptions<'_>| {
            settings_from_raw(r)
                .unwrap()
                .resolve(None, &target, &target, ICP_DISTANCE_RULE)
        };
        let r = resolve(&RawOptions {
            refine: Some("icp-plane"),
            ..raw()
        });
        let (d, rule) = r.icp.clone().unwrap();
        assert!((d - 0.1).abs() < 1e-12 && rule.contains('%'));
        assert!(matches!(
            r.options.refinement,
            Refinement::Icp {
                method: IcpMethod::PointToPlane,
                ..
            }
        ));
        let r = resolve(&RawOptions {
            voxel: Some(0.1),
            refine: Some("icp"),
            ..raw()
        });
        assert_eq!(r.icp, Some((0.2, "2·voxel".to_string())));
        let raw_unused = RawOptions {
            icp_distance: Some(0.6),
            refine: Some("none"),
            ..raw()
        };
        assert!(
            settings_from_raw(&raw_unused)
                .unwrap()
                .unused_icp_distance()
        );
        assert_eq!(resolve(&raw_unused).icp, None);
    }

    #[test]
    fn new_settings_parse() {
        let s = settings_from_raw(&RawOptions {
            rotation_search: Some("yaw"),
            units: Some("scale-free"),
            ..raw()
        })
        .unwrap();
        assert_eq!(s.rotation_search, Some(pcam_core::RotationSearch::Yaw));
        assert_eq!(s.units, Some(pcam_core::Units::ScaleFree));
        assert_eq!(
            option_name(&RawOptions {
                rotation_search: Some("spin"),
                ..raw()
            }),
            "rotation_search"
        );
        assert_eq!(
            option_name(&RawOptions {
                units: Some("feet"),
                ..raw()
            }),
            "units"
        );
    }

    #[test]
    fn invalid_options_are_named() {
        assert_eq!(
            option_name(&RawOptions {
                voxel: Some(0.0),
                ..raw()
            }),
            "voxel"
        );
        assert_eq!(
            option_name(&RawOptions {
                map: Some("dense"),
                ..raw()
            }),
            "map"
        );
        assert_eq!(
            option_name(&RawOptions {
                refine: Some("x"),
                ..raw()
            }),
            "refine"
        );
        assert_eq!(
            option_name(&RawOptions {
                top_n: Some(0),
                ..raw()
            }),
            "top_n"
        );
        assert_eq!(
            option_name(&RawOptions {
                num_points: Some(-3),
                ..raw()
            }),
            "num_points"
        );
        assert_eq!(option_name(&RawOptions { seed: -1, ..raw() }), "seed");
        assert_eq!(
            option_name(&RawOptions {
                seed: 1 << 64,
                ..raw()
            }),
            "seed"
        );
        assert_eq!(
            option_name(&RawOptions {
                max_points: 0,
                ..raw()
            }),
            "max_points"
        );
        assert_eq!(
            option_name(&RawOptions {
                safeguard: Some(f64::NAN),
                ..raw()
            }),
            "safeguard"
        );
        assert_eq!(
            option_name(&RawOptions {
                threshold: Some(f64::INFINITY),
                ..raw()
            }),
            "threshold"
        );
        let s = settings_from_raw(&RawOptions {
            map: Some(" Sparse "),
            seed: (1 << 64) - 1,
            ..raw()
        })
        .unwrap();
        assert_eq!(s.map, Some(MatchMap::Sparse));
        assert_eq!(s.seed, u64::MAX);
    }
}
