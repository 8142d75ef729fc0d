//! Loading the model: `--model`, env `PCAM_MODEL`, or the model embedded at build time.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{Context, Result, bail};
use pcam_core::Model;
use pcam_core::record::ModelRecord;
use sha2::{Digest, Sha256};

use crate::cli::{BackendArg, PipelineArgs};

/// The embedded default model: the bytes the program that runs the command embeds (the `pcam`
/// binary, or the Python extension), given to [`crate::run`].
static BUNDLED_MODEL: OnceLock<Option<&'static [u8]>> = OnceLock::new();

/// Sets the embedded model (once per process; later calls keep the first).
pub fn set_bundled_model(bytes: Option<&'static [u8]>) {
    let _ = BUNDLED_MODEL.set(bytes);
}

fn bundled_model() -> Option<&'static [u8]> {
    BUNDLED_MODEL.get().copied().flatten()
}

/// Whether this program embeds a default model.
pub fn has_bundled_model() -> bool {
    bundled_model().is_some()
}

/// Name under which the embedded model is reported.
pub const BUNDLED_NAME: &str = "pcam-default.safetensors (embedded)";

/// A loaded model and where it came from (its record: the name from metadata `pcam_name`, else
/// the file name; the SHA-256 of the file's bytes; the file it was read from, or `embedded`).
pub use pcam_core::session::LoadedModel;

fn loaded(model: Model, bytes: &[u8], origin: String) -> LoadedModel {
    LoadedModel {
        record: ModelRecord {
            name: model.name.clone(),
            sha256: sha256_hex(bytes),
            origin,
        },
        model,
    }
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    let digest = Sha256::digest(bytes);
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

/// The model of `--model` (see [`load_weights`]) with the network backend of `--backend`.
/// The model the options name. `onnx_threads`: ONNX Runtime's intra-op threads (its runs are
/// serialised, so a batch gives it all of `--threads`); `None`: the current rayon pool's size.
pub fn load_model(args: &PipelineArgs, onnx_threads: Option<usize>) -> Result<LoadedModel> {
    let onnx_options_given =
        args.onnx_model.is_some() || args.onnx_library.is_some() || args.onnx_provider != "cpu";
    if args.backend == BackendArg::Native && onnx_options_given {
        bail!("--onnx-model, --onnx-provider and --onnx-library need --backend onnx");
    }
    let loaded = load_weights(args.model.as_deref())?;
    match args.backend {
        BackendArg::Native => Ok(loaded),
        BackendArg::Onnx => with_onnx(loaded, args, onnx_threads),
    }
}

#[cfg(not(feature = "onnx"))]
fn with_onnx(_: LoadedModel, _: &PipelineArgs, _: Option<usize>) -> Result<LoadedModel> {
    bail!(
        "this pcam was built without the ONNX Runtime backend; rebuild it with \
         `cargo build --release -p pcam-cli --features onnx` (see docs/onnx.md)"
    )
}

#[cfg(feature = "onnx")]
fn with_onnx(
    mut loaded: LoadedModel,
    args: &PipelineArgs,
    threads: Option<usize>,
) -> Result<LoadedModel> {
    use pcam_core::onnx::{OnnxNetwork, OnnxOptions, OnnxProvider};
    let provider: OnnxProvider = args
        .onnx_provider
        .parse()
        .map_err(|e: String| anyhow::anyhow!("invalid option --onnx-provider: {e}"))?;
    let graph = args
        .onnx_model
        .clone()
        .or_else(|| std::env::var_os("PCAM_ONNX_MODEL").filter(|v| !v.is_empty()).map(PathBuf::from))
        .context(
            "--backend onnx needs the ONNX graph: --onnx-model FILE or env PCAM_ONNX_MODEL \
             (export it with `python -m pcam_train.export_onnx --weights MODEL.safetensors --out FILE`)",
        )?;
    let options = OnnxOptions {
        library: args.onnx_library.clone(),
        provider,
        threads,
    };
    let network = OnnxNetwork::load(&graph, &options)?;
    network.check_weights(&loaded.record.sha256)?;
    loaded.record.origin = format!(
        "{}; network: ONNX Runtime ({provider}, {} thread{}) on {}",
        loaded.record.origin,
        network.threads,
        if network.threads == 1 { "" } else { "s" },
        graph.display()
    );
    loaded.model = loaded
        .model
        .with_backend(pcam_core::Backend::Onnx(std::sync::Arc::new(network)));
    Ok(loaded)
}

/// `--model`, else `PCAM_MODEL`, else the embedded model.
pub fn load_weights(explicit: Option<&Path>) -> Result<LoadedModel> {
    let env = std::env::var_os("PCAM_MODEL")
        .filter(|v| !v.is_empty())
        .map(PathBuf::from);
    if let Some(path) = explicit.map(Path::to_path_buf).or(env) {
        // A released model's name (no separator, no extension) reads from the cache.
        if let Some(name) = path
            .to_str()
            .filter(|s| pcam_models::cache::looks_like_name(s))
            && !path.exists()
        {
            let file = pcam_models::cache::Cache::from_env()?.resolve(name)?;
            return load_file(&file);
        }
        return load_file(&path);
    }
    match bundled_model() {
        Some(bytes) => {
            let model =
                Model::from_bytes(bytes, BUNDLED_NAME).context("the embedded model is invalid")?;
            Ok(loaded(model, bytes, "embedded".into()))
        }
        None => bail!(
            "no model: this pcam was built without an embedded model \
             (models/pcam-default.safetensors was absent at build time); \
             pass --model PATH or set PCAM_MODEL"
        ),
    }
}

fn load_file(path: &Path) -> Result<LoadedModel> {
    let meta =
        std::fs::metadata(path).with_context(|| format!("cannot read model {}", path.display()))?;
    if meta.is_dir() {
        bail!("cannot read model {}: is a directory", path.display());
    }
    let bytes =
        std::fs::read(path).with_context(|| format!("cannot read model {}", path.display()))?;
    if bytes.is_empty() {
        bail!("cannot load model {}: the file is empty", path.display());
    }
    let file_name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string());
    let model = Model::from_bytes(&bytes, &file_name)
        .with_context(|| format!("cannot load model {}", path.display()))?;
    Ok(loaded(model, &bytes, path.display().to_string()))
}
