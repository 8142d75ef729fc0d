//! Robustness of the `pcam` binary, measured: every bad input of docs/robustness.md's table gives
//! a non-zero exit, one `error:` line on stderr and no output file; a planar scan registers with
//! a warning; clouds near 1e7 register like the same clouds at the origin; the transform is
//! bitwise the same across processes and thread counts; a batch killed with SIGKILL midway
//! and rerun finishes every pair once and leaves no corrupt file.
//!
//! Run with `--nocapture` to print the table rows (input, exit code, stderr line).

use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use serde_json::Value;

mod common;
use common::{BIN, demo, repo_root, s, stderr};

/// The synthetic model (pcam-core's `Weights::synthetic`) as a file, written once per process.
fn model() -> &'static Path {
    static MODEL: OnceLock<PathBuf> = OnceLock::new();
    MODEL.get_or_init(|| common::synthetic_model(77))
}

/// The bundled default model (scale-free convention: the default pipeline of `pcam register`).
fn bundled_model() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/pcam-default.safetensors")
}

fn pcam(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut c = Command::new(BIN);
    c.args(args)
        .env_remove("PCAM_MODEL")
        .env_remove("RAYON_NUM_THREADS");
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().expect("run pcam")
}

fn files_in(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

fn write_xyz(path: &Path, points: &[[f64; 3]]) {
    let text: String = points
        .iter()
        .map(|p| format!("{} {} {}\n", p[0], p[1], p[2]))
        .collect();
    fs::write(path, text).unwrap();
}

fn binary_ply(count: usize, ty: &str, body: &[u8]) -> Vec<u8> {
    let mut v = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {count}\nproperty {ty} x\nproperty {ty} y\nproperty {ty} z\nend_header\n"
    )
    .into_bytes();
    v.extend_from_slice(body);
    v
}

fn f32_bytes(values: impl IntoIterator<Item = f32>) -> Vec<u8> {
    values.into_iter().flat_map(f32::to_le_bytes).collect()
}

/// A well-spread test cloud (a few hundred points of a wavy sheet with depth).
fn blob(n: usize) -> Vec<[f64; 3]> {
    (0..n)
        .map(|i| {
            let a = i as f64 * 0.37;
            [
                a.cos() * (1.0 + 0.1 * i as f64 % 0.7),
                a.sin() * 0.8,
                (i % 17) as f64 * 0.05,
            ]
        })
        .collect()
}

