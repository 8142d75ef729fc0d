//! `pcam.Model`: a loaded network, shareable between threads, and the model bundled at build time.

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use pcam_core::PcamError;
use pcam_core::record::ModelRecord;
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};

use crate::convert::{is_path_like, type_name};
use crate::errors::{Failure, base_err, guarded, user_warning};
use crate::registration::PyRegistration;

/// The model embedded at build time (repo `models/pcam-default.safetensors`, see build.rs).
#[cfg(bundled_model)]
static BUNDLED_MODEL: Option<&[u8]> = Some(include_bytes!(env!("PCAM_PY_BUNDLED_MODEL")));
#[cfg(not(bundled_model))]
static BUNDLED_MODEL: Option<&[u8]> = None;

/// The name the embedded model is reported under when its metadata has no `pcam_name` (the same
/// as the Rust command's).
pub const BUNDLED_NAME: &str = "pcam-default.safetensors (embedded)";

static DEFAULT_MODEL: OnceLock<Arc<ModelInner>> = OnceLock::new();

/// A loaded model and where it came from: the core's, whose record holds the SHA-256 of the
/// safetensors bytes (lower-case hex) and the origin (the file it was read from, `embedded`, or
/// `bytes`).
pub type ModelInner = pcam_core::session::LoadedModel;

pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

fn from_bytes(bytes: &[u8], source_name: &str, origin: String) -> Result<ModelInner, PcamError> {
    let model = pcam_core::Model::from_bytes(bytes, source_name)?;
    Ok(ModelInner {
        record: ModelRecord {
            name: model.name.clone(),
            sha256: sha256_hex(bytes),
            origin,
        },
        model,
    })
}

/// Reads a safetensors file (the model is named after the file, as in the Rust command).
pub fn load_file(path: &Path) -> Result<ModelInner, PcamError> {
    let io_err = |source: std::io::Error| PcamError::Io {
        path: path.to_path_buf(),
        source,
    };
    let meta = std::fs::metadata(path).map_err(io_err)?;
    if meta.is_dir() {
        return Err(io_err(std::io::Error::new(
            std::io::ErrorKind::IsADirectory,
            "is a directory",
        )));
    }
    let bytes = std::fs::read(path).map_err(io_err)?;
    let file_name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string());
    from_bytes(&bytes, &file_name, path.display().to_string())
}

/// `inner` with its network run by `backend`.
fn with_backend(inner: &ModelInner, backend: pcam_core::Backend) -> ModelInner {
    ModelInner {
        model: inner.model.clone().with_backend(backend),
        record: inner.record.clone(),
    }
}

/// A `UserWarning` when a model read from a file or from bytes carries no input convention
/// (the CLI says the same; a released model loaded by name is the user's explicit choice, and
/// the bundled one has a convention). Raised at load, once per model, not at every call.
fn warn_without_convention(py: Python<'_>, inner: &ModelInner) -> PyResult<()> {
    if matches!(inner.model.convention(), Ok(None)) {
        let what = match inner.record.origin.as_str() {
            "bytes" => inner.model.name.as_str(),
            path => path,
        };
        user_warning(py, &format!("{what}: {}", pcam_core::Warning::NoConvention))?;
    }
    Ok(())
}

/// The bundled model, parsed once per process.
fn default_model(py: Python<'_>) -> PyResult<Arc<ModelInner>> {
    if let Some(m) = DEFAULT_MODEL.get() {
        return Ok(m.clone());
    }
    let Some(bytes) = BUNDLED_MODEL else {
        return Err(base_err(
            py,
            "no model was bundled with this build of pcam (models/pcam-default.safetensors did \
             not exist when it was compiled); pass model=PATH or a pcam.Model, e.g. \
             pcam.Model.load('weights.safetensors')",
        ));
    };
    let loaded = py
        .detach(|| guarded(|| Ok(from_bytes(bytes, BUNDLED_NAME, "embedded".into())?)))
        .map_err(|f| f.to_pyerr(py))?;
    Ok(DEFAULT_MODEL.get_or_init(|| Arc::new(loaded)).clone())
}

/// A PCAM network loaded from safetensors weights (the released ``state_dict`` layout).
///
/// Load one with :meth:`Model.load` (a file), :meth:`Model.from_bytes`, or
/// :meth:`Model.default` (the model bundled at build time). A model is immutable and can be used
/// from several threads at once; loading it once and reusing it avoids re-reading the weights.
#[pyclass(frozen, module = "pcam", name = "Model")]
pub struct PyModel {
    pub inner: Arc<ModelInner>,
}

