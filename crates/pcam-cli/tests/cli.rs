//! End-to-end tests of the `pcam` binary, with synthetic weights (pcam-core's
//! `Weights::synthetic`) written to a model file. The registrations are not expected to be
//! accurate with those weights: the tests check the plumbing, formats and bookkeeping.

use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use nalgebra::{Matrix3, Vector3};
use serde_json::Value;

mod common;
use common::{BIN, demo, s, shared_data, stderr};
use pcam_core::search::MAX_FREE_SPACE_VIOLATION;

/// The synthetic model file, written once per test process.
fn model() -> &'static Path {
    static MODEL: OnceLock<PathBuf> = OnceLock::new();
    MODEL.get_or_init(|| common::synthetic_model(1234))
}

fn pcam(args: &[&str]) -> Output {
    Command::new(BIN)
        .args(args)
        .env_remove("PCAM_MODEL")
        .output()
        .expect("run pcam")
}

fn assert_ok(o: &Output) {
    assert!(
        o.status.success(),
        "pcam failed ({:?}): {}",
        o.status,
        stderr(o)
    );
}

fn read_json(p: &Path) -> Value {
    serde_json::from_str(&fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())))
        .unwrap()
}

fn matrix(v: &Value) -> [[f64; 4]; 4] {
    serde_json::from_value(v.clone()).expect("a 4x4 matrix")
}

fn assert_rigid(m: &[[f64; 4]; 4]) {
    let r = Matrix3::from_fn(|i, j| m[i][j]);
    let orth = (r.transpose() * r - Matrix3::identity()).abs().max();
    assert!(orth < 1e-9, "RᵀR − I = {orth}");
    assert!((r.determinant() - 1.0).abs() < 1e-9);
    assert_eq!(m[3], [0.0, 0.0, 0.0, 1.0]);
}

fn files_in(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

fn model_sha256() -> String {
    use sha2::Digest;
    let d = sha2::Sha256::digest(fs::read(model()).unwrap());
    d.iter().map(|b| format!("{b:02x}")).collect()
}

#[test]
fn register_demo_pair_json_transformed_matches_plot() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("T.json");
    let moved = dir.path().join("moved.ply");
    let matches = dir.path().join("matches.tsv");
    let plot = dir.path().join("plot.png");
    let o = pcam(&[
        "register",
        s(&demo("bun000.ply")),
        s(&demo("bun045.ply")),
        "--model",
        s(model()),
        "--num-points",
        "1024",
        "--seed",
        "7",
        "-o",
        s(&out),
        "--transformed",
        s(&moved),
        "--save-matches",
        s(&matches),
        "--plot",
        s(&plot),
    ]);
    assert_ok(&o);
    let v = read_json(&out);
    // stdout carries the same record.
    let printed: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(printed, v);
    for key in [
        "target_from_source",
        "convention",
        "source",
        "target",
        "points",
        "fitness",
        "inlier_rmse",
        "fitness_distance",
        "confidence",
        "map",
        "refinement",
        "safeguard_fired",
        "model",
        "seed",
        "timings_s",
        "version",
    ] {
        assert!(v.get(key).is_some(), "missing field {key}");
    }
    // The core's record, the layout of the committed example (less the batch-only name and gt).
    let example: Value = serde_json::from_str(
        &fs::read_to_string(common::repo_root().join("tests/data/record-v3.json")).unwrap(),
    )
    .unwrap();
    let keys = |v: &Value| -> Vec<String> {
        v.as_object()
            .unwrap()
            .keys()
            .filter(|k| *k != "name" && *k != "gt")
            .cloned()
            .collect()
    };
    assert_eq!(keys(&v), keys(&example));
    assert!(
        v["convention"]
            .as_str()
            .unwrap()
            .contains("p_target = R p_source + t")
    );
    assert_eq!(v["source"], s(&demo("bun000.ply")));
    assert_eq!(v["seed"], 7);
    assert_eq!(v["map"], "soft");
    assert_eq!(v["safeguard_fired"], false);
    assert_eq!(v["refinement"]["method"], "none");
    assert_eq!(v["points"]["source"]["input"], 40256);
    assert_eq!(v["points"]["target"]["input"], 40097);
    assert_eq!(v["points"]["source"]["voxelized"], 40256);
    assert_eq!(v["points"]["source"]["sampled"], 1024);
    assert_eq!(v["points"]["target"]["sampled"], 1024);
    let c = &v["confidence"];
    for key in [
        "mass",
        "num_above_threshold",
        "mean_raw",
        "min_raw",
        "max_raw",
    ] {
        assert!(c[key].is_number(), "confidence.{key}");
    }
    assert!(c["min_raw"].as_f64().unwrap() <= c["mean_raw"].as_f64().unwrap());
    assert!(c["mean_raw"].as_f64().unwrap() <= c["max_raw"].as_f64().unwrap());
    let fitness = v["fitness"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&fitness));
    assert_eq!(v["model"]["name"], "synthetic-seed-1234");
    assert_eq!(v["model"]["sha256"], model_sha256());
    let t = &v["timings_s"];
    for stage in ["read_source", "read_target", "matcher", "total"] {
        assert!(
            t[stage].as_f64().is_some_and(|x| x >= 0.0),
            "timings_s.{stage}"
        );
    }
    let m = matrix(&v["target_from_source"]);
    assert_rigid(&m);

    // The moved source: full resolution, T applied.
    let src = pcam_core::io::read_point_cloud(&demo("bun000.ply")).unwrap();
    let got = pcam_core::io::read_point_cloud(&moved).unwrap();
    assert_eq!(got.len(), src.len());
    for k in [0, src.len() / 2, src.len() - 1] {
        let p = Vector3::from(src[k]);
        let r = Matrix3::from_fn(|i, j| m[i][j]);
        let q = r * p + Vector3::new(m[0][3], m[1][3], m[2][3]);
        for d in 0..3 {
            assert!((got[k][d] - q[d]).abs() < 1e-6, "point {k}");
        }
    }

    // Matches: 1024 rows of 8 columns, normalised weights summing to 1.
    let text = fs::read_to_string(&matches).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next().unwrap().split('\t').count(), 8);
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split('\t').map(|x| x.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 1024);
    assert!(rows.iter().all(|r| r.len() == 8));
    let wsum: f64 = rows.iter().map(|r| r[7]).sum();
    assert!((wsum - 1.0).abs() < 1e-6, "{wsum}");
    let mass: f64 = rows.iter().map(|r| r[6]).sum();
    assert!((mass - c["mass"].as_f64().unwrap()).abs() < 1e-3 * mass.max(1.0));

    // The plot is a PNG.
    let png = fs::read(&plot).unwrap();
    assert!(png.len() > 1000);
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    // Nothing else (no temporary file) is left.
    assert_eq!(
        files_in(dir.path()),
        ["T.json", "matches.tsv", "moved.ply", "plot.png"]
    );
}