#[test]
fn every_bad_input_gets_one_error_line_and_no_output() {
    let dir = tempfile::tempdir().unwrap();
    let inp = dir.path().join("in");
    let out = dir.path().join("out");
    fs::create_dir_all(&inp).unwrap();
    fs::create_dir_all(&out).unwrap();
    let f = |name: &str| inp.join(name);
    let good = demo("bun045.ply");
    let cloud = f32_bytes((0..300).map(|i| (i as f32 * 0.713).sin()));

    fs::create_dir_all(f("folder.ply")).unwrap();
    fs::write(f("empty.ply"), b"").unwrap();
    fs::write(f("truncated.ply"), binary_ply(100, "float", &cloud[..1000])).unwrap();
    fs::write(f("count_lies.ply"), binary_ply(80, "float", &cloud[..1200])).unwrap();
    fs::write(
        f("type_lies.ply"),
        binary_ply(100, "double", &cloud[..1200]),
    )
    .unwrap();
    fs::write(
        f("ascii_count_lies.ply"),
        "ply\nformat ascii 1.0\nelement vertex 50\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n",
    )
    .unwrap();
    let lorem =
        "Lorem ipsum dolor sit amet,\nconsectetur adipiscing elit,\nsed do eiusmod tempor\n";
    for ext in ["ply", "xyz", "pcd", "off"] {
        fs::write(f(&format!("garbage.{ext}")), lorem).unwrap();
    }
    fs::write(
        f("noise.ply"),
        (0..4096u32)
            .map(|i| (i.wrapping_mul(2654435761) >> 24) as u8)
            .collect::<Vec<u8>>(),
    )
    .unwrap();
    fs::write(f("nan.xyz"), "0 0 0\n1 0 0\nnan 1 0\n0 0 1\n").unwrap();
    let mut inf = cloud[..1200].to_vec();
    inf[40..44].copy_from_slice(&f32::INFINITY.to_le_bytes());
    fs::write(f("inf.ply"), binary_ply(100, "float", &inf)).unwrap();
    fs::write(
        f("nan.pcd"),
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n0 0 0\n0 NaN 1\n",
    )
    .unwrap();
    write_xyz(&f("identical.xyz"), &vec![[0.5, 0.25, -1.0]; 500]);
    write_xyz(&f("few.xyz"), &blob(31));
    write_xyz(&f("metres.xyz"), &blob(2000));
    write_xyz(
        &f("millimetres.xyz"),
        &blob(2000)
            .iter()
            .map(|p| p.map(|v| v * 1000.0))
            .collect::<Vec<_>>(),
    );
    write_xyz(
        &f("line.xyz"),
        &(0..500)
            .map(|i| [i as f64 * 1e-3, 2e-3 * i as f64, 0.5])
            .collect::<Vec<_>>(),
    );
    write_xyz(
        &f("huge.xyz"),
        &blob(300)
            .iter()
            .map(|p| p.map(|v| v * 1e300))
            .collect::<Vec<_>>(),
    );
    write_xyz(
        &f("tiny.xyz"),
        &blob(300)
            .iter()
            .map(|p| p.map(|v| v * 1e-50))
            .collect::<Vec<_>>(),
    );
    // 10^7 vertices declared; the file holds 12 bytes of them.
    fs::write(
        f("ten_million.ply"),
        binary_ply(10_000_000, "float", &cloud[..12]),
    )
    .unwrap();
    // Weights: another network's layout, truncated, not a file.
    let other = {
        let header =
            "{\"encoder.weight\":{\"dtype\":\"F32\",\"shape\":[4,4],\"data_offsets\":[0,64]}}";
        let mut v = (header.len() as u64).to_le_bytes().to_vec();
        v.extend_from_slice(header.as_bytes());
        v.resize(v.len() + 64, 0);
        v
    };
    fs::write(f("other_net.safetensors"), other).unwrap();
    let weights = fs::read(model()).unwrap();
    fs::write(f("truncated.safetensors"), &weights[..weights.len() / 2]).unwrap();
    fs::create_dir_all(f("folder.safetensors")).unwrap();

    let m = s(model());
    // The bundled model carries the scale-free convention, which derives settings from the clouds.
    let bundled = bundled_model();
    let (gs, t_json, moved) = (s(&good), out.join("T.json"), out.join("moved.ply"));
    let rows: Vec<(&str, Vec<String>, &str)> = vec![
        (
            "missing file",
            vec![s(&f("missing.ply")).into(), gs.into()],
            "missing.ply",
        ),
        (
            "directory",
            vec![s(&f("folder.ply")).into(), gs.into()],
            "is a directory",
        ),
        (
            "empty file",
            vec![s(&f("empty.ply")).into(), gs.into()],
            "the file is empty",
        ),
        (
            "truncated binary PLY",
            vec![s(&f("truncated.ply")).into(), gs.into()],
            "truncated data",
        ),
        (
            "PLY header: count too small",
            vec![s(&f("count_lies.ply")).into(), gs.into()],
            "the vertex count or the property types are wrong",
        ),
        (
            "PLY header: wrong type (double for float)",
            vec![s(&f("type_lies.ply")).into(), gs.into()],
            "truncated data",
        ),
        (
            "ASCII PLY header: count too large",
            vec![gs.into(), s(&f("ascii_count_lies.ply")).into()],
            "malformed PLY file",
        ),
        (
            "ASCII garbage .ply",
            vec![s(&f("garbage.ply")).into(), gs.into()],
            "'ply' magic",
        ),
        (
            "ASCII garbage .xyz",
            vec![s(&f("garbage.xyz")).into(), gs.into()],
            "cannot parse 'consectetur'",
        ),
        (
            "ASCII garbage .pcd",
            vec![s(&f("garbage.pcd")).into(), gs.into()],
            "unknown entry",
        ),
        (
            "ASCII garbage .off",
            vec![s(&f("garbage.off")).into(), gs.into()],
            "not an OFF header",
        ),
        (
            "binary noise .ply",
            vec![s(&f("noise.ply")).into(), gs.into()],
            "malformed PLY file",
        ),
        (
            "NaN coordinate (.xyz)",
            vec![s(&f("nan.xyz")).into(), gs.into()],
            "non-finite coordinate",
        ),
        (
            "infinite coordinate (binary .ply)",
            vec![s(&f("inf.ply")).into(), gs.into()],
            "non-finite coordinate",
        ),
        (
            "NaN coordinate (.pcd)",
            vec![gs.into(), s(&f("nan.pcd")).into()],
            "non-finite coordinate",
        ),
        (
            "all points identical",
            vec![s(&f("identical.xyz")).into(), gs.into()],
            "identical",
        ),
        (
            "all points identical in both clouds (no extent to derive the settings from)",
            vec![
                s(&f("identical.xyz")).into(),
                s(&f("identical.xyz")).into(),
                "--model".into(),
                s(&bundled).into(),
            ],
            "identical",
        ),
        (
            "fewer than 32 points",
            vec![s(&f("few.xyz")).into(), gs.into()],
            "fewer than the 32 neighbours",
        ),
        (
            "a cloud in metres against one in millimetres (the bundled model's shared voxel)",
            vec![
                s(&f("metres.xyz")).into(),
                s(&f("millimetres.xyz")).into(),
                "--model".into(),
                s(&bundled).into(),
            ],
            "source cloud keeps 4 of its 2000 points after voxelisation",
        ),
        (
            "collinear points",
            vec![gs.into(), s(&f("line.xyz")).into()],
            "collinear",
        ),
        (
            "coordinates near 1e300",
            vec![s(&f("huge.xyz")).into(), gs.into()],
            "float32 network",
        ),
        (
            "extent near 1e-50",
            vec![s(&f("tiny.xyz")).into(), gs.into()],
            "identical at float32 precision",
        ),
        (
            "header declares 10^7 points, file holds 1",
            vec![s(&f("ten_million.ply")).into(), gs.into()],
            "truncated data",
        ),
        (
            "header declares 10^7 points, --max-points 1000000",
            vec![
                s(&f("ten_million.ply")).into(),
                gs.into(),
                "--max-points".into(),
                "1000000".into(),
            ],
            "larger than --max-points allows",
        ),
        (
            "bunny (40 256 points), --max-points 40000",
            vec![
                s(&demo("bun000.ply")).into(),
                gs.into(),
                "--max-points".into(),
                "40000".into(),
            ],
            "more than the limit of 40000",
        ),
        (
            "weights of another network",
            vec![
                gs.into(),
                gs.into(),
                "--model".into(),
                s(&f("other_net.safetensors")).into(),
            ],
            "missing tensor",
        ),
        (
            "truncated weight file",
            vec![
                gs.into(),
                gs.into(),
                "--model".into(),
                s(&f("truncated.safetensors")).into(),
            ],
            "cannot parse safetensors",
        ),
        (
            "weight path is a directory",
            vec![
                gs.into(),
                gs.into(),
                "--model".into(),
                s(&f("folder.safetensors")).into(),
            ],
            "folder.safetensors",
        ),
    ];
    for (what, inputs, expect) in &rows {
        let mut args: Vec<&str> = vec!["register"];
        args.extend(inputs.iter().map(String::as_str));
        if !inputs.iter().any(|a| a == "--model") {
            args.extend(["--model", m]);
        }
        args.extend([
            "--num-points",
            "256",
            "-o",
            s(&t_json),
            "--transformed",
            s(&moved),
        ]);
        let o = pcam(&args, &[]);
        let err = stderr(&o);
        let lines: Vec<&str> = err.lines().collect();
        eprintln!(
            "| {what} | {} | `{}` |",
            o.status.code().unwrap_or(-1),
            err.trim_end()
        );
        assert!(!o.status.success(), "{what}: succeeded");
        assert_eq!(o.status.code(), Some(1), "{what}: {:?}", o.status);
        assert_eq!(lines.len(), 1, "{what}: stderr is not one line: {err:?}");
        assert!(lines[0].starts_with("error: "), "{what}: {err}");
        assert!(
            lines[0].contains(expect),
            "{what}: '{}' does not mention '{expect}'",
            lines[0]
        );
        assert!(
            !err.contains("panicked") && !err.contains("internal error"),
            "{what}: {err}"
        );
        assert!(o.stdout.is_empty(), "{what}: wrote to stdout");
        assert!(
            files_in(&out).is_empty(),
            "{what}: left {:?}",
            files_in(&out)
        );
    }
}

