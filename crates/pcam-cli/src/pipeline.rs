//! From command-line options to a registration, and from a registration to its JSON record.

use std::path::Path;

use anyhow::Result;
use pcam_core::session::{self, Cloud, Pair, PairFailure, PairOutcome, RunContext, Step};
use pcam_core::{PcamError, PipelineSettings};

use crate::cli::PipelineArgs;
use crate::model::LoadedModel;

/// The ICP-distance rule recorded when the user gave the distance.
const ICP_DISTANCE_RULE: &str = "--icp-distance";

pub use pcam_core::record::to_json_text;

/// The resolved pipeline settings (explicit options over the --config preset over defaults):
/// the core's [`PipelineSettings`], whose `preset` is the one they came from.
#[derive(Clone, Debug)]
pub struct Settings {
    pub pipeline: PipelineSettings,
}

impl std::ops::Deref for Settings {
    type Target = PipelineSettings;
    fn deref(&self) -> &PipelineSettings {
        &self.pipeline
    }
}

/// A setting with a flag and its `--no-` flag (clap keeps the last one given): on, off or unset.
fn either(on: bool, off: bool) -> Option<bool> {
    if on {
        Some(true)
    } else if off {
        Some(false)
    } else {
        None
    }
}

impl Settings {
    pub fn from_args(a: &PipelineArgs) -> Result<Self> {
        let pipeline = PipelineSettings {
            preset: a.config,
            map: a.map,
            // "none" given explicitly is a value of its own: it overrides the preset.
            threshold: a.threshold.map(|m| m.0),
            top_n: a.top.map(|m| m.0).unwrap_or(None),
            voxel: a.voxel.map(|m| m.0),
            num_points: a.num_points,
            center: either(a.center, a.no_center),
            refine: a.refine,
            icp_distance: a.icp_distance,
            fitness_distance: a.fitness_distance,
            safeguard: a.safeguard.map(|m| m.0),
            seed: a.seed,
            max_points: a.max_points,
            rotation_search: a.rotation_search,
            units: a.units,
            precision: a.precision,
            fine: a.fine.map(|f| f == crate::cli::OnOff::On),
            sensors_at_origin: either(a.sensors_at_origin, a.no_sensors_at_origin),
            reverse_check: a.reverse_check.then_some(true),
            inputs_in_sensor_frames: false,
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
        Ok(Settings { pipeline })
    }

    /// The one resolution step (core), as the pair's run does it.
    #[cfg(test)]
    pub fn resolve(
        &self,
        convention: Option<&pcam_core::InputConvention>,
        source: &[pcam_core::Point3],
        target: &[pcam_core::Point3],
    ) -> pcam_core::Resolved {
        self.pipeline
            .resolve(convention, source, target, ICP_DISTANCE_RULE)
    }
}

/// One pair to register.
pub struct PairInput<'a> {
    pub name: Option<&'a str>,
    pub source: &'a Path,
    pub target: &'a Path,
    pub gt: Option<[[f64; 4]; 4]>,
}

/// The core's run of one pair, its failures worded for the command, and its warnings printed.
pub fn run_pair<'a>(
    model: &LoadedModel,
    settings: &Settings,
    input: &PairInput<'a>,
    threads: usize,
) -> Result<PairOutcome<'a>> {
    let pair = Pair {
        name: input.name,
        source: Cloud::Path(input.source),
        target: Cloud::Path(input.target),
        gt: input.gt,
    };
    let run = RunContext {
        threads,
        icp_distance_rule: ICP_DISTANCE_RULE,
    };
    let out =
        session::run_pair(model, &settings.pipeline, &pair, run).map_err(|f| failure(f, input))?;
    // Said after a successful registration only: a failure prints its one error line. In a
    // batch each line names its pair.
    let pair_prefix = input
        .name
        .map(|n| format!("pair {n}: "))
        .unwrap_or_default();
    for w in &out.resolved.warnings {
        match w {
            // A named model is the user's choice; the ICP distance was reported when the
            // options were checked.
            pcam_core::Warning::NoConvention if input.name.is_some() => {}
            pcam_core::Warning::UnusedIcpDistance { .. } => {}
            w => crate::warn(&format!("{pair_prefix}{w}")),
        }
    }
    if let Some(rel) = &out.registration.reliability
        && !rel.reliable
    {
        crate::warn(&format!(
            "{pair_prefix}the registration looks unreliable: {}",
            rel.reasons.join("; ")
        ));
    }
    Ok(out)
}

/// The command's words for a failed pair.
fn failure(f: PairFailure, input: &PairInput<'_>) -> anyhow::Error {
    match f.step {
        Step::ReadSource | Step::ReadTarget => {
            let path = if f.step == Step::ReadSource {
                input.source
            } else {
                input.target
            };
            read_failure(path, f.error)
        }
        Step::Convention => anyhow::Error::new(f.error).context("the model file"),
        Step::Register => match f.error {
            PcamError::NoConfidentMatches { threshold, top_n } => {
                let mut why = Vec::new();
                if let Some(t) = threshold {
                    why.push(format!("every confidence is at most φ = {t}"));
                }
                if let Some(n) = top_n {
                    why.push(format!("top-N = {n}"));
                }
                anyhow::anyhow!(
                    "registration failed: no match keeps a positive weight ({}); lower --threshold, or give --safeguard W to fall back to RANSAC",
                    if why.is_empty() {
                        "all confidences are zero".to_string()
                    } else {
                        why.join(", ")
                    }
                )
            }
            e => anyhow::Error::new(e).context("registration failed"),
        },
    }
}

/// A cloud that could not be read: a clearer message for an empty file, and the option to
/// change for one over the memory guard.
fn read_failure(path: &Path, error: PcamError) -> anyhow::Error {
    if let Ok(meta) = std::fs::metadata(path)
        && meta.is_file()
        && meta.len() == 0
    {
        return anyhow::anyhow!("cannot read {}: the file is empty", path.display());
    }
    match error {
        e @ PcamError::TooManyPoints { .. } => anyhow::Error::new(e).context(format!(
            "{} is larger than --max-points allows",
            path.display()
        )),
        e => anyhow::Error::new(e),
    }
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
    use pcam_core::MatchMap;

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
            assert_eq!(*v, m[k / 4][k % 4], "entry {k}");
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
