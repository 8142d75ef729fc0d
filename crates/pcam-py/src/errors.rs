//! The Python exceptions: `pcam.PcamError` and one subclass per [`pcam_core::PcamError`] variant.
//!
//! The classes are created once per process with `type(name, bases, namespace)`, which lets some
//! of them also derive from a builtin (`FileReadError` is an `OSError`, the input and option
//! errors are `ValueError`s), something `create_exception!` cannot do. [`to_pyerr`] maps the core
//! error with one exhaustive `match`: a new core variant fails to compile here until it is mapped.

use std::any::Any;

use pcam_core::PcamError;
use pyo3::IntoPyObjectExt;
use pyo3::exceptions::{PyException, PyLookupError, PyOSError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::{PyDict, PyTuple, PyType};

/// The exception classes, in the order of [`SPECS`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    Base,
    FileRead,
    MalformedFile,
    UnsupportedFormat,
    EmptyCloud,
    TooFewPoints,
    NonFiniteCoordinate,
    DegenerateGeometry,
    NoConfidentMatches,
    InvalidWeights,
    Safetensors,
    InvalidOption,
    TooManyPoints,
    Onnx,
    Cancelled,
    InvalidBatch,
    ModelNotFound,
    Internal,
}

/// A builtin exception a class derives from besides `PcamError`.
#[derive(Clone, Copy)]
enum Mixin {
    None,
    OsError,
    ValueError,
    RuntimeError,
    LookupError,
}

struct Spec {
    kind: Kind,
    name: &'static str,
    mixin: Mixin,
    doc: &'static str,
}

const SPECS: [Spec; 18] = [
    Spec {
        kind: Kind::Base,
        name: "PcamError",
        mixin: Mixin::None,
        doc: "Base class of every error raised by pcam's computations (wrong argument types and \
              array shapes raise the builtin TypeError / ValueError instead).",
    },
    Spec {
        kind: Kind::FileRead,
        name: "FileReadError",
        mixin: Mixin::OsError,
        doc: "A file could not be opened or read (also an OSError). Attributes: path, errno.",
    },
    Spec {
        kind: Kind::MalformedFile,
        name: "MalformedFileError",
        mixin: Mixin::ValueError,
        doc: "A point-cloud file exists but its content is not what its format requires. \
              Attributes: path, format, reason.",
    },
    Spec {
        kind: Kind::UnsupportedFormat,
        name: "UnsupportedFormatError",
        mixin: Mixin::ValueError,
        doc: "The file extension (or content) names no format pcam can read. Attributes: path, reason.",
    },
    Spec {
        kind: Kind::EmptyCloud,
        name: "EmptyCloudError",
        mixin: Mixin::ValueError,
        doc: "A cloud has no points. Attribute: which ('source' or 'target').",
    },
    Spec {
        kind: Kind::TooFewPoints,
        name: "TooFewPointsError",
        mixin: Mixin::ValueError,
        doc: "A cloud has fewer points than the neighbourhood size the network needs, as given \
              or after voxelisation. Attributes: which, num_points, num_neighbors, before_voxel \
              (the count before the voxel removed points, else None).",
    },
    Spec {
        kind: Kind::NonFiniteCoordinate,
        name: "NonFiniteCoordinateError",
        mixin: Mixin::ValueError,
        doc: "A coordinate is NaN or infinite. Attributes: which, index (the point's row).",
    },
    Spec {
        kind: Kind::DegenerateGeometry,
        name: "DegenerateGeometryError",
        mixin: Mixin::ValueError,
        doc: "The geometry does not determine a rigid transform (all points identical, collinear, \
              ...). Attribute: reason.",
    },
    Spec {
        kind: Kind::NoConfidentMatches,
        name: "NoConfidentMatchesError",
        mixin: Mixin::None,
        doc: "No correspondence keeps a positive weight after top_n / threshold (and no safeguard \
              was set). Attributes: threshold, top_n.",
    },
    Spec {
        kind: Kind::InvalidWeights,
        name: "InvalidWeightsError",
        mixin: Mixin::ValueError,
        doc: "A weight file lacks tensors or has tensors of the wrong shape or type. \
              Attributes: source_name, reason.",
    },
    Spec {
        kind: Kind::Safetensors,
        name: "SafetensorsError",
        mixin: Mixin::ValueError,
        doc: "A safetensors container could not be parsed. Attributes: source_name, reason.",
    },
    Spec {
        kind: Kind::InvalidOption,
        name: "InvalidOptionError",
        mixin: Mixin::ValueError,
        doc: "An option has a value outside its domain. Attributes: name, reason.",
    },
    Spec {
        kind: Kind::TooManyPoints,
        name: "TooManyPointsError",
        mixin: Mixin::ValueError,
        doc: "A cloud has more points than max_points allows. Attributes: which, num_points, limit.",
    },
    Spec {
        kind: Kind::Onnx,
        name: "OnnxError",
        mixin: Mixin::RuntimeError,
        doc: "The ONNX Runtime backend failed.",
    },
    Spec {
        kind: Kind::Cancelled,
        name: "CancelledError",
        mixin: Mixin::None,
        doc: "The computation was cancelled (register_many: a pair that was never started because \
              an earlier pair failed).",
    },
    Spec {
        kind: Kind::InvalidBatch,
        name: "InvalidBatchError",
        mixin: Mixin::ValueError,
        doc: "A batch's pair list, or a runner's use of its plan, is refused (a name that is not \
              a file-safe pair name or that two pairs share, an outcome for a pair that is not \
              run; also a ValueError). Attributes: reason.",
    },
    Spec {
        kind: Kind::ModelNotFound,
        name: "ModelNotFoundError",
        mixin: Mixin::LookupError,
        doc: "Model.load(NAME) names no released model, or one not yet fetched into the cache \
              (run `pcam models fetch NAME`). Attributes: name, reason.",
    },
    Spec {
        kind: Kind::Internal,
        name: "InternalError",
        mixin: Mixin::RuntimeError,
        doc: "A bug in pcam: the Rust code panicked. The message says where; please report it.",
    },
];

