//! Inputs kept from the cargo-fuzz runs (`fuzz/`, docs/robustness.md), replayed through the same
//! checks as the fuzz targets: `tests/fuzz_regressions/<target>/<file>`. A reader must return
//! finite points or a typed error; `register` must return a finite rigid motion or a typed error.
//! None of them may panic.

use std::path::{Path, PathBuf};

use pcam_core::Model;
use pcam_core::io::{PointCloudFormat, parse_point_cloud};
use pcam_core::weights::Weights;

mod fuzz_case;

fn inputs(target: &str) -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fuzz_regressions")
        .join(target);
    let mut files: Vec<PathBuf> = match std::fs::read_dir(&dir) {
        Ok(d) => d
            .map(|e| e.unwrap().path())
            .filter(|p| p.is_file())
            .collect(),
        Err(_) => Vec::new(),
    };
    files.sort();
    assert!(!files.is_empty(), "no inputs in {}", dir.display());
    files
}

fn replay_reader(target: &str, format: PointCloudFormat) -> usize {
    let files = inputs(target);
    for path in &files {
        let bytes = std::fs::read(path).unwrap();
        let result = std::panic::catch_unwind(|| parse_point_cloud(&bytes, format));
        match result {
            Err(_) => panic!("{}: the reader panicked", path.display()),
            Ok(Ok(points)) => {
                assert!(!points.is_empty(), "{}", path.display());
                assert!(
                    points.iter().flatten().all(|v| v.is_finite()),
                    "{}",
                    path.display()
                );
            }
            Ok(Err(e)) => {
                eprintln!("{}: {e}", path.display());
                assert_eq!(e.to_string().lines().count(), 1, "{}: {e}", path.display());
            }
        }
    }
    files.len()
}

#[test]
fn ply_reader_inputs() {
    replay_reader("read_ply", PointCloudFormat::Ply);
}

#[test]
fn pcd_reader_inputs() {
    replay_reader("read_pcd", PointCloudFormat::Pcd);
}

#[test]
fn xyz_reader_inputs() {
    replay_reader("read_xyz", PointCloudFormat::Text);
}

#[test]
fn register_inputs() {
    let model = Model::from_weights(&Weights::synthetic(7));
    let files = inputs("register");
    let mut registered = 0;
    for path in &files {
        let data = std::fs::read(path).unwrap();
        // Every committed case was kept because it decodes: one that no longer does means the
        // decoder changed under the corpus, and the case would test nothing.
        let Some((s, t, opts)) = fuzz_case::decode(&data) else {
            panic!(
                "{}: fuzz_case::decode no longer decodes this committed case ({} bytes)",
                path.display(),
                data.len()
            );
        };
        match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            model.register(&s, &t, &opts)
        })) {
            Err(_) => panic!("{}: register panicked", path.display()),
            Ok(Ok(r)) => {
                registered += 1;
                eprintln!(
                    "{}: registered (planar warning: {})",
                    path.display(),
                    r.planar_warning
                );
                if let Err(e) = fuzz_case::check(&r) {
                    panic!("{}: {e}", path.display());
                }
            }
            Ok(Err(e)) => {
                eprintln!("{}: {e}", path.display());
                assert_eq!(e.to_string().lines().count(), 1, "{}: {e}", path.display());
            }
        }
    }
    // Some cases get through to a registration (3 of the 12 committed ones): a decoder that
    // made every case fail validation (an empty or tiny cloud) would check nothing either.
    assert!(
        registered > 0,
        "none of the {} cases registered: only input validation was exercised",
        files.len()
    );
}
