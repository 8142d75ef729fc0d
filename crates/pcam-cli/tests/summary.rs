//! `pcam register --format`: the short summary a terminal gets, and the JSON record that pipes
//! and `-o` get. Tests run the binary with stdout piped, so `auto` gives the record here.

use std::fs;
use std::path::Path;
use std::process::{Command, Output};

use serde_json::Value;

mod common;
use common::{BIN, demo, s, stderr};

fn pcam(args: &[&str]) -> Output {
    Command::new(BIN)
        .args(args)
        .env_remove("PCAM_MODEL")
        .output()
        .expect("run pcam")
}

fn register(model: &Path, extra: &[&str]) -> Output {
    let (source, target) = (demo("bun000.ply"), demo("bun045.ply"));
    let mut args = vec![
        "register",
        s(&source),
        s(&target),
        "--model",
        s(model),
        "--num-points",
        "256",
    ];
    args.extend_from_slice(extra);
    let o = pcam(&args);
    assert!(o.status.success(), "pcam failed: {}", stderr(&o));
    o
}

fn stdout(o: &Output) -> String {
    String::from_utf8(o.stdout.clone()).expect("UTF-8 on stdout")
}

fn json(text: &str) -> Value {
    serde_json::from_str(text).unwrap_or_else(|e| panic!("not JSON ({e}): {text}"))
}

/// The numbers of the summary's four matrix lines.
fn summary_matrix(text: &str) -> [[f64; 4]; 4] {
    let lines: Vec<&str> = text.lines().collect();
    let at = lines
        .iter()
        .position(|l| l.starts_with("target_from_source"))
        .unwrap_or_else(|| panic!("no matrix in {text}"));
    let mut m = [[0.0; 4]; 4];
    for (i, row) in m.iter_mut().enumerate() {
        let v: Vec<f64> = lines[at + 1 + i]
            .split_whitespace()
            .map(|x| x.parse().unwrap())
            .collect();
        assert_eq!(v.len(), 4, "{text}");
        row.copy_from_slice(&v);
    }
    m
}

#[test]
fn summary_format_prints_the_matrix_fitness_verdict_and_time() {
    let model = common::synthetic_model(1234);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("T.json");
    let o = register(&model, &["--format", "summary", "-o", s(&out)]);
    let text = stdout(&o);
    assert!(serde_json::from_str::<Value>(&text).is_err(), "{text}");
    assert!(text.lines().count() <= 14, "a short summary: {text}");
    // -o still gets the full record, and the summary shows its matrix to six decimals.
    let record = json(&fs::read_to_string(&out).unwrap());
    let m = summary_matrix(&text);
    for (i, row) in m.iter().enumerate() {
        for (j, v) in row.iter().enumerate() {
            let full = record["target_from_source"][i][j].as_f64().unwrap();
            assert!((v - full).abs() <= 5e-7, "[{i}][{j}] {v} against {full}");
        }
    }
    let fitness = record["fitness"].as_f64().unwrap();
    assert!(
        text.contains(&format!("fitness {fitness:.3} within ")),
        "{text}"
    );
    // A model without an input convention runs the exact path: no verdict.
    assert!(record["reliable"].is_null());
    assert!(text.contains("verdict: not assessed"), "{text}");
    assert!(
        text.lines()
            .any(|l| l.starts_with("time ") && l.ends_with(" s")),
        "{text}"
    );
    assert!(
        text.contains(&format!("full record: {}", out.display())),
        "{text}"
    );

    // Without -o, the summary says how to get the record.
    let o = register(&model, &["--format", "summary"]);
    assert!(stdout(&o).contains("--format json"), "{}", stdout(&o));
}

#[test]
fn json_format_and_piped_auto_print_the_record() {
    let model = common::synthetic_model(1234);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("T.json");
    let o = register(&model, &["--format", "json", "-o", s(&out)]);
    let printed = json(&stdout(&o));
    assert_eq!(printed, json(&fs::read_to_string(&out).unwrap()));
    assert!(printed["target_from_source"].is_array());
    assert!(printed["timings_s"]["total"].as_f64().unwrap() > 0.0);
    // The default (auto) with stdout piped: the record, as scripts read it.
    let o = register(&model, &[]);
    let piped = json(&stdout(&o));
    for key in ["target_from_source", "fitness", "reliable", "timings_s"] {
        assert!(piped.get(key).is_some(), "missing {key}");
    }
    // txt is unchanged: the matrix alone, on stdout and in -o.
    let txt = dir.path().join("T.txt");
    let o = register(&model, &["--format", "txt", "-o", s(&txt)]);
    assert_eq!(stdout(&o), fs::read_to_string(&txt).unwrap());
    assert_eq!(stdout(&o).lines().count(), 4);
}

/// The demo pair on the bundled model (the real pipeline), its summary on stdout and its record
/// in `out`.
fn default_summary(out: &Path, extra: &[&str]) -> (String, Value) {
    let (source, target) = (demo("bun000.ply"), demo("bun045.ply"));
    let mut args = vec![
        "register",
        s(&source),
        s(&target),
        "--format",
        "summary",
        "-o",
        s(out),
    ];
    args.extend_from_slice(extra);
    let o = pcam(&args);
    assert!(o.status.success(), "pcam failed: {}", stderr(&o));
    (stdout(&o), json(&fs::read_to_string(out).unwrap()))
}

/// The real pipeline on the bundled model gives a verdict, which the summary prints.
#[test]
fn summary_of_the_default_pipeline_has_a_verdict() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("T.json");
    let (text, _) = default_summary(&out, &[]);
    assert!(
        text.contains("verdict: reliable") || text.contains("verdict: UNRELIABLE"),
        "{text}"
    );
    // Without the sensors declared the verdict went without its free-space test, and says so.
    assert!(
        text.contains("free space: not judged (--sensors-at-origin"),
        "{text}"
    );
    let m = summary_matrix(&text);
    assert_eq!(m[3], [0.0, 0.0, 0.0, 1.0]);
    // With them, it gives the share the test measured, as the record holds it.
    let (text, record) = default_summary(&out, &["--sensors-at-origin"]);
    let share = record["free_space_violation"]
        .as_f64()
        .expect("the free-space share in the record");
    let line = format!(
        "free space: {:.1} % of the judged points in the other sensor's free space",
        100.0 * share
    );
    assert!(text.contains(&line), "{line} in {text}");
    assert!(!text.contains("other way round"), "{text}");
    // The reverse check, when asked for, says whether the other way round agrees.
    let (text, record) = default_summary(&out, &["--reverse-check"]);
    let check = &record["search"]["reverse_check"];
    assert_eq!(check["consistent"], true, "{check}");
    let line = format!(
        "other way round: agrees ({:.2}°,",
        check["rotation_difference_deg"].as_f64().unwrap()
    );
    assert!(text.contains(&line), "{line} in {text}");
}