#[test]
fn clouds_in_two_units_are_said_when_the_run_succeeds() {
    // The exact path (no voxel) registers a cloud in metres to the same cloud in millimetres:
    // a pose comes out, and the warning tells the user why it means nothing.
    let dir = tempfile::tempdir().unwrap();
    let (metres, millimetres) = (dir.path().join("m.xyz"), dir.path().join("mm.xyz"));
    write_xyz(&metres, &blob(600));
    let scaled: Vec<[f64; 3]> = blob(600).iter().map(|p| p.map(|v| v * 1000.0)).collect();
    write_xyz(&millimetres, &scaled);
    let out = dir.path().join("T.json");
    let run = |a: &Path, b: &Path| {
        let o = pcam(
            &[
                "register",
                s(a),
                s(b),
                "--model",
                s(model()),
                "--num-points",
                "256",
                "-o",
                s(&out),
            ],
            &[],
        );
        assert!(o.status.success(), "{}", stderr(&o));
        stderr(&o)
    };
    let err = run(&metres, &millimetres);
    assert!(
        err.lines().any(|l| l.starts_with("warning: ")
            && l.contains("the target cloud is 1000x the size of the source")
            && l.contains("same units")),
        "{err}"
    );
    let err = run(&metres, &metres);
    assert!(!err.contains("the size of the"), "{err}");
}

