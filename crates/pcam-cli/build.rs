//! Embeds `models/pcam-default.safetensors` (repo root) in the binary when it exists at build
//! time: sets `cfg(bundled_model)` and `PCAM_BUNDLED_MODEL_PATH` (absolute path, for
//! `include_bytes!`). The environment variable `PCAM_BUNDLE_MODEL=FILE` embeds another file
//! instead (it must exist).

use std::path::PathBuf;

fn embed(path: &std::path::Path) {
    let abs = path.canonicalize().unwrap_or(path.to_path_buf());
    println!("cargo::rerun-if-changed={}", abs.display());
    println!("cargo::rustc-cfg=bundled_model");
    println!("cargo::rustc-env=PCAM_BUNDLED_MODEL_PATH={}", abs.display());
}

fn main() {
    println!("cargo::rustc-check-cfg=cfg(bundled_model)");
    println!("cargo::rerun-if-changed=build.rs");
    println!("cargo::rerun-if-env-changed=PCAM_BUNDLE_MODEL");
    if let Some(p) = std::env::var_os("PCAM_BUNDLE_MODEL").filter(|p| !p.is_empty()) {
        let p = PathBuf::from(p);
        if !p.is_file() {
            panic!("PCAM_BUNDLE_MODEL={} is not a file", p.display());
        }
        embed(&p);
        return;
    }
    let manifest =
        PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").expect("CARGO_MANIFEST_DIR"));
    let models_dir = manifest.join("..").join("..").join("models");
    let model = models_dir.join("pcam-default.safetensors");
    if model.is_file() {
        embed(&model);
    } else if models_dir.is_dir() {
        // The folder's listing changes when the model appears; watching a missing file would
        // make cargo rerun this script (and rebuild the CLI) on every build.
        println!("cargo::rerun-if-changed={}", models_dir.display());
    } else {
        // Neither exists yet: watch the model path itself so that it is picked up once written
        // (cargo then reruns this script, and rebuilds the CLI, on every build until it exists).
        println!("cargo::rerun-if-changed={}", model.display());
    }
}
