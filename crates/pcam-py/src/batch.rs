//! The core's batch rules (`pcam_core::batch`) for `pcam.distributed`: the settings record and
//! the batch plan (`BatchPlan`: the entries, the pairs to run, the rule that keeps an earlier
//! result on a rerun, how a finished pair is recorded, the summary's layout and counts), so that
//! the Python batch writes the summary.json of `pcam batch` without a rule of its own.
//!
//! Values cross as JSON: Python objects become serde_json values here, and the core's types come
//! back through `json.loads` of their text (which keeps their key order).

use std::path::PathBuf;

use pcam_core::PcamError;
use pcam_core::batch::plan::{BatchPair, Plan};
use pcam_core::batch::{BatchInfo, Fields, SettingsRecord, Verdict};
use pyo3::exceptions::{PyKeyError, PyRuntimeError, PyTypeError, PyValueError};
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
    let text = serde_json::to_string(value)
        .map_err(|e| PyRuntimeError::new_err(format!("cannot write a batch record: {e}")))?;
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

/// A pair of ``pairs`` (a ``(name, source, target, gt)`` tuple) as the plan takes it.
fn batch_pair(i: usize, item: &Bound<'_, PyAny>) -> PyResult<BatchPair> {
    type Row = (String, String, String, Option<[[f64; 4]; 4]>);
    let (name, source, target, gt): Row = item.extract().map_err(|e: PyErr| {
        PyTypeError::new_err(format!(
            "pairs[{i}]: expected a (name, source, target, gt) tuple of three str and a 4x4 \
             nested list of numbers or None, got {}: {}",
            type_name(item),
            e.value(item.py())
        ))
    })?;
    Ok(BatchPair {
        name,
        source,
        target,
        gt,
    })
}

/// The plan's refusal: ``InvalidBatchError`` (a ValueError).
fn plan_error(e: PcamError) -> PyErr {
    Python::attach(|py| to_pyerr(py, &e))
}

/// The plan of a batch (``pcam_core::batch::plan::Plan``, the plan of ``pcam batch``): one entry
/// per pair, in the order of ``pairs`` (``(name, source, target, gt)`` tuples), and the pairs to
/// run (``todo``): all of them with ``force``, else those without an earlier result in
/// ``out_dir`` that a rerun may keep (a kept one is ok and skipped already). ``fields``: the
/// runner's own fields of every entry with their first values (written after the common ones,
/// in their order; see :meth:`set_fields`). ValueError for a name that is not a file-safe pair
/// name or that two pairs share; TypeError for a malformed pair.
#[pyclass(module = "pcam._pcam", name = "BatchPlan")]
pub struct PyBatchPlan {
    plan: Plan,
}

impl PyBatchPlan {
    /// The index of the pair named `name`; KeyError when there is none.
    fn index(&self, name: &str) -> PyResult<usize> {
        self.plan
            .index(name)
            .ok_or_else(|| PyKeyError::new_err(format!("no pair named {name:?} in the batch")))
    }

    /// Sets the runner's fields of pair `k`.
    fn set(&mut self, k: usize, fields: &Bound<'_, PyDict>) -> PyResult<()> {
        for (key, value) in self::fields(fields)?.0 {
            self.plan.set_field(k, &key, value).map_err(plan_error)?;
        }
        Ok(())
    }
}

#[pymethods]
impl PyBatchPlan {
    #[new]
    #[pyo3(signature = (pairs, out_dir, *, force=false, fields=None))]
    fn new(
        py: Python<'_>,
        pairs: &Bound<'_, PyAny>,
        out_dir: PathBuf,
        force: bool,
        fields: Option<&Bound<'_, PyDict>>,
    ) -> PyResult<Self> {
        let pairs = pairs
            .try_iter()?
            .enumerate()
            .map(|(i, item)| batch_pair(i, &item?))
            .collect::<PyResult<Vec<_>>>()?;
        let plan = py
            .detach(|| Plan::new(pairs, &out_dir, force))
            .map_err(plan_error)?;
        let mut out = PyBatchPlan { plan };
        if let Some(fields) = fields {
            for k in 0..out.plan.len() {
                out.set(k, fields)?;
            }
        }
        Ok(out)
    }

    fn __len__(&self) -> usize {
        self.plan.len()
    }