static TYPES: PyOnceLock<Vec<Py<PyType>>> = PyOnceLock::new();

fn build_types(py: Python<'_>) -> PyResult<Vec<Py<PyType>>> {
    let type_ = py.get_type::<PyType>();
    let mut out: Vec<Py<PyType>> = Vec::with_capacity(SPECS.len());
    for (i, spec) in SPECS.iter().enumerate() {
        debug_assert_eq!(spec.kind as usize, i);
        let bases = if i == 0 {
            PyTuple::new(py, [py.get_type::<PyException>()])?
        } else {
            let base = out[0].bind(py).clone();
            match spec.mixin {
                Mixin::None => PyTuple::new(py, [base])?,
                Mixin::OsError => PyTuple::new(py, [base, py.get_type::<PyOSError>()])?,
                Mixin::ValueError => PyTuple::new(py, [base, py.get_type::<PyValueError>()])?,
                Mixin::RuntimeError => PyTuple::new(py, [base, py.get_type::<PyRuntimeError>()])?,
                Mixin::LookupError => PyTuple::new(py, [base, py.get_type::<PyLookupError>()])?,
            }
        };
        let ns = PyDict::new(py);
        ns.set_item("__doc__", spec.doc)?;
        ns.set_item("__module__", "pcam")?;
        let t = type_.call1((spec.name, bases, ns))?.cast_into::<PyType>()?;
        out.push(t.unbind());
    }
    Ok(out)
}

/// The exception class of `kind`.
pub fn exc_type(py: Python<'_>, kind: Kind) -> PyResult<Bound<'_, PyType>> {
    let types = TYPES.get_or_try_init(py, || build_types(py))?;
    Ok(types[kind as usize].bind(py).clone())
}

/// Adds every exception class to the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    for spec in &SPECS {
        m.add(spec.name, exc_type(py, spec.kind)?)?;
    }
    Ok(())
}

