//! `pcam register --backend onnx`: with the `onnx` feature, against the native backend on the
//! demo pair (graph `PCAM_ONNX_DEFAULT`, exported from models/pcam-default.safetensors, and
//! `ORT_DYLIB_PATH`, both provided by scripts/test.sh; without them the tests say so and pass
//! unless `PCAM_ONNX_REQUIRED=1`); without the feature, the clear refusal.

#[cfg(feature = "onnx")]
use std::path::PathBuf;
use std::process::{Command, Output};

mod common;
use common::{BIN, repo_root};

fn pcam(args: &[&str]) -> Output {
    Command::new(BIN)
        .args(args)
        .env_remove("PCAM_MODEL")
        .env_remove("PCAM_ONNX_MODEL")
        .output()
        .expect("run pcam")
}

fn demo_args() -> Vec<String> {
    let demo = repo_root().join("data/demo");
    vec![
        "register".into(),
        demo.join("bun000.ply").display().to_string(),
        demo.join("bun045.ply").display().to_string(),
        "-q".into(),
        "--num-points".into(),
        "1024".into(),
        "--model".into(),
        repo_root()
            .join("models/pcam-default.safetensors")
            .display()
            .to_string(),
    ]
}

fn run(extra: &[&str]) -> Output {
    let mut args = demo_args();
    args.extend(extra.iter().map(|s| s.to_string()));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    pcam(&args)
}

fn failure_line(o: &Output) -> String {
    assert!(!o.status.success(), "expected a failure");
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(err.lines().count(), 1, "one error line: {err}");
    assert!(err.starts_with("error: "), "{err}");
    err
}

#[cfg(not(feature = "onnx"))]
#[test]
fn backend_onnx_without_the_feature_is_a_clear_error() {
    let err = failure_line(&run(&["--backend", "onnx", "--onnx-model", "x.onnx"]));
    assert!(
        err.contains("built without the ONNX Runtime backend"),
        "{err}"
    );
    assert!(err.contains("--features onnx"), "{err}");
}

#[test]
fn onnx_options_need_the_onnx_backend() {
    let err = failure_line(&run(&["--onnx-provider", "cuda"]));
    assert!(err.contains("need --backend onnx"), "{err}");
}

#[cfg(feature = "onnx")]
fn default_graph() -> Option<PathBuf> {
    let required = std::env::var_os("PCAM_ONNX_REQUIRED").is_some_and(|v| v == "1");
    let graph = std::env::var_os("PCAM_ONNX_DEFAULT")
        .map(PathBuf::from)
        .filter(|p| p.is_file());
    let library = std::env::var_os("ORT_DYLIB_PATH");
    match (graph, library) {
        (Some(g), Some(_)) => Some(g),
        _ if required => {
            panic!("ONNX tests required but PCAM_ONNX_DEFAULT or ORT_DYLIB_PATH is missing")
        }
        _ => {
            pcam_core::absent::absent(
                "onnx",
                "PCAM_ONNX_DEFAULT / ORT_DYLIB_PATH not set (see docs/onnx.md)",
            );
            None
        }
    }
}

#[cfg(feature = "onnx")]
fn record(o: &Output) -> serde_json::Value {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).expect("JSON record")
}

#[cfg(feature = "onnx")]
#[test]
fn onnx_backend_gives_the_native_pose_on_the_demo_pair() {
    let Some(graph) = default_graph() else { return };
    // The exact PCAM path (its stage names say which backend ran), then the default pipeline.
    let exact = [
        "--units",
        "metric",
        "--rotation-search",
        "none",
        "--refine",
        "none",
    ];
    let onnx_args = [
        "--backend",
        "onnx",
        "--onnx-model",
        graph.to_str().unwrap(),
        "--onnx-provider",
        "cpu",
    ];
    let native = record(&run(&exact));
    let onnx = record(&run(&[&exact[..], &onnx_args[..]].concat()));
    let native_default = record(&run(&[]));
    let onnx_default = record(&run(&onnx_args));
    let m = |v: &serde_json::Value| -> Vec<f64> {
        v["target_from_source"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()))
            .collect()
    };
    let worst = m(&native)
        .iter()
        .zip(m(&onnx))
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    eprintln!(
        "demo pair, 1024 points: ONNX vs native pose, largest matrix entry difference {worst:.2e}"
    );
    assert!(worst < 1e-4, "{worst:.3e}");
    let worst_default = m(&native_default)
        .iter()
        .zip(m(&onnx_default))
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    eprintln!("default pipeline: largest matrix entry difference {worst_default:.2e}");
    assert!(worst_default < 1e-3, "{worst_default:.3e}");
    assert_eq!(native["model"]["sha256"], onnx["model"]["sha256"]);
    let origin = onnx["model"]["origin"].as_str().unwrap();
    assert!(origin.contains("ONNX Runtime (cpu, "), "{origin}");
    assert!(onnx["timings_s"].get("onnx").is_some() && onnx["timings_s"].get("matcher").is_none());
    assert!(
        native["timings_s"].get("matcher").is_some() && native["timings_s"].get("onnx").is_none()
    );
}

