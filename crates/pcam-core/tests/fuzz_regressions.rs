//! Inputs kept from the cargo-fuzz runs (`fuzz/`, docs/robustness.md), replayed through the same
//! checks as the fuzz targets: `tests/fuzz_regressions/<target>/<file>`. A reader must return
//! finite points or a typed error; `register` must return a finite rigid motion or a typed error.
//! None of them may panic.

use std::path::{Path, PathBuf};

use pcam_core::io::{PointCloudFormat, parse_point_cloud};
use pcam_core::refine::IcpMethod;
use pcam_core::weights::Weights;
use pcam_core::{MatchMap, Model, Refinement, RegisterOptions};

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

/// Source, target and options of one `register` input.
type RegisterCase = (Vec<[f64; 3]>, Vec<[f64; 3]>, RegisterOptions);

/// The decoding of `fuzz/fuzz_targets/register.rs`, kept in step with it.
fn decode_register_input(data: &[u8]) -> Option<RegisterCase> {
    if data.len() < 2 {
        return None;
    }
    let (flags, num_source) = (data[0], data[1] as usize);
    let points: Vec<[f64; 3]> = if flags & 4 != 0 {
        data[2..]
            .chunks_exact(24)
            .map(|c| {
                std::array::from_fn(|k| f64::from_le_bytes(c[8 * k..8 * k + 8].try_into().unwrap()))
            })
            .collect()
    } else {
        data[2..]
            .chunks_exact(6)
            .map(|c| {
                std::array::from_fn(|k| i16::from_le_bytes([c[2 * k], c[2 * k + 1]]) as f64 / 256.0)
            })
            .collect()
    };
    let split = num_source.min(points.len());
    let (s, t) = points.split_at(split);
    let opts = RegisterOptions {
        map: Some(if flags & 1 != 0 {
            MatchMap::Sparse
        } else {
            MatchMap::Soft
        }),
        center: flags & 2 != 0,
        refinement: if flags & 8 != 0 {
            Refinement::Icp {
                method: IcpMethod::PointToPoint,
                max_distance: 0.5,
            }
        } else {
            Refinement::None
        },
        voxel: (flags & 16 != 0).then_some(1.0 / 16.0),
        threshold: (flags & 32 != 0).then_some(0.5),
        safeguard: (flags & 64 != 0).then_some(0.5),
        num_points: 0,
        ..RegisterOptions::default()
    };
    Some((
        s[..s.len().min(96)].to_vec(),
        t[..t.len().min(96)].to_vec(),
        opts,
    ))
}

#[test]
fn register_inputs() {
    let model = Model::from_weights(&Weights::synthetic(7));
    for path in inputs("register") {
        let data = std::fs::read(&path).unwrap();
        let Some((s, t, opts)) = decode_register_input(&data) else {
            continue;
        };
        match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            model.register(&s, &t, &opts)
        })) {
            Err(_) => panic!("{}: register panicked", path.display()),
            Ok(Ok(r)) => {
                eprintln!(
                    "{}: registered (planar warning: {})",
                    path.display(),
                    r.planar_warning
                );
                let m = r.matrix();
                assert!(
                    m.iter().flatten().all(|v| v.is_finite()),
                    "{}: {m:?}",
                    path.display()
                );
                let det = r
                    .target_from_source
                    .rotation
                    .to_rotation_matrix()
                    .matrix()
                    .determinant();
                assert!((det - 1.0).abs() < 1e-6, "{}: det {det}", path.display());
            }
            Ok(Err(e)) => {
                eprintln!("{}: {e}", path.display());
                assert_eq!(e.to_string().lines().count(), 1, "{}: {e}", path.display());
            }
        }
    }
}
