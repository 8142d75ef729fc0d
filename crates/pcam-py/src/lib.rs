//! `pcam._pcam`, the extension module of the `pcam` Python package.
//!
//! Inputs are converted while attached to the interpreter (arrays are copied out, paths are kept
//! as paths); everything else (file reading, the network, refinement) runs detached
//! (`Python::detach`), so other Python threads keep running. Every computation runs under
//! `catch_unwind`: a Rust panic becomes `pcam.InternalError`, never an unwinding into Python.

mod batch;
mod command;
mod convert;
mod errors;
mod eval;
mod model;
mod registration;
mod run;
mod settings;

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use numpy::{IntoPyArray, PyArray2};
use pcam_core::PcamError;
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use rayon::prelude::*;

use crate::convert::{Cloud, cloud_arg, pair_items, type_name};
use crate::errors::{Failure, guarded, to_pyerr};
use crate::model::{ModelInner, PyModel, resolve_model};
use crate::registration::{Outcome, PyRegistration, run_pair};
use crate::run::settings_from;
use crate::settings::{RawOptions, Settings};

/// Register ``source`` onto ``target``: estimate ``target_from_source`` (``p_target = R p_source + t``).
///
/// ``source`` and ``target`` are (N, 3) float32 or float64 arrays (any memory layout; other
/// array-likes are converted with ``numpy.asarray``; an Open3D cloud is
/// ``numpy.asarray(pcd.points)``) or paths to point-cloud files (.ply, .xyz/.txt/.pts/.csv, .npy,
/// .pcd, KITTI .bin, .off, .obj).
///
/// Options (keyword-only), as in the Rust command ``pcam register``:
///
/// * ``voxel``: voxel size, one point kept per occupied voxel before sampling (default: none).
/// * ``num_points``: seeded random sample size after voxelisation; 0 keeps every point
///   (default: the model's input convention, else 4096).
/// * ``units``: 'scale-free' (sizes in units of the clouds' robust radius; ``voxel`` is then a
///   fraction of it) or 'metric' (the input's units); default: the model's convention.
/// * ``rotation_search``: 'none', 'yaw', 'full', 'data', 'data-then-full' or 'auto' (default):
///   one network pass per rotation hypothesis, the best candidate kept by a score that needs no
///   ground truth; 'data' tries the poses FPFH descriptors vote for (one pass, on the best one's
///   rotation), 'data-then-full' adds the 24 cube rotations when the verdict rejects that pose.
/// * ``map``: 'soft' or 'sparse' (default: the model's own, soft otherwise).
/// * ``threshold``: confidence threshold φ (strict >); ``top_n``: keep the N most confident.
/// * ``refine``: 'none', 'icp', 'icp-plane' (ICP between the voxelised full clouds) or 'opt'
///   (DGR's robust optimisation, skipped when the safeguard fires); default: 'icp-plane' with a
///   model that carries an input convention, else 'none'.
/// * ``icp_distance``: maximum ICP correspondence distance (default: from the sampling density,
///   2·voxel in input units, else 2 % of the target's bounding-box diagonal).
/// * ``fitness_distance``: distance of the reported fitness / inlier RMSE (default: 1.5 × the
///   sampling spacing with a convention or a rotation search; else the ICP distance, else
///   2·voxel, else 1 % of the target's bounding-box diagonal).
/// * ``safeguard``: fall back to RANSAC when the confidence mass is below this value (the exact
///   path only: with the rotation search or scale-free units it has no effect, and a
///   ``UserWarning`` says so).
/// * ``precision``: 'f32' (default) or 'bf16' (the network's large products with bfloat16
///   factors and float32 sums, on CPUs with AMX or AVX512-BF16; InvalidOptionError elsewhere).
/// * ``center``: centre each cloud on its mean first (3DMatch protocol); undone on the result.
/// * ``fine``: the fine stage at the input's point spacing, with the pose's uncertainty
///   (default True; the search path with ICP only).
/// * ``sensors_at_origin``: each cloud's sensor sits at its origin (LiDAR sweeps, depth frames,
///   fragments in their first camera's frame): the verdict also flags a pose that puts a cloud
///   in the free space the other's sensor saw (``free_space_violation``), and prefers a finalist
///   that crosses none to a closer fit that does, flagged (``search["passed_over"]`` in
///   :meth:`Registration.to_dict`). Default: True when both clouds are KITTI ``.bin`` files
///   (their format places the sensor there), else False: not for object scans in a shared frame
///   or centred clouds.
/// * ``reverse_check``: register the pair the other way round too (the target onto the source)
///   and flag a pose the two directions disagree on (``search["reverse_check"]`` in
///   :meth:`Registration.to_dict`); when they agree, an ambiguity stands down. For clouds in any
///   frame, at the cost of a second search.
///   Default False.
/// * ``seed``: seed of the sampling and of RANSAC; ``max_points``: refuse larger inputs.
/// * ``model``: None (the bundled model, :meth:`Model.default`), a :class:`Model`, or a path to
///   safetensors weights (loaded on every call: prefer a Model for repeated use).
///
/// Returns a :class:`Registration` (``target_from_source``, ``fitness``, ``reliable``, ...).
/// The computation releases the GIL (a Ctrl-C during it is raised when it returns). Errors:
/// :class:`PcamError` subclasses; TypeError for a wrong dtype or argument type, ValueError for a
/// wrong shape.
#[pyfunction]
#[pyo3(signature = (source, target, *, model=None, **options))]
fn register(
    py: Python<'_>,
    source: &Bound<'_, PyAny>,
    target: &Bound<'_, PyAny>,
    model: Option<&Bound<'_, PyAny>>,
    options: Option<&Bound<'_, PyDict>>,
) -> PyResult<PyRegistration> {
    let raw = RawOptions::from_kwargs(options, "register", &["model"])?;
    // Options first: a bad option fails before any model is loaded.
    settings_from(py, &raw)?;
    let model = resolve_model(py, model)?;
    run::register_with(py, source, target, &raw, model)
}

