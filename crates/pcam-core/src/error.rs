//! The one error type of pcam-core.

use std::path::PathBuf;

/// Everything that can go wrong in pcam-core. Every variant carries enough context to print one
/// clear line for a user.
#[derive(Debug, thiserror::Error)]
pub enum PcamError {
    /// A file could not be opened or read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the operating system said.
        #[source]
        source: std::io::Error,
    },

    /// A point-cloud file exists but its content is not what its format requires.
    #[error("malformed {format} file {path}: {reason}")]
    MalformedFile {
        /// The file.
        path: PathBuf,
        /// The format it was read as (`PLY`, `PCD`, ...).
        format: &'static str,
        /// What is wrong, for a user.
        reason: String,
    },

    /// The file extension (or content) names no format pcam can read.
    #[error("unsupported point-cloud format for {path}: {reason}")]
    UnsupportedFormat {
        /// The file.
        path: PathBuf,
        /// Why no reader applies.
        reason: String,
    },

    /// A cloud has no points.
    #[error("the {which} cloud is empty")]
    EmptyCloud {
        /// `"source"` or `"target"`.
        which: &'static str,
    },

    /// A cloud has fewer points than the neighbourhood size the network needs, as given or
    /// after voxelisation (`before_voxel`: how many it had before, when the voxel removed them).
    #[error("{}", too_few_message(which, *num_points, *num_neighbors, *before_voxel))]
    TooFewPoints {
        /// `"source"` or `"target"`.
        which: &'static str,
        /// The points it has (after voxelisation, when a voxel applies).
        num_points: usize,
        /// The neighbours per point the network needs.
        num_neighbors: usize,
        /// The points it had before the voxel, when the voxel is what removed them.
        before_voxel: Option<usize>,
    },

    /// A coordinate is NaN or infinite.
    #[error("the {which} cloud has a non-finite coordinate at point {index}")]
    NonFiniteCoordinate {
        /// `"source"` or `"target"`.
        which: &'static str,
        /// The point's index in the cloud.
        index: usize,
    },

    /// The geometry does not determine a rigid transform (all points identical, collinear, ...).
    #[error("degenerate geometry: {reason}")]
    DegenerateGeometry {
        /// What is degenerate, for a user.
        reason: String,
    },

    /// No correspondence keeps a positive weight (e.g. every confidence is below the threshold).
    #[error("{}", no_confident_message(*threshold, *top_n))]
    NoConfidentMatches {
        /// The confidence threshold φ applied, if any.
        threshold: Option<f32>,
        /// The top-N selection applied, if any.
        top_n: Option<usize>,
    },

    /// A weight file is missing tensors or has tensors of the wrong shape or type.
    #[error("invalid weights in {source_name}: {reason}")]
    InvalidWeights {
        /// The weight file (or the name given to bytes).
        source_name: String,
        /// The missing or mis-shaped tensors.
        reason: String,
    },

    /// A safetensors container could not be parsed.
    #[error("cannot parse safetensors file {source_name}: {reason}")]
    Safetensors {
        /// The weight file (or the name given to bytes).
        source_name: String,
        /// The parser's message.
        reason: String,
    },

    /// An option has a value outside its domain.
    #[error("invalid option {name}: {reason}")]
    InvalidOption {
        /// The option, as named in the settings (`num_points`, `voxel`, ...).
        name: &'static str,
        /// Why the value is refused.
        reason: String,
    },

    /// The input is larger than the configured memory guard allows.
    #[error(
        "the {which} cloud has {num_points} points, more than the limit of {limit}; downsample it first (e.g. a voxel size)"
    )]
    TooManyPoints {
        /// `"source"` or `"target"`.
        which: &'static str,
        /// The points it has.
        num_points: usize,
        /// The largest cloud accepted (`max_points`).
        limit: usize,
    },

    /// The ONNX Runtime backend failed.
    #[error("ONNX Runtime: {0}")]
    Onnx(String),

    /// The computation was cancelled by the caller.
    #[error("cancelled")]
    Cancelled,

    /// A batch's pair list or a runner's use of its plan is refused (a name that is not a
    /// file-safe pair name or that two pairs share, an outcome for a pair that is not run).
    #[error("invalid batch: {reason}")]
    InvalidBatch {
        /// Why.
        reason: String,
    },
}

fn too_few_message(
    which: &str,
    num_points: usize,
    num_neighbors: usize,
    before_voxel: Option<usize>,
) -> String {
    match before_voxel {
        Some(before) => format!(
            "the {which} cloud keeps {num_points} of its {before} points after voxelisation, fewer than the {num_neighbors} neighbours the network needs: the voxel is too coarse for it (a smaller voxel, or both clouds in the same units)"
        ),
        _ => format!(
            "the {which} cloud has {num_points} points, fewer than the {num_neighbors} neighbours the network needs"
        ),
    }
}

fn no_confident_message(threshold: Option<f32>, top_n: Option<usize>) -> String {
    let mut filters = Vec::new();
    if let Some(t) = threshold {
        filters.push(format!("the confidence threshold {t}"));
    }
    if let Some(n) = top_n {
        filters.push(format!("top-{n} selection"));
    }
    if filters.is_empty() {
        "every correspondence has zero confidence".to_string()
    } else {
        format!(
            "no correspondence is left after {}; lower the threshold or use a safeguard",
            filters.join(" and ")
        )
    }
}

/// The result of every fallible pcam-core function.
pub type Result<T, E = PcamError> = std::result::Result<T, E>;

impl PcamError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        PcamError::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn malformed(
        path: impl Into<PathBuf>,
        format: &'static str,
        reason: impl Into<String>,
    ) -> Self {
        PcamError::MalformedFile {
            path: path.into(),
            format,
            reason: reason.into(),
        }
    }
}

/// The value of `all` that `given` names (trimmed, case-insensitive, `_` read as `-`), else
/// [`PcamError::InvalidOption`] for `option`: "unknown {what} '...' (expected 'a', 'b' or 'c')".
/// The `FromStr` of every setting that takes a name.
pub(crate) fn parse_named<T: Copy>(
    option: &'static str,
    what: &str,
    given: &str,
    all: &[T],
    name: fn(T) -> &'static str,
) -> Result<T> {
    let wanted = given.trim().to_ascii_lowercase().replace('_', "-");
    if let Some(&v) = all.iter().find(|&&v| name(v) == wanted) {
        return Ok(v);
    }
    let names: Vec<String> = all.iter().map(|&v| format!("'{}'", name(v))).collect();
    let expected = match names.split_last() {
        Some((last, rest)) if !rest.is_empty() => format!("{} or {last}", rest.join(", ")),
        _ => names.join(""),
    };
    Err(PcamError::InvalidOption {
        name: option,
        reason: format!("unknown {what} '{}' (expected {expected})", given.trim()),
    })
}
