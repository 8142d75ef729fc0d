//! One registration run without the GIL, and `pcam.Registration`, its result.

use std::time::Instant;

use nalgebra::Isometry3;
use numpy::{IntoPyArray, PyArray1, PyArray2};
use pcam_core::metrics::matrix_from_isometry;
use pcam_core::record::Record;
use pcam_core::register::PointCounts;
use pcam_core::session::{self, LoadedModel, Pair, RunContext};
use pcam_core::{PcamError, Point3, Registration};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};

use crate::convert::Cloud;
use crate::settings::{ICP_DISTANCE_RULE, Settings};

/// The convention string of the JSON record (the core's, as the Rust command writes it).
pub use pcam_core::record::CONVENTION;

/// A finished registration: the core's result, its record, and the settings' warnings.
pub struct Outcome {
    pub registration: Registration,
    pub record: Record,
    pub warnings: Vec<pcam_core::Warning>,
}

/// The core's run of one pair (no Python involved), with the total time recorded last.
pub fn run_pair(
    model: &LoadedModel,
    settings: &Settings,
    source: &Cloud,
    target: &Cloud,
    threads: usize,
) -> Result<Outcome, PcamError> {
    let started = Instant::now();
    let pair = Pair {
        name: None,
        source: source.as_core(),
        target: target.as_core(),
        gt: None,
    };
    let run = RunContext {
        threads,
        icp_distance_rule: ICP_DISTANCE_RULE,
    };
    let mut out = session::run_pair(model, settings, &pair, run)?;
    out.record
        .push_timing("total", started.elapsed().as_secs_f64());
    Ok(Outcome {
        registration: out.registration,
        record: out.record,
        warnings: out.resolved.warnings,
    })
}

/// The result of :func:`pcam.register`.
///
/// Transforms are ``target_from_source``: ``p_target = R @ p_source + t``, as row-major 4×4
/// float64 matrices ``[R t; 0 0 0 1]``. Arrays are new copies on every access.
#[pyclass(frozen, module = "pcam", name = "Registration")]
pub struct PyRegistration {
    pub r: Registration,
    pub record: Record,
}

impl From<Outcome> for PyRegistration {
    fn from(o: Outcome) -> Self {
        PyRegistration {
            r: o.registration,
            record: o.record,
        }
    }
}

fn matrix_array<'py>(py: Python<'py>, t: &Isometry3<f64>) -> Bound<'py, PyArray2<f64>> {
    let m = matrix_from_isometry(t);
    ndarray::Array2::from_shape_fn((4, 4), |(i, j)| m[i][j]).into_pyarray(py)
}

fn matrix6_array<'py>(py: Python<'py>, m: &[[f64; 6]; 6]) -> Bound<'py, PyArray2<f64>> {
    ndarray::Array2::from_shape_fn((6, 6), |(i, j)| m[i][j]).into_pyarray(py)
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

impl PyRegistration {
    /// The transform as a row-major 4×4 array.
    pub fn matrix(&self) -> [[f64; 4]; 4] {
        matrix_from_isometry(&self.r.target_from_source)
    }

    /// The core's record of this registration (the `pcam register` JSON), as compact JSON.
    fn record_json(&self) -> String {
        serde_json::to_string(&self.record).expect("records serialise")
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
        for (k, v) in &self.record.timings_s.0 {
            d.set_item(k, v)?;
        }
        Ok(d)
    }

    /// The final pose's 6×6 information matrix, as Open3D's
    /// ``get_information_matrix_from_point_clouds`` defines it on the input clouds at
    /// ``fine["fitness_distance"]`` (order ωx, ωy, ωz, tx, ty, tz), float64; None when the fine
    /// stage did not run (the exact PCAM path, ``fine=False``, or no ICP).
    #[getter]
    fn information_matrix<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray2<f64>>> {
        self.r
            .fine
            .as_ref()
            .map(|f| matrix6_array(py, &f.information_matrix))
    }

    /// The final pose's 6×6 covariance σ²·(JᵀJ)⁻¹ from the fine stage's point-to-plane residuals
    /// (same order as ``information_matrix``), float64; None when the fine stage did not run or
    /// refused. It reflects the residuals' noise only: a wrong basin is the verdict's concern.
    #[getter]
    fn covariance<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray2<f64>>> {
        self.r
            .fine
            .as_ref()
            .and_then(|f| f.covariance.as_ref())
            .map(|c| matrix6_array(py, c))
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
        self.record.refinement.method
    }

    /// Whether the pose can be trusted (None: not assessed, the exact PCAM path). The verdict
    /// is False when few source points fit and those loosely, when the fit is loose (not judged
    /// with `sensors_at_origin=True`, whose free-space test takes its place), when a pose
    /// elsewhere scores almost as well, when the pose crosses the free space a sensor saw (with
    /// `sensors_at_origin=True`), or when the fine stage refused the pose
    /// (`reliability_reasons` says which).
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

    /// Which test gave each of ``reliability_reasons``, in the same order: 'low_fitness',
    /// 'low_fitness_not_tight', 'loose_fit', 'ambiguous', 'free_space_crossed',
    /// 'chosen_over_closer_fit', 'reverse_disagrees' or 'fine_refused'.
    #[getter]
    fn reliability_codes(&self) -> Vec<&'static str> {
        self.r
            .reliability
            .as_ref()
            .map(|x| x.codes.iter().map(|c| c.name()).collect())
            .unwrap_or_default()
    }

    /// With ``sensors_at_origin=True``: the share of the points one sensor could judge that lie
    /// in the free space it saw (the larger of the two clouds'); None when not assessed.
    #[getter]
    fn free_space_violation(&self) -> Option<f64> {
        self.r.free_space_violation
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
        &self.record.model.name
    }

    /// The seed of the sampling and of RANSAC.
    #[getter]
    fn seed(&self) -> u64 {
        self.record.seed
    }

    /// The JSON record of the Rust command (``pcam register``), as a dict with the same keys:
    /// version, source, target (paths, or None for arrays), convention, target_from_source
    /// (nested lists), rotation_angle_deg, translation_norm, euler_zyx_deg,
    /// network_target_from_source, points, fitness, inlier_rmse, fitness_distance, confidence,
    /// map, refinement, safeguard, safeguard_fired, planar_warning, model, seed, options,
    /// reliable, reliability_reasons, reliability_codes, free_space_violation, applied, search,
    /// fine (the fine
    /// stage: its levels, fitness at the input's resolution, information_matrix, covariance,
    /// rotation_std_deg, translation_std, warnings), timings_s.
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let json = py.import("json")?;
        json.call_method1("loads", (self.record_json(),))?
            .cast_into::<PyDict>()
            .map_err(Into::into)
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
