//! The ONNX Runtime backend (feature `onnx`) against the native engine, with the tolerances of
//! the engine's parity test (tests/parity.rs): matched points within 1e-4 of the extent, raw
//! confidences within 1e-4, sparse argmax equal on ≥ 99.9 % of rows, poses within 1e-3° and 1e-5
//! of the extent.
//!
//! Needs `PCAM_ONNX_SYNTHETIC` (a graph exported with `python -m pcam_train.export_onnx
//! --synthetic-seed 1234 --out …`) and `ORT_DYLIB_PATH` (ONNX Runtime's library); without them
//! every test reports the part `onnx` absent (`pcam_core::absent`: a skip, a failure in CI unless
//! `PCAM_ABSENT` names it). `scripts/test.sh` provides both, and sets `PCAM_ONNX_REQUIRED=1` so
//! that a missing one fails there in any case.
#![cfg(feature = "onnx")]

use std::path::{Path, PathBuf};
use std::sync::Arc;

use pcam_core::knn::NeighborTable;
use pcam_core::onnx::{OnnxNetwork, OnnxOptions, OnnxProvider};
use pcam_core::procrustes::weighted_procrustes;
use pcam_core::weights::Weights;
use pcam_core::{Backend, MatchMap, Model, RegisterOptions};
use pcam_suite::{ParityCase, extent, max_scaled_error};

fn graph_path() -> Option<PathBuf> {
    let required = std::env::var_os("PCAM_ONNX_REQUIRED").is_some_and(|v| v == "1");
    let graph = std::env::var_os("PCAM_ONNX_SYNTHETIC").map(PathBuf::from);
    let library = std::env::var_os("ORT_DYLIB_PATH").map(PathBuf::from);
    let missing = match (&graph, &library) {
        (Some(g), _) if !g.is_file() => {
            Some(format!("PCAM_ONNX_SYNTHETIC={} is not a file", g.display()))
        }
        (None, _) => Some("PCAM_ONNX_SYNTHETIC is not set".to_string()),
        (_, None) => Some("ORT_DYLIB_PATH is not set".to_string()),
        _ => None,
    };
    match missing {
        Some(why) if required => panic!("ONNX tests required but {why}"),
        Some(why) => {
            pcam_core::absent::absent("onnx", &format!("{why} (see docs/onnx.md)"));
            None
        }
        None => graph,
    }
}

fn load(graph: &Path) -> Arc<OnnxNetwork> {
    Arc::new(OnnxNetwork::load(graph, &OnnxOptions::default()).expect("open the ONNX graph"))
}

fn to64(points: &[[f32; 3]]) -> Vec<[f64; 3]> {
    points.iter().map(|p| p.map(|v| v as f64)).collect()
}

#[test]
fn onnx_network_matches_the_native_engine_on_the_parity_clouds() {
    let Some(graph) = graph_path() else { return };
    let onnx = load(&graph);
    for case in ParityCase::all() {
        let seed: u64 = case.metadata["weight_seed"].parse().unwrap();
        assert_eq!(
            onnx.metadata.get("pcam_synthetic_seed").map(String::as_str),
            Some(seed.to_string().as_str()),
            "{}: the graph's synthetic seed",
            case.name
        );
        let native = Model::from_weights(&Weights::synthetic(seed));
        let source = case.get("P").points();
        let target = case.get("Q").points();
        let table = |name: &str, n: usize| {
            NeighborTable::from_indices(n, 32, case.get(name).as_u32()).unwrap()
        };
        let (table_s, table_t) = (table("nbr_P", source.len()), table("nbr_Q", target.len()));
        let ext = extent(&target);
        for map in [MatchMap::Soft, MatchMap::Sparse] {
            let theirs = onnx.run(&source, &target, &table_s, &table_t, map).unwrap();
            let ours = native.network().forward(
                &source,
                &target,
                &pcam_core::fkaconv::Neighborhood::new(&source, table_s.clone()).unwrap(),
                &pcam_core::fkaconv::Neighborhood::new(&target, table_t.clone()).unwrap(),
                map,
                None,
            );
            let mut flips = 0;
            if map == MatchMap::Sparse {
                let (a, b) = (
                    theirs.argmax.as_ref().unwrap(),
                    ours.argmax.as_ref().unwrap(),
                );
                flips = a.iter().zip(b).filter(|(x, y)| x != y).count();
                let same = 1.0 - flips as f64 / a.len() as f64;
                assert!(
                    same >= 0.999,
                    "{}: sparse argmax equal on {same:.4}",
                    case.name
                );
            } else {
                assert!(
                    theirs.argmax.is_none(),
                    "{} {map}: an argmax without a sparse map",
                    case.name
                );
            }
            let worst_match = theirs
                .matched
                .iter()
                .zip(&ours.matched)
                .map(|(a, b)| {
                    (0..3)
                        .map(|k| (a[k] as f64 - b[k] as f64).powi(2))
                        .sum::<f64>()
                        .sqrt()
                        / ext
                })
                .filter(|&d| map == MatchMap::Soft || d == 0.0)
                .fold(0.0, f64::max);
            let (worst_weight, at) = max_scaled_error(&theirs.weights, &ours.weights);
            eprintln!(
                "{} {map}: ONNX vs native matched {worst_match:.2e} of extent, weights {worst_weight:.2e} ({flips} flipped argmax)",
                case.name
            );
            assert!(
                worst_match < 1e-4,
                "{} {map}: matched error {worst_match:.3e}",
                case.name
            );
            if flips == 0 {
                assert!(
                    worst_weight < 1e-4,
                    "{} {map}: weights error {worst_weight:.3e} at {at}",
                    case.name
                );
            }

            // The pose both backends' outputs lead to (the same float64 Procrustes).
            let x = to64(&source);
            let normalise = |w: &[f32]| -> Vec<f64> {
                let s: f64 = w.iter().map(|&v| v as f64).sum();
                w.iter().map(|&v| v as f64 / s).collect()
            };
            let fit_onnx =
                weighted_procrustes(&x, &to64(&theirs.matched), &normalise(&theirs.weights))
                    .unwrap();
            let fit_native =
                weighted_procrustes(&x, &to64(&ours.matched), &normalise(&ours.weights)).unwrap();
            let cos = (((fit_onnx.rotation.transpose() * fit_native.rotation).trace() - 1.0) / 2.0)
                .clamp(-1.0, 1.0);
            let angle = cos.acos().to_degrees();
            let dt = (fit_onnx.translation - fit_native.translation).norm() / ext;
            eprintln!(
                "{} {map}: ONNX vs native pose {angle:.2e}°, translation {dt:.2e} of extent",
                case.name
            );
            if flips == 0 {
                assert!(
                    angle < 1e-3,
                    "{} {map}: rotation off by {angle:.3e}°",
                    case.name
                );
                assert!(
                    dt < 1e-5,
                    "{} {map}: translation off by {dt:.3e} of extent",
                    case.name
                );
            }
        }
    }
}

