//! pcam-models: the authors' released PCAM models without torch.
//!
//! [`catalog`] names the ten released models and their configurations, [`fetch`] downloads the
//! release archive (resuming a broken transfer) and extracts what is asked for, [`torch`] reads a
//! torch checkpoint without running it, [`convert`] writes it as safetensors with its input
//! convention, and [`cache`] keeps the results (`PCAM_HOME`, else the platform's cache folder).

mod archive;
pub mod cache;
pub mod catalog;
pub mod convert;
pub mod error;
pub mod fetch;
mod pickle;
pub mod torch;

pub use catalog::{RELEASE_URL, RELEASED, Released};
pub use error::{ModelsError, Result};
