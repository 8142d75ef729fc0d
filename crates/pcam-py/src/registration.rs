//! One registration run without the GIL, and `pcam.Registration`, its result.

use std::borrow::Cow;
use std::time::Instant;

use nalgebra::Isometry3;
use numpy::{IntoPyArray, PyArray1, PyArray2};
use pcam_core::metrics::{euler_zyx_deg, matrix_from_isometry};
use pcam_core::register::PointCounts;
use pcam_core::{PcamError, Point3, Registration};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};

use crate::convert::Cloud;
use crate::model::ModelInner;
use crate::settings::{ICP_DISTANCE_RULE, Settings};

/// The convention string of the JSON record (the Rust command's).
pub const CONVENTION: &str =
    "p_target = R p_source + t; target_from_source is row-major 4x4 [R t; 0 0 0 1]";

/// What the JSON record needs besides the core result.
pub struct RecordContext {
    pub source: Option<String>,
    pub target: Option<String>,
    pub settings: Settings,
    pub resolved: pcam_core::Resolved,
    pub threads: usize,
    pub timings: Vec<(String, f64)>,
    pub model_name: String,
    pub model_sha256: String,
    pub model_origin: String,
}

/// A finished registration.
pub struct Outcome {
    pub registration: Registration,
    pub context: RecordContext,
}

fn read<'a>(
    cloud: &'a Cloud,
    max_points: usize,
    stage: &str,
    timings: &mut Vec<(String, f64)>,
) -> Result<Cow<'a, [Point3]>, PcamError> {
    match cloud {
        Cloud::Points(p) => Ok(Cow::Borrowed(p.as_slice())),
        Cloud::Path(path) => {
            let clock = Instant::now();
            // The memory guard applies from the file's header, before any point is parsed.
            let pts = pcam_core::io::read_point_cloud_limited(path, max_points)?;
            timings.push((stage.to_string(), clock.elapsed().as_secs_f64()));
            Ok(Cow::Owned(pts))
        }
    }
}

/// Reads the clouds that are files, then registers (no Python involved).
pub fn run_pair(
    model: &ModelInner,
    settings: &Settings,
    source: &Cloud,
    target: &Cloud,
    threads: usize,
) -> Result<Outcome, PcamError> {
    let started = Instant::now();
    let mut timings = Vec::new();
    let src = read(source, settings.max_points, "read_source", &mut timings)?;
    let tgt = read(target, settings.max_points, "read_target", &mut timings)?;
    let convention = model.model.convention()?;
    let resolved = settings.resolve(convention.as_ref(), &src, &tgt, ICP_DISTANCE_RULE);
    let registration = model.model.register(&src, &tgt, &resolved.options)?;
    for (stage, t) in &registration.timings {
        timings.push(((*stage).to_string(), *t));
    }
    timings.push(("total".to_string(), started.elapsed().as_secs_f64()));
    Ok(Outcome {
        context: RecordContext {
            source: source.describe(),
            target: target.describe(),
            settings: settings.clone(),
            resolved,
            threads,
            timings,
            model_name: model.model.name.clone(),
            model_sha256: model.sha256.clone(),
            model_origin: model.origin.clone(),
        },
        registration,
    })
}

/// The result of :func:`pcam.register`.
///
/// Transforms are ``target_from_source``: ``p_target = R @ p_source + t``, as row-major 4×4
/// float64 matrices ``[R t; 0 0 0 1]``. Arrays are new copies on every access.
#[pyclass(frozen, module = "pcam", name = "Registration")]
pub struct PyRegistration {
    pub r: Registration,
    pub ctx: RecordContext,
}

impl From<Outcome> for PyRegistration {
    fn from(o: Outcome) -> Self {
        PyRegistration {
            r: o.registration,
            ctx: o.context,
        }
    }
}

fn matrix_array<'py>(py: Python<'py>, t: &Isometry3<f64>) -> Bound<'py, PyArray2<f64>> {
    let m = matrix_from_isometry(t);
    ndarray::Array2::from_shape_fn((4, 4), |(i, j)| m[i][j]).into_pyarray(py)
}

