//! The JSON record of one registration, defined once: `pcam register` writes it, each pair of
//! `pcam batch` is one, and Python's `Registration.to_dict()` is the same object. Its layout is
//! versioned by [`RECORD_VERSION`] and checked against a committed example
//! (`crates/pcam-core/tests/data/record-v3.json`).

use serde::Serialize;
use serde::ser::SerializeMap;

use crate::metrics::{euler_zyx_deg, matrix_from_isometry};
use crate::options::{Applied, PipelineSettings, Preset, Resolved};
use crate::register::{PointCounts, Registration};
use crate::search::{FineReport, ReasonCode, SearchReport};

/// The record layout's version: raised when a field changes meaning or goes away.
pub const RECORD_VERSION: u32 = 3;

/// The transform convention, written into every record.
pub const CONVENTION: &str =
    "p_target = R p_source + t; target_from_source is row-major 4x4 [R t; 0 0 0 1]";

/// Per-stage timings, serialised as an ordered JSON object.
#[derive(Clone, Debug, Default)]
pub struct Timings(pub Vec<(String, f64)>);

impl Serialize for Timings {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

/// Point counts of the record (`points`).
#[derive(Serialize, Clone, Debug)]
pub struct PointsRecord {
    /// Source point counts after each preprocessing step.
    pub source: PointCounts,
    /// Target point counts after each preprocessing step.
    pub target: PointCounts,
    /// Matches through the network (= sampled source points).
    pub matches: usize,
}

/// The confidences of the matches (`confidence`).
#[derive(Serialize, Clone, Debug)]
pub struct ConfidenceRecord {
    /// Σ of the thresholded (top-N, φ) raw weights, before L1 normalisation: what the
    /// safeguard compares with W.
    pub mass: f64,
    /// Matches kept by top-N and φ (all positive weights without them).
    pub num_above_threshold: usize,
    /// Matches through the network.
    pub num_matches: usize,
    /// Confidence threshold φ applied, if any.
    pub threshold: Option<f64>,
    /// Top-N applied, if any.
    pub top_n: Option<usize>,
    /// Mean raw confidence (sigmoid output).
    pub mean_raw: f64,
    /// Smallest raw confidence.
    pub min_raw: f64,
    /// Largest raw confidence.
    pub max_raw: f64,
}

/// The refinement after the network's pose (`refinement`).
#[derive(Serialize, Clone, Debug)]
pub struct RefinementRecord {
    /// none, icp, icp-plane or opt.
    pub method: &'static str,
    /// ICP's maximum correspondence distance, input units, when ICP runs.
    pub icp_distance: Option<f64>,
    /// How the ICP distance was chosen.
    pub icp_distance_rule: Option<String>,
    /// opt is skipped when the safeguard fires.
    pub applied: bool,
}

/// The model file (`model`).
#[derive(Serialize, Clone, Debug, PartialEq, Eq)]
pub struct ModelRecord {
    /// The model's name.
    pub name: String,
    /// SHA-256 of the model file, hex.
    pub sha256: String,
    /// A path, `embedded` or `bytes`.
    pub origin: String,
}

/// The options of the run (`options`).
#[derive(Serialize, Clone, Debug)]
pub struct OptionsRecord {
    /// The `--config` preset's name, if any.
    pub config: Option<&'static str>,
    /// Voxel size applied, input units.
    pub voxel: Option<f64>,
    /// Sample size per cloud; 0 keeps every point.
    pub num_points: usize,
    /// Whether each cloud was centred on its own mean.
    pub center: bool,
    /// Memory guard: the largest cloud accepted.
    pub max_points: usize,
    /// Worker threads.
    pub threads: usize,
    /// The instruction set pcam's kernels ran at (`avx512`, `avx2`, `generic`): what the CPU
    /// has, capped by `PCAM_SIMD`.
    pub kernels: &'static str,
}

/// The record of one registration.
#[derive(Serialize, Clone, Debug)]
pub struct Record {
    /// The record layout's version ([`RECORD_VERSION`]).
    pub record_version: u32,
    /// Version of the pcam-core crate that wrote the record.
    pub version: &'static str,
    /// The pair's name in a batch.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// The clouds' files (`null` for arrays given in memory).
    pub source: Option<String>,
    /// The target cloud's file.
    pub target: Option<String>,
    /// The transform convention ([`CONVENTION`]).
    pub convention: &'static str,
    /// The estimated pose, row-major 4×4.
    pub target_from_source: [[f64; 4]; 4],
    /// Angle of the rotation, degrees.
    pub rotation_angle_deg: f64,
    /// Length of the translation, input units.
    pub translation_norm: f64,
    /// scipy `as_euler('zyx', degrees=True)` of R.
    pub euler_zyx_deg: [f64; 3],
    /// The pose of the weighted Procrustes alone, before safeguard and refinement.
    pub network_target_from_source: [[f64; 4]; 4],
    /// The ground truth of a batch pair, when the pair list has one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gt: Option<[[f64; 4]; 4]>,
    /// Point counts of both clouds.
    pub points: PointsRecord,
    /// Open3D-style fitness between the (voxelised) clouds at `fitness_distance`.
    pub fitness: f64,
    /// Inlier RMSE at `fitness_distance`, input units.
    pub inlier_rmse: f64,
    /// Distance of `fitness` and `inlier_rmse`, input units.
    pub fitness_distance: f64,
    /// Statistics of the match confidences.
    pub confidence: ConfidenceRecord,
    /// The map used: `soft` or `sparse`.
    pub map: String,
    /// The refinement after the network's pose.
    pub refinement: RefinementRecord,
    /// Safeguard threshold on the confidence mass, if any.
    pub safeguard: Option<f64>,
    /// Whether the safeguard fired.
    pub safeguard_fired: bool,
    /// The weighted points are (nearly) planar: the rotation is less well determined.
    pub planar_warning: bool,
    /// The model that ran.
    pub model: ModelRecord,
    /// Seed of the random sampling and of RANSAC.
    pub seed: u64,
    /// The options of the run.
    pub options: OptionsRecord,
    /// Whether the pose can be trusted; `null`: not assessed (the exact PCAM path).
    pub reliable: Option<bool>,
    /// Why not, when `reliable` is false.
    pub reliability_reasons: Vec<String>,
    /// Which test gave each of `reliability_reasons`, in the same order (`low_fitness`,
    /// `low_fitness_not_tight`, `loose_fit`, `ambiguous`, `free_space_crossed`,
    /// `chosen_over_closer_fit`, `reverse_disagrees`, `fine_refused`).
    pub reliability_codes: Vec<ReasonCode>,
    /// With `sensors_at_origin`: the share of the points one sensor could judge that lie in the
    /// free space it saw, the larger of the two clouds' (`null`: not assessed).
    pub free_space_violation: Option<f64>,
    /// Every setting applied, with its value and origin (explicit, preset, model, data,
    /// input-format, default).
    pub applied: Vec<Applied>,
    /// The rotation search and the convention's scale (`null` on the exact PCAM path).
    pub search: Option<SearchReport>,
    /// The fine stage at the input's resolution, with the pose's information matrix and
    /// uncertainty (`null`: not run: the exact PCAM path, `--fine off`, or no ICP).
    pub fine: Option<FineReport>,
    /// Seconds per stage; `total` is the wall time up to writing this record.
    pub timings_s: Timings,
}

/// What the record needs besides the registration and the resolved options.
pub struct RecordContext<'a> {
    /// The pair's name in a batch.
    pub name: Option<&'a str>,
    /// The source cloud's file (`None` for arrays given in memory).
    pub source: Option<String>,
    /// The target cloud's file (`None` for arrays given in memory).
    pub target: Option<String>,
    /// The ground truth of a batch pair, row-major 4×4, if any.
    pub gt: Option<[[f64; 4]; 4]>,
    /// The model file.
    pub model: ModelRecord,
    /// The settings as the user gave them.
    pub settings: &'a PipelineSettings,
    /// Worker threads.
    pub threads: usize,
    /// Seconds per stage so far, in pipeline order.
    pub timings: Vec<(String, f64)>,
}

