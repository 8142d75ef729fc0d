//! The input convention a model was trained in, carried in its safetensors metadata
//! (`pcam_convention`, JSON), and the scale-free normalisation that applies it.
//!
//! A model trained on clouds normalised by their extent (`units: "scale-free"`) sees any input
//! the same way whatever its units: one robust radius `r` for both clouds (the larger of the two
//! 95th-percentile distances to the cloud's centroid), points beyond `2r` from their centroid
//! dropped, a voxel of `r · voxel`, a seeded sample of `num_points`, each sample centred on its
//! mean and both scaled by one factor so that the larger fits the unit sphere. `training/pcam_train/
//! data.py::scan_convention` makes the training pairs the same way.

use serde::{Deserialize, Serialize};

use super::types::RefineMethod;
pub use super::types::Units;
use crate::attention::MatchMap;
use crate::error::{PcamError, Result};
use crate::geometry::{Point3, squared_distance};
use crate::sampling;

/// Metadata key of the convention.
pub const METADATA_KEY: &str = "pcam_convention";
/// The format version this engine writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// Quantile of the point-to-centroid distances that defines a cloud's robust radius.
pub const RADIUS_QUANTILE: f64 = 0.95;
/// Points farther than this many robust radii from their cloud's centroid are left out.
pub const CLIP_FACTOR: f64 = 2.0;

/// How a model expects its input (written by `pcam_train.export` / `pcam_train.convert`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputConvention {
    /// Version of this metadata format ([`FORMAT_VERSION`]).
    pub format_version: u32,
    /// Units of the convention's sizes.
    pub units: Units,
    /// Voxel size in `units` (a fraction of the robust radius when scale-free); `None`: none.
    pub voxel: Option<f64>,
    /// Points sampled per cloud after voxelisation; 0 keeps every point.
    pub num_points: usize,
    /// Each cloud centred on its own mean (always so when scale-free).
    pub center: bool,
    /// `"soft"` or `"sparse"`.
    pub map: String,
    /// Confidence threshold φ of the model's best configuration, if any.
    pub threshold: Option<f64>,
    /// Keep only the `top_n` most confident pairs in the model's best configuration, if any.
    pub top_n: Option<usize>,
    /// The largest rotation per axis (degrees) of the training pairs; 180: any rotation.
    pub max_rotation_deg: f64,
    /// Refinement of the model's best configuration (`none`, `icp`, `icp-plane`, `opt`);
    /// absent: the default pipeline's point-to-plane ICP.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refine: Option<String>,
    /// ICP distance of that configuration, in input units (metric conventions only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub icp_distance: Option<f64>,
    /// DGR safeguard threshold (sum of the confidence weights) of that configuration.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub safeguard: Option<f64>,
}

impl InputConvention {
    /// Parses and checks the metadata value.
    pub fn from_json(text: &str) -> Result<Self> {
        let c: InputConvention =
            serde_json::from_str(text).map_err(|e| PcamError::InvalidOption {
                name: "pcam_convention",
                reason: format!("the model's input convention is malformed: {e}"),
            })?;
        c.validate()?;
        Ok(c)
    }

    /// Serialises the convention as the metadata's JSON value.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("the convention serialises")
    }

    /// Checks the format version and every value's domain.
    pub fn validate(&self) -> Result<()> {
        let bad = |reason: String| {
            Err(PcamError::InvalidOption {
                name: "pcam_convention",
                reason,
            })
        };
        if self.format_version != FORMAT_VERSION {
            return bad(format!(
                "format version {} is not supported (this engine reads {FORMAT_VERSION})",
                self.format_version
            ));
        }
        if let Some(v) = self.voxel
            && !(v > 0.0 && v.is_finite())
        {
            return bad(format!("voxel must be positive, got {v}"));
        }
        if self.map.parse::<MatchMap>().is_err() {
            return bad(format!("unknown map '{}'", self.map));
        }
        if let Some(r) = &self.refine
            && r.parse::<RefineMethod>().is_err()
        {
            return bad(format!("unknown refine '{r}'"));
        }
        for (name, v) in [
            ("icp_distance", self.icp_distance),
            ("safeguard", self.safeguard),
        ] {
            if let Some(v) = v
                && !(v > 0.0 && v.is_finite())
            {
                return bad(format!("{name} must be positive, got {v}"));
            }
        }
        if !(self.max_rotation_deg > 0.0 && self.max_rotation_deg <= 180.0) {
            return bad(format!(
                "max_rotation_deg must lie in (0, 180], got {}",
                self.max_rotation_deg
            ));
        }
        Ok(())
    }

    /// The match map named by `map` (soft when it does not parse).
    pub fn match_map(&self) -> MatchMap {
        self.map.parse().unwrap_or_default()
    }

    /// The refinement the model asks for, if it names one (validated).
    pub fn refine_method(&self) -> Option<RefineMethod> {
        self.refine.as_deref().and_then(|r| r.parse().ok())
    }
}