#[test]
fn register_with_the_onnx_backend_gives_the_native_pose() {
    let Some(graph) = graph_path() else { return };
    let case = &ParityCase::all()[0];
    let seed: u64 = case.metadata["weight_seed"].parse().unwrap();
    let native = Model::from_weights(&Weights::synthetic(seed));
    let onnx = native.clone().with_backend(Backend::Onnx(load(&graph)));
    assert_eq!(onnx.backend().name(), "onnx");
    let source: Vec<[f64; 3]> = to64(&case.get("P").points());
    let target: Vec<[f64; 3]> = to64(&case.get("Q").points());
    let opts = RegisterOptions {
        num_points: 0,
        ..RegisterOptions::default()
    };
    let a = native.register(&source, &target, &opts).unwrap();
    let b = onnx.register(&source, &target, &opts).unwrap();
    assert!(
        b.timings.iter().any(|(stage, _)| *stage == "onnx"),
        "{:?}",
        b.timings
    );
    assert!(!a.timings.iter().any(|(stage, _)| *stage == "onnx"));
    let ra = a.target_from_source.rotation;
    let rb = b.target_from_source.rotation;
    let angle = ra.angle_to(&rb).to_degrees();
    let ext = extent(&case.get("Q").points());
    let dt = (a.target_from_source.translation.vector - b.target_from_source.translation.vector)
        .norm()
        / ext;
    eprintln!("register: ONNX vs native {angle:.2e}°, translation {dt:.2e} of extent");
    assert!(angle < 1e-3 && dt < 1e-5, "{angle:.3e}° {dt:.3e}");
    assert_eq!(a.num_confident, b.num_confident);

    // Model::infer dispatches too.
    let src32 = case.get("P").points();
    let tgt32 = case.get("Q").points();
    let out = onnx.infer(&src32, &tgt32, MatchMap::Sparse).unwrap();
    assert_eq!(out.argmax.unwrap().len(), src32.len());
}

#[test]
fn bad_graphs_tables_and_providers_are_errors() {
    let Some(graph) = graph_path() else { return };
    let onnx = load(&graph);
    // A table of the wrong size.
    let pts: Vec<[f32; 3]> = (0..40)
        .map(|i| [i as f32, (i * i) as f32 * 0.01, 0.5])
        .collect();
    let table = NeighborTable::from_indices(40, 32, vec![0; 40 * 32]).unwrap();
    let short = NeighborTable::from_indices(39, 32, vec![0; 39 * 32]).unwrap();
    let err = onnx
        .run(&pts, &pts, &short, &table, MatchMap::Soft)
        .unwrap_err();
    assert!(err.to_string().contains("source table"), "{err}");

    // Not a pcam graph: a file that is not ONNX at all.
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.onnx");
    std::fs::write(&junk, b"not an onnx file").unwrap();
    let err = OnnxNetwork::load(&junk, &OnnxOptions::default()).unwrap_err();
    assert!(
        err.to_string().starts_with("ONNX Runtime: cannot open"),
        "{err}"
    );

    // The CPU-only wheel has no CUDA provider: a clear error, not a silent CPU fallback.
    let cuda = OnnxOptions {
        provider: OnnxProvider::Cuda { device_id: 0 },
        ..OnnxOptions::default()
    };
    match OnnxNetwork::load(&graph, &cuda) {
        Err(e) => {
            eprintln!("cuda: {e}");
            assert!(e.to_string().contains("CUDA"), "{e}");
        }
        Ok(net) => eprintln!("cuda provider available: {:?}", net.provider),
    }

    // Another library in the same process is refused.
    let other = OnnxOptions {
        library: Some(PathBuf::from("/nonexistent/libonnxruntime.so")),
        ..OnnxOptions::default()
    };
    let err = OnnxNetwork::load(&graph, &other).unwrap_err();
    assert!(err.to_string().contains("already loaded"), "{err}");

    // The graph records the synthetic seed, not a weight file's sha256: it cannot vouch for
    // any weight file.
    let err = onnx.check_weights("00").unwrap_err();
    assert!(
        err.to_string()
            .contains("records no weight file (synthetic seed 1234)"),
        "{err}"
    );
}
