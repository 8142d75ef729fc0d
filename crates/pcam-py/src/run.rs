//! One `register` call from Python: its options checked, its pair run by the core without the
//! GIL, its warnings raised.

use std::sync::Arc;

use pcam_core::session::LoadedModel;
use pyo3::prelude::*;

use crate::convert::cloud_arg;
use crate::errors::{guarded, to_pyerr, user_warning};
use crate::registration::{PyRegistration, run_pair};
use crate::settings::{RawOptions, Settings, settings_from_raw};

/// Validates the options (InvalidOptionError) and warns about an unused icp_distance.
pub(crate) fn settings_from(py: Python<'_>, raw: &RawOptions) -> PyResult<Settings> {
    let s = settings_from_raw(raw).map_err(|e| to_pyerr(py, &e))?;
    if s.unused_icp_distance() {
        user_warning(
            py,
            &format!(
                "icp_distance has no effect with refine={:?}",
                s.refine.map(|r| r.name()).unwrap_or("none")
            ),
        )?;
    }
    Ok(s)
}

/// `register` with a resolved model.
pub(crate) fn register_with(
    py: Python<'_>,
    source: &Bound<'_, PyAny>,
    target: &Bound<'_, PyAny>,
    raw: &RawOptions,
    model: Arc<LoadedModel>,
) -> PyResult<PyRegistration> {
    let settings = settings_from(py, raw)?;
    let src = cloud_arg(source, "source")?;
    let tgt = cloud_arg(target, "target")?;
    let threads = rayon::current_num_threads();
    // `rayon::scope` from this (Python) thread runs the pair on a worker of the pool, as the
    // command does: parallel regions started from outside the pool block and wake the caller
    // each time (a 768-point exact pass on one thread: 0.39 s outside, 0.34 s inside).
    let outcome = py
        .detach(|| {
            rayon::scope(|_| guarded(|| Ok(run_pair(&model, &settings, &src, &tgt, threads)?)))
        })
        .map_err(|f| f.to_pyerr(py))?;
    for w in &outcome.warnings {
        match w {
            // The ICP distance was raised when the options were checked (before the run, so a
            // failed run raises it too). A model without an input convention is a property of
            // the model, not of this call: the record's `applied` settings show their origins.
            pcam_core::Warning::UnusedIcpDistance { .. } | pcam_core::Warning::NoConvention => {}
            w => user_warning(py, &w.to_string())?,
        }
    }
    Ok(PyRegistration::from(outcome))
}