#[test]
fn a_planar_scan_registers_with_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let src = pcam_core::io::read_point_cloud(&demo("bun000.ply")).unwrap();
    let plane: Vec<[f64; 3]> = src.iter().map(|p| [p[0], p[1], 0.25]).collect();
    let path = dir.path().join("plane.npy");
    pcam_core::io::write_npy(&path, &plane).unwrap();
    let out = dir.path().join("T.json");
    // The exact path (a synthetic model without a convention) and the default pipeline of the
    // bundled model (rotation search, scale-free units).
    let bundled = bundled_model();
    for (what, model_path, num_points) in [
        ("exact path", model(), "512"),
        ("default pipeline", bundled.as_path(), "768"),
    ] {
        let o = pcam(
            &[
                "register",
                s(&path),
                s(&path),
                "--model",
                s(model_path),
                "--num-points",
                num_points,
                "-o",
                s(&out),
            ],
            &[],
        );
        let err = stderr(&o);
        eprintln!(
            "| planar scan, {what} | {} | `{}` |",
            o.status.code().unwrap_or(-1),
            err.trim_end()
        );
        assert!(o.status.success(), "{what}: {err}");
        assert!(
            err.lines()
                .any(|l| l.starts_with("warning: ") && l.contains("planar")),
            "{what}: {err}"
        );
        let v: Value = serde_json::from_str(&fs::read_to_string(&out).unwrap()).unwrap();
        assert_eq!(v["planar_warning"], true, "{what}: {v}");
    }
}

fn record(path: &Path) -> Value {
    serde_json::from_str(
        &fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())),
    )
    .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn matrix(v: &Value) -> [[f64; 4]; 4] {
    serde_json::from_value(v["target_from_source"].clone()).unwrap()
}

#[test]
fn clouds_near_1e7_register_like_the_clouds_at_the_origin() {
    let dir = tempfile::tempdir().unwrap();
    let shift = [8_388_608.0, -8_388_608.0, 8_388_608.0];
    let mut paths = Vec::new();
    for name in ["bun000", "bun045"] {
        let pts = pcam_core::io::read_point_cloud(&demo(&format!("{name}.ply"))).unwrap();
        let far: Vec<[f64; 3]> = pts
            .iter()
            .map(|p| [p[0] + shift[0], p[1] + shift[1], p[2] + shift[2]])
            .collect();
        let path = dir.path().join(format!("{name}_far.npy"));
        pcam_core::io::write_npy(&path, &far).unwrap();
        paths.push(path);
    }
    let run = |a: &Path, b: &Path, out: &Path| {
        let o = pcam(
            &[
                "register",
                s(a),
                s(b),
                "--model",
                s(model()),
                "--num-points",
                "512",
                "-q",
                "-o",
                s(out),
            ],
            &[],
        );
        assert!(o.status.success(), "{}", stderr(&o));
        matrix(&record(out))
    };
    let near = run(
        &demo("bun000.ply"),
        &demo("bun045.ply"),
        &dir.path().join("near.json"),
    );
    let far = run(&paths[0], &paths[1], &dir.path().join("far.json"));
    // far = S near S⁻¹: same rotation; t_far + R s − s = t_near.
    for i in 0..3 {
        for j in 0..3 {
            assert!(
                (far[i][j] - near[i][j]).abs() < 1e-6,
                "R[{i}][{j}]: {} vs {}",
                far[i][j],
                near[i][j]
            );
        }
        let rs: f64 = (0..3).map(|j| far[i][j] * shift[j]).sum();
        let t = far[i][3] + rs - shift[i];
        assert!(
            (t - near[i][3]).abs() < 1e-5,
            "t[{i}]: {t} vs {}",
            near[i][3]
        );
    }
}