#[pymethods]
impl PyModel {
    /// Load a safetensors weight file, or a released model by name (``'3dmatch-soft'``,
    /// ``'kitti-sparse'``, …) from the cache that ``pcam models fetch NAME`` fills (``PCAM_HOME``,
    /// else the platform's cache folder).
    ///
    /// ``path``: the file (str or path-like), or a released model's name. ``backend``: 'native'
    /// (default) or 'onnx'; with 'onnx', the network runs in ONNX Runtime on the graph
    /// ``onnx_model`` exported from this file, with ``onnx_provider`` and ``onnx_library`` as in
    /// :meth:`Model.with_backend`.
    ///
    /// Raises FileReadError when the file cannot be read, SafetensorsError when it is not a
    /// safetensors file, InvalidWeightsError when tensors are missing or mis-shaped and
    /// ModelNotFoundError when a name is unknown or not fetched yet. Warns (``UserWarning``) when
    /// a file carries no input convention: the clouds then go to the network as given.
    #[staticmethod]
    #[pyo3(signature = (path, *, backend="native", onnx_model=None, onnx_provider="cpu", onnx_library=None))]
    fn load(
        py: Python<'_>,
        path: PathBuf,
        backend: &str,
        onnx_model: Option<PathBuf>,
        onnx_provider: &str,
        onnx_library: Option<PathBuf>,
    ) -> PyResult<Self> {
        let choice = BackendChoice::parse(backend, onnx_model, onnx_provider, onnx_library)
            .map_err(|e| Failure::from(e).to_pyerr(py))?;
        let (inner, by_name) = py
            .detach(|| {
                guarded(|| {
                    // A released model's name (no separator, no extension) reads from the cache.
                    if let Some(name) = path
                        .to_str()
                        .filter(|s| pcam_models::cache::looks_like_name(s))
                        && !path.exists()
                    {
                        let file = pcam_models::cache::Cache::from_env()?.resolve(name)?;
                        return Ok((load_file(&file)?, true));
                    }
                    Ok((load_file(&path)?, false))
                })
            })
            .map_err(|f| f.to_pyerr(py))?;
        if !by_name {
            warn_without_convention(py, &inner)?;
        }
        choice.apply(py, Arc::new(inner))
    }

    /// This model with its network run by ``backend``: 'native' (pcam's engine) or 'onnx'
    /// (ONNX Runtime on ``onnx_model``, a graph exported from the same weights with
    /// ``python -m pcam_train.export_onnx --weights MODEL.safetensors --out FILE``).
    ///
    /// ``onnx_provider``: 'cpu', 'cuda' or 'cuda:N'; ``onnx_library``: the ONNX Runtime shared
    /// library (default: env ORT_DYLIB_PATH, else libonnxruntime.so on the loader path).
    /// Everything around the network (sampling, kNN, Procrustes, refinement) is the same.
    ///
    /// Raises OnnxError when this build has no ONNX backend (the ``onnx`` cargo feature), when
    /// the library or graph cannot be loaded, the provider is unavailable, or the graph was
    /// exported from other weights; InvalidOptionError for an unknown backend or provider.
    #[pyo3(signature = (backend, *, onnx_model=None, onnx_provider="cpu", onnx_library=None))]
    fn with_backend(
        &self,
        py: Python<'_>,
        backend: &str,
        onnx_model: Option<PathBuf>,
        onnx_provider: &str,
        onnx_library: Option<PathBuf>,
    ) -> PyResult<Self> {
        let choice = BackendChoice::parse(backend, onnx_model, onnx_provider, onnx_library)
            .map_err(|e| Failure::from(e).to_pyerr(py))?;
        choice.apply(py, self.inner.clone())
    }