/// The `q`-quantile of the distances of `points` to their centroid (linear interpolation between
/// order statistics, as numpy's default).
pub fn radius_quantile(points: &[Point3], q: f64) -> f64 {
    if points.is_empty() {
        return 0.0;
    }
    let c = sampling::centroid(points);
    let mut d: Vec<f64> = points
        .iter()
        .map(|p| squared_distance(p, &c).sqrt())
        .collect();
    let pos = q.clamp(0.0, 1.0) * (d.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let (_, &mut a, upper) = d.select_nth_unstable_by(lo, f64::total_cmp);
    let frac = pos - lo as f64;
    if frac == 0.0 || upper.is_empty() {
        return a;
    }
    let b = upper.iter().copied().fold(f64::INFINITY, f64::min);
    a + frac * (b - a)
}

/// Each cloud's robust radius (the [`RADIUS_QUANTILE`] of its distances to its centroid).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RobustRadii {
    /// Robust radius of the source cloud, input units.
    pub source: f64,
    /// Robust radius of the target cloud, input units.
    pub target: f64,
}

impl RobustRadii {
    /// Both clouds' robust radii.
    pub fn of(source: &[Point3], target: &[Point3]) -> Self {
        RobustRadii {
            source: radius_quantile(source, RADIUS_QUANTILE),
            target: radius_quantile(target, RADIUS_QUANTILE),
        }
    }

    /// The radius both clouds are measured by: the larger.
    pub fn shared(&self) -> f64 {
        self.source.max(self.target)
    }
}

/// The robust radius shared by both clouds.
pub fn shared_radius(source: &[Point3], target: &[Point3]) -> f64 {
    RobustRadii::of(source, target).shared()
}

/// The points within `CLIP_FACTOR · radius` of the cloud's centroid.
pub fn clip_outliers(points: &[Point3], radius: f64) -> Vec<Point3> {
    let c = sampling::centroid(points);
    let r2 = (CLIP_FACTOR * radius).powi(2);
    points
        .iter()
        .filter(|p| squared_distance(p, &c) <= r2)
        .copied()
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_round_trip_and_errors() {
        let c = crate::pipeline::released::released("3dmatch", MatchMap::Soft).unwrap();
        assert_eq!(InputConvention::from_json(&c.to_json()).unwrap(), c);
        let bad = c
            .to_json()
            .replace("\"format_version\":1", "\"format_version\":9");
        let e = InputConvention::from_json(&bad).unwrap_err().to_string();
        assert!(e.contains("format version 9"), "{e}");
        let e = InputConvention::from_json("{\"units\":\"parsecs\"}")
            .unwrap_err()
            .to_string();
        assert!(e.contains("malformed"), "{e}");
    }

    #[test]
    fn quantile_matches_numpy_linear_interpolation() {
        // distances 0..=10 along x about centroid 5: |x - 5| = 5,4,3,2,1,0,1,2,3,4,5
        let pts: Vec<Point3> = (0..=10).map(|i| [i as f64, 0.0, 0.0]).collect();
        // numpy.quantile([0,1,1,2,2,3,3,4,4,5,5], 0.95) = 5.0; at 0.5 = 3.0; at 0.25 = 1.5
        assert!((radius_quantile(&pts, 0.95) - 5.0).abs() < 1e-12);
        assert!((radius_quantile(&pts, 0.5) - 3.0).abs() < 1e-12);
        assert!((radius_quantile(&pts, 0.25) - 1.5).abs() < 1e-12);
        let clipped = clip_outliers(&pts, 1.0);
        assert_eq!(clipped.len(), 5); // |x - 5| <= 2
    }
}