#[cfg(feature = "onnx")]
#[test]
fn onnx_batch_follows_threads() {
    let Some(graph) = default_graph() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let demo = repo_root().join("data/demo");
    let pairs = dir.join("pairs.tsv");
    std::fs::write(
        &pairs,
        format!(
            "name\tsource\ttarget\ndemo\t{}\t{}\n",
            demo.join("bun000.ply").display(),
            demo.join("bun045.ply").display()
        ),
    )
    .unwrap();
    let model = repo_root().join("models/pcam-default.safetensors");
    let out = dir.join("out");
    let o = pcam(&[
        "--threads",
        "1",
        "batch",
        pairs.to_str().unwrap(),
        "--out-dir",
        out.to_str().unwrap(),
        "-q",
        "--num-points",
        "256",
        "--model",
        model.to_str().unwrap(),
        "--backend",
        "onnx",
        "--onnx-model",
        graph.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let record: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("demo.json")).unwrap()).unwrap();
    let origin = record["model"]["origin"].as_str().unwrap();
    assert!(origin.contains("ONNX Runtime (cpu, 1 thread)"), "{origin}");
}

#[cfg(feature = "onnx")]
#[test]
fn onnx_backend_errors_are_one_clear_line() {
    let Some(graph) = default_graph() else { return };
    let g = graph.to_str().unwrap();
    let err = failure_line(&run(&["--backend", "onnx"]));
    assert!(err.contains("needs the ONNX graph"), "{err}");
    let err = failure_line(&run(&[
        "--backend",
        "onnx",
        "--onnx-model",
        "/nonexistent/m.onnx",
    ]));
    assert!(
        err.contains("no ONNX graph at /nonexistent/m.onnx"),
        "{err}"
    );
    let err = failure_line(&run(&[
        "--backend",
        "onnx",
        "--onnx-model",
        g,
        "--onnx-provider",
        "tpu",
    ]));
    assert!(err.contains("invalid option --onnx-provider"), "{err}");
    // The onnxruntime wheel is CPU-only: CUDA is refused, not silently replaced by the CPU.
    let err = failure_line(&run(&[
        "--backend",
        "onnx",
        "--onnx-model",
        g,
        "--onnx-provider",
        "cuda",
    ]));
    assert!(
        err.contains("CUDA execution provider is not available"),
        "{err}"
    );
    let err = failure_line(&run(&[
        "--backend",
        "onnx",
        "--onnx-model",
        g,
        "--onnx-library",
        "/nonexistent/libonnxruntime.so",
    ]));
    assert!(
        err.contains("cannot load the ONNX Runtime library"),
        "{err}"
    );

    // A graph of other weights than --model.
    let dir = tempfile::tempdir().unwrap();
    let other = dir.path().join("synthetic.safetensors");
    std::fs::write(
        &other,
        pcam_core::weights::Weights::synthetic(7)
            .to_safetensors()
            .unwrap(),
    )
    .unwrap();
    let mut args = demo_args();
    let at = args.iter().position(|a| a == "--model").unwrap();
    args[at + 1] = other.display().to_string();
    args.extend(["--backend", "onnx", "--onnx-model", g].map(String::from));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let err = failure_line(&pcam(&args));
    assert!(err.contains("exported from other weights"), "{err}");
}