    /// 'native' or 'onnx': what runs the network.
    #[getter]
    fn backend(&self) -> &'static str {
        self.inner.model.backend().name()
    }

    /// Load safetensors weights from memory; ``name`` is used in messages and as the model's
    /// name when the metadata has no ``pcam_name``. Warns (``UserWarning``) when they carry no
    /// input convention.
    #[staticmethod]
    #[pyo3(signature = (data, name = "<bytes>"))]
    fn from_bytes(py: Python<'_>, data: Vec<u8>, name: &str) -> PyResult<Self> {
        let name = name.to_string();
        let inner = py
            .detach(|| guarded(|| Ok(from_bytes(&data, &name, "bytes".into())?)))
            .map_err(|f| f.to_pyerr(py))?;
        warn_without_convention(py, &inner)?;
        Ok(PyModel {
            inner: Arc::new(inner),
        })
    }

    /// The model bundled at build time (``models/pcam-default.safetensors``).
    ///
    /// ``backend``, ``onnx_model``, ``onnx_provider`` and ``onnx_library`` as in
    /// :meth:`Model.with_backend`.
    ///
    /// Raises PcamError when this build has no bundled model. The model is parsed once per
    /// process; every call returns the same weights.
    #[staticmethod]
    #[pyo3(signature = (*, backend="native", onnx_model=None, onnx_provider="cpu", onnx_library=None))]
    fn default(
        py: Python<'_>,
        backend: &str,
        onnx_model: Option<PathBuf>,
        onnx_provider: &str,
        onnx_library: Option<PathBuf>,
    ) -> PyResult<Self> {
        let choice = BackendChoice::parse(backend, onnx_model, onnx_provider, onnx_library)
            .map_err(|e| Failure::from(e).to_pyerr(py))?;
        choice.apply(py, default_model(py)?)
    }

    /// The model's name: metadata ``pcam_name``, else the file name.
    #[getter]
    fn name(&self) -> &str {
        &self.inner.model.name
    }

    /// The map the model was trained for ('soft' or 'sparse'), used when ``map=None``.
    #[getter]
    fn default_map(&self) -> String {
        self.inner.model.default_map.to_string()
    }

    /// The safetensors ``__metadata__`` as a dict of str.
    #[getter]
    fn metadata<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        let mut items: Vec<_> = self.inner.model.metadata.iter().collect();
        items.sort();
        for (k, v) in items {
            d.set_item(k, v)?;
        }
        Ok(d)
    }

    /// SHA-256 of the weight bytes (hex), as in the Rust command's JSON.
    #[getter]
    fn sha256(&self) -> &str {
        &self.inner.record.sha256
    }

    /// Where the model came from: the file path, 'embedded' or 'bytes'.
    #[getter]
    fn origin(&self) -> &str {
        &self.inner.record.origin
    }

    /// Register ``source`` onto ``target`` with this model; returns a :class:`Registration`.
    ///
    /// ``source`` and ``target`` are (N, 3) float32 or float64 arrays or point-cloud paths. The
    /// keyword ``options`` (``voxel``, ``num_points``, ``units``, ``rotation_search``, ``map``,
    /// ``threshold``, ``refine``, ``seed``, ...) are those of :func:`pcam.register`, where each
    /// is described (``pcam._pcam._OPTION_DEFAULTS`` lists them all with their defaults).
    #[pyo3(signature = (source, target, **options))]
    fn register(
        &self,
        py: Python<'_>,
        source: &Bound<'_, PyAny>,
        target: &Bound<'_, PyAny>,
        options: Option<&Bound<'_, PyDict>>,
    ) -> PyResult<PyRegistration> {
        let raw = crate::settings::RawOptions::from_kwargs(options, "Model.register", &[])?;
        crate::run::register_with(py, source, target, &raw, self.inner.clone())
    }

    fn __repr__(&self) -> String {
        format!(
            "Model(name={:?}, default_map='{}', origin={:?}, backend='{}')",
            self.inner.model.name,
            self.inner.model.default_map,
            self.inner.record.origin,
            self.inner.model.backend().name()
        )
    }
}

/// A checked `backend=` choice.
enum BackendChoice {
    Native,
    #[cfg_attr(not(feature = "onnx"), allow(dead_code))]
    Onnx {
        graph: PathBuf,
        provider: String,
        library: Option<PathBuf>,
    },
}

