//! The network through ONNX Runtime (feature `onnx`): an ONNX graph exported from the torch twin
//! (`python -m pcam_train.export_onnx`) replaces the native matcher, map and confidence network;
//! preprocessing, kNN, Procrustes, safeguard and refinement stay the same (see
//! [`crate::register::Backend`] and `docs/onnx.md`).
//!
//! ONNX Runtime is loaded at run time (ort's `load-dynamic` mode), from an explicit path, else
//! `ORT_DYLIB_PATH`, else `libonnxruntime.so` on the loader path; nothing is needed at build time.

use crate::error::{PcamError, Result};
use crate::geometry::knn::{NUM_NEIGHBORS, NeighborTable};
use crate::net::attention::MatchMap;
use crate::net::network::NetworkOutput;
use ndarray::{ArrayView1, ArrayView2};
use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::{TensorElementType, TensorRef};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// The interface version written by `pcam_train.export_onnx` (metadata `pcam_onnx_interface`).
pub const INTERFACE_VERSION: &str = "1";
/// The environment variable naming the ONNX Runtime shared library.
pub const DYLIB_ENV: &str = "ORT_DYLIB_PATH";

const INPUTS: [(&str, TensorElementType); 5] = [
    ("P", TensorElementType::Float32),
    ("Q", TensorElementType::Float32),
    ("nbr_P", TensorElementType::Int64),
    ("nbr_Q", TensorElementType::Int64),
    ("sparse_map", TensorElementType::Int64),
];
const OUTPUTS: [(&str, TensorElementType); 3] = [
    ("matched", TensorElementType::Float32),
    ("weights", TensorElementType::Float32),
    ("argmax", TensorElementType::Int64),
];

/// Where ONNX Runtime runs the graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum OnnxProvider {
    /// ONNX Runtime's CPU execution provider.
    #[default]
    Cpu,
    /// The CUDA execution provider on GPU `device_id` (needs an ONNX Runtime built with CUDA,
    /// e.g. the `onnxruntime-gpu` wheel, and the CUDA / cuDNN libraries it was built against).
    Cuda {
        /// The CUDA device index.
        device_id: i32,
    },
}

impl std::str::FromStr for OnnxProvider {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let s = s.trim().to_ascii_lowercase();
        match s.as_str() {
            "cpu" => Ok(OnnxProvider::Cpu),
            "cuda" => Ok(OnnxProvider::Cuda { device_id: 0 }),
            _ => match s.strip_prefix("cuda:").map(str::parse::<i32>) {
                Some(Ok(device_id)) if device_id >= 0 => Ok(OnnxProvider::Cuda { device_id }),
                _ => Err(format!(
                    "unknown ONNX Runtime provider '{s}' (expected cpu, cuda or cuda:N)"
                )),
            },
        }
    }
}

impl std::fmt::Display for OnnxProvider {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            OnnxProvider::Cpu => f.write_str("cpu"),
            OnnxProvider::Cuda { device_id: 0 } => f.write_str("cuda"),
            OnnxProvider::Cuda { device_id } => write!(f, "cuda:{device_id}"),
        }
    }
}

/// How to open an ONNX graph.
#[derive(Clone, Debug, Default)]
pub struct OnnxOptions {
    /// The ONNX Runtime library; `None`: `ORT_DYLIB_PATH`, else `libonnxruntime.so`.
    pub library: Option<PathBuf>,
    /// The execution provider to run on.
    pub provider: OnnxProvider,
    /// Intra-op threads; `None`: the current rayon pool's size.
    pub threads: Option<usize>,
}

/// An ONNX Runtime session on a PCAM graph. `Sync`: runs are serialised (ORT's `run` needs
/// exclusive access to the session).
pub struct OnnxNetwork {
    session: Mutex<Session>,
    /// The graph file.
    pub path: PathBuf,
    /// The graph's `metadata_props` (`pcam_name`, `pcam_map`, `pcam_weights_sha256`, ...).
    pub metadata: HashMap<String, String>,
    /// The execution provider the session runs on.
    pub provider: OnnxProvider,
    /// ONNX Runtime's intra-op threads.
    pub threads: usize,
    /// The ONNX Runtime library that was loaded.
    pub library: PathBuf,
}

