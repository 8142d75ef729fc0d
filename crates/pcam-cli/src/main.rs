//! `pcam`: the command of [`pcam_cli::run`], with the model embedded at build time.

use std::process::ExitCode;

/// The embedded default model (repo `models/pcam-default.safetensors` at build time).
#[cfg(bundled_model)]
static BUNDLED_MODEL: Option<&[u8]> = Some(include_bytes!(env!("PCAM_BUNDLED_MODEL_PATH")));
#[cfg(not(bundled_model))]
static BUNDLED_MODEL: Option<&[u8]> = None;

fn main() -> ExitCode {
    pcam_cli::install_panic_hook();
    ExitCode::from(pcam_cli::run(std::env::args_os(), BUNDLED_MODEL))
}