fn points_array<'py>(py: Python<'py>, pts: &[Point3]) -> Bound<'py, PyArray2<f64>> {
    ndarray::Array2::from_shape_fn((pts.len(), 3), |(i, j)| pts[i][j]).into_pyarray(py)
}

fn counts_dict<'py>(py: Python<'py>, c: &PointCounts) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("input", c.input)?;
    d.set_item("voxelized", c.voxelized)?;
    d.set_item("sampled", c.sampled)?;
    Ok(d)
}

fn nested<'py>(py: Python<'py>, m: &[[f64; 4]; 4]) -> PyResult<Bound<'py, PyList>> {
    PyList::new(py, m.iter().map(|row| row.to_vec()))
}

impl PyRegistration {
    /// The transform as a row-major 4×4 array.
    pub fn matrix(&self) -> [[f64; 4]; 4] {
        matrix_from_isometry(&self.r.target_from_source)
    }

    fn refinement_applied(&self) -> bool {
        self.ctx.resolved.refinement_applied(self.r.safeguard_fired)
    }
}

#[pymethods]
impl PyRegistration {
    /// The rigid motion (4×4 float64) mapping source coordinates into the target frame.
    #[getter]
    fn target_from_source<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        matrix_array(py, &self.r.target_from_source)
    }

    /// The pose of the weighted Procrustes alone, before safeguard and refinement (4×4).
    #[getter]
    fn network_target_from_source<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        matrix_array(py, &self.r.network_target_from_source)
    }

    /// The 3×3 rotation R of target_from_source.
    #[getter]
    fn rotation<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let m = self.matrix();
        ndarray::Array2::from_shape_fn((3, 3), |(i, j)| m[i][j]).into_pyarray(py)
    }

    /// The translation t of target_from_source, shape (3,).
    #[getter]
    fn translation<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        let m = self.matrix();
        vec![m[0][3], m[1][3], m[2][3]].into_pyarray(py)
    }

    /// Open3D-style fitness: share of the (voxelised) source points with a target point within
    /// fitness_distance after the transform.
    #[getter]
    fn fitness(&self) -> f64 {
        self.r.fitness
    }

    /// Open3D-style RMS distance over those inliers.
    #[getter]
    fn inlier_rmse(&self) -> f64 {
        self.r.inlier_rmse
    }

    /// The distance used for fitness and inlier_rmse.
    #[getter]
    fn fitness_distance(&self) -> f64 {
        self.r.fitness_distance
    }

    /// The weights of the Procrustes fit (after top_n, threshold and L1 normalisation), float64,
    /// shape (N,), one per sampled source point.
    #[getter]
    fn weights<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        self.r.weights.clone().into_pyarray(py)
    }

    /// The raw confidences (sigmoid outputs of the network), float32, shape (N,).
    #[getter]
    fn weights_raw<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f32>> {
        self.r.weights_raw.clone().into_pyarray(py)
    }

    /// ``(source_points, matched_points)``: the N sampled source points and the target point
    /// each is matched to, both (N, 3) float64 in their input frames.
    #[getter]
    fn matches<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyTuple>> {
        PyTuple::new(
            py,
            [
                points_array(py, &self.r.source_points),
                points_array(py, &self.r.matched_points),
            ],
        )
    }

    /// The sampled target points that went through the network, (M, 3) float64.
    #[getter]
    fn target_points<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        points_array(py, &self.r.target_points)
    }

    /// For the sparse map, the index of each match in target_points (uint32); None for soft.
    #[getter]
    fn matched_indices<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray1<u32>>> {
        self.r.matched_indices.clone().map(|v| v.into_pyarray(py))
    }

    /// Seconds per stage, in pipeline order (read_source / read_target when paths were given,
    /// then the core's stages and total).
    #[getter]
    fn timings<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for (k, v) in &self.ctx.timings {
            d.set_item(k, v)?;
        }
        Ok(d)
    }

    /// Whether the safeguard fell back to RANSAC (confidence_mass below ``safeguard``).
    #[getter]
    fn safeguard_fired(&self) -> bool {
        self.r.safeguard_fired
    }

    /// Σ of the thresholded raw confidences before normalisation (what the safeguard compares).
    #[getter]
    fn confidence_mass(&self) -> f64 {
        self.r.confidence_mass
    }

    /// Number of matches kept by top_n and threshold.
    #[getter]
    fn num_confident(&self) -> usize {
        self.r.num_confident
    }

    /// The map used: 'soft' or 'sparse'.
    #[getter]
    fn map(&self) -> String {
        self.r.map.to_string()
    }

    /// The refinement requested: 'none', 'icp', 'icp-plane' or 'opt'.
    #[getter]
    fn refinement(&self) -> &'static str {
        self.ctx.resolved.refine.name()
    }

    /// Whether the pose can be trusted (None: not assessed, the exact PCAM path). The verdict
    /// is False on a low fitness at the data's own scale or when rotation hypotheses disagree.
    #[getter]
    fn reliable(&self) -> Option<bool> {
        self.r.reliability.as_ref().map(|x| x.reliable)
    }

    /// Why the pose looks unreliable (empty when it does not).
    #[getter]
    fn reliability_reasons(&self) -> Vec<String> {
        self.r
            .reliability
            .as_ref()
            .map(|x| x.reasons.clone())
            .unwrap_or_default()
    }

    /// The weighted points are (nearly) planar: the rotation is less well determined.
    #[getter]
    fn planar_warning(&self) -> bool {
        self.r.planar_warning
    }

    /// Point counts of the source: {'input', 'voxelized', 'sampled'}.
    #[getter]
    fn source_counts<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        counts_dict(py, &self.r.source_counts)
    }

    /// Point counts of the target: {'input', 'voxelized', 'sampled'}.
    #[getter]
    fn target_counts<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        counts_dict(py, &self.r.target_counts)
    }

    /// The name of the model that produced this result.
    #[getter]
    fn model_name(&self) -> &str {
        &self.ctx.model_name
    }

    /// The seed of the sampling and of RANSAC.
    #[getter]
    fn seed(&self) -> u64 {
        self.ctx.settings.seed
    }

    /// The JSON record of the Rust command (``pcam register``), as a dict with the same keys:
    /// version, source, target (paths, or None for arrays), convention, target_from_source
    /// (nested lists), rotation_angle_deg, translation_norm, euler_zyx_deg,
    /// network_target_from_source, points, fitness, inlier_rmse, fitness_distance, confidence,
    /// map, refinement, safeguard, safeguard_fired, planar_warning, model, seed, options,
    /// timings_s.
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let r = &self.r;
        let s = &self.ctx.settings;
        let t = &r.target_from_source;
        let d = PyDict::new(py);
        d.set_item("version", env!("CARGO_PKG_VERSION"))?;
        d.set_item("source", self.ctx.source.as_deref())?;
        d.set_item("target", self.ctx.target.as_deref())?;
        d.set_item("convention", CONVENTION)?;
        d.set_item("target_from_source", nested(py, &matrix_from_isometry(t))?)?;
        d.set_item("rotation_angle_deg", t.rotation.angle().to_degrees())?;
        d.set_item("translation_norm", t.translation.vector.norm())?;
        d.set_item(
            "euler_zyx_deg",
            euler_zyx_deg(t.rotation.to_rotation_matrix().matrix()).to_vec(),
        )?;
        d.set_item(
            "network_target_from_source",
            nested(py, &matrix_from_isometry(&r.network_target_from_source))?,
        )?;

        let n = r.weights_raw.len();
        let points = PyDict::new(py);
        points.set_item("source", counts_dict(py, &r.source_counts)?)?;
        points.set_item("target", counts_dict(py, &r.target_counts)?)?;
        points.set_item("matches", n)?;
        d.set_item("points", points)?;
        d.set_item("fitness", r.fitness)?;
        d.set_item("inlier_rmse", r.inlier_rmse)?;
        d.set_item("fitness_distance", r.fitness_distance)?;

        let (mut lo, mut hi, mut sum) = (f64::INFINITY, f64::NEG_INFINITY, 0.0);
        for &w in &r.weights_raw {
            let w = w as f64;
            lo = lo.min(w);
            hi = hi.max(w);
            sum += w;
        }
        if n == 0 {
            lo = 0.0;
            hi = 0.0;
        }
        let conf = PyDict::new(py);
        conf.set_item("mass", r.confidence_mass)?;
        conf.set_item("num_above_threshold", r.num_confident)?;
        conf.set_item("num_matches", n)?;
        let o = &self.ctx.resolved.options;
        conf.set_item("threshold", o.threshold)?;
        conf.set_item("top_n", o.top_n)?;
        conf.set_item("mean_raw", if n > 0 { sum / n as f64 } else { 0.0 })?;
        conf.set_item("min_raw", lo)?;
        conf.set_item("max_raw", hi)?;
        d.set_item("confidence", conf)?;
        d.set_item("map", r.map.to_string())?;

        let refinement = PyDict::new(py);
        refinement.set_item("method", self.ctx.resolved.refine.name())?;
        let icp = self.ctx.resolved.icp.as_ref();
        refinement.set_item("icp_distance", icp.map(|x| x.0))?;
        refinement.set_item("icp_distance_rule", icp.map(|x| x.1.clone()))?;
        refinement.set_item("applied", self.refinement_applied())?;
        d.set_item("refinement", refinement)?;
        d.set_item("safeguard", o.safeguard)?;
        d.set_item("safeguard_fired", r.safeguard_fired)?;
        d.set_item("planar_warning", r.planar_warning)?;

        let model = PyDict::new(py);
        model.set_item("name", &self.ctx.model_name)?;
        model.set_item("sha256", &self.ctx.model_sha256)?;
        model.set_item("origin", &self.ctx.model_origin)?;
        d.set_item("model", model)?;
        d.set_item("seed", s.seed)?;

        let options = PyDict::new(py);
        options.set_item("config", py.None())?;
        options.set_item("voxel", o.voxel)?;
        options.set_item("num_points", o.num_points)?;
        options.set_item("center", o.center)?;
        options.set_item("max_points", s.max_points)?;
        options.set_item("threads", self.ctx.threads)?;
        d.set_item("options", options)?;
        let rel = r.reliability.as_ref();
        d.set_item("reliable", rel.map(|x| x.reliable))?;
        d.set_item(
            "reliability_reasons",
            rel.map(|x| x.reasons.clone()).unwrap_or_default(),
        )?;
        let json = py.import("json")?;
        let loads = |v: String| json.call_method1("loads", (v,));
        d.set_item(
            "applied",
            loads(serde_json::to_string(&self.ctx.resolved.applied).expect("serialises"))?,
        )?;
        d.set_item(
            "search",
            loads(serde_json::to_string(&r.search).expect("serialises"))?,
        )?;
        d.set_item("timings_s", self.timings(py)?)?;
        Ok(d)
    }

    /// :meth:`to_dict` as JSON text (``indent`` as in :func:`json.dumps`).
    #[pyo3(signature = (indent = Some(2)), text_signature = "($self, /, indent=2)")]
    fn to_json(&self, py: Python<'_>, indent: Option<usize>) -> PyResult<String> {
        let json = py.import("json")?;
        let kwargs = PyDict::new(py);
        kwargs.set_item("indent", indent)?;
        kwargs.set_item("ensure_ascii", false)?;
        json.call_method("dumps", (self.to_dict(py)?,), Some(&kwargs))?
            .extract()
    }

    fn __repr__(&self) -> String {
        let t = &self.r.target_from_source;
        format!(
            "Registration(rotation_angle_deg={:.4}, translation_norm={:.6}, fitness={:.4}, \
             inlier_rmse={:.6}, num_confident={}, map='{}')",
            t.rotation.angle().to_degrees(),
            t.translation.vector.norm(),
            self.r.fitness,
            self.r.inlier_rmse,
            self.r.num_confident,
            self.r.map
        )
    }
}
