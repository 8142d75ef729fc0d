//! The rotation hypotheses of the search: which rotations of the source are tried, and why.
//! The search's passes take a [`Hypothesis`] list, so a new source of hypotheses (issue #33)
//! only has to produce one.

use std::str::FromStr;

use nalgebra::{Rotation3, Vector3};
use serde::Serialize;

use crate::error::{PcamError, Result, parse_named};

/// Which rotations of the source are tried.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum RotationSearch {
    /// One pass, the source as given (the exact PCAM path).
    None,
    /// Turns about the z axis (gravity-aligned data such as LiDAR): [`YAW_HYPOTHESES`].
    Yaw,
    /// The 24 rotations of the cube, covering SO(3).
    Full,
    /// Hypotheses from the data: the poses FPFH descriptor matches vote for, the best one's
    /// rotation refined by one network pass.
    Data,
    /// `data`, then the 24 of `full` as well when the reliability verdict rejects its pose.
    DataThenFull,
    /// `data` when the model was trained on a limited rotation range, else `none`.
    #[default]
    Auto,
}

/// Number of yaw hypotheses (45° apart).
pub const YAW_HYPOTHESES: usize = 8;

impl RotationSearch {
    /// Every mode, in the order of the help.
    pub const ALL: [RotationSearch; 6] = [
        RotationSearch::None,
        RotationSearch::Yaw,
        RotationSearch::Full,
        RotationSearch::Data,
        RotationSearch::DataThenFull,
        RotationSearch::Auto,
    ];

    /// The name users give: `none`, `yaw`, `full`, `data`, `data-then-full` or `auto`.
    pub fn name(self) -> &'static str {
        match self {
            RotationSearch::None => "none",
            RotationSearch::Yaw => "yaw",
            RotationSearch::Full => "full",
            RotationSearch::Data => "data",
            RotationSearch::DataThenFull => "data-then-full",
            RotationSearch::Auto => "auto",
        }
    }

    /// What the mode tries, in a line (the command's help).
    pub fn description(self) -> &'static str {
        match self {
            RotationSearch::None => "one pass, the source as given (the exact PCAM path)",
            RotationSearch::Yaw => {
                "8 turns about z, 45° apart (gravity-aligned data such as LiDAR)"
            }
            RotationSearch::Full => "the 24 rotations of the cube",
            RotationSearch::Data => {
                "the poses FPFH descriptor matches vote for, the best one's rotation refined by one network pass (the 24 of full when they find none)"
            }
            RotationSearch::DataThenFull => {
                "data, then the 24 of full as well when the reliability verdict rejects its pose (slower, a few more right poses)"
            }
            RotationSearch::Auto => {
                "data when the model was trained on a limited rotation range, else none"
            }
        }
    }

    /// `auto` resolved against the model's trained range (degrees per axis).
    pub fn resolve(self, max_rotation_deg: Option<f64>) -> RotationSearch {
        match self {
            RotationSearch::Auto => match max_rotation_deg {
                Some(a) if a < 180.0 => RotationSearch::Data,
                _ => RotationSearch::None,
            },
            other => other,
        }
    }

    /// Whether the poses of FPFH descriptors are tried.
    pub fn uses_descriptors(self) -> bool {
        matches!(self, RotationSearch::Data | RotationSearch::DataThenFull)
    }

    /// The fixed hypotheses, identity first (`data`: none; `data-then-full`: those of `full`,
    /// its fallback).
    pub fn rotations(self) -> Vec<Rotation3<f64>> {
        match self {
            RotationSearch::Data => Vec::new(),
            RotationSearch::None | RotationSearch::Auto => vec![Rotation3::identity()],
            RotationSearch::Yaw => (0..YAW_HYPOTHESES)
                .map(|k| {
                    let a = k as f64 * std::f64::consts::TAU / YAW_HYPOTHESES as f64;
                    Rotation3::from_axis_angle(&Vector3::z_axis(), a)
                })
                .collect(),
            RotationSearch::Full | RotationSearch::DataThenFull => cube_rotations(),
        }
    }
}

impl FromStr for RotationSearch {
    type Err = PcamError;
    fn from_str(s: &str) -> Result<Self> {
        parse_named(
            "rotation_search",
            "mode",
            s,
            &RotationSearch::ALL,
            RotationSearch::name,
        )
    }
}