/// The lines of the JSON record that hold the transform, as printed (shortest round-trip
/// decimal of each float64, so equal text is equal bits), and the fitness line.
fn transform_text(json: &str) -> String {
    let start = json
        .find("\"target_from_source\"")
        .expect("target_from_source");
    let end = start + json[start..].find("]\n  ]").expect("end of the matrix");
    let fitness = json
        .lines()
        .find(|l| l.trim_start().starts_with("\"fitness\""))
        .unwrap();
    format!("{}\n{fitness}", &json[start..end])
}

/// The record without what may differ between runs: the timings and the thread count.
fn without_run_details(mut v: Value) -> Value {
    let o = v.as_object_mut().unwrap();
    o.remove("timings_s");
    if let Some(opts) = o.get_mut("options").and_then(Value::as_object_mut) {
        opts.remove("threads");
    }
    v
}

#[test]
fn the_transform_is_bitwise_identical_across_processes_and_thread_counts() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (demo("bun000.ply"), demo("bun045.ply"));
    let base = [
        "register",
        s(&a),
        s(&b),
        "--model",
        s(model()),
        "--num-points",
        "1024",
        "--seed",
        "5",
        "-q",
    ];
    let mut runs: Vec<(String, String, Value)> = Vec::new();
    for (k, (label, extra, env)) in [
        (
            "RAYON_NUM_THREADS=1",
            vec![],
            vec![("RAYON_NUM_THREADS", "1")],
        ),
        (
            "RAYON_NUM_THREADS=2",
            vec![],
            vec![("RAYON_NUM_THREADS", "2")],
        ),
        (
            "RAYON_NUM_THREADS=2, second process",
            vec![],
            vec![("RAYON_NUM_THREADS", "2")],
        ),
        ("--threads 1", vec!["--threads", "1"], vec![]),
        ("--threads 2", vec!["--threads", "2"], vec![]),
        ("--threads 3", vec!["--threads", "3"], vec![]),
    ]
    .into_iter()
    .enumerate()
    {
        let out = dir.path().join(format!("run{k}.json"));
        let mut args = base.to_vec();
        args.extend(extra);
        args.extend(["-o", s(&out)]);
        let o = pcam(&args, &env);
        assert!(o.status.success(), "{label}: {}", stderr(&o));
        let json = fs::read_to_string(&out).unwrap();
        let v = record(&out);
        let m = matrix(&v);
        assert!(m.iter().flatten().all(|x| x.is_finite()), "{label}: {m:?}");
        runs.push((
            label.to_string(),
            transform_text(&json),
            without_run_details(v),
        ));
    }
    for (label, text, rest) in &runs[1..] {
        assert_eq!(text, &runs[0].1, "{label} differs from {}", runs[0].0);
        // Everything else too (fitness, inlier RMSE, confidences), but the timings.
        assert_eq!(rest, &runs[0].2, "{label} differs from {}", runs[0].0);
    }
    // With ICP and a voxel size too (more stages, same rule).
    let icp = |threads: &str, out: &Path| {
        let mut args = base.to_vec();
        args.extend([
            "--voxel",
            "0.003",
            "--refine",
            "icp",
            "--icp-distance",
            "0.01",
            "-o",
            s(out),
        ]);
        let o = pcam(&args, &[("RAYON_NUM_THREADS", threads)]);
        assert!(o.status.success(), "{}", stderr(&o));
        transform_text(&fs::read_to_string(out).unwrap())
    };
    assert_eq!(
        icp("1", &dir.path().join("icp1.json")),
        icp("2", &dir.path().join("icp2.json"))
    );
}

