//! One pair, run the same way by every front end (`pcam register`, `pcam batch`, Python's
//! `register` / `Model.register` / `register_many`, `python -m pcam`): read the clouds that are
//! files, resolve the settings against the model's input convention, register, and build the
//! record. Front ends parse their arguments, call [`run_pair`], and print or write what it returns.

use std::borrow::Cow;
use std::fmt;
use std::path::Path;
use std::time::Instant;

use crate::error::PcamError;
use crate::geometry::Point3;
use crate::options::{PipelineSettings, Resolved};
use crate::record::{ModelRecord, Record, RecordContext};
use crate::register::{Model, Registration};

/// One cloud of a pair: a file to read, or points already in memory.
#[derive(Clone, Copy, Debug)]
pub enum Cloud<'a> {
    /// A point-cloud file (any format [`crate::io::read_point_cloud`] reads).
    Path(&'a Path),
    /// Points given in memory (the record names no file).
    Points(&'a [Point3]),
}

impl Cloud<'_> {
    /// Whether the cloud is a file whose format places its sensor at the origin (KITTI `.bin`).
    pub fn in_sensor_frame(&self) -> bool {
        match self {
            Cloud::Path(p) => crate::io::PointCloudFormat::from_path(p)
                .is_some_and(crate::io::PointCloudFormat::in_sensor_frame),
            Cloud::Points(_) => false,
        }
    }

    /// The file, as the record names it (`None` for points in memory).
    pub fn describe(&self) -> Option<String> {
        match self {
            Cloud::Path(p) => Some(p.display().to_string()),
            Cloud::Points(_) => None,
        }
    }
}

/// A model and what the record says about it.
pub struct LoadedModel {
    /// The network and its metadata.
    pub model: Model,
    /// Its name, file hash and origin, as recorded.
    pub record: ModelRecord,
}

/// One pair to register.
#[derive(Clone, Copy, Debug)]
pub struct Pair<'a> {
    /// The pair's name in a batch.
    pub name: Option<&'a str>,
    /// The cloud that is moved.
    pub source: Cloud<'a>,
    /// The cloud that stays fixed.
    pub target: Cloud<'a>,
    /// The ground truth of a batch pair, row-major 4×4, if any.
    pub gt: Option<[[f64; 4]; 4]>,
}

/// How a run is recorded besides the pair: the worker threads, and the rule written when the
/// user gave the ICP distance (each front end names its own option: `--icp-distance`,
/// `icp_distance`).
#[derive(Clone, Copy, Debug)]
pub struct RunContext<'a> {
    /// Worker threads of the run.
    pub threads: usize,
    /// The ICP-distance rule recorded when the user gave the distance.
    pub icp_distance_rule: &'a str,
}

/// The step of [`run_pair`] that failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Step {
    /// Reading the source file.
    ReadSource,
    /// Reading the target file.
    ReadTarget,
    /// Reading the model's input convention from its metadata.
    Convention,
    /// The registration itself.
    Register,
}

/// A failed [`run_pair`]: the core's error, and the step it came from (front ends word their
/// message by the step).
#[derive(Debug)]
pub struct PairFailure {
    /// Where it failed.
    pub step: Step,
    /// Why.
    pub error: PcamError,
}

impl fmt::Display for PairFailure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.error.fmt(f)
    }
}

impl From<PairFailure> for PcamError {
    fn from(f: PairFailure) -> Self {
        f.error
    }
}

/// A finished pair: the registration, the clouds it ran on, the resolved settings and the record.
pub struct PairOutcome<'a> {
    /// The core's result.
    pub registration: Registration,
    /// The source cloud as read (borrowed when it was given in memory).
    pub source_points: Cow<'a, [Point3]>,
    /// The target cloud as read.
    pub target_points: Cow<'a, [Point3]>,
    /// The settings resolved against the clouds and the model's convention.
    pub resolved: Resolved,
    /// The record of the pair; its timings hold the reads and the core's stages (a front end
    /// adds its own, e.g. `total`).
    pub record: Record,
}

fn read<'a>(
    cloud: Cloud<'a>,
    max_points: usize,
    stage: &str,
    timings: &mut Vec<(String, f64)>,
) -> Result<Cow<'a, [Point3]>, PcamError> {
    match cloud {
        Cloud::Points(p) => Ok(Cow::Borrowed(p)),
        Cloud::Path(path) => {
            let clock = Instant::now();
            // The memory guard applies from the file's header, before any point is parsed.
            let points = crate::io::read_point_cloud_limited(path, max_points)?;
            timings.push((stage.to_string(), clock.elapsed().as_secs_f64()));
            Ok(Cow::Owned(points))
        }
    }
}