/// How often `register_many` looks for Ctrl-C.
const SIGNAL_POLL: Duration = Duration::from_millis(50);

/// Runs every pair on the pool while the calling thread polls for signals. Returns the results
/// in pair order, and the exception (KeyboardInterrupt) that stopped it, if any: pairs not yet
/// started then are skipped (`Cancelled`), pairs in flight finish.
fn run_many(
    model: &ModelInner,
    settings: &Settings,
    jobs: &[(Cloud, Cloud)],
    pool: Option<&rayon::ThreadPool>,
    threads: usize,
) -> (Vec<Result<Outcome, Failure>>, Option<PyErr>) {
    let cancel = AtomicBool::new(false);
    let mut results: Vec<Option<Result<Outcome, Failure>>> =
        (0..jobs.len()).map(|_| None).collect();
    let mut interrupt: Option<PyErr> = None;
    let (tx, rx) = mpsc::channel::<(usize, Result<Outcome, Failure>)>();
    std::thread::scope(|scope| {
        let cancel = &cancel;
        scope.spawn(move || {
            let work = move || {
                jobs.par_iter()
                    .enumerate()
                    .for_each_with(tx, |tx, (i, (src, tgt))| {
                        let r = if cancel.load(Ordering::Relaxed) {
                            Err(Failure::Pcam(PcamError::Cancelled))
                        } else {
                            guarded(|| Ok(run_pair(model, settings, src, tgt, threads)?))
                        };
                        let _ = tx.send((i, r));
                    });
            };
            let run = || match pool {
                Some(p) => p.install(work),
                None => work(),
            };
            if let Err(payload) = std::panic::catch_unwind(std::panic::AssertUnwindSafe(run)) {
                // Only reachable through a bug outside the per-pair guard; the pairs that did
                // not report become internal errors below.
                let _ = errors::panic_message(payload.as_ref());
            }
        });
        let mut last_poll = Instant::now();
        loop {
            match rx.recv_timeout(SIGNAL_POLL) {
                Ok((i, r)) => results[i] = Some(r),
                Err(mpsc::RecvTimeoutError::Timeout) => {}
                Err(mpsc::RecvTimeoutError::Disconnected) => break,
            }
            if interrupt.is_none() && last_poll.elapsed() >= SIGNAL_POLL {
                last_poll = Instant::now();
                if let Err(e) = Python::attach(|py| py.check_signals()) {
                    interrupt = Some(e);
                    cancel.store(true, Ordering::Relaxed);
                }
            }
        }
    });
    let results = results
        .into_iter()
        .map(|r| {
            r.unwrap_or_else(|| {
                Err(Failure::Panic(
                    "a register_many worker stopped early".into(),
                ))
            })
        })
        .collect();
    (results, interrupt)
}

