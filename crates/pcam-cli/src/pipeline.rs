//! From command-line options to a registration, and from a registration to its JSON record.

use std::path::Path;
use std::time::Instant;

use anyhow::{Result, bail};
use pcam_core::metrics::{euler_zyx_deg, matrix_from_isometry};
use pcam_core::register::PointCounts;
use pcam_core::{MatchMap, Point3, Registration};
use pcam_core::{PcamError, PipelineSettings, Preset};
use serde::Serialize;
use serde::ser::SerializeMap;

use crate::cli::{MapArg, Maybe, PipelineArgs, RefineArg};
use crate::model::LoadedModel;

/// The ICP-distance rule recorded when the user gave the distance.
const ICP_DISTANCE_RULE: &str = "--icp-distance";

pub const CONVENTION: &str =
    "p_target = R p_source + t; target_from_source is row-major 4x4 [R t; 0 0 0 1]";

/// The resolved pipeline settings (explicit options over the --config preset over defaults):
/// the core's [`PipelineSettings`] plus the preset they came from.
#[derive(Clone, Debug)]
pub struct Settings {
    pub preset: Option<Preset>,
    pub pipeline: PipelineSettings,
    pub explicit_none: ExplicitNone,
}

impl std::ops::Deref for Settings {
    type Target = PipelineSettings;
    fn deref(&self) -> &PipelineSettings {
        &self.pipeline
    }
}

impl Settings {
    pub fn from_args(a: &PipelineArgs) -> Result<Self> {
        let pipeline = PipelineSettings {
            preset: a.config,
            map: a.map.map(|m| match m {
                MapArg::Soft => MatchMap::Soft,
                MapArg::Sparse => MatchMap::Sparse,
            }),
            // "none" given explicitly is a value of its own: it overrides the preset.
            threshold: a.threshold.map(|m| m.0).unwrap_or(None),
            top_n: a.top.map(|m| m.0).unwrap_or(None),
            voxel: a.voxel.map(|m| m.0).unwrap_or(None),
            num_points: a.num_points,
            center: if a.center {
                Some(true)
            } else if a.no_center {
                Some(false)
            } else {
                None
            },
            refine: a.refine.map(RefineArg::method),
            icp_distance: a.icp_distance,
            fitness_distance: a.fitness_distance,
            safeguard: a.safeguard.map(|m| m.0).unwrap_or(None),
            seed: a.seed,
            max_points: a.max_points,
            rotation_search: a.rotation_search.map(|m| m.mode()),
            units: a.units.map(|u| u.units()),
        };
        let explicit_none = ExplicitNone {
            threshold: matches!(a.threshold, Some(Maybe(None))),
            voxel: matches!(a.voxel, Some(Maybe(None))),
            safeguard: matches!(a.safeguard, Some(Maybe(None))),
        };
        // Checks what can be checked before reading any file, naming the option as typed.
        pipeline.validate().map_err(|e| match e {
            PcamError::InvalidOption { name, reason } => {
                let flag = if name == "top_n" {
                    "top".to_string()
                } else {
                    name.replace('_', "-")
                };
                anyhow::anyhow!("invalid option --{flag}: {reason}")
            }
            other => anyhow::Error::new(other),
        })?;
        if pipeline.unused_icp_distance() {
            // Harmless, but probably a mistake: say so without failing.
            crate::warn(&format!(
                "--icp-distance has no effect with --refine {}",
                pipeline.refine.map(|r| r.name()).unwrap_or("none")
            ));
        }
        Ok(Settings {
            preset: a.config,
            pipeline,
            explicit_none,
        })
    }

    /// The one resolution step (core), with "none" given on the command line honoured.
    pub fn resolve(
        &self,
        convention: Option<&pcam_core::InputConvention>,
        source: &[Point3],
        target: &[Point3],
    ) -> pcam_core::Resolved {
        let mut r = self
            .pipeline
            .resolve(convention, source, target, ICP_DISTANCE_RULE);
        let o = &mut r.options;
        if self.explicit_none.threshold {
            o.threshold = None;
        }
        if self.explicit_none.voxel {
            o.voxel = None;
        }
        if self.explicit_none.safeguard {
            o.safeguard = None;
        }
        r
    }
}