impl Record {
    /// The record of registration `r` run with `resolved`.
    pub fn new(ctx: RecordContext<'_>, resolved: &Resolved, r: &Registration) -> Self {
        let raw = &r.weights_raw;
        let n = raw.len();
        let (mut lo, mut hi, mut sum) = (f64::INFINITY, f64::NEG_INFINITY, 0.0);
        for &w in raw {
            let w = w as f64;
            lo = lo.min(w);
            hi = hi.max(w);
            sum += w;
        }
        if n == 0 {
            lo = 0.0;
            hi = 0.0;
        }
        let t = &r.target_from_source;
        let s = ctx.settings;
        Record {
            record_version: RECORD_VERSION,
            version: env!("CARGO_PKG_VERSION"),
            name: ctx.name.map(str::to_string),
            source: ctx.source,
            target: ctx.target,
            convention: CONVENTION,
            target_from_source: matrix_from_isometry(t),
            rotation_angle_deg: t.rotation.angle().to_degrees(),
            translation_norm: t.translation.vector.norm(),
            euler_zyx_deg: euler_zyx_deg(t.rotation.to_rotation_matrix().matrix()),
            network_target_from_source: matrix_from_isometry(&r.network_target_from_source),
            gt: ctx.gt,
            points: PointsRecord {
                source: r.source_counts,
                target: r.target_counts,
                matches: n,
            },
            fitness: r.fitness,
            inlier_rmse: r.inlier_rmse,
            fitness_distance: r.fitness_distance,
            confidence: ConfidenceRecord {
                mass: r.confidence_mass,
                num_above_threshold: r.num_confident,
                num_matches: n,
                threshold: resolved.options.threshold,
                top_n: resolved.options.top_n,
                mean_raw: if n > 0 { sum / n as f64 } else { 0.0 },
                min_raw: lo,
                max_raw: hi,
            },
            map: r.map.to_string(),
            refinement: RefinementRecord {
                method: resolved.refine.name(),
                icp_distance: resolved.icp.as_ref().map(|x| x.0),
                icp_distance_rule: resolved.icp.as_ref().map(|x| x.1.clone()),
                applied: resolved.refinement_applied(r.safeguard_fired),
            },
            safeguard: resolved.options.safeguard,
            safeguard_fired: r.safeguard_fired,
            planar_warning: r.planar_warning,
            model: ctx.model,
            seed: s.seed,
            options: OptionsRecord {
                config: s.preset.map(Preset::name),
                voxel: resolved.options.voxel,
                num_points: resolved.options.num_points,
                center: resolved.options.center,
                max_points: s.max_points,
                threads: ctx.threads,
                kernels: crate::simd::kernel_level(),
            },
            reliable: r.reliability.as_ref().map(|x| x.reliable),
            reliability_reasons: r
                .reliability
                .as_ref()
                .map(|x| x.reasons.clone())
                .unwrap_or_default(),
            reliability_codes: r
                .reliability
                .as_ref()
                .map(|x| x.codes.clone())
                .unwrap_or_default(),
            free_space_violation: r.free_space_violation,
            applied: resolved.applied.clone(),
            search: r.search.clone(),
            fine: r.fine.clone(),
            timings_s: Timings(ctx.timings),
        }
    }