/// Reads the clouds that are files, resolves `settings`, registers and records the pair.
pub fn run_pair<'a>(
    model: &LoadedModel,
    settings: &PipelineSettings,
    pair: &Pair<'a>,
    run: RunContext<'_>,
) -> Result<PairOutcome<'a>, PairFailure> {
    let fail = |step| move |error| PairFailure { step, error };
    let mut timings = Vec::new();
    let max = settings.max_points;
    let source_points =
        read(pair.source, max, "read_source", &mut timings).map_err(fail(Step::ReadSource))?;
    let target_points =
        read(pair.target, max, "read_target", &mut timings).map_err(fail(Step::ReadTarget))?;
    let convention = model.model.convention().map_err(fail(Step::Convention))?;
    let settings = &PipelineSettings {
        inputs_in_sensor_frames: pair.source.in_sensor_frame() && pair.target.in_sensor_frame(),
        ..settings.clone()
    };
    let resolved = settings.resolve(
        convention.as_ref(),
        &source_points,
        &target_points,
        run.icp_distance_rule,
    );
    let registration = model
        .model
        .register(&source_points, &target_points, &resolved.options)
        .map_err(fail(Step::Register))?;
    timings.extend(
        registration
            .timings
            .iter()
            .map(|(stage, t)| ((*stage).to_string(), *t)),
    );
    let record = Record::new(
        RecordContext {
            name: pair.name,
            source: pair.source.describe(),
            target: pair.target.describe(),
            gt: pair.gt,
            model: model.record.clone(),
            settings,
            threads: run.threads,
            timings,
        },
        &resolved,
        &registration,
    );
    Ok(PairOutcome {
        registration,
        source_points,
        target_points,
        resolved,
        record,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::Weights;

    fn model() -> LoadedModel {
        LoadedModel {
            model: Model::from_weights(&Weights::synthetic(3)),
            record: ModelRecord {
                name: "synthetic".into(),
                sha256: "00".into(),
                origin: "bytes".into(),
            },
        }
    }

    fn cloud(n: usize, shift: f64) -> Vec<Point3> {
        (0..n)
            .map(|i| {
                let t = i as f64;
                [(t * 0.37).sin() + shift, (t * 0.11).cos(), 0.01 * t]
            })
            .collect()
    }

    #[test]
    fn a_pair_in_memory_is_registered_and_recorded() {
        let (src, tgt) = (cloud(300, 0.0), cloud(300, 0.1));
        let settings = PipelineSettings {
            num_points: Some(64),
            ..PipelineSettings::default()
        };
        let pair = Pair {
            name: Some("p"),
            source: Cloud::Points(&src),
            target: Cloud::Points(&tgt),
            gt: None,
        };
        let run = RunContext {
            threads: 2,
            icp_distance_rule: "--icp-distance",
        };
        let out = run_pair(&model(), &settings, &pair, run).unwrap();
        assert!(matches!(out.source_points, Cow::Borrowed(_)));
        assert_eq!(out.record.name.as_deref(), Some("p"));
        assert_eq!(out.record.source, None);
        assert_eq!(out.record.options.threads, 2);
        assert_eq!(out.record.model.name, "synthetic");
        assert_eq!(out.record.points.matches, 64);
        let stages: Vec<&str> = out
            .record
            .timings_s
            .0
            .iter()
            .map(|x| x.0.as_str())
            .collect();
        assert!(!stages.contains(&"read_source"), "{stages:?}");
        assert_eq!(
            out.record.target_from_source,
            crate::metrics::matrix_from_isometry(&out.registration.target_from_source)
        );
    }

    #[test]
    fn a_failure_names_its_step() {
        let tgt = cloud(300, 0.0);
        let missing = Path::new("/no/such/cloud.ply");
        let pair = Pair {
            name: None,
            source: Cloud::Path(missing),
            target: Cloud::Points(&tgt),
            gt: None,
        };
        let run = RunContext {
            threads: 1,
            icp_distance_rule: "x",
        };
        let settings = PipelineSettings::default();
        let Err(e) = run_pair(&model(), &settings, &pair, run) else {
            panic!("a missing file must fail");
        };
        assert_eq!(e.step, Step::ReadSource);
        assert!(e.to_string().contains("/no/such/cloud.ply"), "{e}");
        let empty: Vec<Point3> = Vec::new();
        let pair = Pair {
            source: Cloud::Points(&tgt),
            target: Cloud::Points(&empty),
            ..pair
        };
        let Err(e) = run_pair(&model(), &settings, &pair, run) else {
            panic!("an empty cloud must fail");
        };
        assert_eq!(e.step, Step::Register);
    }
}
