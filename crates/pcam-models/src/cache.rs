//! The local model cache: `$PCAM_HOME/models/NAME.safetensors`, else the platform's cache folder
//! (`~/.cache/pcam` on Linux, `~/Library/Caches/pcam` on macOS, `%LOCALAPPDATA%\pcam` on Windows).
//! Files appear there only whole: each is written to a temporary file in the same folder and
//! renamed into place.

use std::path::{Path, PathBuf};

use crate::catalog::{self, Released};
use crate::error::{ModelsError, Result};

/// A cache root (not created until something is written).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Cache {
    pub root: PathBuf,
}

impl Cache {
    pub fn at(root: impl Into<PathBuf>) -> Self {
        Cache { root: root.into() }
    }

    /// `PCAM_HOME`, else the platform's cache folder.
    pub fn from_env() -> Result<Self> {
        if let Some(h) = std::env::var_os("PCAM_HOME").filter(|v| !v.is_empty()) {
            return Ok(Cache::at(h));
        }
        dirs::cache_dir()
            .map(|d| Cache::at(d.join("pcam")))
            .ok_or(ModelsError::NoCacheDir)
    }

    /// Where converted models live.
    pub fn models_dir(&self) -> PathBuf {
        self.root.join("models")
    }

    /// Where downloads are kept (a broken transfer resumes from its `.part` file).
    pub fn downloads_dir(&self) -> PathBuf {
        self.root.join("downloads")
    }

    /// The cache path of a released model (whether or not it is there).
    pub fn path_of(&self, model: &Released) -> PathBuf {
        self.models_dir().join(model.file_name())
    }

    /// The local file of a released model by name; when absent, an error that says how to
    /// fetch it.
    pub fn resolve(&self, name: &str) -> Result<PathBuf> {
        let model = catalog::find(name)?;
        let path = self.path_of(model);
        if path.is_file() {
            Ok(path)
        } else {
            Err(ModelsError::NotFetched {
                name: model.name.to_string(),
                dir: self.models_dir(),
            })
        }
    }
}

/// Whether a `--model` value is meant as a model name rather than a file: no path separator and
/// no extension.
pub fn looks_like_name(spec: &str) -> bool {
    !spec.is_empty() && !spec.contains(['/', '\\', '.'])
}

/// Writes `bytes` to `path` atomically (the core's writer: a temporary file in the same folder,
/// synced, mode 0644, renamed), creating the folder first.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = pcam_core::io::atomic::parent_dir(path);
    std::fs::create_dir_all(&dir).map_err(|e| ModelsError::io(&dir, e))?;
    pcam_core::io::atomic::write_file(path, bytes).map_err(|e| ModelsError::io(path, e))
}
