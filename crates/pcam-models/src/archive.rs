//! Zip archives (the release archive, and torch's zip checkpoints): what they hold.

use std::io::{Read, Seek};

/// The names of the archive's entries.
pub(crate) fn entry_names<R: Read + Seek>(zip: &zip::ZipArchive<R>) -> Vec<String> {
    zip.file_names()
        .filter_map(|n| n.ok().map(|c| c.into_owned()))
        .collect()
}
