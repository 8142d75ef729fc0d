//! `pcam.evaluate`: rotation / translation errors and registration recall (spec §12 metrics).

use nalgebra::{Matrix3, Vector3};
use numpy::PyUntypedArray;
use numpy::prelude::*;
use pcam_core::PcamError;
use pcam_core::metrics::{isometry_from_matrix, rotation_error_deg, translation_error};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::convert::{matrix_from_obj, shape_text, type_name};
use crate::errors::to_pyerr;
use crate::registration::PyRegistration;

/// The 4×4 matrices of an `estimated` / `ground_truth` argument: a Registration, a (4, 4) or
/// (K, 4, 4) array, or a sequence of Registrations and 4×4 array-likes.
fn matrices(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<[[f64; 4]; 4]>> {
    if let Ok(r) = obj.cast::<PyRegistration>() {
        return Ok(vec![r.get().matrix()]);
    }
    let py = obj.py();
    let np = py.import("numpy")?;
    // Numeric array-likes: one matrix (4, 4) or a stack (K, 4, 4).
    if let Ok(a) = np.call_method1("asarray", (obj,))
        && let Ok(arr) = a.cast::<PyUntypedArray>()
        && matches!(arr.dtype().kind(), b'f' | b'i' | b'u')
    {
        return match arr.shape() {
            [4, 4] => Ok(vec![matrix_from_obj(arr.as_any(), what)?]),
            [_, 4, 4] => (0..arr.shape()[0])
                .map(|i| matrix_from_obj(&arr.get_item(i)?, &format!("{what}[{i}]")))
                .collect(),
            other => Err(PyValueError::new_err(format!(
                "{what} must be a 4x4 matrix, a (K, 4, 4) array or a sequence of 4x4 \
                 matrices / Registrations, got an array of shape {}",
                shape_text(other)
            ))),
        };
    }
    let iter = obj.try_iter().map_err(|_| {
        PyTypeError::new_err(format!(
            "{what} must be a 4x4 matrix, a (K, 4, 4) array or a sequence of 4x4 matrices / \
             Registrations, got {}",
            type_name(obj)
        ))
    })?;
    let mut out = Vec::new();
    for (i, item) in iter.enumerate() {
        let item = item?;
        if let Ok(r) = item.cast::<PyRegistration>() {
            out.push(r.get().matrix());
        } else {
            out.push(matrix_from_obj(&item, &format!("{what}[{i}]"))?);
        }
    }
    Ok(out)
}

fn rotation_block(m: &[[f64; 4]; 4]) -> Matrix3<f64> {
    Matrix3::from_fn(|i, j| m[i][j])
}

fn translation_part(m: &[[f64; 4]; 4]) -> Vector3<f64> {
    Vector3::new(m[0][3], m[1][3], m[2][3])
}

/// Registration errors and recall of estimated transforms against ground truth.
///
/// ``estimated`` and ``ground_truth`` are each a 4×4 matrix, a (K, 4, 4) array, or a sequence of
/// 4×4 array-likes (``estimated`` may also hold :class:`Registration` results); both must give
/// the same number K of ``target_from_source`` transforms. Each must be a rigid transform (its
/// 3×3 block a rotation within 1e-3), else InvalidOptionError.
///
/// Per pair: ``RE = arccos(clip((tr(R_estᵀ R_gt) − 1) / 2, −1 + 1e-16, 1 − 1e-16))`` in degrees and
/// ``TE = ‖t_gt − t_est‖``; a pair is a success when ``RE < rot_threshold`` and
/// ``TE < trans_threshold`` (strict). Returns a dict: ``recall`` (successes / K), ``re_all`` and
/// ``te_all`` (means over all pairs), ``re`` and ``te`` (means over the successes, None without
/// any), ``num_pairs``, ``num_success``, the thresholds, and ``pairs``: one
/// ``{'re', 'te', 'success'}`` dict per pair.
#[pyfunction]
#[pyo3(signature = (estimated, ground_truth, rot_threshold = 15.0, trans_threshold = 0.3))]
pub fn evaluate<'py>(
    py: Python<'py>,
    estimated: &Bound<'py, PyAny>,
    ground_truth: &Bound<'py, PyAny>,
    rot_threshold: f64,
    trans_threshold: f64,
) -> PyResult<Bound<'py, PyDict>> {
    for (name, v) in [
        ("rot_threshold", rot_threshold),
        ("trans_threshold", trans_threshold),
    ] {
        if !(v > 0.0 && v.is_finite()) {
            return Err(to_pyerr(
                py,
                &PcamError::InvalidOption {
                    name,
                    reason: format!("must be a positive finite number, got {v}"),
                },
            ));
        }
    }
    let est = matrices(estimated, "estimated")?;
    let gt = matrices(ground_truth, "ground_truth")?;
    if est.len() != gt.len() {
        return Err(PyValueError::new_err(format!(
            "estimated has {} transforms but ground_truth has {}",
            est.len(),
            gt.len()
        )));
    }
    if est.is_empty() {
        return Err(PyValueError::new_err("evaluate needs at least one pair"));
    }
    for (name, ms) in [("estimated", &est), ("ground_truth", &gt)] {
        for (i, m) in ms.iter().enumerate() {
            if let Err(e) = isometry_from_matrix(m) {
                let reason = match e {
                    PcamError::InvalidOption { reason, .. } => reason,
                    other => other.to_string(),
                };
                return Err(to_pyerr(
                    py,
                    &PcamError::InvalidOption {
                        name,
                        reason: format!("transform {i} is not rigid: {reason}"),
                    },
                ));
            }
        }
    }

    let pairs = PyList::empty(py);
    let (mut re_all, mut te_all, mut re_ok, mut te_ok, mut n_ok) = (0.0, 0.0, 0.0, 0.0, 0usize);
    for (e, g) in est.iter().zip(&gt) {
        let re = rotation_error_deg(&rotation_block(e), &rotation_block(g));
        let te = translation_error(&translation_part(e), &translation_part(g));
        let success = re < rot_threshold && te < trans_threshold;
        re_all += re;
        te_all += te;
        if success {
            re_ok += re;
            te_ok += te;
            n_ok += 1;
        }
        let p = PyDict::new(py);
        p.set_item("re", re)?;
        p.set_item("te", te)?;
        p.set_item("success", success)?;
        pairs.append(p)?;
    }
    let k = est.len() as f64;
    let d = PyDict::new(py);
    d.set_item("recall", n_ok as f64 / k)?;
    d.set_item("re_all", re_all / k)?;
    d.set_item("te_all", te_all / k)?;
    d.set_item("re", (n_ok > 0).then(|| re_ok / n_ok as f64))?;
    d.set_item("te", (n_ok > 0).then(|| te_ok / n_ok as f64))?;
    d.set_item("num_pairs", est.len())?;
    d.set_item("num_success", n_ok)?;
    d.set_item("rot_threshold", rot_threshold)?;
    d.set_item("trans_threshold", trans_threshold)?;
    d.set_item("pairs", pairs)?;
    Ok(d)
}