    /// Appends a stage's time, seconds.
    pub fn push_timing(&mut self, stage: &str, seconds: f64) {
        self.timings_s.0.push((stage.to_string(), seconds));
    }

    /// Pretty JSON with arrays of numbers on one line (a 4×4 matrix reads as 4 rows).
    pub fn to_json(&self) -> String {
        to_json_text(self)
    }
}

/// Pretty JSON with arrays of numbers (and nulls) kept on one line, and a final newline.
pub fn to_json_text<T: Serialize>(value: &T) -> String {
    let pretty = serde_json::to_string_pretty(value).expect("records serialise");
    let mut out = compact_number_arrays(&pretty);
    out.push('\n');
    out
}

/// Rewrites every `[ … ]` of numbers (and nulls) of a pretty-printed JSON text onto one line.
fn compact_number_arrays(text: &str) -> String {
    let b = text.as_bytes();
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    let mut in_string = false;
    let mut last = 0;
    while i < b.len() {
        let c = b[i];
        if in_string {
            if c == b'\\' {
                i += 2;
                continue;
            }
            if c == b'"' {
                in_string = false;
            }
        } else if c == b'"' {
            in_string = true;
        } else if c == b'['
            && let Some(len) = b[i + 1..].iter().position(|&x| x == b']')
        {
            let inner = &text[i + 1..i + 1 + len];
            let scalar = inner
                .bytes()
                .all(|x| x.is_ascii_digit() || b".-+eE,nul \n\r\t".contains(&x));
            if scalar && inner.contains('\n') {
                out.push_str(&text[last..i]);
                let items: Vec<&str> = inner
                    .split(',')
                    .map(str::trim)
                    .filter(|t| !t.is_empty())
                    .collect();
                out.push('[');
                out.push_str(&items.join(", "));
                out.push(']');
                i += len + 2;
                last = i;
                continue;
            }
        }
        i += 1;
    }
    out.push_str(&text[last..]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn number_arrays_are_compacted() {
        let v = serde_json::json!({"m": [[1.0, 2.5], [3, -4e-20]], "s": "a[1,\n2]", "e": [], "o": [{"x": [1, 2]}]});
        let t = to_json_text(&v);
        assert!(t.contains("[1.0, 2.5]"), "{t}");
        assert!(t.contains("\"x\": [1, 2]"), "{t}");
        let back: serde_json::Value = serde_json::from_str(&t).unwrap();
        assert_eq!(back, v);
    }
}