/// Names of the exception classes, for `__all__`.
pub fn names() -> Vec<&'static str> {
    SPECS.iter().map(|s| s.name).collect()
}

type Attrs<'py> = Vec<(&'static str, Bound<'py, PyAny>)>;

/// An exception of class `kind` with message `msg` and the given attributes.
pub fn new_err(py: Python<'_>, kind: Kind, msg: &str, attrs: Attrs<'_>) -> PyErr {
    let make = || -> PyResult<PyErr> {
        let inst = exc_type(py, kind)?.call1((msg,))?;
        for (k, v) in attrs {
            inst.setattr(k, v)?;
        }
        Ok(PyErr::from_value(inst))
    };
    make().unwrap_or_else(|e| e)
}

/// A `PcamError` (the base class) with a message.
/// A `UserWarning` with `msg`, attributed to the caller's caller (the user's line).
pub fn user_warning(py: Python<'_>, msg: &str) -> PyResult<()> {
    let msg = std::ffi::CString::new(msg).expect("no NUL in the message");
    PyErr::warn(
        py,
        &py.get_type::<pyo3::exceptions::PyUserWarning>(),
        &msg,
        2,
    )
}

pub fn base_err(py: Python<'_>, msg: &str) -> PyErr {
    new_err(py, Kind::Base, msg, Vec::new())
}

/// The Python exception of a pair-list error: the list could not be read, or is malformed
/// (a ground truth that is not rigid is reported through the core error's own class).
pub fn pairs_to_pyerr(py: Python<'_>, e: &pcam_pairs::PairsError) -> PyErr {
    match e {
        pcam_pairs::PairsError::Geometry(core) => to_pyerr(py, core),
        _ if e.is_read_error() => new_err(py, Kind::FileRead, &e.to_string(), Vec::new()),
        _ => new_err(py, Kind::MalformedFile, &e.to_string(), Vec::new()),
    }
}

/// The Python exception of a core error: one arm per variant, no wildcard.
pub fn to_pyerr(py: Python<'_>, e: &PcamError) -> PyErr {
    let msg = e.to_string();
    macro_rules! v {
        ($x:expr) => {
            ($x).into_bound_py_any(py)
                .unwrap_or_else(|_| py.None().into_bound(py))
        };
    }
    let (kind, attrs): (Kind, Attrs<'_>) = match e {
        PcamError::Io { path, source } => (
            Kind::FileRead,
            vec![
                ("path", v!(path.display().to_string())),
                ("errno", v!(source.raw_os_error())),
            ],
        ),
        PcamError::MalformedFile {
            path,
            format,
            reason,
        } => (
            Kind::MalformedFile,
            vec![
                ("path", v!(path.display().to_string())),
                ("format", v!(*format)),
                ("reason", v!(reason.as_str())),
            ],
        ),
        PcamError::UnsupportedFormat { path, reason } => (
            Kind::UnsupportedFormat,
            vec![
                ("path", v!(path.display().to_string())),
                ("reason", v!(reason.as_str())),
            ],
        ),
        PcamError::EmptyCloud { which } => (Kind::EmptyCloud, vec![("which", v!(*which))]),
        PcamError::TooFewPoints {
            which,
            num_points,
            num_neighbors,
            before_voxel,
        } => (
            Kind::TooFewPoints,
            vec![
                ("which", v!(*which)),
                ("num_points", v!(*num_points)),
                ("num_neighbors", v!(*num_neighbors)),
                ("before_voxel", v!(*before_voxel)),
            ],
        ),
        PcamError::NonFiniteCoordinate { which, index } => (
            Kind::NonFiniteCoordinate,
            vec![("which", v!(*which)), ("index", v!(*index))],
        ),
        PcamError::DegenerateGeometry { reason } => (
            Kind::DegenerateGeometry,
            vec![("reason", v!(reason.as_str()))],
        ),
        PcamError::NoConfidentMatches { threshold, top_n } => (
            Kind::NoConfidentMatches,
            vec![
                ("threshold", v!(threshold.map(f64::from))),
                ("top_n", v!(*top_n)),
            ],
        ),
        PcamError::InvalidWeights {
            source_name,
            reason,
        } => (
            Kind::InvalidWeights,
            vec![
                ("source_name", v!(source_name.as_str())),
                ("reason", v!(reason.as_str())),
            ],
        ),
        PcamError::Safetensors {
            source_name,
            reason,
        } => (
            Kind::Safetensors,
            vec![
                ("source_name", v!(source_name.as_str())),
                ("reason", v!(reason.as_str())),
            ],
        ),
        PcamError::InvalidOption { name, reason } => (
            Kind::InvalidOption,
            vec![("name", v!(*name)), ("reason", v!(reason.as_str()))],
        ),
        PcamError::TooManyPoints {
            which,
            num_points,
            limit,
        } => (
            Kind::TooManyPoints,
            vec![
                ("which", v!(*which)),
                ("num_points", v!(*num_points)),
                ("limit", v!(*limit)),
            ],
        ),
        PcamError::Onnx(_) => (Kind::Onnx, Vec::new()),
        PcamError::Cancelled => (Kind::Cancelled, Vec::new()),
        PcamError::InvalidBatch { reason } => {
            (Kind::InvalidBatch, vec![("reason", v!(reason.as_str()))])
        }
    };
    new_err(py, kind, &msg, attrs)
}