/// Options given as "none" on the command line (they clear a preset's value).
#[derive(Clone, Copy, Debug, Default)]
pub struct ExplicitNone {
    pub threshold: bool,
    pub voxel: bool,
    pub safeguard: bool,
}

/// Reads a cloud, with a clearer message for an empty file; a file that declares more than
/// `max_points` points is refused before its points are parsed (the memory guard).
pub fn read_cloud(path: &Path, max_points: usize) -> Result<Vec<Point3>> {
    if let Ok(meta) = std::fs::metadata(path)
        && meta.is_file()
        && meta.len() == 0
    {
        bail!("cannot read {}: the file is empty", path.display());
    }
    match pcam_core::io::read_point_cloud_limited(path, max_points) {
        Err(e @ pcam_core::PcamError::TooManyPoints { .. }) => Err(anyhow::Error::new(e).context(
            format!("{} is larger than --max-points allows", path.display()),
        )),
        r => Ok(r?),
    }
}

/// One pair to register.
pub struct PairInput<'a> {
    pub name: Option<&'a str>,
    pub source: &'a Path,
    pub target: &'a Path,
    pub gt: Option<[[f64; 4]; 4]>,
}

/// A finished registration with everything the outputs need.
pub struct PairOutcome {
    pub registration: Registration,
    pub source_points: Vec<Point3>,
    pub target_points: Vec<Point3>,
    pub record: Record,
}

/// Reads both clouds and registers them.
pub fn run_pair(
    model: &LoadedModel,
    settings: &Settings,
    input: &PairInput<'_>,
    threads: usize,
) -> Result<PairOutcome> {
    let started = Instant::now();
    let mut timings: Vec<(String, f64)> = Vec::new();
    let clock = Instant::now();
    let source_points = read_cloud(input.source, settings.max_points)?;
    timings.push(("read_source".into(), clock.elapsed().as_secs_f64()));
    let clock = Instant::now();
    let target_points = read_cloud(input.target, settings.max_points)?;
    timings.push(("read_target".into(), clock.elapsed().as_secs_f64()));

    let convention = model
        .model
        .convention()
        .map_err(|e| anyhow::Error::new(e).context("the model file"))?;
    let resolved = settings.resolve(convention.as_ref(), &source_points, &target_points);
    let opts = &resolved.options;
    let registration = match model.model.register(&source_points, &target_points, opts) {
        Ok(r) => r,
        Err(pcam_core::PcamError::NoConfidentMatches { threshold, top_n }) => {
            let mut why = Vec::new();
            if let Some(t) = threshold {
                why.push(format!("every confidence is at most φ = {t}"));
            }
            if let Some(n) = top_n {
                why.push(format!("top-N = {n}"));
            }
            bail!(
                "registration failed: no match keeps a positive weight ({}); lower --threshold, or give --safeguard W to fall back to RANSAC",
                if why.is_empty() {
                    "all confidences are zero".to_string()
                } else {
                    why.join(", ")
                }
            );
        }
        Err(e) => return Err(anyhow::Error::new(e).context("registration failed")),
    };
    for (stage, t) in &registration.timings {
        timings.push(((*stage).to_string(), *t));
    }
    // Said after a successful registration only: a failure prints its one error line.
    for w in &resolved.warnings {
        if !(w.contains("no input convention") && input.name.is_some()) {
            crate::warn(w);
        }
    }
    if let Some(rel) = &registration.reliability
        && !rel.reliable
    {
        crate::warn(&format!(
            "the registration looks unreliable: {}",
            rel.reasons.join("; ")
        ));
    }
    let record = Record::new(
        model,
        settings,
        &resolved,
        input,
        &registration,
        threads,
        timings,
        started,
    );
    Ok(PairOutcome {
        registration,
        source_points,
        target_points,
        record,
    })
}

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

#[derive(Serialize, Clone, Debug)]
pub struct PointsRecord {
    pub source: PointCounts,
    pub target: PointCounts,
    /// Matches through the network (= sampled source points).
    pub matches: usize,
}

#[derive(Serialize, Clone, Debug)]
pub struct ConfidenceRecord {
    /// Σ of the thresholded (top-N, φ) raw weights, before L1 normalisation: what the
    /// safeguard compares with W.
    pub mass: f64,
    /// Matches kept by top-N and φ (all positive weights without them).
    pub num_above_threshold: usize,
    pub num_matches: usize,
    pub threshold: Option<f64>,
    pub top_n: Option<usize>,
    pub mean_raw: f64,
    pub min_raw: f64,
    pub max_raw: f64,
}