#[test]
fn register_txt_format_npy_matches_and_xyz_output() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("T.txt");
    let npy = dir.path().join("m.npy");
    let xyz = dir.path().join("moved.xyz");
    let o = pcam(&[
        "register",
        s(&demo("bun000.ply")),
        s(&demo("bun045.ply")),
        "--model",
        s(model()),
        "--num-points",
        "512",
        "--voxel",
        "0.002",
        "--format",
        "txt",
        "-o",
        s(&out),
        "--save-matches",
        s(&npy),
        "--transformed",
        s(&xyz),
    ]);
    assert_ok(&o);
    let text = fs::read_to_string(&out).unwrap();
    assert_eq!(String::from_utf8_lossy(&o.stdout), text);
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 4);
    let mut m = [[0.0; 4]; 4];
    for (i, l) in lines.iter().enumerate() {
        let v: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
        assert_eq!(v.len(), 4, "line {i}: {l:?}");
        m[i].copy_from_slice(&v);
    }
    assert_eq!(lines[3], "0 0 0 1");
    assert_rigid(&m);
    let b = fs::read(&npy).unwrap();
    assert_eq!(&b[..6], b"\x93NUMPY");
    let hlen = u16::from_le_bytes([b[8], b[9]]) as usize;
    let header = String::from_utf8_lossy(&b[10..10 + hlen]);
    assert!(header.contains("'shape': (512, 8)"), "{header}");
    assert_eq!(b.len(), 10 + hlen + 512 * 8 * 8);
    assert_eq!(pcam_core::io::read_point_cloud(&xyz).unwrap().len(), 40256);
    // Quiet with -o: nothing on stdout.
    let o = pcam(&[
        "register",
        s(&demo("bun000.ply")),
        s(&demo("bun045.ply")),
        "--model",
        s(model()),
        "--num-points",
        "256",
        "--refine",
        "icp",
        "--quiet",
        "-o",
        s(&dir.path().join("q.json")),
    ]);
    assert_ok(&o);
    assert!(o.stdout.is_empty());
    let v = read_json(&dir.path().join("q.json"));
    assert_eq!(v["refinement"]["method"], "icp");
    assert!(v["refinement"]["icp_distance"].as_f64().unwrap() > 0.0);
}

/// Runs a failing command: non-zero exit, one `error:` line on stderr, no output left.
fn assert_clean_failure(args: &[&str], out_dir: &Path, expect: &str) {
    let before = files_in(out_dir);
    let o = pcam(args);
    assert!(!o.status.success(), "{args:?} succeeded");
    let err = stderr(&o);
    let lines: Vec<&str> = err.lines().collect();
    assert_eq!(lines.len(), 1, "{args:?}: stderr is not one line: {err:?}");
    assert!(lines[0].starts_with("error: "), "{err}");
    assert!(
        lines[0].contains(expect),
        "{args:?}: '{}' does not mention '{expect}'",
        lines[0]
    );
    assert!(!err.contains("panicked") && !err.contains("RUST_BACKTRACE"));
    assert_eq!(files_in(out_dir), before, "{args:?} left files behind");
}

#[test]
fn error_paths_give_one_line_and_no_output() {
    let dir = tempfile::tempdir().unwrap();
    let inputs = dir.path().join("in");
    let outs = dir.path().join("out");
    fs::create_dir_all(&inputs).unwrap();
    fs::create_dir_all(&outs).unwrap();
    let empty = inputs.join("empty.ply");
    fs::write(&empty, b"").unwrap();
    let nan = inputs.join("nan.xyz");
    fs::write(&nan, "0 0 0\n1 0 0\nnan 1 0\n0 0 1\n").unwrap();
    let nan_ply = inputs.join("nan.ply");
    fs::write(
        &nan_ply,
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 nan 0\n0 0 1\n",
    )
    .unwrap();
    let folder = inputs.join("cloud.ply");
    fs::create_dir_all(&folder).unwrap();
    let garbage = inputs.join("garbage.safetensors");
    fs::write(
        &garbage,
        b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all",
    )
    .unwrap();
    let good_s = demo("bun000.ply");
    let good_t = demo("bun045.ply");
    let out = outs.join("T.json");
    let moved = outs.join("moved.ply");
    let m = s(model());
    let missing = inputs.join("missing.ply");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec![s(&missing), s(&good_t), "--model", m], "missing.ply"),
        (vec![s(&good_s), s(&missing), "--model", m], "missing.ply"),
        (vec![s(&empty), s(&good_t), "--model", m], "empty"),
        (vec![s(&nan), s(&good_t), "--model", m], "non-finite"),
        (vec![s(&good_s), s(&nan_ply), "--model", m], "NaN"),
        (vec![s(&folder), s(&good_t), "--model", m], "directory"),
        (
            vec![s(&good_s), s(&good_t), "--model", s(&garbage)],
            "garbage.safetensors",
        ),
        (
            vec![s(&good_s), s(&good_t), "--model", s(&missing)],
            "missing.ply",
        ),
        (
            vec![
                s(&good_s),
                s(&good_t),
                "--model",
                m,
                "--num-points",
                "256",
                "--threshold",
                "2",
            ],
            "threshold",
        ),
    ];
    for (extra, expect) in cases {
        let mut args = vec!["register"];
        args.extend(extra);
        args.extend(["-o", s(&out), "--transformed", s(&moved)]);
        assert_clean_failure(&args, &outs, expect);
    }
    // An output folder that does not exist fails before any work.
    let nowhere = outs.join("no/such/T.json");
    assert_clean_failure(
        &[
            "register",
            s(&good_s),
            s(&good_t),
            "--model",
            m,
            "-o",
            s(&nowhere),
        ],
        &outs,
        "does not exist",
    );
    // Without --model: the embedded model, or a clear message asking for one.
    let o = pcam(&[
        "register",
        s(&good_s),
        s(&good_t),
        "--num-points",
        "256",
        "-q",
        "-o",
        s(&out),
    ]);
    if !o.status.success() {
        let err = stderr(&o);
        assert_eq!(err.lines().count(), 1, "{err}");
        assert!(
            err.starts_with("error: ") && err.contains("--model") && err.contains("PCAM_MODEL"),
            "{err}"
        );
        assert!(!out.exists());
    }
    // PCAM_MODEL is honoured.
    let o = Command::new(BIN)
        .args([
            "register",
            s(&good_s),
            s(&good_t),
            "--num-points",
            "256",
            "--format",
            "txt",
        ])
        .env("PCAM_MODEL", model())
        .output()
        .unwrap();
    assert_ok(&o);
    assert_eq!(String::from_utf8_lossy(&o.stdout).lines().count(), 4);
}