impl std::fmt::Debug for OnnxNetwork {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxNetwork")
            .field("path", &self.path)
            .field("provider", &self.provider)
            .field("library", &self.library)
            .finish_non_exhaustive()
    }
}

/// The library [`OnnxNetwork::load`] would load: `explicit`, else `ORT_DYLIB_PATH`, else the bare
/// name `libonnxruntime.so` (searched on the loader path).
pub fn library_path(explicit: Option<&Path>) -> PathBuf {
    explicit
        .map(Path::to_path_buf)
        .or_else(|| {
            std::env::var_os(DYLIB_ENV)
                .filter(|v| !v.is_empty())
                .map(PathBuf::from)
        })
        .unwrap_or_else(|| PathBuf::from("libonnxruntime.so"))
}

/// The process-wide ONNX Runtime environment (ONNX Runtime allows one library per process).
static RUNTIME: Mutex<Option<(PathBuf, ort::environment::Environment)>> = Mutex::new(None);

fn environment(library: &Path) -> Result<ort::environment::Environment> {
    let mut slot = RUNTIME.lock().unwrap_or_else(|p| p.into_inner());
    if let Some((loaded, env)) = slot.as_ref() {
        if loaded != library {
            return Err(PcamError::Onnx(format!(
                "ONNX Runtime is already loaded from {} in this process; cannot also load {}",
                loaded.display(),
                library.display()
            )));
        }
        return Ok(env.clone());
    }
    let builder = ort::init_from(library).map_err(|e| {
        PcamError::Onnx(format!(
            "cannot load the ONNX Runtime library ({e}); set {DYLIB_ENV} to libonnxruntime.so* \
             (e.g. the one in the onnxruntime wheel: site-packages/onnxruntime/capi/), see docs/onnx.md"
        ))
    })?;
    let env = builder
        .with_name("pcam")
        .build()
        .map_err(|e| PcamError::Onnx(format!("cannot create the ONNX Runtime environment: {e}")))?;
    *slot = Some((library.to_path_buf(), env.clone()));
    Ok(env)
}

fn build_session(
    env: &ort::environment::Environment,
    path: &Path,
    provider: OnnxProvider,
    threads: usize,
) -> ort::Result<Session> {
    let mut builder = Session::builder(env)?
        // `All`, not `Level3`: the latter maps to a level that ONNX Runtime < 1.23 rejects.
        .with_optimization_level(GraphOptimizationLevel::All)?
        .with_intra_threads(threads.max(1))?;
    if let OnnxProvider::Cuda { device_id } = provider {
        builder = builder.with_execution_providers([ort::ep::CUDA::default()
            .with_device_id(device_id)
            .build()
            .error_on_failure()])?;
    }
    builder.commit_from_file(path)
}

impl OnnxNetwork {
    /// Open the graph at `path` (written by `pcam_train.export_onnx`) and check its interface.
    pub fn load(path: &Path, opts: &OnnxOptions) -> Result<Self> {
        if !path.is_file() {
            return Err(PcamError::Onnx(format!(
                "no ONNX graph at {} (export one with `python -m pcam_train.export_onnx --weights \
                 MODEL.safetensors --out {}`)",
                path.display(),
                path.display()
            )));
        }
        let library = library_path(opts.library.as_deref());
        let env = environment(&library)?;
        if let OnnxProvider::Cuda { .. } = opts.provider {
            use ort::ep::ExecutionProvider;
            let available = ort::ep::CUDA::is_available().unwrap_or(false);
            if !available {
                return Err(PcamError::Onnx(format!(
                    "the CUDA execution provider is not available in the ONNX Runtime at {} (a \
                     CPU-only build, e.g. the `onnxruntime` wheel; use the `onnxruntime-gpu` \
                     wheel's library, see docs/onnx.md)",
                    library.display()
                )));
            }
        }
        let threads = opts.threads.unwrap_or_else(rayon::current_num_threads);
        let session = build_session(&env, path, opts.provider, threads).map_err(|e| {
            PcamError::Onnx(format!(
                "cannot open {} with the {} provider: {e}",
                path.display(),
                opts.provider
            ))
        })?;
        check_interface(&session, path)?;
        let metadata = read_metadata(&session)?;
        match metadata.get("pcam_onnx_interface").map(String::as_str) {
            Some(INTERFACE_VERSION) => {}
            other => {
                return Err(PcamError::Onnx(format!(
                    "{} is not a pcam graph of interface version {INTERFACE_VERSION} (metadata \
                     pcam_onnx_interface = {other:?}); export it again with pcam_train.export_onnx",
                    path.display()
                )));
            }
        }
        Ok(OnnxNetwork {
            session: Mutex::new(session),
            path: path.to_path_buf(),
            metadata,
            provider: opts.provider,
            threads,
            library,
        })
    }