/// Several real pairs: the bunny scans of ../shared/data when present, else (the part reported
/// absent) the demo pair in both directions and with itself.
fn batch_pairs(dir: &Path) -> Vec<String> {
    let shared = repo_root().join("../shared/data/stanford_bunny");
    let mut pairs: Vec<(String, PathBuf, PathBuf)> = Vec::new();
    if let Ok(text) = fs::read_to_string(shared.join("pairs.tsv")) {
        let scan = |n: &str| shared.join("range_scans").join(format!("{n}.ply"));
        for line in text.lines().skip(1).take(6) {
            let c: Vec<&str> = line.split('\t').collect();
            if scan(c[0]).is_file() && scan(c[1]).is_file() {
                pairs.push((format!("{}-{}", c[0], c[1]), scan(c[0]), scan(c[1])));
            }
        }
    }
    if pairs.len() < 4 {
        pcam_core::absent::absent(
            "shared-data",
            "../shared/data/stanford_bunny has fewer than 4 scan pairs: the demo pair instead",
        );
        pairs.clear();
        let (a, b) = (demo("bun000.ply"), demo("bun045.ply"));
        for (k, (x, y)) in [(&a, &b), (&b, &a), (&a, &a), (&b, &b), (&a, &b)]
            .into_iter()
            .enumerate()
        {
            pairs.push((format!("demo{k}"), x.clone(), y.clone()));
        }
    }
    let mut tsv = String::from("name\tsource\ttarget\n");
    for (n, x, y) in &pairs {
        tsv.push_str(&format!("{n}\t{}\t{}\n", s(x), s(y)));
    }
    fs::write(dir.join("pairs.tsv"), tsv).unwrap();
    pairs.into_iter().map(|p| p.0).collect()
}

fn result_files(out: &Path) -> Vec<String> {
    files_in(out)
        .into_iter()
        .filter(|f| f.ends_with(".json") && f != "summary.json" && !f.starts_with('.'))
        .collect()
}

#[test]
fn a_batch_killed_midway_resumes_without_redoing_finished_pairs() {
    let dir = tempfile::tempdir().unwrap();
    let names = batch_pairs(dir.path());
    let tsv = dir.path().join("pairs.tsv");
    let out = dir.path().join("out");
    let args = [
        "batch",
        s(&tsv),
        "--out-dir",
        s(&out),
        "--model",
        s(model()),
        "--num-points",
        "2048",
        "-q",
    ];
    let mut child = Command::new(BIN)
        .args(args)
        .env_remove("PCAM_MODEL")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let clock = Instant::now();
    while !out.is_dir() || result_files(&out).is_empty() {
        assert!(
            clock.elapsed() < Duration::from_secs(120),
            "no result after 2 minutes"
        );
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the batch ended ({status}) before it could be killed");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL: no cleanup of any kind runs
    child.wait().unwrap();
    let done_before = result_files(&out);
    assert!(
        done_before.len() < names.len(),
        "every pair finished before the kill: {done_before:?}"
    );
    // What the killed batch left: every result file and the summary parse.
    let mut kept = Vec::new();
    for f in &done_before {
        let v = record(&out.join(f));
        assert!(matrix(&v).iter().flatten().all(|x| x.is_finite()), "{f}");
        kept.push((f.clone(), fs::read(out.join(f)).unwrap()));
    }
    let summary = record(&out.join("summary.json"));
    assert_eq!(summary["complete"], false);
    let leftovers: Vec<String> = files_in(&out)
        .into_iter()
        .filter(|f| f.ends_with(".tmp"))
        .collect();
    eprintln!(
        "killed after {:.2} s with {} of {} pairs done; temporaries left: {leftovers:?}",
        clock.elapsed().as_secs_f64(),
        done_before.len(),
        names.len()
    );

    // A kill during a write leaves the temporary it was writing (never renamed into place);
    // plant such files, truncated mid-record, for a pending pair and for the summary.
    let pending = names
        .iter()
        .find(|n| !done_before.contains(&format!("{n}.json")))
        .unwrap();
    fs::write(
        out.join(format!(".{pending}.json.Zq81xK.tmp")),
        "{\n  \"version\": \"0.1.0\",\n  \"sour",
    )
    .unwrap();
    fs::write(
        out.join(".summary.json.p0GmT2.tmp"),
        "{\n  \"complete\": fal",
    )
    .unwrap();

    let o = pcam(&args, &[]);
    assert!(o.status.success(), "rerun: {}", stderr(&o));
    let summary = record(&out.join("summary.json"));
    assert_eq!(summary["complete"], true);
    assert_eq!(summary["num_pairs"], names.len());
    assert_eq!(summary["num_ok"], names.len(), "{summary}");
    assert_eq!(summary["num_skipped"], done_before.len());
    let pairs = summary["pairs"].as_array().unwrap();
    assert_eq!(pairs.len(), names.len());
    for (entry, name) in pairs.iter().zip(&names) {
        assert_eq!(entry["name"], name.as_str(), "{name}");
        assert_eq!(entry["status"], "ok", "{name}: {entry}");
        let json = format!("{name}.json");
        assert_eq!(entry["skipped"], done_before.contains(&json), "{name}");
        let v = record(&out.join(&json));
        assert!(
            matrix(&v).iter().flatten().all(|x| x.is_finite()),
            "{name}: {v}"
        );
    }
    // Finished pairs were not redone: their files are byte-identical.
    for (f, bytes) in &kept {
        assert_eq!(&fs::read(out.join(f)).unwrap(), bytes, "{f} was rewritten");
    }
    let mut expected: Vec<String> = names.iter().map(|n| format!("{n}.json")).collect();
    expected.push("summary.json".into());
    expected.sort();
    assert_eq!(
        files_in(&out),
        expected,
        "stray files (temporaries of the killed run?)"
    );
}

/// `pcam batch LIST --out-dir OUT` with the synthetic model at 256 points, and `extra`.
fn batch_256(list: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "batch",
        s(list),
        "--out-dir",
        s(out),
        "--model",
        s(model()),
        "--num-points",
        "256",
    ];
    args.extend_from_slice(extra);
    pcam(&args, &[])
}