    /// The names of the pairs to run, in the order of the pairs.
    #[getter]
    fn todo(&self) -> Vec<String> {
        let entries = self.plan.entries();
        self.plan
            .todo()
            .iter()
            .map(|&k| entries[k].entry.name.clone())
            .collect()
    }

    /// The entry of the pair ``name`` as summary.json writes it (a dict); KeyError for none.
    fn entry<'py>(&self, py: Python<'py>, name: &str) -> PyResult<Bound<'py, PyAny>> {
        to_python(py, &self.plan.entries()[self.index(name)?])
    }

    /// Sets the runner's own fields of the pair ``name`` (in place when set before, else after
    /// the others); ValueError for a field that every entry has (``status``, ...).
    #[pyo3(signature = (name, **fields))]
    fn set_fields(&mut self, name: &str, fields: Option<&Bound<'_, PyDict>>) -> PyResult<()> {
        let k = self.index(name)?;
        match fields {
            Some(f) => self.set(k, f),
            None => Ok(()),
        }
    }

    /// Records that the pair ``name`` registered in ``time_s`` seconds, its result in
    /// ``out_dir/<name>.json``, with the verdict ``reliable`` and the codes of its reasons
    /// ``reliability_codes`` (``Registration.reliability_codes``); ValueError for a kept pair.
    #[pyo3(signature = (name, *, time_s, reliable, reliability_codes = None))]
    fn record_ok(
        &mut self,
        name: &str,
        time_s: f64,
        reliable: Option<bool>,
        reliability_codes: Option<Vec<String>>,
    ) -> PyResult<()> {
        let k = self.index(name)?;
        let verdict = Verdict {
            reliable,
            codes: reliability_codes,
        };
        self.plan.record_ok(k, verdict, time_s).map_err(plan_error)
    }

    /// Records that the pair ``name`` failed with ``error`` after ``time_s`` seconds (None:
    /// unknown), and removes a leftover ``out_dir/<name>.json``; returns the error as recorded
    /// (one line). ValueError for a kept pair.
    #[pyo3(signature = (name, *, error, time_s))]
    fn record_failed(
        &mut self,
        py: Python<'_>,
        name: &str,
        error: &str,
        time_s: Option<f64>,
    ) -> PyResult<String> {
        let k = self.index(name)?;
        let plan = &mut self.plan;
        py.detach(|| plan.record_failed(k, error, time_s))
            .map_err(plan_error)
    }

    /// The time recorded in the pair's ``out_dir/<name>.json`` when that file is one a rerun
    /// would keep (the result is readable here), else None.
    fn valid_result(&self, py: Python<'_>, name: &str) -> PyResult<Option<f64>> {
        let k = self.index(name)?;
        let plan = &self.plan;
        Ok(py.detach(|| plan.valid_result(k)))
    }

    /// Removes the temporary files that an earlier batch killed while writing left in
    /// ``out_dir`` (those of these pairs and of the summary).
    fn remove_stale_temporaries(&self, py: Python<'_>) {
        let plan = &self.plan;
        py.detach(|| plan.remove_stale_temporaries());
    }

    /// The counts of summary.json (``num_pairs``, ``num_ok``, ``num_failed``, ``num_pending``,
    /// ``num_skipped``, ``num_unreliable``).
    fn counts<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let c = self.plan.counts();
        let d = PyDict::new(py);
        for (key, n) in [
            ("num_pairs", c.pairs),
            ("num_ok", c.ok),
            ("num_failed", c.failed),
            ("num_pending", c.pending),
            ("num_skipped", c.skipped),
            ("num_unreliable", c.unreliable),
        ] {
            d.set_item(key, n)?;
        }
        Ok(d)
    }

    /// summary.json as ``pcam batch`` writes it, as a dict: the entries, counted here;
    /// ``settings`` is :func:`_batch_settings_record`'s; ``executor`` (a dict), when given, is
    /// written after the settings.
    #[pyo3(signature = (*, pairs_file, out_dir, complete, jobs, threads_per_job, elapsed_s,
                        model, settings, executor=None))]
    #[allow(clippy::too_many_arguments)]
    fn summary<'py>(
        &self,
        py: Python<'py>,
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
        let info = BatchInfo {
            pairs_file,
            out_dir,
            jobs,
            threads_per_job,
            model: model.get().inner.record.clone(),
            settings: from_dict(settings, "settings")?,
            executor: executor.map(fields).transpose()?,
        };
        to_python(py, &self.plan.summary(&info, complete, elapsed_s))
    }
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