/// Builds pairs.tsv in `dir`: 3 real bunny pairs (absolute paths, GT from the shared list), a
/// missing file and a corrupt file. Returns the 5 (name, gt) rows.
fn bunny_pairs(shared: &Path, dir: &Path) -> Vec<(String, [[f64; 4]; 4])> {
    let bunny = shared.join("stanford_bunny");
    let text = fs::read_to_string(bunny.join("pairs.tsv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split('\t').collect();
    let col = |n: &str| header.iter().position(|h| *h == n).unwrap();
    let (ci, ti, gi) = (col("src"), col("tgt"), col("T_src_to_tgt_rowmajor_16"));
    let scan = |n: &str| bunny.join("range_scans").join(format!("{n}.ply"));
    let corrupt = dir.join("corrupt.ply");
    fs::write(&corrupt, "ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\nproperty float y\nproperty float z\nend_header\n\x01\x02").unwrap();
    let mut tsv = String::from("name\tsource\ttarget\tgt\n");
    let mut rows = Vec::new();
    let parse16 = |t: &str| -> [[f64; 4]; 4] {
        let v: Vec<f64> = t.split_whitespace().map(|x| x.parse().unwrap()).collect();
        let mut m = [[0.0; 4]; 4];
        for k in 0..16 {
            m[k / 4][k % 4] = v[k];
        }
        m
    };
    let mut first_gt = String::new();
    for l in lines.take(3) {
        let c: Vec<&str> = l.split('\t').collect();
        let name = format!("{}-{}", c[ci], c[ti]);
        tsv.push_str(&format!(
            "{name}\t{}\t{}\t{}\n",
            s(&scan(c[ci])),
            s(&scan(c[ti])),
            c[gi]
        ));
        rows.push((name, parse16(c[gi])));
        if first_gt.is_empty() {
            first_gt = c[gi].to_string();
        }
    }
    tsv.push_str(&format!(
        "missing\t{}\t{}\t{first_gt}\n",
        s(&dir.join("does-not-exist.ply")),
        s(&scan("bun045"))
    ));
    rows.push(("missing".into(), parse16(&first_gt)));
    // Relative to the TSV's folder.
    tsv.push_str(&format!(
        "corrupt\tcorrupt.ply\t{}\t{first_gt}\n",
        s(&scan("bun045"))
    ));
    rows.push(("corrupt".into(), parse16(&first_gt)));
    fs::write(dir.join("pairs.tsv"), tsv).unwrap();
    rows
}

fn errors(est: &[[f64; 4]; 4], gt: &[[f64; 4]; 4]) -> (f64, f64) {
    let r = |m: &[[f64; 4]; 4]| Matrix3::from_fn(|i, j| m[i][j]);
    let c = (((r(est).transpose() * r(gt)).trace() - 1.0) / 2.0).clamp(-1.0 + 1e-16, 1.0 - 1e-16);
    let te = ((0..3).map(|k| (gt[k][3] - est[k][3]).powi(2)).sum::<f64>()).sqrt();
    (c.acos().to_degrees(), te)
}

#[test]
fn batch_rerun_and_eval_on_bunny_pairs() {
    let Some(shared) = shared_data("the bunny batch") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let rows = bunny_pairs(&shared, dir.path());
    let tsv = dir.path().join("pairs.tsv");
    let out = dir.path().join("out");
    let batch = |extra: &[&str]| {
        let mut args = vec![
            "batch",
            s(&tsv),
            "--out-dir",
            s(&out),
            "--model",
            s(model()),
            "--num-points",
            "384",
        ];
        args.extend(extra);
        pcam(&args)
    };
    let o = batch(&["--jobs", "2"]);
    assert_ok(&o);
    let summary = read_json(&out.join("summary.json"));
    assert_eq!(summary["num_pairs"], 5);
    assert_eq!(summary["num_ok"], 3);
    assert_eq!(summary["num_failed"], 2);
    assert_eq!(summary["complete"], true);
    let pairs = summary["pairs"].as_array().unwrap();
    assert_eq!(pairs.len(), 5);
    for (p, (name, _)) in pairs.iter().zip(&rows) {
        assert_eq!(p["name"], name.as_str(), "{name}");
        assert!(p["time_s"].as_f64().is_some(), "{name}: {p}");
        assert_eq!(p["skipped"], false, "{name}");
        if name == "missing" || name == "corrupt" {
            assert_eq!(p["status"], "failed", "{name}");
            let msg = p["error"].as_str().unwrap();
            assert!(
                msg.contains(if name == "missing" {
                    "does-not-exist.ply"
                } else {
                    "corrupt.ply"
                }),
                "{name}: {msg}"
            );
            assert!(
                !out.join(format!("{name}.json")).exists(),
                "{name}: a failed pair's record"
            );
        } else {
            assert_eq!(p["status"], "ok", "{name}: {p}");
            assert!(p["error"].is_null(), "{name}: {p}");
            // The verdict as the pair's record gives it.
            let record = read_json(&out.join(format!("{name}.json")));
            assert_eq!(p["reliable"], record["reliable"], "{name}");
            assert_eq!(
                p["reliability_codes"], record["reliability_codes"],
                "{name}"
            );
        }
    }
    let verdicts: Vec<(Value, Value)> = pairs[..3]
        .iter()
        .map(|p| (p["reliable"].clone(), p["reliability_codes"].clone()))
        .collect();
    // Each pair's JSON: the register schema plus name and gt.
    let mut mtimes = Vec::new();
    for (name, gt) in &rows[..3] {
        let f = out.join(format!("{name}.json"));
        let v = read_json(&f);
        assert_eq!(v["name"], name.as_str(), "{name}");
        assert_eq!(matrix(&v["gt"]), *gt, "{name}");
        assert_rigid(&matrix(&v["target_from_source"]));
        assert_eq!(v["points"]["source"]["sampled"], 384, "{name}");
        assert!(v["model"]["sha256"].is_string(), "{name}: {v}");
        mtimes.push(fs::metadata(&f).unwrap().modified().unwrap());
    }

    // A rerun keeps the finished pairs and retries the failed ones.
    let o = batch(&[]);
    assert_ok(&o);
    let summary = read_json(&out.join("summary.json"));
    assert_eq!(summary["num_ok"], 3);
    assert_eq!(summary["num_failed"], 2);
    assert_eq!(summary["num_skipped"], 3);
    for (p, verdict) in summary["pairs"].as_array().unwrap()[..3]
        .iter()
        .zip(&verdicts)
    {
        assert_eq!(p["skipped"], true, "{p}");
        assert_eq!(p["status"], "ok", "{p}");
        // A kept pair keeps its verdict.
        assert_eq!(
            (&p["reliable"], &p["reliability_codes"]),
            (&verdict.0, &verdict.1),
            "{p}"
        );
    }
    let flagged = verdicts.iter().filter(|v| v.0 == false).count();
    assert_eq!(summary["num_unreliable"], flagged);
    for ((name, _), before) in rows[..3].iter().zip(&mtimes) {
        let after = fs::metadata(out.join(format!("{name}.json")))
            .unwrap()
            .modified()
            .unwrap();
        assert_eq!(after, *before, "{name} was recomputed");
    }
    // A corrupted pair JSON is not valid any more and is recomputed.
    fs::write(
        out.join(format!("{}.json", rows[1].0)),
        "{\"target_from_source\": [[1, 0]",
    )
    .unwrap();
    assert_ok(&batch(&["--quiet"]));
    let summary = read_json(&out.join("summary.json"));
    assert_eq!(summary["num_skipped"], 2);
    assert_eq!(summary["pairs"][1]["skipped"], false);
    assert_rigid(&matrix(
        &read_json(&out.join(format!("{}.json", rows[1].0)))["target_from_source"],
    ));

    // eval: thresholds loose enough that some synthetic-weight estimates may pass.
    let (rot, trans) = (45.0, 0.05);
    let o = pcam(&["eval", s(&out), "--rot", "45", "--trans", "0.05"]);
    assert_ok(&o);
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(table.contains("recall"), "{table}");
    let ev = read_json(&out.join("eval.json"));
    for key in [
        "recall",
        "re_all",
        "te_all",
        "re",
        "te",
        "num_pairs",
        "num_success",
        "num_failed",
        "rot_threshold_deg",
        "trans_threshold",
        "pairs",
    ] {
        assert!(ev.get(key).is_some(), "eval.json lacks {key}");
    }
    assert_eq!(ev["num_pairs"], 5);
    assert_eq!(ev["num_failed"], 2);
    assert_eq!(ev["rot_threshold_deg"], rot);
    assert_eq!(ev["trans_threshold"], trans);
    // Recompute from the pair JSONs and the GT of the list.
    let (mut res, mut tes, mut succ_re, mut succ_te) = (vec![], vec![], vec![], vec![]);
    let mut flagged_by = serde_json::Map::new();
    for (k, (name, gt)) in rows[..3].iter().enumerate() {
        let record = read_json(&out.join(format!("{name}.json")));
        let est = matrix(&record["target_from_source"]);
        let (re, te) = errors(&est, gt);
        let p = &ev["pairs"][k];
        assert_eq!(
            p["reliability_codes"], record["reliability_codes"],
            "{name}"
        );
        for code in record["reliability_codes"].as_array().unwrap() {
            let side = if re < rot && te < trans {
                "right"
            } else {
                "wrong"
            };
            let t = flagged_by
                .entry(code.as_str().unwrap())
                .or_insert(serde_json::json!({"wrong": 0, "right": 0}));
            t[side] = (t[side].as_u64().unwrap() + 1).into();
        }
        assert_eq!(p["name"], name.as_str(), "{name}");
        assert!(
            (p["re_deg"].as_f64().unwrap() - re).abs() < 1e-9,
            "{name}: {p} vs {re}"
        );
        assert!(
            (p["te"].as_f64().unwrap() - te).abs() < 1e-12,
            "{name}: {p} vs {te}"
        );
        let ok = re < rot && te < trans;
        assert_eq!(p["success"], ok, "{name}: RE {re}, TE {te}");
        res.push(re);
        tes.push(te);
        if ok {
            succ_re.push(re);
            succ_te.push(te);
        }
    }
    assert_eq!(ev["flagged_by"], serde_json::Value::Object(flagged_by));
    for k in 3..5 {
        assert_eq!(ev["pairs"][k]["status"], "failed", "{}", ev["pairs"][k]);
        assert_eq!(ev["pairs"][k]["success"], false, "{}", ev["pairs"][k]);
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    assert_eq!(ev["num_success"], succ_re.len());
    assert!((ev["recall"].as_f64().unwrap() - succ_re.len() as f64 / 5.0).abs() < 1e-12);
    assert!((ev["re_all"].as_f64().unwrap() - mean(&res)).abs() < 1e-9);
    assert!((ev["te_all"].as_f64().unwrap() - mean(&tes)).abs() < 1e-12);
    if succ_re.is_empty() {
        assert!(ev["re"].is_null() && ev["te"].is_null());
    } else {
        assert!((ev["re"].as_f64().unwrap() - mean(&succ_re)).abs() < 1e-9);
        assert!((ev["te"].as_f64().unwrap() - mean(&succ_te)).abs() < 1e-12);
    }
    // The same figures from --gt with the pair list as the GT table.
    let o = pcam(&[
        "eval",
        s(&out),
        "--gt",
        s(&tsv),
        "--rot",
        "45",
        "--trans",
        "0.05",
        "--quiet",
    ]);
    assert_ok(&o);
    let ev2 = read_json(&out.join("eval.json"));
    assert_eq!(ev2["num_pairs"], 5);
    assert_eq!(ev2["re_all"], ev["re_all"]);
    assert_eq!(ev2["recall"], ev["recall"]);
}

#[test]
fn gt_log_batch_and_eval() {
    // Fragments: the demo scans as cloud_bin_0 (bun000) and cloud_bin_1 (bun045).
    let dir = tempfile::tempdir().unwrap();
    let frags = dir.path().join("fragments");
    fs::create_dir_all(&frags).unwrap();
    fs::copy(demo("bun000.ply"), frags.join("cloud_bin_0.ply")).unwrap();
    fs::copy(demo("bun045.ply"), frags.join("cloud_bin_1.ply")).unwrap();
    let gt_text = fs::read_to_string(demo("bun000_to_bun045_gt.txt")).unwrap();
    let t: Vec<f64> = gt_text
        .split_whitespace()
        .map(|x| x.parse().unwrap())
        .collect();
    let mut gt = [[0.0; 4]; 4];
    for k in 0..16 {
        gt[k / 4][k % 4] = t[k];
    }
    // P_1 ≈ T P_0: source fragment 0, target fragment 1. Fragment 7 does not exist.
    let rows = |m: &[[f64; 4]; 4]| {
        m.iter()
            .map(|r| {
                r.iter()
                    .map(|v| format!("{v:.9}"))
                    .collect::<Vec<_>>()
                    .join("\t")
            })
            .collect::<Vec<_>>()
            .join("\n")
    };
    let log = format!("1\t0\t2\n{}\n7\t0\t2\n{}\n", rows(&gt), rows(&gt));
    let log_path = dir.path().join("gt.log");
    fs::write(&log_path, log).unwrap();
    let out = dir.path().join("out");
    let o = pcam(&[
        "batch",
        s(&log_path),
        "--fragments",
        s(&frags),
        "--out-dir",
        s(&out),
        "--model",
        s(model()),
        "--num-points",
        "256",
        "--quiet",
    ]);
    assert_ok(&o);
    let summary = read_json(&out.join("summary.json"));
    assert_eq!(summary["num_pairs"], 2);
    assert_eq!(summary["num_ok"], 1);
    assert_eq!(summary["num_failed"], 1);
    let p = &summary["pairs"][0];
    assert_eq!(p["name"], "cloud_bin_0__cloud_bin_1");
    assert!(p["source"].as_str().unwrap().ends_with("cloud_bin_0.ply"));
    assert!(p["target"].as_str().unwrap().ends_with("cloud_bin_1.ply"));
    assert!(
        summary["pairs"][1]["error"]
            .as_str()
            .unwrap()
            .contains("cloud_bin_7.ply")
    );
    let rec = read_json(&out.join("cloud_bin_0__cloud_bin_1.json"));
    let rgt = matrix(&rec["gt"]);
    for i in 0..4 {
        for j in 0..4 {
            assert!((rgt[i][j] - gt[i][j]).abs() < 1e-9, "gt[{i}][{j}]");
        }
    }
    // eval from the records and from the gt.log agree.
    assert_ok(&pcam(&["eval", s(&out), "--quiet"]));
    let a = read_json(&out.join("eval.json"));
    assert_ok(&pcam(&["eval", s(&out), "--gt", s(&log_path), "--quiet"]));
    let b = read_json(&out.join("eval.json"));
    assert_eq!(a["num_pairs"], 2);
    assert_eq!(b["num_pairs"], 2);
    assert_eq!(a["num_failed"], 1);
    assert_eq!(a["re_all"], b["re_all"]);
    assert_eq!(a["te_all"], b["te_all"]);
    let (re, te) = errors(&matrix(&rec["target_from_source"]), &rgt);
    assert!((b["re_all"].as_f64().unwrap() - re).abs() < 1e-9);
    assert!((b["te_all"].as_f64().unwrap() - te).abs() < 1e-12);
    // A malformed gt.log is one clear error.
    fs::write(&log_path, "1 0 2\n1 0 0\n").unwrap();
    let o = pcam(&[
        "batch",
        s(&log_path),
        "--out-dir",
        s(&out),
        "--model",
        s(model()),
    ]);
    assert!(!o.status.success());
    let err = stderr(&o);
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(
        err.starts_with("error: ") && err.contains("gt.log"),
        "{err}"
    );
}

#[test]
fn eval_with_kitti_poses_on_a_hand_made_batch() {
    // A batch folder written by hand: frame 0 → frame 1 estimated, frame 1 → frame 2 failed.
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    fs::create_dir_all(&out).unwrap();
    let (c, s10) = (10f64.to_radians().cos(), 10f64.to_radians().sin());
    // Poses T_world_from_frame: frame 1 is 2 m ahead of frame 0 along x, rotated 10° about z.
    let poses = format!(
        "1 0 0 0 0 1 0 0 0 0 1 0\n{c} {} 0 2 {s10} {c} 0 0 0 0 1 0\n1 0 0 4 0 1 0 0 0 0 1 0\n",
        -s10
    );
    let poses_path = dir.path().join("poses.txt");
    fs::write(&poses_path, poses).unwrap();
    // GT target_from_source = inv(P1) P0 = [Rᵀ, −Rᵀ t]; the estimate is off by 0.1 in x.
    let gt = [
        [c, s10, 0.0, -2.0 * c],
        [-s10, c, 0.0, 2.0 * s10],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ];
    let mut est = gt;
    est[0][3] += 0.1;
    let rec = serde_json::json!({"name": "a", "source": "/k/000000.bin", "target": "/k/000001.bin", "target_from_source": est});
    fs::write(out.join("a.json"), rec.to_string()).unwrap();
    let summary = serde_json::json!({"pairs": [
        {"name": "a", "source": "/k/000000.bin", "target": "/k/000001.bin", "status": "ok", "json": "a.json", "time_s": 1.5},
        {"name": "b", "source": "/k/000001.bin", "target": "/k/000002.bin", "status": "failed", "error": "boom"},
    ]});
    fs::write(out.join("summary.json"), summary.to_string()).unwrap();
    let o = pcam(&[
        "eval",
        s(&out),
        "--gt",
        s(&poses_path),
        "--rot",
        "5",
        "--trans",
        "0.6",
    ]);
    assert_ok(&o);
    let ev = read_json(&out.join("eval.json"));
    assert_eq!(ev["num_pairs"], 2);
    assert_eq!(ev["num_success"], 1);
    assert_eq!(ev["num_failed"], 1);
    assert_eq!(ev["recall"], 0.5);
    assert!((ev["te_all"].as_f64().unwrap() - 0.1).abs() < 1e-9, "{ev}");
    assert!(ev["re_all"].as_f64().unwrap() < 1e-5);
    assert_eq!(ev["pairs"][1]["error"], "boom");
    // A strict translation threshold at exactly TE fails (strict <).
    assert_ok(&pcam(&[
        "eval",
        s(&out),
        "--gt",
        s(&poses_path),
        "--trans",
        "0.1",
        "--quiet",
    ]));
    let ev = read_json(&out.join("eval.json"));
    assert!(ev["num_success"] == 0 || ev["pairs"][0]["te"].as_f64().unwrap() < 0.1);
    // A pair list restricting the pairs: the estimate of (0, 1) has no GT when only (1, 2) is listed.
    let list = dir.path().join("pairs.txt");
    fs::write(&list, "1 2\n").unwrap();
    assert_ok(&pcam(&[
        "eval",
        s(&out),
        "--gt",
        s(&poses_path),
        "--kitti-pairs",
        s(&list),
        "--quiet",
    ]));
    let ev = read_json(&out.join("eval.json"));
    assert_eq!(ev["num_pairs"], 1);
    assert_eq!(ev["num_without_gt"], 1);
}

/// The command with no option at all, on the embedded model: its input convention, the rotation
/// search and ICP apply, and the record says what was applied, from where, and whether to trust it.
#[test]
fn no_options_run_the_real_scan_pipeline_and_record_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("T.json");
    let o = pcam(&[
        "register",
        s(&demo("bun000.ply")),
        s(&demo("bun045.ply")),
        "-o",
        s(&out),
        "--quiet",
    ]);
    assert_ok(&o);
    assert!(stderr(&o).is_empty(), "{}", stderr(&o));
    let v = read_json(&out);
    let gt: Vec<f64> = fs::read_to_string(demo("bun000_to_bun045_gt.txt"))
        .unwrap()
        .split_whitespace()
        .map(|x| x.parse().unwrap())
        .collect();
    let t = &v["target_from_source"];
    let te = ((0..3)
        .map(|i| (t[i][3].as_f64().unwrap() - gt[4 * i + 3]).powi(2))
        .sum::<f64>())
    .sqrt();
    assert!(te < 0.005, "TE {te}");
    assert_eq!(v["reliable"], true);
    assert_eq!(v["refinement"]["method"], "icp-plane");
    // hypotheses from the data: the descriptors' rotation alone ran
    assert_eq!(v["search"]["mode"], "data");
    assert_eq!(v["search"]["stopped_early"], false);
    assert_eq!(v["search"]["hypotheses"], 1);
    assert_eq!(v["search"]["hypothesis_labels"][0], "fpfh descriptors");
    assert_eq!(v["points"]["source"]["sampled"], 768);
    let applied = v["applied"].as_array().unwrap();
    let origin = |name: &str| {
        applied
            .iter()
            .find(|a| a["name"] == name)
            .map(|a| a["origin"].as_str().unwrap().to_string())
    };
    assert_eq!(origin("units").as_deref(), Some("model"));
    assert_eq!(origin("num_points").as_deref(), Some("model"));
    assert_eq!(origin("icp_distance").as_deref(), Some("data"));
    // the fitness distance follows the sampling density (millimetres on the bunny)
    assert!(v["fitness_distance"].as_f64().unwrap() < 0.01);
    // the sensors are not declared at the origins: the free space is not assessed
    assert_eq!(origin("sensors_at_origin").as_deref(), Some("default"));
    assert!(v["free_space_violation"].is_null());
    // nor is the reverse check asked for
    assert_eq!(origin("reverse_check").as_deref(), Some("default"));
    assert!(v["search"]["reverse_check"].is_null());
    // and nothing is passed over for the free space
    assert!(v["search"]["passed_over"].is_null());

    // the exact PCAM path is one flag set away, and says it was not assessed
    let o = pcam(&[
        "register",
        s(&demo("bun000.ply")),
        s(&demo("bun045.ply")),
        "--units",
        "metric",
        "--rotation-search",
        "none",
        "--refine",
        "none",
        "--num-points",
        "64",
        "-o",
        s(&out),
        "--quiet",
    ]);
    assert_ok(&o);
    let v = read_json(&out);
    assert!(v["search"].is_null() && v["reliable"].is_null());
    assert_eq!(origin_of(&v, "num_points"), "explicit");
}

/// `pcam register` on the demo pair with `extra` flags: its record.
fn register_demo(extra: &[&str]) -> Value {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("T.json");
    let (source, target) = (demo("bun000.ply"), demo("bun045.ply"));
    let mut args = vec!["register", s(&source), s(&target)];
    args.extend_from_slice(extra);
    args.extend_from_slice(&["-o", s(&out), "--quiet"]);
    let o = pcam(&args);
    assert_ok(&o);
    read_json(&out)
}

/// summary.json gives each pair's verdict as its record does (`reliable` and
/// `reliability_codes`), and a rerun that keeps the results keeps their verdicts and counts: the
/// demo pair (reliable) and the bunny onto a helix (nothing of it there: flagged), the default
/// model and pipeline.
#[test]
fn a_batch_summary_carries_each_verdict_and_a_rerun_keeps_it() {
    let dir = tempfile::tempdir().unwrap();
    let helix = dir.path().join("helix.xyz");
    let text: String = (0..6000)
        .map(|k| {
            let a = k as f64 * 0.01;
            format!("{} {} {}\n", 0.05 * a.cos(), 0.05 * a.sin(), 0.002 * a)
        })
        .collect();
    fs::write(&helix, text).unwrap();
    let tsv = dir.path().join("pairs.tsv");
    let bunny = demo("bun000.ply");
    fs::write(
        &tsv,
        format!(
            "name\tsource\ttarget\ndemo\t{}\t{}\nhelix\t{}\t{}\n",
            s(&bunny),
            s(&demo("bun045.ply")),
            s(&bunny),
            s(&helix)
        ),
    )
    .unwrap();
    let out = dir.path().join("out");
    let batch = || {
        let o = pcam(&["batch", s(&tsv), "--out-dir", s(&out), "--quiet"]);
        assert_ok(&o);
        read_json(&out.join("summary.json"))
    };
    let first = batch();
    assert_eq!(
        (&first["num_ok"], &first["num_unreliable"]),
        (&2.into(), &1.into())
    );
    for p in first["pairs"].as_array().unwrap() {
        let record = read_json(&out.join(p["json"].as_str().unwrap()));
        assert_eq!(p["reliable"], record["reliable"], "{p}");
        assert_eq!(p["reliability_codes"], record["reliability_codes"], "{p}");
    }
    assert_eq!(first["pairs"][0]["reliable"], true);
    assert_eq!(
        first["pairs"][0]["reliability_codes"],
        serde_json::json!([])
    );
    assert_eq!(first["pairs"][1]["reliable"], false);
    assert!(
        !first["pairs"][1]["reliability_codes"]
            .as_array()
            .unwrap()
            .is_empty()
    );

    let again = batch();
    assert_eq!(again["num_skipped"], 2);
    assert_eq!(again["num_unreliable"], 1);
    for (a, b) in again["pairs"]
        .as_array()
        .unwrap()
        .iter()
        .zip(first["pairs"].as_array().unwrap())
    {
        assert_eq!(a["skipped"], true, "{a}");
        assert_eq!(
            (&a["reliable"], &a["reliability_codes"]),
            (&b["reliable"], &b["reliability_codes"])
        );
    }
}

/// `--sensors-at-origin`: the record carries the free space's share, a fraction, and says the
/// setting was given.
#[test]
fn sensors_at_origin_assess_the_free_space() {
    let v = register_demo(&["--sensors-at-origin"]);
    let share = v["free_space_violation"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&share), "{share}");
    assert_eq!(origin_of(&v, "sensors_at_origin"), "explicit");
}

/// KITTI `.bin` scans are in their sensor's frame by the format's definition: with both clouds in
/// that format the free space is judged unless the user says otherwise. The real rotating-LiDAR
/// pair of `shared/data`, written as KITTI scans.
#[test]
fn kitti_scans_have_their_free_space_judged_by_default() {
    let Some(shared) = shared_data("the KITTI scans") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let lidar = shared.join("lidar_pair_koide");
    let bin = |name: &str| {
        let points = pcam_core::io::read_point_cloud(&lidar.join(format!("{name}.ply"))).unwrap();
        let mut bytes = Vec::with_capacity(points.len() * 16);
        for p in &points {
            for v in [p[0] as f32, p[1] as f32, p[2] as f32, 0.0] {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
        }
        let path = dir.path().join(format!("{name}.bin"));
        std::fs::write(&path, bytes).unwrap();
        path
    };
    let (source, target) = (bin("source"), bin("target"));
    let gt: Vec<f64> = std::fs::read_to_string(lidar.join("T_target_source.txt"))
        .unwrap()
        .split_whitespace()
        .map(|x| x.parse().unwrap())
        .collect();
    let gt: [[f64; 4]; 4] = std::array::from_fn(|r| std::array::from_fn(|c| gt[4 * r + c]));
    let run = |extra: &[&str]| {
        let out = dir.path().join("T.json");
        let mut args = vec!["register", s(&source), s(&target), "-o", s(&out), "--quiet"];
        args.extend_from_slice(extra);
        assert_ok(&pcam(&args));
        read_json(&out)
    };
    let v = run(&[]);
    let (re, te) = errors(&matrix(&v["target_from_source"]), &gt);
    assert!(re < 1.0 && te < 0.2, "RE {re}° TE {te}");
    assert_eq!(origin_of(&v, "sensors_at_origin"), "input-format");
    let share = v["free_space_violation"].as_f64().unwrap();
    assert!(share < MAX_FREE_SPACE_VIOLATION, "{share}");
    assert_eq!(v["reliable"], true, "{}", v["reliability_reasons"]);
    let v = run(&["--no-sensors-at-origin"]);
    assert_eq!(origin_of(&v, "sensors_at_origin"), "explicit");
    assert!(v["free_space_violation"].is_null());
}

/// `--reverse-check`: the demo pair registered the other way round lands on the inverse, so the
/// record's check is consistent, its pose is that inverse, and the verdict still passes.
#[test]
fn the_reverse_check_agrees_on_the_demo_pair() {
    let v = register_demo(&["--reverse-check"]);
    assert_eq!(origin_of(&v, "reverse_check"), "explicit");
    let check = &v["search"]["reverse_check"];
    assert_eq!(check["consistent"], true, "{check}");
    assert!(
        check["rotation_difference_deg"].as_f64().unwrap() < 0.5,
        "{check}"
    );
    assert_eq!(v["reliable"], true);
    assert!(v["timings_s"]["reverse check"].as_f64().unwrap() > 0.0);
    let m = |value: &Value| nalgebra::Matrix4::from_fn(|r, c| value[r][c].as_f64().unwrap());
    let round_trip = m(&check["source_from_target"]) * m(&v["target_from_source"]);
    assert!(
        (round_trip - nalgebra::Matrix4::identity()).abs().max() < 0.01,
        "{round_trip}"
    );
}

/// Two real BALM sweeps (`shared/data/train_real`) whose right pose has a rival within 5 %: with
/// no option the pose is flagged as ambiguous only; with `--reverse-check` the target registered
/// onto the source comes back to the pose's inverse, the ambiguity stands down, and the pose is
/// the same.
#[test]
fn the_reverse_check_settles_an_ambiguity_on_real_sweeps() {
    let Some(shared) = shared_data("the BALM sweeps") else {
        return;
    };
    let balm = shared.join("train_real/outdoor_lidar/balm_realworld");
    let dir = tempfile::tempdir().unwrap();
    let run = |extra: &[&str]| {
        let out = dir.path().join("T.json");
        let (source, target) = (balm.join("scan_156.ply"), balm.join("scan_076.ply"));
        let mut args = vec!["register", s(&source), s(&target), "-o", s(&out), "--quiet"];
        args.extend_from_slice(extra);
        assert_ok(&pcam(&args));
        read_json(&out)
    };
    let plain = run(&[]);
    assert_eq!(plain["reliable"], false);
    assert_eq!(plain["reliability_codes"], serde_json::json!(["ambiguous"]));
    assert!(plain["search"]["reverse_check"].is_null());
    let checked = run(&["--reverse-check"]);
    assert_eq!(
        checked["reliable"], true,
        "{}",
        checked["reliability_reasons"]
    );
    assert_eq!(checked["reliability_codes"], serde_json::json!([]));
    let check = &checked["search"]["reverse_check"];
    assert_eq!(check["consistent"], true, "{check}");
    assert_eq!(checked["target_from_source"], plain["target_from_source"]);
}

fn origin_of(v: &Value, name: &str) -> String {
    v["applied"]
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["name"] == name)
        .map(|a| a["origin"].as_str().unwrap().to_string())
        .unwrap_or_default()
}

/// `--precision bf16` (the embedded model): where the CPU has a bf16 kernel, the pose follows
/// f32's within 0.05° and the record says bf16 was applied; elsewhere an error naming the option.
#[test]
fn precision_bf16_runs_or_is_refused_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let run = |precision: &str, out: &Path| {
        pcam(&[
            "register",
            demo("bun000.ply").to_str().unwrap(),
            demo("bun045.ply").to_str().unwrap(),
            "--units",
            "metric",
            "--rotation-search",
            "none",
            "--num-points",
            "512",
            "--precision",
            precision,
            "-o",
            out.to_str().unwrap(),
            "--quiet",
        ])
    };
    let (f32_out, bf16_out) = (dir.path().join("f32.json"), dir.path().join("bf16.json"));
    assert_ok(&run("f32", &f32_out));
    let o = run("bf16", &bf16_out);
    if !pcam_core::gemm::bf16_available() {
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("precision") && err.contains("BF16"), "{err}");
        assert!(!bf16_out.exists());
        pcam_core::absent::absent(
            "bf16",
            "the refusal checked; the bf16 record needs a bf16 CPU",
        );
        return;
    }
    assert_ok(&o);
    let (a, b) = (read_json(&f32_out), read_json(&bf16_out));
    assert_eq!(origin_of(&b, "precision"), "explicit");
    let value = |v: &Value| {
        v["applied"]
            .as_array()
            .unwrap()
            .iter()
            .find(|x| x["name"] == "precision")
            .map(|x| x["value"].clone())
    };
    assert_eq!(value(&a), Some(Value::from("f32")));
    assert_eq!(value(&b), Some(Value::from("bf16")));
    let (ma, mb) = (
        matrix(&a["target_from_source"]),
        matrix(&b["target_from_source"]),
    );
    let ra = nalgebra::Matrix3::from_fn(|i, j| ma[i][j]);
    let rb = nalgebra::Matrix3::from_fn(|i, j| mb[i][j]);
    let cos = (((ra.transpose() * rb).trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
    assert!(
        cos.acos().to_degrees() < 0.05,
        "bf16 pose off f32 by {}°",
        cos.acos().to_degrees()
    );
    assert_ne!(a["confidence"], b["confidence"], "bf16 did not run");
}

/// Options that do nothing are each said once on stderr (an ICP distance without ICP, a
/// safeguard on the default pipeline), and the run still succeeds.
#[test]
fn each_unused_option_is_warned_once() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("t.json");
    let o = pcam(&[
        "register",
        demo("bun000.ply").to_str().unwrap(),
        demo("bun045.ply").to_str().unwrap(),
        "--num-points",
        "256",
        "--refine",
        "none",
        "--icp-distance",
        "0.1",
        "--safeguard",
        "930",
        "-o",
        out.to_str().unwrap(),
    ]);
    assert_ok(&o);
    let err = stderr(&o);
    let count = |what: &str| {
        err.lines()
            .filter(|l| l.starts_with("warning: ") && l.to_lowercase().contains(what))
            .count()
    };
    assert_eq!(
        count("icp-distance has no effect") + count("icp distance has no effect"),
        1,
        "{err}"
    );
    assert_eq!(count("safeguard has no effect"), 1, "{err}");
}

