use std::path::PathBuf;

/// Everything that can go wrong listing, fetching or converting a model. Each message is one line
/// that says what to do next where there is something to do.
#[derive(Debug, thiserror::Error)]
pub enum ModelsError {
    #[error("unknown model '{name}': the released models are {known} (see `pcam models list`)")]
    UnknownModel { name: String, known: String },
    #[error("model '{name}' is not in the local cache ({dir}): run `pcam models fetch {name}`")]
    NotFetched { name: String, dir: PathBuf },
    #[error(
        "cannot download {url}: {reason}. Offline? Download the archive by hand from a machine \
         with internet ({default_url}), then run `pcam models fetch {name} --url PATH/TO/trained_models.zip` \
         (or `pcam models convert check_point_last.pth -o OUT.safetensors --config {name}`)"
    )]
    Download {
        url: String,
        reason: String,
        default_url: String,
        name: String,
    },
    #[error("{path}: not a zip archive of the released models ({reason})")]
    Archive { path: PathBuf, reason: String },
    #[error("{archive}: holds no checkpoint for '{name}' (expected an entry ending in {entry})")]
    MissingCheckpoint {
        archive: PathBuf,
        name: String,
        entry: String,
    },
    #[error("{path}: cannot read the torch checkpoint: {reason}")]
    Checkpoint { path: PathBuf, reason: String },
    #[error(
        "{path}: the checkpoint refers to the Python global '{global}', which is not on pcam's \
         allow-list (pcam parses checkpoints without running them and accepts only torch's tensor \
         rebuilders and storage types, OrderedDict, Counter, set, numpy scalars and their byte strings)"
    )]
    DisallowedGlobal { path: PathBuf, global: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("no cache folder: set PCAM_HOME to a writable folder")]
    NoCacheDir,
    #[error(transparent)]
    Core(#[from] pcam_core::PcamError),
}

impl ModelsError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        ModelsError::Io {
            path: path.into(),
            source,
        }
    }
}

pub type Result<T> = std::result::Result<T, ModelsError>;