#[test]
fn a_batch_with_corrupt_pairs_finishes_every_good_pair() {
    let dir = tempfile::tempdir().unwrap();
    fs::write(
        dir.path().join("corrupt.ply"),
        binary_ply(1000, "float", &[1, 2, 3]),
    )
    .unwrap();
    fs::write(dir.path().join("nan.xyz"), "0 0 0\nnan 0 0\n").unwrap();
    write_xyz(&dir.path().join("few.xyz"), &blob(10));
    let (a, b) = (demo("bun000.ply"), demo("bun045.ply"));
    let tsv = format!(
        "name\tsource\ttarget\ngood1\t{a}\t{b}\ncorrupt\tcorrupt.ply\t{b}\nmissing\tnope.ply\t{b}\ngood2\t{b}\t{a}\nnan\t{a}\tnan.xyz\nfew\tfew.xyz\t{a}\n",
        a = s(&a),
        b = s(&b)
    );
    let list = dir.path().join("pairs.tsv");
    fs::write(&list, tsv).unwrap();
    let out = dir.path().join("out");
    let o = batch_256(&list, &out, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let err = stderr(&o);
    for bad in ["corrupt", "missing", "nan", "few"] {
        assert!(
            err.lines()
                .any(|l| l.starts_with(&format!("warning: pair {bad} failed: "))),
            "{bad}: {err}"
        );
    }
    let summary = record(&out.join("summary.json"));
    assert_eq!(
        (summary["num_ok"].as_u64(), summary["num_failed"].as_u64()),
        (Some(2), Some(4)),
        "{summary}"
    );
    assert_eq!(summary["complete"], true);
    assert_eq!(
        files_in(&out),
        vec!["good1.json", "good2.json", "summary.json"]
    );
}

#[test]
fn a_batch_names_the_pair_in_each_warning() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (demo("bun000.ply"), demo("bun045.ply"));
    let list = dir.path().join("pairs.tsv");
    fs::write(
        &list,
        format!("name\tsource\ttarget\nfirst\t{}\t{}\n", s(&a), s(&b)),
    )
    .unwrap();
    let out = dir.path().join("out");
    let o = batch_256(&list, &out, &["--sensors-at-origin"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(
        err.lines().any(
            |l| l.starts_with("warning: pair first: the sensors at the origins have no effect")
        ),
        "{err}"
    );
}