/// Sets ``pair_index`` on an exception (and a note on Python ≥ 3.11).
fn tag_pair(py: Python<'_>, err: &PyErr, index: usize, note: bool) {
    let value = err.value(py);
    let _ = value.setattr("pair_index", index);
    if note && value.hasattr("add_note").unwrap_or(false) {
        let _ = value.call_method1("add_note", (format!("while registering pairs[{index}]"),));
    }
}

/// Register many pairs in parallel; returns one :class:`Registration` per pair, in order.
///
/// ``pairs`` is a sequence of ``(source, target)``, each an (N, 3) array or a path (files are
/// read in parallel too). The pairs run at once on a Rayon pool of ``threads`` threads (default:
/// the global pool, one thread per core), which also runs the work inside each pair; results
/// equal those of :func:`register` with the same options. ``model`` is as in :func:`register`
/// (None: the bundled model), loaded once for all pairs. The other keyword options are those of
/// :func:`register`, shared by every pair.
///
/// A failing pair raises its exception (the first failing pair in pair order, with a
/// ``pair_index`` attribute) after every pair has run; with ``return_exceptions=True`` the list
/// holds the exception object in that pair's place instead. Ctrl-C (KeyboardInterrupt) stops it:
/// pairs not yet started are skipped, the ones in flight finish, then KeyboardInterrupt is raised.
/// The GIL is released meanwhile.
#[pyfunction]
#[pyo3(signature = (pairs, *, threads=None, return_exceptions=false, model=None, **options))]
fn register_many<'py>(
    py: Python<'py>,
    pairs: &Bound<'py, PyAny>,
    threads: Option<i64>,
    return_exceptions: bool,
    model: Option<&Bound<'py, PyAny>>,
    options: Option<&Bound<'py, PyDict>>,
) -> PyResult<Bound<'py, PyList>> {
    let raw = RawOptions::from_kwargs(
        options,
        "register_many",
        &["threads", "return_exceptions", "model"],
    )?;
    let settings = settings_from(py, &raw)?;
    let pool = match threads {
        None => None,
        Some(t) if t < 1 => {
            return Err(to_pyerr(
                py,
                &PcamError::InvalidOption {
                    name: "threads",
                    reason: format!("must be at least 1 (or None for one per core), got {t}"),
                },
            ));
        }
        Some(t) => Some(
            rayon::ThreadPoolBuilder::new()
                .num_threads(t as usize)
                .thread_name(|i| format!("pcam-{i}"))
                .build()
                .map_err(|e| errors::base_err(py, &format!("cannot start {t} threads: {e}")))?,
        ),
    };
    let nthreads = pool
        .as_ref()
        .map(|p| p.current_num_threads())
        .unwrap_or_else(rayon::current_num_threads);
    let iter = pairs.try_iter().map_err(|_| {
        PyTypeError::new_err(format!(
            "pairs must be a sequence of (source, target) pairs, got {}",
            type_name(pairs)
        ))
    })?;
    let mut jobs = Vec::new();
    for (i, item) in iter.enumerate() {
        let (s, t) = pair_items(&item?, i)?;
        jobs.push((
            cloud_arg(&s, &format!("pairs[{i}][0] (source)"))?,
            cloud_arg(&t, &format!("pairs[{i}][1] (target)"))?,
        ));
    }
    let model = resolve_model(py, model)?;
    let (results, interrupt) =
        py.detach(|| run_many(&model, &settings, &jobs, pool.as_ref(), nthreads));
    drop(pool);
    if let Some(e) = interrupt {
        return Err(e);
    }
    let out = PyList::empty(py);
    for (i, r) in results.into_iter().enumerate() {
        match r {
            Ok(o) => out.append(Bound::new(py, PyRegistration::from(o))?)?,
            Err(f) => {
                let err = f.to_pyerr(py);
                tag_pair(py, &err, i, !return_exceptions);
                if !return_exceptions {
                    return Err(err);
                }
                out.append(err.into_value(py))?;
            }
        }
    }
    Ok(out)
}

