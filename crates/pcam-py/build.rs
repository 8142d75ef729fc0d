//! Embeds the default model in the extension when it exists at build time.
//!
//! The model is `models/pcam-default.safetensors` at the repository root (two levels above this
//! crate, which is also where it lands in the sdist, see `[tool.maturin] include` in the root
//! pyproject.toml). When it exists, this script sets `cfg(bundled_model)` and
//! `PCAM_PY_BUNDLED_MODEL` (its absolute path, for `include_bytes!`); otherwise
//! `pcam.Model.default()` raises a PcamError saying that no model was bundled.
//! `PCAM_PY_MODEL_FILE` overrides the path (an empty value disables embedding).

use std::path::PathBuf;

fn main() {
    println!("cargo::rustc-check-cfg=cfg(bundled_model)");
    println!("cargo::rerun-if-changed=build.rs");
    println!("cargo::rerun-if-env-changed=PCAM_PY_MODEL_FILE");
    let manifest = PathBuf::from(
        std::env::var_os("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR"),
    );
    let models_dir = manifest.join("..").join("..").join("models");
    let model = match std::env::var_os("PCAM_PY_MODEL_FILE") {
        Some(v) if v.is_empty() => return,
        Some(v) => PathBuf::from(v),
        None => models_dir.join("pcam-default.safetensors"),
    };
    if model.is_file() {
        let abs = model.canonicalize().unwrap_or_else(|_| model.clone());
        println!("cargo::rerun-if-changed={}", abs.display());
        println!("cargo::rustc-cfg=bundled_model");
        println!("cargo::rustc-env=PCAM_PY_BUNDLED_MODEL={}", abs.display());
    } else if let Some(dir) = model.parent().filter(|d| d.is_dir()) {
        // A folder's mtime changes when a file appears in it: cargo reruns this script once the
        // model is written, without rerunning (and rebuilding) on every build meanwhile.
        println!("cargo::rerun-if-changed={}", dir.display());
    } else {
        // Neither exists: watch the missing path itself, so that the model is picked up once it
        // is written. Until then cargo treats the crate as stale and recompiles it (this crate
        // only, a few seconds) on every build.
        println!("cargo::rerun-if-changed={}", model.display());
    }
}