    /// Error unless the graph was exported from the weight file of sha256 `sha256` (hex), as
    /// its metadata `pcam_weights_sha256` records; a graph of synthetic test weights records
    /// no file and is refused too.
    pub fn check_weights(&self, sha256: &str) -> Result<()> {
        match (
            self.metadata.get("pcam_weights_sha256"),
            self.metadata.get("pcam_synthetic_seed"),
        ) {
            (Some(theirs), _) if theirs.eq_ignore_ascii_case(sha256) => Ok(()),
            (Some(theirs), _) => Err(PcamError::Onnx(format!(
                "{} was exported from other weights (sha256 {theirs}) than the model in use \
                 (sha256 {sha256}); export it again from this model",
                self.path.display()
            ))),
            (None, seed) => Err(PcamError::Onnx(format!(
                "{} records no weight file (synthetic seed {}), so it cannot be checked against \
                 the model in use; export it with --weights MODEL.safetensors",
                self.path.display(),
                seed.map(String::as_str).unwrap_or("unknown")
            ))),
        }
    }

    /// The network on prepared clouds and their neighbour tables: matched points, raw
    /// confidences and (sparse map) the matched indices.
    pub fn run(
        &self,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        table_source: &NeighborTable,
        table_target: &NeighborTable,
        map: MatchMap,
    ) -> Result<NetworkOutput> {
        let (n, m) = (source.len(), target.len());
        for (table, count, which) in [(table_source, n, "source"), (table_target, m, "target")] {
            if table.num_points() != count || table.num_neighbors() != NUM_NEIGHBORS {
                return Err(PcamError::InvalidOption {
                    name: "neighbor table",
                    reason: format!(
                        "the {which} table is {} × {}, expected {count} × {NUM_NEIGHBORS}",
                        table.num_points(),
                        table.num_neighbors()
                    ),
                });
            }
        }
        let flat = |pts: &[[f32; 3]]| -> Vec<f32> { pts.iter().flatten().copied().collect() };
        let wide =
            |t: &NeighborTable| -> Vec<i64> { t.indices().iter().map(|&i| i as i64).collect() };
        let (p, q) = (flat(source), flat(target));
        let (nbr_p, nbr_q) = (wide(table_source), wide(table_target));
        let sparse = [i64::from(map == MatchMap::Sparse)];
        let shape_err = |e: ndarray::ShapeError| PcamError::Onnx(format!("input shape: {e}"));
        let ort_err =
            |e: ort::Error| PcamError::Onnx(format!("running {}: {e}", self.path.display()));
        let p = ArrayView2::from_shape((n, 3), &p).map_err(shape_err)?;
        let q = ArrayView2::from_shape((m, 3), &q).map_err(shape_err)?;
        let nbr_p = ArrayView2::from_shape((n, NUM_NEIGHBORS), &nbr_p).map_err(shape_err)?;
        let nbr_q = ArrayView2::from_shape((m, NUM_NEIGHBORS), &nbr_q).map_err(shape_err)?;
        let sparse = ArrayView1::from(&sparse);

        let mut session = self.session.lock().unwrap_or_else(|p| p.into_inner());
        let outputs = session
            .run(ort::inputs![
                "P" => TensorRef::from_array_view(p).map_err(ort_err)?,
                "Q" => TensorRef::from_array_view(q).map_err(ort_err)?,
                "nbr_P" => TensorRef::from_array_view(nbr_p).map_err(ort_err)?,
                "nbr_Q" => TensorRef::from_array_view(nbr_q).map_err(ort_err)?,
                "sparse_map" => TensorRef::from_array_view(sparse).map_err(ort_err)?,
            ])
            .map_err(ort_err)?;
        let output = |name: &str, len: usize| -> Result<Vec<f32>> {
            let (_, data) = outputs[name].try_extract_tensor::<f32>().map_err(ort_err)?;
            if data.len() != len {
                return Err(PcamError::Onnx(format!(
                    "output {name} has {} values, expected {len}",
                    data.len()
                )));
            }
            Ok(data.to_vec())
        };
        let matched: Vec<[f32; 3]> = output("matched", 3 * n)?
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        let weights = output("weights", n)?;
        let argmax = if map == MatchMap::Sparse {
            let (_, idx) = outputs["argmax"]
                .try_extract_tensor::<i64>()
                .map_err(ort_err)?;
            if idx.len() != n || idx.iter().any(|&i| i < 0 || i as usize >= m) {
                return Err(PcamError::Onnx("output argmax is out of range".into()));
            }
            Some(idx.iter().map(|&i| i as u32).collect())
        } else {
            None
        };
        Ok(NetworkOutput {
            matched,
            weights,
            argmax,
        })
    }
}