/// pcam's own kernels at each instruction set the CPU has (`PCAM_SIMD` caps the level) give the
/// same network output: the pose and the confidences of one pass of the bundled model agree to
/// float rounding, and the record names the level that ran.
#[test]
fn kernels_at_every_level_give_the_same_pass() {
    let dir = tempfile::tempdir().unwrap();
    let run = |level: &str| -> Value {
        let out = dir.path().join(format!("{level}.json"));
        let o = Command::new(BIN)
            .args([
                "register",
                s(&demo("bun000.ply")),
                s(&demo("bun045.ply")),
                "--num-points",
                "512",
                "--rotation-search",
                "none",
                "--refine",
                "none",
                "-o",
                s(&out),
            ])
            .env_remove("PCAM_MODEL")
            .env_remove("PCAM_NO_SIMD")
            .env("PCAM_SIMD", level)
            .output()
            .expect("run pcam");
        assert_ok(&o);
        read_json(&out)
    };
    let best = run("avx512");
    let kernels = |v: &Value| v["options"]["kernels"].as_str().unwrap().to_string();
    if std::env::var_os("PCAM_SIMD").is_none() && std::env::var_os("PCAM_NO_SIMD").is_none() {
        assert_eq!(kernels(&best), pcam_core::kernel_level());
    }
    let m0 = matrix(&best["target_from_source"]);
    let r0 = Matrix3::from_fn(|i, j| m0[i][j]);
    for level in ["avx2", "generic"] {
        let v = run(level);
        if level == "generic" || kernels(&best) != "generic" {
            assert_eq!(kernels(&v), level, "PCAM_SIMD={level}");
        }
        let m = matrix(&v["target_from_source"]);
        let r = Matrix3::from_fn(|i, j| m[i][j]);
        let angle = ((((r0.transpose() * r).trace() - 1.0) / 2.0).clamp(-1.0, 1.0))
            .acos()
            .to_degrees();
        let shift = (0..3)
            .map(|i| (m[i][3] - m0[i][3]).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(
            angle < 1e-3 && shift < 1e-5,
            "{level}: {angle}° and {shift} from the best level"
        );
        let mean = |v: &Value| v["confidence"]["mean_raw"].as_f64().unwrap();
        assert!(
            (mean(&v) - mean(&best)).abs() < 1e-5,
            "{level}: confidences differ"
        );
    }
}
