//! The core's batch rules (`pcam_core::batch`) for `pcam.distributed`: the settings record, the
//! rule that keeps an earlier result on a rerun, and the summary (its layout and counts), so that
//! the Python batch writes the summary.json of `pcam batch` without a rule of its own.
//!
//! Values cross as JSON: Python objects become serde_json values here, and the core's types come
//! back through `json.loads` of their text (which keeps their key order).

use std::path::PathBuf;

use pcam_core::batch::{BatchInfo, ExtendedEntry, Fields, SettingsRecord, Summary};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyInt, PyList, PyString, PyTuple};
use serde::Serialize;
use serde_json::Value;

use crate::convert::type_name;
use crate::errors::to_pyerr;
use crate::model::PyModel;
use crate::settings::{RawOptions, settings_from_raw};

/// A JSON-like Python value (None, bool, int, float, str, list, tuple, dict with str keys) as a
/// serde_json value; NaN and infinities become null, as in the files the batch writes.
fn to_value(obj: &Bound<'_, PyAny>) -> PyResult<Value> {
    if obj.is_none() {
        return Ok(Value::Null);
    }
    if let Ok(b) = obj.cast::<PyBool>() {
        return Ok(Value::Bool(b.is_true()));
    }
    if obj.cast::<PyInt>().is_ok() {
        if let Ok(i) = obj.extract::<i64>() {
            return Ok(Value::from(i));
        }
        return Ok(Value::from(obj.extract::<u64>()?));
    }
    if let Ok(f) = obj.cast::<PyFloat>() {
        return Ok(Value::from(f.value()));
    }
    if let Ok(s) = obj.cast::<PyString>() {
        return Ok(Value::String(s.to_cow()?.into_owned()));
    }
    if let Ok(d) = obj.cast::<PyDict>() {
        return Ok(Value::Object(
            fields(d)?.0.into_iter().collect::<serde_json::Map<_, _>>(),
        ));
    }
    if obj.cast::<PyList>().is_ok() || obj.cast::<PyTuple>().is_ok() {
        return obj
            .try_iter()?
            .map(|item| to_value(&item?))
            .collect::<PyResult<Vec<_>>>()
            .map(Value::Array);
    }
    Err(PyTypeError::new_err(format!(
        "cannot write a {} into summary.json",
        type_name(obj)
    )))
}

/// A dict as an ordered JSON object.
fn fields(d: &Bound<'_, PyDict>) -> PyResult<Fields> {
    d.iter()
        .map(|(k, v)| {
            let key = k.cast::<PyString>().map_err(|_| {
                PyTypeError::new_err(format!("a key of summary.json is a {}", type_name(&k)))
            })?;
            Ok((key.to_cow()?.into_owned(), to_value(&v)?))
        })
        .collect::<PyResult<Vec<_>>>()
        .map(Fields)
}

/// A Python dict as the core's `T`; `what` names it in a ValueError.
fn from_dict<T: serde::de::DeserializeOwned>(d: &Bound<'_, PyAny>, what: &str) -> PyResult<T> {
    serde_json::from_value(to_value(d)?).map_err(|e| PyValueError::new_err(format!("{what}: {e}")))
}

/// The core's value as Python objects, keys in the core's order.
fn to_python<'py, T: Serialize>(py: Python<'py>, value: &T) -> PyResult<Bound<'py, PyAny>> {
    let text = serde_json::to_string(value).expect("batch records serialise");
    py.import("json")?.call_method1("loads", (text,))
}

/// The ``settings`` of summary.json for the keyword options of :func:`pcam.register` (validated
/// as there), with ``config``, the released configuration they started from, recorded as given.
#[pyfunction]
#[pyo3(signature = (config=None, **options))]
pub fn _batch_settings_record<'py>(
    py: Python<'py>,
    config: Option<String>,
    options: Option<&Bound<'py, PyDict>>,
) -> PyResult<Bound<'py, PyAny>> {
    let raw = RawOptions::from_kwargs(options, "_batch_settings_record", &["config"])?;
    let settings = settings_from_raw(&raw).map_err(|e| to_pyerr(py, &e))?;
    let record = SettingsRecord {
        config,
        ..SettingsRecord::new(&settings)
    };
    to_python(py, &record)
}