impl BackendChoice {
    fn parse(
        backend: &str,
        onnx_model: Option<PathBuf>,
        onnx_provider: &str,
        onnx_library: Option<PathBuf>,
    ) -> Result<Self, PcamError> {
        match backend {
            "native" => {
                if onnx_model.is_some() || onnx_library.is_some() || onnx_provider != "cpu" {
                    return Err(PcamError::InvalidOption {
                        name: "backend",
                        reason: "onnx_model, onnx_provider and onnx_library need backend='onnx'"
                            .into(),
                    });
                }
                Ok(BackendChoice::Native)
            }
            "onnx" => {
                if cfg!(not(feature = "onnx")) {
                    return Err(PcamError::Onnx(
                        "this build of pcam has no ONNX Runtime backend; build the wheel with \
                         `maturin build --release --features onnx` (see docs/onnx.md)"
                            .into(),
                    ));
                }
                let graph = onnx_model.ok_or_else(|| PcamError::InvalidOption {
                    name: "onnx_model",
                    reason: "backend='onnx' needs onnx_model=PATH, a graph exported with \
                             `python -m pcam_train.export_onnx --weights MODEL --out PATH`"
                        .into(),
                })?;
                Ok(BackendChoice::Onnx {
                    graph,
                    provider: onnx_provider.to_string(),
                    library: onnx_library,
                })
            }
            other => Err(PcamError::InvalidOption {
                name: "backend",
                reason: format!("must be 'native' or 'onnx', got {other:?}"),
            }),
        }
    }

    fn apply(self, py: Python<'_>, inner: Arc<ModelInner>) -> PyResult<PyModel> {
        match self {
            BackendChoice::Native if inner.model.backend().name() == "native" => {
                Ok(PyModel { inner })
            }
            BackendChoice::Native => Ok(PyModel {
                inner: Arc::new(with_backend(&inner, pcam_core::Backend::Native)),
            }),
            #[cfg(feature = "onnx")]
            BackendChoice::Onnx {
                graph,
                provider,
                library,
            } => {
                use pcam_core::onnx::{OnnxNetwork, OnnxOptions, OnnxProvider};
                let built = py
                    .detach(|| {
                        guarded(|| {
                            let provider: OnnxProvider =
                                provider
                                    .parse()
                                    .map_err(|reason| PcamError::InvalidOption {
                                        name: "onnx_provider",
                                        reason,
                                    })?;
                            let options = OnnxOptions {
                                library,
                                provider,
                                threads: None,
                            };
                            let network = OnnxNetwork::load(&graph, &options)?;
                            network.check_weights(&inner.record.sha256)?;
                            let backend = pcam_core::Backend::Onnx(Arc::new(network));
                            Ok(with_backend(&inner, backend))
                        })
                    })
                    .map_err(|f| f.to_pyerr(py))?;
                Ok(PyModel {
                    inner: Arc::new(built),
                })
            }
            #[cfg(not(feature = "onnx"))]
            BackendChoice::Onnx { .. } => Err(Failure::from(PcamError::Onnx(
                "this build of pcam has no ONNX Runtime backend".into(),
            ))
            .to_pyerr(py)),
        }
    }
}

/// The model of a `model=` argument: None (the bundled model), a Model, or a path.
pub fn resolve_model(
    py: Python<'_>,
    model: Option<&Bound<'_, PyAny>>,
) -> PyResult<Arc<ModelInner>> {
    match model {
        None => default_model(py),
        Some(m) if m.is_none() => default_model(py),
        Some(m) => {
            if let Ok(pm) = m.cast::<PyModel>() {
                return Ok(pm.get().inner.clone());
            }
            if is_path_like(m) {
                let path: PathBuf = m.extract()?;
                let inner = py
                    .detach(|| guarded(|| Ok(load_file(&path)?)))
                    .map_err(|f: Failure| f.to_pyerr(py))?;
                warn_without_convention(py, &inner)?;
                return Ok(Arc::new(inner));
            }
            Err(PyTypeError::new_err(format!(
                "model must be None, a pcam.Model or a path to a safetensors file, got {}",
                type_name(m)
            )))
        }
    }
}

/// Whether this build embeds a default model (``models/pcam-default.safetensors`` at build
/// time): when False, :meth:`Model.default` and ``register(..., model=None)`` raise PcamError.
#[pyfunction]
pub fn has_bundled_model() -> bool {
    BUNDLED_MODEL.is_some()
}

/// The embedded model's bytes (the command of ``python -m pcam`` embeds the same model).
pub fn bundled_model_bytes() -> Option<&'static [u8]> {
    BUNDLED_MODEL
}

/// Safetensors bytes of deterministic synthetic weights (for tests: no trained model needed).
#[pyfunction]
pub fn _synthetic_model_bytes<'py>(py: Python<'py>, seed: u64) -> PyResult<Bound<'py, PyBytes>> {
    let bytes = py
        .detach(|| guarded(|| Ok(pcam_core::weights::Weights::synthetic(seed).to_safetensors()?)))
        .map_err(|f| f.to_pyerr(py))?;
    Ok(PyBytes::new(py, &bytes))
}
