//! A torch checkpoint to the engine's safetensors: the 741 tensors in state-dict order, f32, with
//! the metadata `pcam_train.convert` writes (map, name, provenance, input convention).

use std::collections::HashMap;
use std::path::Path;

use pcam_core::convention;
use sha2::{Digest, Sha256};

use crate::catalog::{self, Released};
use crate::error::{ModelsError, Result};
use crate::torch;

/// Which configuration to record in the converted file.
#[derive(Clone, Copy, Debug)]
pub enum Config {
    /// The released model's configuration.
    Released(&'static Released),
    /// From the released folder names in the checkpoint's path; none when they say nothing.
    FromPath,
    /// No convention: the engine then runs the clouds as given, with a warning.
    None,
}

impl Config {
    /// `--config` as users spell it: a released model's name, `auto` or `none`.
    pub fn parse(s: &str) -> Result<Config> {
        match s.trim().to_ascii_lowercase().as_str() {
            "auto" => Ok(Config::FromPath),
            "none" => Ok(Config::None),
            other => catalog::find(other).map(Config::Released),
        }
    }
}

/// What a conversion produced.
pub struct Converted {
    /// The safetensors file's bytes.
    pub bytes: Vec<u8>,
    /// The released model it was recorded as, if any.
    pub model: Option<&'static Released>,
    /// SHA-256 of the checkpoint file.
    pub checkpoint_sha256: String,
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

/// Lower-case hex of a digest.
pub(crate) fn hex(digest: &[u8]) -> String {
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

/// Converts `checkpoint`. `provenance_path`: the path recorded as its origin (the archive entry
/// when extracted from the release), `extra`: further metadata (the archive's sha256).
pub fn convert_checkpoint(
    checkpoint: &Path,
    config: Config,
    provenance_path: &str,
    extra: &[(&str, String)],
) -> Result<Converted> {
    let bytes = std::fs::read(checkpoint).map_err(|e| ModelsError::io(checkpoint, e))?;
    let checkpoint_sha256 = sha256_hex(&bytes);
    drop(bytes);
    let model = match config {
        Config::Released(r) => Some(r),
        Config::FromPath => catalog::guess_from_path(provenance_path),
        Config::None => None,
    };
    let map = model.map(|r| r.map).unwrap_or_else(|| {
        if provenance_path.to_ascii_lowercase().contains("sparse") {
            pcam_core::MatchMap::Sparse
        } else {
            pcam_core::MatchMap::Soft
        }
    });
    let name = model.map(|r| r.name.to_string()).unwrap_or_else(|| {
        Path::new(provenance_path)
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "converted".into())
    });
    let mut metadata: HashMap<String, String> = [
        ("format", "pt".to_string()),
        ("pcam_map", map.to_string()),
        (
            "pcam_provenance",
            format!("{provenance_path} sha256={checkpoint_sha256} (converted by pcam-models)"),
        ),
        (
            "pcam_num_neighbors",
            pcam_core::knn::NUM_NEIGHBORS.to_string(),
        ),
        ("pcam_nb_encoders", "6".to_string()),
        ("pcam_name", name),
        ("pcam_dtype", "f32".to_string()),
        ("pcam_source_sha256", checkpoint_sha256.clone()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    if let Some(r) = model {
        metadata.insert(convention::METADATA_KEY.into(), r.convention().to_json());
    }
    for (k, v) in extra {
        metadata.insert((*k).to_string(), v.clone());
    }
    let weights = torch::read_checkpoint(checkpoint, metadata)?;
    Ok(Converted {
        bytes: weights.to_safetensors()?,
        model,
        checkpoint_sha256,
    })
}