#[derive(Serialize, Clone, Debug)]
pub struct RefinementRecord {
    /// none, icp, icp-plane or opt.
    pub method: &'static str,
    pub icp_distance: Option<f64>,
    /// How the ICP distance was chosen.
    pub icp_distance_rule: Option<String>,
    /// opt is skipped when the safeguard fires.
    pub applied: bool,
}

#[derive(Serialize, Clone, Debug)]
pub struct ModelRecord {
    pub name: String,
    pub sha256: String,
    pub origin: String,
}

#[derive(Serialize, Clone, Debug)]
pub struct OptionsRecord {
    pub config: Option<&'static str>,
    pub voxel: Option<f64>,
    pub num_points: usize,
    pub center: bool,
    pub max_points: usize,
    pub threads: usize,
}

/// The JSON record of one registration (`pcam register`, and each pair of `pcam batch`).
#[derive(Serialize, Clone, Debug)]
pub struct Record {
    pub version: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    pub source: String,
    pub target: String,
    pub convention: &'static str,
    pub target_from_source: [[f64; 4]; 4],
    /// Angle of the rotation, degrees.
    pub rotation_angle_deg: f64,
    pub translation_norm: f64,
    /// scipy `as_euler('zyx', degrees=True)` of R.
    pub euler_zyx_deg: [f64; 3],
    /// The pose of the weighted Procrustes alone, before safeguard and refinement.
    pub network_target_from_source: [[f64; 4]; 4],
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gt: Option<[[f64; 4]; 4]>,
    pub points: PointsRecord,
    pub fitness: f64,
    pub inlier_rmse: f64,
    pub fitness_distance: f64,
    pub confidence: ConfidenceRecord,
    pub map: String,
    pub refinement: RefinementRecord,
    pub safeguard: Option<f64>,
    pub safeguard_fired: bool,
    pub planar_warning: bool,
    pub model: ModelRecord,
    pub seed: u64,
    pub options: OptionsRecord,
    /// Whether the pose can be trusted; `null`: not assessed (the exact PCAM path).
    pub reliable: Option<bool>,
    /// Why not, when `reliable` is false.
    pub reliability_reasons: Vec<String>,
    /// Every setting applied, with its value and origin (explicit, preset, model, data, default).
    pub applied: Vec<pcam_core::Applied>,
    /// The rotation search and the convention's scale (`null` on the exact PCAM path).
    pub search: Option<pcam_core::SearchReport>,
    /// Seconds per stage; `total` is the wall time up to writing this record.
    pub timings_s: Timings,
}

impl Record {
    #[allow(clippy::too_many_arguments)]
    fn new(
        model: &LoadedModel,
        s: &Settings,
        resolved: &pcam_core::Resolved,
        input: &PairInput<'_>,
        r: &Registration,
        threads: usize,
        timings: Vec<(String, f64)>,
        _started: Instant,
    ) -> Self {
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
        Record {
            version: env!("CARGO_PKG_VERSION"),
            name: input.name.map(str::to_string),
            source: input.source.display().to_string(),
            target: input.target.display().to_string(),
            convention: CONVENTION,
            target_from_source: matrix_from_isometry(t),
            rotation_angle_deg: t.rotation.angle().to_degrees(),
            translation_norm: t.translation.vector.norm(),
            euler_zyx_deg: euler_zyx_deg(t.rotation.to_rotation_matrix().matrix()),
            network_target_from_source: matrix_from_isometry(&r.network_target_from_source),
            gt: input.gt,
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
            model: ModelRecord {
                name: model.name.clone(),
                sha256: model.sha256.clone(),
                origin: model.origin.clone(),
            },
            seed: s.seed,
            options: OptionsRecord {
                config: s.preset.map(Preset::name),
                voxel: resolved.options.voxel,
                num_points: resolved.options.num_points,
                center: resolved.options.center,
                max_points: s.max_points,
                threads,
            },
            reliable: r.reliability.as_ref().map(|x| x.reliable),
            reliability_reasons: r
                .reliability
                .as_ref()
                .map(|x| x.reasons.clone())
                .unwrap_or_default(),
            applied: resolved.applied.clone(),
            search: r.search.clone(),
            timings_s: Timings(timings),
        }
    }

