//! The keyword options of `register` / `register_many`, validated as the Rust command validates
//! them, and their translation into [`RegisterOptions`].

use pcam_core::refine::IcpMethod;
use pcam_core::{MatchMap, PcamError, Point3, Refinement, RegisterOptions};

/// `refine=`: none, icp, icp-plane or opt.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Refine {
    None,
    Icp,
    IcpPlane,
    Opt,
}

impl Refine {
    pub fn name(self) -> &'static str {
        match self {
            Refine::None => "none",
            Refine::Icp => "icp",
            Refine::IcpPlane => "icp-plane",
            Refine::Opt => "opt",
        }
    }

    fn parse(s: Option<&str>) -> Result<Self, PcamError> {
        let Some(s) = s else { return Ok(Refine::None) };
        match s.trim().to_ascii_lowercase().as_str() {
            "none" => Ok(Refine::None),
            "icp" => Ok(Refine::Icp),
            "icp-plane" | "icp_plane" => Ok(Refine::IcpPlane),
            "opt" => Ok(Refine::Opt),
            other => Err(PcamError::InvalidOption {
                name: "refine",
                reason: format!(
                    "unknown method '{other}' (expected None, 'icp', 'icp-plane' or 'opt')"
                ),
            }),
        }
    }
}

/// The options as given to Python, before validation.
pub struct RawOptions<'a> {
    pub voxel: Option<f64>,
    pub num_points: i64,
    pub map: Option<&'a str>,
    pub threshold: Option<f64>,
    pub top_n: Option<i64>,
    pub refine: Option<&'a str>,
    pub icp_distance: Option<f64>,
    pub fitness_distance: Option<f64>,
    pub safeguard: Option<f64>,
    pub center: bool,
    pub seed: i128,
    pub max_points: i64,
}

/// Validated pipeline settings.
#[derive(Clone, Debug)]
pub struct Settings {
    pub map: Option<MatchMap>,
    pub threshold: Option<f64>,
    pub top_n: Option<usize>,
    pub voxel: Option<f64>,
    pub num_points: usize,
    pub center: bool,
    pub refine: Refine,
    pub icp_distance: Option<f64>,
    pub fitness_distance: Option<f64>,
    pub safeguard: Option<f64>,
    pub seed: u64,
    pub max_points: usize,
}

fn invalid(name: &'static str, reason: impl Into<String>) -> PcamError {
    PcamError::InvalidOption {
        name,
        reason: reason.into(),
    }
}

impl Settings {
    pub fn from_raw(r: &RawOptions<'_>) -> Result<Self, PcamError> {
        let positive = |name: &'static str, v: Option<f64>| -> Result<Option<f64>, PcamError> {
            match v {
                Some(x) if !(x > 0.0 && x.is_finite()) => Err(invalid(
                    name,
                    format!("must be a positive finite number, got {x}"),
                )),
                _ => Ok(v),
            }
        };
        let finite = |name: &'static str, v: Option<f64>| -> Result<Option<f64>, PcamError> {
            match v {
                Some(x) if !x.is_finite() => Err(invalid(name, format!("must be finite, got {x}"))),
                _ => Ok(v),
            }
        };
        let map = match r.map {
            None => None,
            Some(m) => Some(
                m.trim()
                    .parse::<MatchMap>()
                    .map_err(|e| invalid("map", e))?,
            ),
        };
        let num_points = usize::try_from(r.num_points).map_err(|_| {
            invalid(
                "num_points",
                format!("must be >= 0 (0 keeps every point), got {}", r.num_points),
            )
        })?;
        let top_n = match r.top_n {
            None => None,
            Some(n) if n < 1 => {
                return Err(invalid("top_n", format!("must be at least 1, got {n}")));
            }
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
        Ok(Settings {
            map,
            threshold: finite("threshold", r.threshold)?,
            top_n,
            voxel: positive("voxel", r.voxel)?,
            num_points,
            center: r.center,
            refine: Refine::parse(r.refine)?,
            icp_distance: positive("icp_distance", r.icp_distance)?,
            fitness_distance: positive("fitness_distance", r.fitness_distance)?,
            safeguard: finite("safeguard", r.safeguard)?,
            seed,
            max_points: r.max_points as usize,
        })
    }

    /// `icp_distance` given without ICP refinement (harmless, probably a mistake).
    pub fn unused_icp_distance(&self) -> bool {
        self.icp_distance.is_some() && !matches!(self.refine, Refine::Icp | Refine::IcpPlane)
    }

    /// The ICP distance actually used, and the rule that gave it (the Rust command's rule).
    pub fn icp_distance_for(&self, target: &[Point3]) -> (f64, &'static str) {
        match self.icp_distance {
            Some(d) => (d, "icp_distance"),
            None => pcam_core::register::default_icp_distance(self.voxel, target),
        }
    }

    /// The ICP distance and its rule when ICP runs.
    pub fn icp_for(&self, target: &[Point3]) -> Option<(f64, &'static str)> {
        match self.refine {
            Refine::Icp | Refine::IcpPlane => Some(self.icp_distance_for(target)),
            Refine::None | Refine::Opt => None,
        }
    }

    pub fn register_options(&self, target: &[Point3]) -> RegisterOptions {
        let refinement = match self.refine {
            Refine::None => Refinement::None,
            Refine::Opt => Refinement::Opt,
            Refine::Icp | Refine::IcpPlane => Refinement::Icp {
                method: if self.refine == Refine::Icp {
                    IcpMethod::PointToPoint
                } else {
                    IcpMethod::PointToPlane
                },
                max_distance: self.icp_distance_for(target).0,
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

    fn raw() -> RawOptions<'static> {
        RawOptions {
            voxel: None,
            num_points: 4096,
            map: None,
            threshold: None,
            top_n: None,
            refine: None,
            icp_distance: None,
            fitness_distance: None,
            safeguard: None,
            center: false,
            seed: 0,
            max_points: 50_000_000,
        }
    }

    fn option_name(r: &RawOptions<'_>) -> &'static str {
        match Settings::from_raw(r) {
            Err(PcamError::InvalidOption { name, .. }) => name,
            other => panic!("expected InvalidOption, got {other:?}"),
        }
    }

    #[test]
    fn defaults_match_register_options_defaults() {
        let s = Settings::from_raw(&raw()).unwrap();
        let o = s.register_options(&[[0.0; 3], [1.0, 0.0, 0.0]]);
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
        let r = RawOptions {
            refine: Some("icp-plane"),
            ..raw()
        };
        let s = Settings::from_raw(&r).unwrap();
        let (d, rule) = s.icp_distance_for(&target);
        assert!((d - 0.1).abs() < 1e-12 && rule.contains('%'));
        assert!(matches!(
            s.register_options(&target).refinement,
            Refinement::Icp {
                method: IcpMethod::PointToPlane,
                ..
            }
        ));
        let s = Settings::from_raw(&RawOptions {
            voxel: Some(0.1),
            refine: Some("icp"),
            ..raw()
        })
        .unwrap();
        assert_eq!(s.icp_for(&target), Some((0.2, "2·voxel")));
        let s = Settings::from_raw(&RawOptions {
            icp_distance: Some(0.6),
            ..raw()
        })
        .unwrap();
        assert!(s.unused_icp_distance());
        assert_eq!(s.icp_for(&target), None);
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
                num_points: -3,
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
        let s = Settings::from_raw(&RawOptions {
            map: Some(" Sparse "),
            seed: (1 << 64) - 1,
            ..raw()
        })
        .unwrap();
        assert_eq!(s.map, Some(MatchMap::Sparse));
        assert_eq!(s.seed, u64::MAX);
    }
}