/// The 24 proper rotations that map the coordinate axes onto themselves (signed permutation
/// matrices of determinant +1), identity first. Every rotation lies within 62.8° of one of them.
pub fn cube_rotations() -> Vec<Rotation3<f64>> {
    let perms = [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ];
    let mut out = Vec::with_capacity(24);
    for p in perms {
        for signs in 0..8u32 {
            let mut m = nalgebra::Matrix3::<f64>::zeros();
            for (row, &col) in p.iter().enumerate() {
                m[(row, col)] = if signs & (1 << row) != 0 { -1.0 } else { 1.0 };
            }
            if m.determinant() > 0.0 {
                out.push(Rotation3::from_matrix_unchecked(m));
            }
        }
    }
    out
}

/// One rotation of the source the search tries, and why it was tried.
#[derive(Clone, Debug, PartialEq)]
pub struct Hypothesis {
    /// The rotation applied to the normalised source about its centre.
    pub rotation: Rotation3<f64>,
    /// Why it was tried (`as given`, `yaw 45°`, `cube rotation 3`, `fpfh descriptors`): the
    /// record's `search.hypothesis_labels`.
    pub label: String,
}

impl RotationSearch {
    /// The hypotheses of this mode, identity first, each labelled by its source.
    pub fn hypotheses(self) -> Vec<Hypothesis> {
        let rotations = self.rotations();
        rotations
            .into_iter()
            .enumerate()
            .map(|(k, rotation)| Hypothesis {
                rotation,
                label: match self {
                    RotationSearch::None | RotationSearch::Auto => "as given".to_string(),
                    RotationSearch::Yaw => {
                        format!("yaw {}°", k * 360 / YAW_HYPOTHESES)
                    }
                    RotationSearch::Full | RotationSearch::Data | RotationSearch::DataThenFull => {
                        format!("cube rotation {k}")
                    }
                },
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cube_group_has_24_distinct_proper_rotations_covering_so3() {
        let g = cube_rotations();
        assert_eq!(g.len(), 24);
        assert!(g[0].angle().abs() < 1e-12);
        for (i, a) in g.iter().enumerate() {
            assert!(
                (a.matrix().determinant() - 1.0).abs() < 1e-12,
                "rotation {i}"
            );
            for (j, b) in g.iter().enumerate().skip(i + 1) {
                assert!(a.angle_to(b) > 1.0, "rotations {i} and {j}");
            }
        }
        // covering radius: random rotations are within 62.8° of the group
        let mut worst = 0.0f64;
        for k in 0..2000 {
            let axis = Vector3::new(
                (k as f64 * 0.37).sin(),
                (k as f64 * 0.71).cos(),
                (k as f64 * 1.3).sin(),
            );
            let r = Rotation3::from_axis_angle(
                &nalgebra::Unit::new_normalize(axis),
                (k as f64 * 0.113) % std::f64::consts::PI,
            );
            let d = g
                .iter()
                .map(|h| h.angle_to(&r))
                .fold(f64::INFINITY, f64::min);
            worst = worst.max(d);
        }
        assert!(worst.to_degrees() < 62.9, "{}", worst.to_degrees());
    }

    #[test]
    fn modes_parse_and_resolve() {
        for m in [
            RotationSearch::None,
            RotationSearch::Yaw,
            RotationSearch::Full,
            RotationSearch::Data,
            RotationSearch::Auto,
        ] {
            assert_eq!(
                m.name().parse::<RotationSearch>().unwrap(),
                m,
                "{}",
                m.name()
            );
        }
        assert!(" x ".parse::<RotationSearch>().is_err());
        assert_eq!(
            RotationSearch::Auto.resolve(Some(45.0)),
            RotationSearch::Data
        );
        assert_eq!(
            RotationSearch::Auto.resolve(Some(180.0)),
            RotationSearch::None
        );
        assert_eq!(RotationSearch::Auto.resolve(None), RotationSearch::None);
        assert_eq!(RotationSearch::Yaw.rotations().len(), YAW_HYPOTHESES);
        assert_eq!(RotationSearch::None.rotations().len(), 1);
    }

    #[test]
    fn hypotheses_carry_the_rotations_and_their_labels() {
        let h = RotationSearch::Yaw.hypotheses();
        assert_eq!(h.len(), YAW_HYPOTHESES);
        assert_eq!(h[2].label, "yaw 90°");
        assert!((h[2].rotation.angle() - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        let full = RotationSearch::Full.hypotheses();
        assert_eq!(full.len(), 24);
        assert_eq!(full[5].rotation, cube_rotations()[5]);
        assert_eq!(full[5].label, "cube rotation 5");
        assert_eq!(RotationSearch::None.hypotheses()[0].label, "as given");
    }
}