fn check_interface(session: &Session, path: &Path) -> Result<()> {
    let describe = |outlets: &[ort::value::Outlet]| -> Vec<(String, Option<TensorElementType>)> {
        outlets
            .iter()
            .map(|o| (o.name().to_string(), o.dtype().tensor_type()))
            .collect()
    };
    let inputs = describe(session.inputs());
    let outputs = describe(session.outputs());
    for (kind, have, want) in [
        ("input", &inputs, &INPUTS[..]),
        ("output", &outputs, &OUTPUTS[..]),
    ] {
        for (name, ty) in want {
            match have.iter().find(|(n, _)| n == name) {
                Some((_, Some(t))) if t == ty => {}
                Some((_, t)) => {
                    return Err(PcamError::Onnx(format!(
                        "{}: {kind} {name} has type {t:?}, expected {ty:?}",
                        path.display()
                    )));
                }
                None => {
                    return Err(PcamError::Onnx(format!(
                        "{}: the graph has no {kind} {name} (not a pcam graph?)",
                        path.display()
                    )));
                }
            }
        }
    }
    Ok(())
}

fn read_metadata(session: &Session) -> Result<HashMap<String, String>> {
    let err = |e: ort::Error| PcamError::Onnx(format!("cannot read the graph's metadata: {e}"));
    let meta = session.metadata().map_err(err)?;
    let mut out = HashMap::new();
    for key in meta.custom_keys().map_err(err)? {
        if let Some(value) = meta.custom(&key) {
            out.insert(key, value);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn providers_parse_and_print() {
        assert_eq!("cpu".parse::<OnnxProvider>().unwrap(), OnnxProvider::Cpu);
        assert_eq!(
            "CUDA".parse::<OnnxProvider>().unwrap(),
            OnnxProvider::Cuda { device_id: 0 }
        );
        assert_eq!(
            "cuda:2".parse::<OnnxProvider>().unwrap(),
            OnnxProvider::Cuda { device_id: 2 }
        );
        assert_eq!(OnnxProvider::Cuda { device_id: 2 }.to_string(), "cuda:2");
        for bad in ["tpu", "cuda:", "cuda:-1", "cuda:x"] {
            assert!(bad.parse::<OnnxProvider>().is_err(), "{bad}");
        }
    }

    #[test]
    fn a_missing_library_is_an_error_not_a_panic() {
        let err = environment(Path::new("/nonexistent/libonnxruntime.so.1")).unwrap_err();
        assert!(
            err.to_string()
                .contains("cannot load the ONNX Runtime library"),
            "{err}"
        );
        assert!(err.to_string().contains(DYLIB_ENV), "{err}");
    }

    #[test]
    fn a_missing_graph_is_an_error() {
        let err = OnnxNetwork::load(
            Path::new("/nonexistent/model.onnx"),
            &OnnxOptions::default(),
        )
        .unwrap_err();
        assert!(err.to_string().contains("no ONNX graph"), "{err}");
    }
}