    pub fn push_timing(&mut self, stage: &str, seconds: f64) {
        self.timings_s.0.push((stage.to_string(), seconds));
    }

    pub fn to_json(&self) -> String {
        to_json_text(self)
    }
}

/// Pretty JSON with arrays of numbers kept on one line (so a 4×4 matrix reads as 4 rows).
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

/// The 4×4 text of a transform: four lines of four numbers, shortest exact decimal form.
pub fn matrix_text(m: &[[f64; 4]; 4]) -> String {
    let mut out = String::new();
    for row in m {
        let cells: Vec<String> = row.iter().map(|v| format_number(*v)).collect();
        out.push_str(&cells.join(" "));
        out.push('\n');
    }
    out
}

/// Shortest round-trip form, in scientific notation for very small or large magnitudes.
pub fn format_number(v: f64) -> String {
    let a = v.abs();
    if v == 0.0 {
        "0".into()
    } else if (1e-4..1e15).contains(&a) {
        format!("{v}")
    } else {
        format!("{v:e}")
    }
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

    #[test]
    fn matrix_text_round_trips() {
        let m = [
            [0.826350588, 0.00413668099, -0.56314083, 0.0368384619],
            [-1.2e-17, 1.0, 0.0, -0.000257167502],
            [0.5, 0.25, 1e20, 3.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let text = matrix_text(&m);
        let back: Vec<f64> = text
            .split_whitespace()
            .map(|t| t.parse().unwrap())
            .collect();
        assert_eq!(back.len(), 16);
        for (k, v) in back.iter().enumerate() {
            assert_eq!(*v, m[k / 4][k % 4]);
        }
        assert_eq!(text.lines().count(), 4);
        assert!(text.lines().nth(3).unwrap() == "0 0 0 1");
    }

    #[test]
    fn presets_and_overrides() {
        use clap::Parser;
        #[derive(Parser)]
        struct T {
            #[command(flatten)]
            p: PipelineArgs,
        }
        let t = T::parse_from([
            "t",
            "--config",
            "3dmatch-sparse-safeguard",
            "--threshold",
            "none",
        ]);
        let pts = [[0.0; 3], [3.0, 4.0, 0.0]];
        let resolve = |s: &Settings| s.resolve(None, &pts, &pts).options;
        let s = Settings::from_args(&t.p).unwrap();
        let o = resolve(&s);
        assert_eq!(o.map, Some(MatchMap::Sparse));
        assert_eq!(o.voxel, Some(0.05));
        assert_eq!(o.threshold, None);
        assert_eq!(o.safeguard, Some(930.0));
        assert_eq!(o.refinement, pcam_core::Refinement::Opt);
        assert!(o.center);
        let t = T::parse_from([
            "t",
            "--config",
            "kitti-soft-icp",
            "--no-center",
            "--num-points",
            "0",
        ]);
        let s = Settings::from_args(&t.p).unwrap();
        let r = s.resolve(None, &pts, &pts);
        assert_eq!(r.options.num_points, 0);
        assert_eq!(r.icp.as_ref().map(|x| x.0), Some(0.6));
        assert_eq!(r.refine, pcam_core::RefineMethod::Icp);
        assert!(!r.options.center);
        let t = T::parse_from(["t"]);
        let s = Settings::from_args(&t.p).unwrap();
        let o = resolve(&s);
        assert_eq!(o.num_points, 4096);
        assert_eq!(o.voxel, None);
        assert_eq!(o.map, None);
        let t = T::parse_from(["t", "--refine", "icp"]);
        let (d, rule) = Settings::from_args(&t.p)
            .unwrap()
            .resolve(None, &pts, &pts)
            .icp
            .unwrap();
        assert!((d - 0.1).abs() < 1e-12 && rule.contains('%'));
        let t = T::parse_from(["t", "--voxel", "0.1", "--refine", "icp"]);
        let s = Settings::from_args(&t.p).unwrap();
        assert_eq!(s.resolve(None, &pts, &pts).icp.unwrap().0, 0.2);
        let t = T::parse_from(["t", "--top", "0"]);
        assert!(Settings::from_args(&t.p).is_err());
    }
}
