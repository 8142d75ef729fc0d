//! The registration record's layout (`pcam_core::record`, `RECORD_VERSION`) against the committed
//! example `tests/data/record-v3.json`: the same keys at every level and the same JSON types.
//! The record comes from a real registration (the bundled model on the demo pair, the default
//! pipeline: rotation search and reliability verdict included, with the reverse check so that the
//! example shows its layout). After a deliberate change of the
//! layout, raise `RECORD_VERSION` and regenerate the example with `PCAM_WRITE_RECORD_EXAMPLE=1`.

use pcam_core::record::{ModelRecord, RECORD_VERSION, Record, RecordContext};
use pcam_core::{Model, PipelineSettings};
use serde_json::Value;

fn example_path() -> std::path::PathBuf {
    pcam_suite::repo_root().join(format!("tests/data/record-v{RECORD_VERSION}.json"))
}

fn record() -> (Value, String) {
    let root = pcam_suite::repo_root();
    let model = Model::load(&root.join("models/pcam-default.safetensors")).unwrap();
    let demo = root.join("data/demo");
    let s = pcam_core::io::read_point_cloud(&demo.join("bun000.ply")).unwrap();
    let t = pcam_core::io::read_point_cloud(&demo.join("bun045.ply")).unwrap();
    let settings = PipelineSettings {
        reverse_check: Some(true),
        ..PipelineSettings::default()
    };
    let conv = model.convention().unwrap();
    let resolved = settings.resolve(conv.as_ref(), &s, &t, "--icp-distance");
    let r = model.register(&s, &t, &resolved.options).unwrap();
    let record = Record::new(
        RecordContext {
            name: Some("bun000-bun045"),
            source: Some("bun000.ply".into()),
            target: Some("bun045.ply".into()),
            gt: Some([
                [1.0, 0.0, 0.0, 0.0],
                [0.0, 1.0, 0.0, 0.0],
                [0.0, 0.0, 1.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
            ]),
            model: ModelRecord {
                name: model.name.clone(),
                sha256: "0".repeat(64),
                origin: "models/pcam-default.safetensors".into(),
            },
            settings: &settings,
            threads: 2,
            timings: r.timings.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
        },
        &resolved,
        &r,
    );
    let text = record.to_json();
    (serde_json::from_str(&text).unwrap(), text)
}

fn kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "bool",
        Value::Number(_) => "number",
        Value::String(_) => "string",
        Value::Array(_) => "array",
        Value::Object(_) => "object",
    }
}

/// Differences of layout between `a` (built) and `b` (the example) under `path`. Free-form maps
/// (`timings_s`) are compared as maps of numbers; arrays by their first element.
fn compare(a: &Value, b: &Value, path: &str, out: &mut Vec<String>) {
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            if path == "timings_s" {
                if !x.values().chain(y.values()).all(Value::is_number) {
                    out.push(format!("{path}: timings are numbers"));
                }
                return;
            }
            let kx: Vec<&String> = x.keys().collect();
            let ky: Vec<&String> = y.keys().collect();
            if kx != ky {
                out.push(format!("{path}: keys {kx:?}, the example has {ky:?}"));
                return;
            }
            for (k, v) in x {
                let p = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                compare(v, &y[k], &p, out);
            }
        }
        (Value::Array(x), Value::Array(y)) => {
            if let (Some(p), Some(q)) = (x.first(), y.first()) {
                compare(p, q, &format!("{path}[0]"), out);
            }
        }
        // A value the example has as null may be set here (options the demo leaves unset), but
        // never the other way round for what the example shows set.
        (_, Value::Null) => {}
        _ if kind(a) != kind(b) => out.push(format!(
            "{path}: {} here, {} in the example",
            kind(a),
            kind(b)
        )),
        _ => {}
    }
}

#[test]
fn the_record_has_the_layout_of_its_committed_example() {
    let (built, text) = record();
    assert_eq!(built["record_version"], RECORD_VERSION);
    let path = example_path();
    if std::env::var_os("PCAM_WRITE_RECORD_EXAMPLE").is_some() {
        std::fs::write(&path, text).unwrap();
    }
    let example: Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap_or_else(|e| {
            panic!(
                "{}: {e} (regenerate with PCAM_WRITE_RECORD_EXAMPLE=1)",
                path.display()
            )
        }))
        .unwrap();
    let mut problems = Vec::new();
    compare(&built, &example, "", &mut problems);
    assert!(
        problems.is_empty(),
        "the record's layout changed (raise RECORD_VERSION if on purpose):\n{}",
        problems.join("\n")
    );
    // The example shows the parts a reader relies on.
    for key in [
        "search",
        "reliable",
        "applied",
        "target_from_source",
        "gt",
        "name",
    ] {
        assert!(!example[key].is_null(), "{key} is shown in the example");
    }
}
