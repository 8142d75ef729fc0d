//! `python -m pcam`: the Rust command itself (`pcam_cli::run`), with this extension's embedded
//! model, so that its flags, help, records, files, messages and exit codes are the command's.

use std::ffi::OsString;

use pyo3::prelude::*;

/// Run the ``pcam`` command on ``argv`` (the first item is the program's name, as usage lines
/// show it) and return its exit code. The command prints on the process's stdout and stderr;
/// the GIL is released while it runs.
#[pyfunction]
pub fn cli_main(py: Python<'_>, argv: Vec<OsString>) -> u8 {
    let bundled = crate::model::bundled_model_bytes();
    py.detach(|| pcam_cli::run(argv, bundled))
}
