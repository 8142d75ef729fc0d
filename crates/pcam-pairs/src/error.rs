//! The one error type of pcam-pairs.

use std::fmt::Display;
use std::path::PathBuf;

pub type Result<T, E = PairsError> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum PairsError {
    /// The file could not be read at all (missing, a directory, no permission, not UTF-8).
    #[error("cannot read {}: {cause}", path.display())]
    Read {
        path: PathBuf,
        cause: std::io::Error,
    },
    /// The content does not follow the format.
    #[error("{0}")]
    Malformed(String),
    /// A ground-truth matrix that is not a rigid motion.
    #[error(transparent)]
    Geometry(#[from] pcam_core::PcamError),
    /// `context: cause`; the cause is kept in the message (not as `source()`), so that error
    /// reporters which print the source chain do not print it twice.
    #[error("{context}: {cause}")]
    Context {
        context: String,
        cause: Box<dyn std::error::Error + Send + Sync + 'static>,
    },
}

impl PairsError {
    /// True when the innermost cause is a failure to read a file (not its content).
    pub fn is_read_error(&self) -> bool {
        match self {
            PairsError::Read { .. } => true,
            PairsError::Context { cause, .. } => cause
                .downcast_ref::<PairsError>()
                .is_some_and(PairsError::is_read_error),
            _ => false,
        }
    }
}

/// `with_context` for any error: wraps it as [`PairsError::Context`].
pub(crate) trait Context<T> {
    fn with_context<C: Display, F: FnOnce() -> C>(self, f: F) -> Result<T>;
}

impl<T, E: std::error::Error + Send + Sync + 'static> Context<T> for std::result::Result<T, E> {
    fn with_context<C: Display, F: FnOnce() -> C>(self, f: F) -> Result<T> {
        self.map_err(|e| PairsError::Context {
            context: f().to_string(),
            cause: Box::new(e),
        })
    }
}

macro_rules! bail {
    ($($arg:tt)*) => {
        return Err($crate::error::PairsError::Malformed(format!($($arg)*)))
    };
}
pub(crate) use bail;