/// The Python exception of a model-cache error (`Model.load(NAME)`): one arm per variant.
pub fn models_to_pyerr(py: Python<'_>, e: &pcam_models::ModelsError) -> PyErr {
    use pcam_models::ModelsError as E;
    let msg = e.to_string();
    match e {
        E::Core(core) => to_pyerr(py, core),
        E::UnknownModel { name, .. } | E::NotFetched { name, .. } => {
            let reason = if matches!(e, E::UnknownModel { .. }) {
                "unknown"
            } else {
                "not fetched"
            };
            let attrs = vec![
                ("name", name.as_str().into_bound_py_any(py)),
                ("reason", reason.into_bound_py_any(py)),
            ]
            .into_iter()
            .filter_map(|(k, v)| v.ok().map(|v| (k, v)))
            .collect();
            new_err(py, Kind::ModelNotFound, &msg, attrs)
        }
        E::Io { .. } => new_err(py, Kind::FileRead, &msg, Vec::new()),
        E::Download { .. }
        | E::Archive { .. }
        | E::MissingCheckpoint { .. }
        | E::Checkpoint { .. }
        | E::DisallowedGlobal { .. }
        | E::NoCacheDir => new_err(py, Kind::Base, &msg, Vec::new()),
    }
}

/// A failure of a computation run without the GIL: a core error, a model-cache error or a
/// caught panic.
#[derive(Debug)]
pub enum Failure {
    Pcam(PcamError),
    Models(pcam_models::ModelsError),
    Panic(String),
}

impl From<pcam_models::ModelsError> for Failure {
    fn from(e: pcam_models::ModelsError) -> Self {
        Failure::Models(e)
    }
}

impl From<PcamError> for Failure {
    fn from(e: PcamError) -> Self {
        Failure::Pcam(e)
    }
}

impl Failure {
    pub fn to_pyerr(&self, py: Python<'_>) -> PyErr {
        match self {
            Failure::Pcam(e) => to_pyerr(py, e),
            Failure::Models(e) => models_to_pyerr(py, e),
            Failure::Panic(msg) => new_err(
                py,
                Kind::Internal,
                &format!("internal error: pcam panicked ({msg}); please report this bug"),
                Vec::new(),
            ),
        }
    }
}

/// The message of a panic payload.
pub fn panic_message(payload: &(dyn Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "a panic without a message".to_string()
    }
}

