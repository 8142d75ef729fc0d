//! The keyword options of `register`, `register_many` and `Model.register`, defined once: their
//! names, Python types and defaults ([`RawOptions`], taken from a call's `**options`), converted
//! from Python's integers and strings, then validated by the core's [`PipelineSettings`], exactly
//! as the Rust command does.

use pcam_core::{MatchMap, PcamError, PipelineSettings, RefineMethod};
use pyo3::conversion::FromPyObjectOwned;
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// The settings of one registration (the core's, shared with the command).
pub type Settings = PipelineSettings;

/// The ICP-distance rule recorded when the user gave the distance.
pub const ICP_DISTANCE_RULE: &str = "icp_distance";

/// The options struct, its defaults, its keyword names and the keyword → field conversion, from
/// one list: `name: Rust type (as a pyo3 parameter of that type converts it) = default`.
macro_rules! keyword_options {
    ($($(#[$doc:meta])* $name:ident: $ty:ty = $default:expr,)*) => {
        /// The options as given to Python, before validation.
        #[derive(Clone, Debug, PartialEq)]
        pub struct RawOptions {
            $($(#[$doc])* pub $name: $ty,)*
        }

        impl Default for RawOptions {
            fn default() -> Self {
                RawOptions { $($name: $default,)* }
            }
        }

        /// The option keywords, in the order of the stubs.
        pub const OPTION_NAMES: &[&str] = &[$(stringify!($name)),*];

        impl RawOptions {
            /// Sets the option `key` from `value`; `None` when there is no such option.
            fn set(&mut self, key: &str, value: &Bound<'_, PyAny>) -> Option<PyResult<()>> {
                match key {
                    $(stringify!($name) => Some(
                        extract_option::<$ty>(value, stringify!($name)).map(|v| self.$name = v),
                    ),)*
                    _ => None,
                }
            }

            /// The defaults, as Python values: `{name: default}` in [`OPTION_NAMES`] order.
            pub fn defaults_dict<'py>(py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
                let d = RawOptions::default();
                let out = PyDict::new(py);
                $(out.set_item(stringify!($name), &d.$name)?;)*
                Ok(out)
            }
        }
    };
}

keyword_options! {
    voxel: Option<f64> = None,
    num_points: Option<i64> = None,
    map: Option<String> = None,
    threshold: Option<f64> = None,
    top_n: Option<i64> = None,
    refine: Option<String> = None,
    icp_distance: Option<f64> = None,
    fitness_distance: Option<f64> = None,
    safeguard: Option<f64> = None,
    center: Option<bool> = None,
    rotation_search: Option<String> = None,
    units: Option<String> = None,
    precision: Option<String> = None,
    seed: i128 = 0,
    max_points: i64 = PipelineSettings::default().max_points as i64,
    fine: Option<bool> = None,
    sensors_at_origin: Option<bool> = None,
    reverse_check: Option<bool> = None,
}

/// `value` as the option `name`: the conversion of a pyo3 parameter of type `T`, and its error
/// (the same exception, with the note "while processing 'name'", as pyo3 adds to it).
fn extract_option<'py, T: FromPyObjectOwned<'py>>(
    value: &Bound<'py, PyAny>,
    name: &str,
) -> PyResult<T> {
    value.extract::<T>().map_err(|e| {
        let e: PyErr = e.into();
        let py = value.py();
        let _ = e
            .value(py)
            .call_method1("add_note", (format!("while processing '{name}'"),));
        e
    })
}

impl RawOptions {
    /// The options of a call's `**options`: every keyword must be one of [`OPTION_NAMES`]; a
    /// wrong type raises what the parameter's conversion raises (TypeError, OverflowError),
    /// noted with the keyword, and an unknown keyword the TypeError of Python's own functions,
    /// followed by the valid keywords (`own`, the function's other keyword parameters, then the
    /// options).
    pub fn from_kwargs(
        kwargs: Option<&Bound<'_, PyDict>>,
        function: &str,
        own: &[&str],
    ) -> PyResult<Self> {
        let mut raw = RawOptions::default();
        let Some(kwargs) = kwargs else {
            return Ok(raw);
        };
        for (key, value) in kwargs.iter() {
            let key: String = key.extract()?;
            match raw.set(&key, &value) {
                Some(r) => r?,
                None => {
                    let valid: Vec<&str> = own.iter().chain(OPTION_NAMES).copied().collect();
                    return Err(PyTypeError::new_err(format!(
                        "{function}() got an unexpected keyword argument '{key}' (the keywords \
                         are {})",
                        valid.join(", ")
                    )));
                }
            }
        }
        Ok(raw)
    }
}

fn invalid(name: &'static str, reason: impl Into<String>) -> PcamError {
    PcamError::InvalidOption {
        name,
        reason: reason.into(),
    }
}

/// Python's values into the core's settings: integer ranges and names here, every other
/// domain check in [`PipelineSettings::validate`].
pub fn settings_from_raw(r: &RawOptions) -> Result<Settings, PcamError> {
    let map = r.map.as_deref().map(str::parse::<MatchMap>).transpose()?;
    let refine = r
        .refine
        .as_deref()
        .map(str::parse::<RefineMethod>)
        .transpose()?;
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
        .as_deref()
        .map(str::parse::<pcam_core::RotationSearch>)
        .transpose()?;
    let units = r
        .units
        .as_deref()
        .map(str::parse::<pcam_core::Units>)
        .transpose()?;
    let precision = r
        .precision
        .as_deref()
        .map(str::parse::<pcam_core::Precision>)
        .transpose()?;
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
        precision,
        fine: r.fine,
        sensors_at_origin: r.sensors_at_origin,
        reverse_check: r.reverse_check,
        inputs_in_sensor_frames: false,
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

    fn raw() -> RawOptions {
        RawOptions::default()
    }

    fn option_name(r: &RawOptions) -> &'static str {
        match settings_from_raw(r) {
            Err(PcamError::InvalidOption { name, .. }) => name,
            other => panic!("expected InvalidOption, got {other:?}"),
        }
    }

    #[test]
    fn defaults_are_the_stubs() {
        let d = raw();
        assert_eq!((d.seed, d.max_points), (0, 50_000_000));
        assert_eq!(OPTION_NAMES.len(), 18);
        assert_eq!(OPTION_NAMES[0], "voxel");
        assert_eq!(OPTION_NAMES[12], "precision");
        assert_eq!(OPTION_NAMES[14], "max_points");
        assert_eq!(OPTION_NAMES[15], "fine");
        assert_eq!(OPTION_NAMES[16], "sensors_at_origin");
        assert_eq!(OPTION_NAMES[17], "reverse_check");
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
        let resolve = |r: &RawOptions| {
            settings_from_raw(r)
                .unwrap()
                .resolve(None, &target, &target, ICP_DISTANCE_RULE)
        };
        let r = resolve(&RawOptions {
            refine: Some("icp-plane".into()),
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
            refine: Some("icp".into()),
            ..raw()
        });
        assert_eq!(r.icp, Some((0.2, "2·voxel".to_string())));
        let raw_unused = RawOptions {
            icp_distance: Some(0.6),
            refine: Some("none".into()),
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
            rotation_search: Some("yaw".into()),
            units: Some("scale-free".into()),
            ..raw()
        })
        .unwrap();
        assert_eq!(s.rotation_search, Some(pcam_core::RotationSearch::Yaw));
        assert_eq!(s.units, Some(pcam_core::Units::ScaleFree));
        assert_eq!(
            option_name(&RawOptions {
                rotation_search: Some("spin".into()),
                ..raw()
            }),
            "rotation_search"
        );
        assert_eq!(
            option_name(&RawOptions {
                units: Some("feet".into()),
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
                map: Some("dense".into()),
                ..raw()
            }),
            "map"
        );
        assert_eq!(
            option_name(&RawOptions {
                refine: Some("x".into()),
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
            map: Some(" Sparse ".into()),
            seed: (1 << 64) - 1,
            ..raw()
        })
        .unwrap();
        assert_eq!(s.map, Some(MatchMap::Sparse));
        assert_eq!(s.seed, u64::MAX);
    }
}
