//! Helpers shared by the `pcam` binary's integration tests.
#![allow(dead_code)] // each test file uses its own subset

use std::fs;
use std::path::{Path, PathBuf};
use std::process::Output;
use std::sync::{Mutex, OnceLock};

pub const BIN: &str = env!("CARGO_BIN_EXE_pcam");

pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

pub fn demo(name: &str) -> PathBuf {
    repo_root().join("data/demo").join(name)
}

/// `../shared/data` beside the repository, if present; if not, reported absent for `what` (a
/// failure in CI unless `PCAM_ABSENT` names `shared-data`).
pub fn shared_data(what: &str) -> Option<PathBuf> {
    let p = repo_root().join("../shared/data");
    if !p.is_dir() {
        pcam_core::absent::absent("shared-data", &format!("../shared/data is missing: {what}"));
        return None;
    }
    Some(p)
}

/// pcam-core's `Weights::synthetic(seed)` as a file under the target's temp folder, written
/// (atomically) once per seed and test process.
pub fn synthetic_model(seed: u64) -> PathBuf {
    static WRITTEN: OnceLock<Mutex<Vec<u64>>> = OnceLock::new();
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"));
    let path = dir.join(format!("pcam-cli-synthetic-{seed}.safetensors"));
    let mut written = WRITTEN.get_or_init(Default::default).lock().unwrap();
    if !written.contains(&seed) {
        fs::create_dir_all(dir).unwrap();
        let bytes = pcam_core::weights::Weights::synthetic(seed)
            .to_safetensors()
            .unwrap();
        if fs::read(&path).ok().as_deref() != Some(&bytes[..]) {
            let tmp = dir.join(format!(
                "pcam-cli-synthetic-{seed}.{}.tmp",
                std::process::id()
            ));
            fs::write(&tmp, &bytes).unwrap();
            fs::rename(&tmp, &path).unwrap();
        }
        written.push(seed);
    }
    path
}

pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}
