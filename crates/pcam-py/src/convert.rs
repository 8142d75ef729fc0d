//! Python inputs to Rust data: point clouds (arrays or paths) and 4×4 matrices.

use std::path::PathBuf;

use numpy::prelude::*;
use numpy::{PyArray2, PyArrayDescr, PyUntypedArray};
use pcam_core::Point3;
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyString, PyTuple};

/// A cloud argument: points copied out of an array, or a file to read later (without the GIL).
pub enum Cloud {
    Points(Vec<Point3>),
    Path(PathBuf),
}

impl Cloud {
    /// The core's view of this cloud.
    pub fn as_core(&self) -> pcam_core::session::Cloud<'_> {
        match self {
            Cloud::Points(p) => pcam_core::session::Cloud::Points(p),
            Cloud::Path(p) => pcam_core::session::Cloud::Path(p),
        }
    }
}

/// Whether `obj` is a `str` or an `os.PathLike`.
pub fn is_path_like(obj: &Bound<'_, PyAny>) -> bool {
    obj.is_instance_of::<PyString>() || obj.hasattr("__fspath__").unwrap_or(false)
}

/// A source / target argument: a path (str or os.PathLike) or an (N, 3) array.
pub fn cloud_arg(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Cloud> {
    if is_path_like(obj) {
        let p: PathBuf = obj.extract()?;
        return Ok(Cloud::Path(p));
    }
    Ok(Cloud::Points(points_from_array(obj, what)?))
}

/// `(5, 4)`, `(5,)`, `()` as Python prints a shape.
pub fn shape_text(shape: &[usize]) -> String {
    match shape {
        [] => "()".into(),
        [n] => format!("({n},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

fn dtype_text(dt: &Bound<'_, PyArrayDescr>) -> String {
    dt.str()
        .map(|s| s.to_string())
        .unwrap_or_else(|_| "?".into())
}

/// The numpy array of `obj`: itself when it is one, else `numpy.asarray(obj, dtype=float64)`.
fn as_ndarray<'py>(obj: &Bound<'py, PyAny>, what: &str) -> PyResult<Bound<'py, PyUntypedArray>> {
    if let Ok(a) = obj.cast::<PyUntypedArray>() {
        return Ok(a.clone());
    }
    let np = obj.py().import("numpy")?;
    let converted = np.call_method1("asarray", (obj, "float64")).map_err(|e| {
        PyTypeError::new_err(format!(
            "{what} must be a path or an (N, 3) array of float32 / float64 points; \
             cannot convert {} to an array: {e}",
            type_name(obj)
        ))
    })?;
    Ok(converted.cast_into::<PyUntypedArray>()?)
}

pub fn type_name(obj: &Bound<'_, PyAny>) -> String {
    obj.get_type()
        .name()
        .map(|n| n.to_string())
        .unwrap_or_else(|_| "object".into())
}

/// Copies an (N, 3) float32 or float64 array (any strides or order, any byte order) into points.
/// Wrong shape: ValueError; wrong dtype: TypeError. float32 values convert exactly.
pub fn points_from_array(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<Point3>> {
    let arr = as_ndarray(obj, what)?;
    let shape = arr.shape().to_vec();
    if shape.len() != 2 || shape[1] != 3 {
        return Err(PyValueError::new_err(format!(
            "{what} must be an (N, 3) array of points, got an array of shape {}",
            shape_text(&shape)
        )));
    }
    let dt = arr.dtype();
    let itemsize = dt.itemsize();
    if dt.kind() != b'f' || !(itemsize == 4 || itemsize == 8) {
        return Err(PyTypeError::new_err(format!(
            "{what} must be a float32 or float64 array, got dtype {}",
            dtype_text(&dt)
        )));
    }
    // Non-native byte order: let numpy swap it (a copy) so that the typed view applies.
    let arr = if dt.is_native_byteorder() == Some(false) {
        arr.call_method1("astype", (format!("=f{itemsize}"),))?
            .cast_into::<PyUntypedArray>()?
    } else {
        arr
    };
    let points = if itemsize == 8 {
        let a = arr.cast::<PyArray2<f64>>()?.readonly();
        a.as_array()
            .rows()
            .into_iter()
            .map(|r| [r[0], r[1], r[2]])
            .collect()
    } else {
        let a = arr.cast::<PyArray2<f32>>()?.readonly();
        a.as_array()
            .rows()
            .into_iter()
            .map(|r| [r[0] as f64, r[1] as f64, r[2] as f64])
            .collect()
    };
    Ok(points)
}

/// A 4×4 matrix from anything numpy converts to a (4, 4) float64 array.
pub fn matrix_from_obj(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<[[f64; 4]; 4]> {
    let np = obj.py().import("numpy")?;
    let a = np
        .call_method1("asarray", (obj, "float64"))
        .map_err(|e| PyTypeError::new_err(format!("{what} must be a 4x4 matrix: {e}")))?;
    let a = a.cast_into::<PyUntypedArray>()?;
    if a.shape() != [4, 4] {
        return Err(PyValueError::new_err(format!(
            "{what} must be a 4x4 matrix, got an array of shape {}",
            shape_text(a.shape())
        )));
    }
    let a = a.cast::<PyArray2<f64>>()?.readonly();
    let v = a.as_array();
    let mut m = [[0.0; 4]; 4];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, x) in row.iter_mut().enumerate() {
            *x = v[(i, j)];
        }
    }
    Ok(m)
}

/// The two items of a (source, target) pair.
pub fn pair_items<'py>(
    obj: &Bound<'py, PyAny>,
    index: usize,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let bad = || {
        PyTypeError::new_err(format!(
            "pairs[{index}] must be a (source, target) pair, got {}",
            type_name(obj)
        ))
    };
    if is_path_like(obj) || obj.cast::<PyUntypedArray>().is_ok() {
        return Err(bad());
    }
    let t: Bound<'py, PyTuple> = match obj.cast::<PyTuple>() {
        Ok(t) => t.clone(),
        Err(_) => {
            let items: Vec<Bound<'py, PyAny>> = obj
                .try_iter()
                .map_err(|_| bad())?
                .collect::<PyResult<_>>()
                .map_err(|_| bad())?;
            PyTuple::new(obj.py(), items)?
        }
    };
    if t.len() != 2 {
        return Err(PyValueError::new_err(format!(
            "pairs[{index}] must have 2 items (source, target), got {}",
            t.len()
        )));
    }
    Ok((t.get_item(0)?, t.get_item(1)?))
}