/// The total time of an earlier result of the pair ``source`` → ``target`` at ``path``, if a
/// rerun may keep it (as ``pcam batch`` decides: the JSON parses, holds a finite 4x4
/// ``target_from_source`` and names the same source and target); else None.
#[pyfunction]
pub fn _existing_result(py: Python<'_>, path: PathBuf, source: &str, target: &str) -> Option<f64> {
    py.detach(|| pcam_core::batch::existing_result(&path, source, target))
}

/// summary.json as ``pcam batch`` writes it, as a dict: ``entries`` are the pairs (dicts with the
/// keys of the command's entries, then any of the runner's own, kept in order), counted here;
/// ``settings`` is :func:`_batch_settings_record`'s; ``executor`` (a dict), when given, is
/// written after the settings.
#[pyfunction]
#[pyo3(signature = (entries, *, pairs_file, out_dir, complete, jobs, threads_per_job, elapsed_s,
                    model, settings, executor=None))]
#[allow(clippy::too_many_arguments)]
pub fn _batch_summary<'py>(
    py: Python<'py>,
    entries: &Bound<'py, PyAny>,
    pairs_file: String,
    out_dir: String,
    complete: bool,
    jobs: usize,
    threads_per_job: usize,
    elapsed_s: f64,
    model: &Bound<'py, PyModel>,
    settings: &Bound<'py, PyAny>,
    executor: Option<&Bound<'py, PyDict>>,
) -> PyResult<Bound<'py, PyAny>> {
    let mut pairs = Vec::new();
    for (i, item) in entries.try_iter()?.enumerate() {
        let item = item?;
        let mut e: ExtendedEntry = from_dict(&item, &format!("entries[{i}]"))?;
        // serde_json's map sorted the runner's fields: back to the dict's order.
        let order: Vec<String> = item
            .cast::<PyDict>()?
            .keys()
            .iter()
            .map(|k| k.extract())
            .collect::<PyResult<_>>()?;
        e.extra
            .0
            .sort_by_key(|(k, _)| order.iter().position(|o| o == k));
        pairs.push(e);
    }
    let m = &model.get().inner;
    let info = BatchInfo {
        pairs_file,
        out_dir,
        jobs,
        threads_per_job,
        model: m.record.clone(),
        settings: from_dict(settings, "settings")?,
        executor: executor.map(fields).transpose()?,
    };
    to_python(py, &Summary::new(&info, &pairs, complete, elapsed_s))
}

/// Removes the temporary files that an earlier batch killed while writing left in ``out_dir``
/// (those of the pairs ``names`` and of the summary): the core's rule, shared with ``pcam batch``.
#[pyfunction]
pub fn _remove_stale_temporaries(out_dir: PathBuf, names: Vec<String>) {
    pcam_core::batch::remove_stale_temporaries(&out_dir, names.iter().map(String::as_str));
}

/// Writes ``text`` to ``path`` whole: the core's atomic writer (a temporary file beside it,
/// fsync, mode 0644, rename), as every file of ``pcam`` is written. ``before_rename`` (a test
/// hook) is called once the temporary file is complete.
#[pyfunction]
#[pyo3(signature = (path, text, before_rename=None))]
pub fn _write_text_atomic(
    path: PathBuf,
    text: &str,
    before_rename: Option<Bound<'_, PyAny>>,
) -> PyResult<()> {
    let mut hook_error = None;
    let result = pcam_core::io::atomic::write_file_before_rename(
        &path,
        |w| w.write_all(text.as_bytes()),
        || match &before_rename {
            Some(f) => f.call0().map(drop).map_err(|e| {
                hook_error = Some(e);
                std::io::Error::other("before_rename failed")
            }),
            None => Ok(()),
        },
    );
    match (result, hook_error) {
        (_, Some(e)) => Err(e),
        (r, None) => r.map_err(|e| {
            pyo3::exceptions::PyOSError::new_err(format!("cannot write {}: {e}", path.display()))
        }),
    }
}