/// Runs `f`, turning a panic into [`Failure::Panic`] so that it never unwinds into Python.
pub fn guarded<T>(f: impl FnOnce() -> Result<T, Failure>) -> Result<T, Failure> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(payload) => Err(Failure::Panic(panic_message(payload.as_ref()))),
    }
}

/// One sample of every core error variant, by variant name (for the tests of the mapping).
pub fn sample_core_error(variant: &str) -> Option<PcamError> {
    use std::path::PathBuf;
    Some(match variant {
        "Io" => PcamError::Io {
            path: PathBuf::from("/no/such/file.ply"),
            source: std::io::Error::from_raw_os_error(2),
        },
        "MalformedFile" => PcamError::MalformedFile {
            path: PathBuf::from("bad.ply"),
            format: "PLY",
            reason: "truncated".into(),
        },
        "UnsupportedFormat" => PcamError::UnsupportedFormat {
            path: PathBuf::from("cloud.foo"),
            reason: "unknown extension '.foo'".into(),
        },
        "EmptyCloud" => PcamError::EmptyCloud { which: "source" },
        "TooFewPoints" => PcamError::TooFewPoints {
            which: "target",
            num_points: 10,
            num_neighbors: 32,
            before_voxel: Some(3000),
        },
        "NonFiniteCoordinate" => PcamError::NonFiniteCoordinate {
            which: "source",
            index: 7,
        },
        "DegenerateGeometry" => PcamError::DegenerateGeometry {
            reason: "collinear".into(),
        },
        "NoConfidentMatches" => PcamError::NoConfidentMatches {
            threshold: Some(0.5),
            top_n: Some(3),
        },
        "InvalidWeights" => PcamError::InvalidWeights {
            source_name: "w.safetensors".into(),
            reason: "1 missing tensor(s): x".into(),
        },
        "Safetensors" => PcamError::Safetensors {
            source_name: "w.safetensors".into(),
            reason: "header too large".into(),
        },
        "InvalidOption" => PcamError::InvalidOption {
            name: "voxel",
            reason: "must be positive".into(),
        },
        "TooManyPoints" => PcamError::TooManyPoints {
            which: "source",
            num_points: 200,
            limit: 100,
        },
        "Onnx" => PcamError::Onnx("session failed".into()),
        "Cancelled" => PcamError::Cancelled,
        "InvalidBatch" => PcamError::InvalidBatch {
            reason: "two pairs are named \"a\"".into(),
        },
        _ => return None,
    })
}

/// The variant names [`sample_core_error`] knows.
pub const CORE_VARIANTS: [&str; 15] = [
    "Io",
    "MalformedFile",
    "UnsupportedFormat",
    "EmptyCloud",
    "TooFewPoints",
    "NonFiniteCoordinate",
    "DegenerateGeometry",
    "NoConfidentMatches",
    "InvalidWeights",
    "Safetensors",
    "InvalidOption",
    "TooManyPoints",
    "Onnx",
    "Cancelled",
    "InvalidBatch",
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_sample_variant_exists_and_specs_are_in_kind_order() {
        for v in CORE_VARIANTS {
            assert!(sample_core_error(v).is_some(), "{v}");
        }
        assert!(sample_core_error("Nope").is_none());
        for (i, s) in SPECS.iter().enumerate() {
            assert_eq!(s.kind as usize, i, "{}", s.name);
        }
        let mut names = names();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), SPECS.len());
    }

    #[test]
    fn panics_are_caught() {
        let r: Result<(), Failure> = guarded(|| panic!("boom {}", 7));
        match r {
            Err(Failure::Panic(m)) => assert_eq!(m, "boom 7"),
            other => panic!("{other:?}"),
        }
        let r: Result<u8, Failure> = guarded(|| Err(PcamError::Cancelled.into()));
        assert!(matches!(r, Err(Failure::Pcam(PcamError::Cancelled))));
    }
}