/// Read the point-cloud file ``path`` (str or path-like) into an (N, 3) float64 array.
///
/// Formats by extension (case-insensitive): .ply, .xyz/.txt/.pts/.csv, .npy, .pcd, KITTI .bin,
/// .off, .obj. Raises FileReadError, MalformedFileError or UnsupportedFormatError.
#[pyfunction]
fn read_point_cloud(py: Python<'_>, path: PathBuf) -> PyResult<Bound<'_, PyArray2<f64>>> {
    let pts = py
        .detach(|| guarded(|| Ok(pcam_core::io::read_point_cloud(&path)?)))
        .map_err(|f| f.to_pyerr(py))?;
    let n = pts.len();
    let flat: Vec<f64> = pts.into_iter().flatten().collect();
    let arr = ndarray::Array2::from_shape_vec((n, 3), flat).expect("3 coordinates per point");
    Ok(arr.into_pyarray(py))
}

/// Write ``points``, an (N, 3) float32 or float64 array, to the point-cloud file ``path`` (str or
/// path-like), atomically, in the format of the extension:
/// .ply (binary little-endian float32 x y z), .xyz / .txt (one ``x y z`` line per point, exact
/// shortest decimals) or .npy (float64). Raises UnsupportedFormatError for another extension.
#[pyfunction]
fn write_point_cloud(py: Python<'_>, path: PathBuf, points: &Bound<'_, PyAny>) -> PyResult<()> {
    let pts = convert::points_from_array(points, "points")?;
    py.detach(|| {
        guarded(|| {
            let ext = path
                .extension()
                .map(|e| e.to_string_lossy().to_ascii_lowercase())
                .unwrap_or_default();
            match ext.as_str() {
                "ply" => pcam_core::io::write_ply(&path, &pts)?,
                "xyz" | "txt" => pcam_core::io::write_xyz(&path, &pts)?,
                "npy" => pcam_core::io::write_npy(&path, &pts)?,
                _ => {
                    return Err(PcamError::UnsupportedFormat {
                        path: path.clone(),
                        reason: format!(
                            "cannot write '.{ext}' files (use .ply, .xyz, .txt or .npy)"
                        ),
                    }
                    .into());
                }
            }
            Ok(())
        })
    })
    .map_err(|f| f.to_pyerr(py))
}

/// The values of the settings that take a name, as the core lists them: {setting: [names]}
/// (``python -m pcam``'s choices; the stubs' literals are tested against them).
fn setting_values(py: Python<'_>) -> PyResult<Bound<'_, pyo3::types::PyDict>> {
    use pcam_core::{MatchMap, Precision, RefineMethod, RotationSearch, Units};
    let d = pyo3::types::PyDict::new(py);
    d.set_item("map", MatchMap::ALL.map(|v| v.name()).to_vec())?;
    d.set_item("refine", RefineMethod::ALL.map(|v| v.name()).to_vec())?;
    d.set_item(
        "rotation_search",
        RotationSearch::ALL.map(|v| v.name()).to_vec(),
    )?;
    d.set_item("units", Units::ALL.map(|v| v.name()).to_vec())?;
    d.set_item("precision", Precision::ALL.map(|v| v.name()).to_vec())?;
    Ok(d)
}

/// Read a pair list as ``pcam batch`` does: a TSV (header naming ``source`` and ``target``,
/// optionally ``name`` and ``gt``; relative paths resolved against the TSV's folder) or a 3DMatch
/// ``gt.log`` (source = fragment j, target = fragment i, in ``fragments`` or the log's folder).
///
/// Returns ``[(name, source, target, gt), ...]``: unique file-safe names, absolute paths, and the
/// ground truth as a nested 4x4 list (row-major target_from_source) or None. Raises PcamError
/// with the command's message for an unreadable or malformed list.
#[pyfunction]
#[pyo3(signature = (path, fragments=None))]
#[allow(clippy::type_complexity)]
fn _read_pairs(
    py: Python<'_>,
    path: PathBuf,
    fragments: Option<PathBuf>,
) -> PyResult<Vec<(String, String, String, Option<Vec<Vec<f64>>>)>> {
    let pairs = py
        .detach(|| pcam_pairs::read_pairs(&path, fragments.as_deref()))
        .map_err(|e| errors::pairs_to_pyerr(py, &e))?;
    Ok(pairs
        .into_iter()
        .map(|p| {
            (
                p.name,
                p.source.display().to_string(),
                p.target.display().to_string(),
                p.gt.map(|m| m.iter().map(|row| row.to_vec()).collect()),
            )
        })
        .collect())
}

/// Panics inside the same guard as every computation (tests that a panic becomes InternalError).
#[pyfunction]
fn _panic_for_test(py: Python<'_>, message: String) -> PyResult<()> {
    py.detach(|| guarded(|| -> Result<(), Failure> { panic!("{message}") }))
        .map_err(|f| f.to_pyerr(py))
}

/// The Python exception of a sample core error of `variant` (tests of the mapping), as
/// `(exception, rust_message)`.
#[pyfunction]
fn _core_error_for_test(py: Python<'_>, variant: &str) -> PyResult<(Py<PyAny>, String)> {
    let e = errors::sample_core_error(variant)
        .ok_or_else(|| pyo3::exceptions::PyKeyError::new_err(variant.to_string()))?;
    Ok((to_pyerr(py, &e).into_value(py).into_any(), e.to_string()))
}

/// The released configurations of the core's preset table (`pcam --config`), as the keyword
/// options of `register`: {name: {option: value}}, only the options each preset sets.
#[pyfunction]
fn _presets(py: Python<'_>) -> PyResult<Py<PyDict>> {
    let all = PyDict::new(py);
    for preset in pcam_core::Preset::ALL {
        let v = preset.values();
        let d = PyDict::new(py);
        if let Some(map) = v.map {
            d.set_item("map", map.to_string())?;
        }
        let set_number = |key: &str, value: Option<f64>| match value {
            Some(x) => d.set_item(key, x),
            None => Ok(()),
        };
        set_number("threshold", v.threshold)?;
        set_number("voxel", v.voxel)?;
        if let Some(n) = v.num_points {
            d.set_item("num_points", n)?;
        }
        if v.center {
            d.set_item("center", true)?;
        }
        if let Some(r) = v.refine {
            d.set_item("refine", r.name())?;
        }
        set_number("icp_distance", v.icp_distance)?;
        set_number("safeguard", v.safeguard)?;
        all.set_item(preset.name(), d)?;
    }
    Ok(all.unbind())
}

#[pymodule]
fn _pcam(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("CONVENTION", registration::CONVENTION)?;
    m.add("NUM_NEIGHBORS", pcam_core::knn::NUM_NEIGHBORS)?;
    errors::register(m)?;
    m.add_class::<PyModel>()?;
    m.add_class::<PyRegistration>()?;
    m.add_class::<batch::PyBatchPlan>()?;
    m.add_function(wrap_pyfunction!(register, m)?)?;
    m.add_function(wrap_pyfunction!(register_many, m)?)?;
    m.add_function(wrap_pyfunction!(read_point_cloud, m)?)?;
    m.add_function(wrap_pyfunction!(write_point_cloud, m)?)?;
    m.add_function(wrap_pyfunction!(eval::evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(model::has_bundled_model, m)?)?;
    m.add_function(wrap_pyfunction!(model::_synthetic_model_bytes, m)?)?;
    m.add_function(wrap_pyfunction!(_read_pairs, m)?)?;
    m.add_function(wrap_pyfunction!(_presets, m)?)?;
    m.add_function(wrap_pyfunction!(batch::_batch_settings_record, m)?)?;
    m.add_function(wrap_pyfunction!(batch::_write_text_atomic, m)?)?;
    m.add_function(wrap_pyfunction!(command::cli_main, m)?)?;
    m.add_function(wrap_pyfunction!(_panic_for_test, m)?)?;
    m.add_function(wrap_pyfunction!(_core_error_for_test, m)?)?;
    m.add("_EXCEPTION_NAMES", errors::names())?;
    m.add("_CORE_VARIANTS", errors::CORE_VARIANTS.to_vec())?;
    m.add("_SETTING_VALUES", setting_values(m.py())?)?;
    // The keyword options of register, register_many and Model.register: {name: default}.
    m.add("_OPTION_DEFAULTS", RawOptions::defaults_dict(m.py())?)?;
    Ok(())
}
