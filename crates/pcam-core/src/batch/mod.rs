//! The rules of a batch folder, defined once for every runner that writes one: the layout of
//! `summary.json` and of its per-pair entries, the settings record it carries, how its counts are
//! made, and when an earlier `<name>.json` may be kept on a rerun.
//!
//! A runner plans its batch with a [`plan::Plan`] (one entry per pair, the pairs to run, how a
//! finished pair is recorded) and writes [`plan::Plan::summary`] whole after every finished
//! pair. How the pairs are run, and how the text is written (and where), is the runner's business.

use std::path::Path;

use serde::de::{MapAccess, Visitor};
use serde::ser::SerializeMap;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use serde_json::Value;

use crate::options::{PipelineSettings, Preset};
use crate::record::{ModelRecord, Record};

/// The batch plan ([`plan::Plan`]): its own module, which uses this one's rules.
pub mod plan;

/// The summary's file name in the output folder.
pub const SUMMARY_FILE: &str = "summary.json";

/// The `status` of an entry: registered (now, or by an earlier run and kept).
pub const OK: &str = "ok";
/// The `status` of an entry: the registration failed (see its `error`).
pub const FAILED: &str = "failed";
/// The `status` of an entry: not attempted yet (the batch is running, or was interrupted).
pub const PENDING: &str = "pending";

/// The file of a pair's result in the output folder.
pub fn result_file_name(pair_name: &str) -> String {
    format!("{pair_name}.json")
}

/// One pair in summary.json.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Entry {
    /// The pair's name (unique and file-safe; its result is `DIR/<name>.json`).
    pub name: String,
    /// The source cloud's path.
    pub source: String,
    /// The target cloud's path.
    pub target: String,
    /// [`OK`], [`FAILED`] or [`PENDING`].
    pub status: String,
    /// The result was already in `DIR/<name>.json` from an earlier run and was kept.
    #[serde(default)]
    pub skipped: bool,
    /// Why the pair failed (failed pairs only), one line.
    #[serde(default)]
    pub error: Option<String>,
    /// Seconds of this pair's registration (the earlier run's, when skipped).
    #[serde(default)]
    pub time_s: Option<f64>,
    /// The pair's JSON file, relative to DIR (ok pairs only).
    #[serde(default)]
    pub json: Option<String>,
    /// The pair's ground truth from the pair list (row-major target_from_source), if any.
    #[serde(default)]
    pub gt: Option<[[f64; 4]; 4]>,
    /// The registration's reliability verdict (ok pairs; `null`: not assessed).
    #[serde(default)]
    pub reliable: Option<bool>,
    /// The codes of the verdict's reasons, as the pair's record gives them
    /// (`reliability_codes`: empty for a reliable pose or one not assessed; `null` for a failed
    /// or pending pair, and for a kept result whose record has none).
    #[serde(default)]
    pub reliability_codes: Option<Vec<String>>,
}

/// A registered pair's reliability verdict as summary.json gives it: `reliable` (`None`: not
/// assessed) and the codes of its reasons (`None`: not recorded).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Verdict {
    /// The record's `reliable`.
    pub reliable: Option<bool>,
    /// The record's `reliability_codes`.
    pub codes: Option<Vec<String>>,
}

impl Verdict {
    /// The verdict of a pair's `record`.
    pub fn of(record: &Record) -> Self {
        Verdict {
            reliable: record.reliable,
            codes: Some(
                record
                    .reliability_codes
                    .iter()
                    .map(|c| c.name().to_string())
                    .collect(),
            ),
        }
    }

    /// The verdict a pair's JSON `record` holds (as written: [`Verdict::of`] of the record).
    pub fn of_record(record: &Value) -> Self {
        let reliable = record.get("reliable").and_then(Value::as_bool);
        let codes = record
            .get("reliability_codes")
            .and_then(Value::as_array)
            .and_then(|codes| {
                codes
                    .iter()
                    .map(|c| c.as_str().map(str::to_string))
                    .collect()
            });
        Verdict { reliable, codes }
    }
}

impl Entry {
    /// A pair not attempted yet.
    pub fn pending(name: &str, source: &str, target: &str, gt: Option<[[f64; 4]; 4]>) -> Self {
        Entry {
            name: name.to_string(),
            source: source.to_string(),
            target: target.to_string(),
            status: PENDING.into(),
            skipped: false,
            error: None,
            time_s: None,
            json: None,
            gt,
            reliable: None,
            reliability_codes: None,
        }
    }
}

/// The keys of an [`Entry`] in summary.json, in their order (a runner's own fields take others).
pub const ENTRY_FIELDS: [&str; 11] = [
    "name",
    "source",
    "target",
    "status",
    "skipped",
    "error",
    "time_s",
    "json",
    "gt",
    "reliable",
    "reliability_codes",
];

impl AsRef<Entry> for Entry {
    fn as_ref(&self) -> &Entry {
        self
    }
}

/// A JSON object whose keys keep the order they were given in (serde_json's own map sorts them).
/// The values are plain JSON values: an object among them is written in key order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Fields(pub Vec<(String, Value)>);

impl Serialize for Fields {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

impl<'de> Deserialize<'de> for Fields {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Ordered;
        impl<'de> Visitor<'de> for Ordered {
            type Value = Fields;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("a JSON object")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Fields, A::Error> {
                let mut out = Vec::with_capacity(map.size_hint().unwrap_or(0));
                while let Some(entry) = map.next_entry::<String, Value>()? {
                    out.push(entry);
                }
                Ok(Fields(out))
            }
        }
        d.deserialize_map(Ordered)
    }
}

impl Fields {
    /// Sets `key` to `value`: in its place when it is there, else after the others.
    pub fn set(&mut self, key: &str, value: Value) {
        match self.0.iter_mut().find(|(k, _)| k == key) {
            Some((_, v)) => *v = value,
            None => self.0.push((key.to_string(), value)),
        }
    }
}

/// An entry with the fields a runner records besides the common ones (how often the pair was
/// attempted, where it ran, ...): written after them, in their order.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct ExtendedEntry {
    /// The common fields.
    #[serde(flatten)]
    pub entry: Entry,
    /// The runner's own fields.
    #[serde(flatten)]
    pub extra: Fields,
}

impl AsRef<Entry> for ExtendedEntry {
    fn as_ref(&self) -> &Entry {
        &self.entry
    }
}

/// The `settings` of summary.json: the options the batch ran with (`null`: not given, the
/// model's or the data's value was used), in key order.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct SettingsRecord {
    /// `center`: each cloud centred on its mean first.
    pub center: Option<bool>,
    /// The released configuration the options started from.
    pub config: Option<String>,
    /// Absent when not given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fine: Option<bool>,
    /// `fitness_distance`: the distance of the reported fitness.
    pub fitness_distance: Option<f64>,
    /// `icp_distance`: ICP's maximum correspondence distance.
    pub icp_distance: Option<f64>,
    /// `map`: `soft` or `sparse`.
    pub map: Option<String>,
    /// `max_points`: the largest cloud accepted.
    pub max_points: usize,
    /// `num_points`: the sample size after voxelisation.
    pub num_points: Option<usize>,
    /// Absent when not given (summaries written before the option existed have none).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub precision: Option<String>,
    /// `refine`: `none`, `icp`, `icp-plane` or `opt`.
    pub refine: Option<String>,
    /// `reverse_check`: the pair registered the other way round too. Absent when not given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reverse_check: Option<bool>,
    /// `rotation_search`: `none`, `yaw`, `full`, `data`, `data-then-full` or `auto`.
    pub rotation_search: Option<String>,
    /// `safeguard`: the confidence mass below which RANSAC takes over.
    pub safeguard: Option<f64>,
    /// `sensors_at_origin`: each cloud's sensor at its origin. Absent when not given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sensors_at_origin: Option<bool>,
    /// `seed`: of the sampling and of RANSAC.
    pub seed: u64,
    /// `threshold`: the confidence threshold φ.
    pub threshold: Option<f64>,
    /// `top_n`: the most confident matches kept.
    pub top_n: Option<usize>,
    /// `units`: `scale-free` or `metric`.
    pub units: Option<String>,
    /// `voxel`: the voxel size.
    pub voxel: Option<f64>,
}

impl SettingsRecord {
    /// The record of validated settings; `config` is the name of their preset.
    pub fn new(s: &PipelineSettings) -> Self {
        SettingsRecord {
            center: s.center,
            config: s.preset.map(|p| Preset::name(p).to_string()),
            fine: s.fine,
            fitness_distance: s.fitness_distance,
            icp_distance: s.icp_distance,
            map: s.map.map(|m| m.to_string()),
            max_points: s.max_points,
            num_points: s.num_points,
            precision: s.precision.map(|p| p.name().to_string()),
            refine: s.refine.map(|r| r.name().to_string()),
            reverse_check: s.reverse_check,
            rotation_search: s.rotation_search.map(|r| r.name().to_string()),
            safeguard: s.safeguard.flatten(),
            sensors_at_origin: s.sensors_at_origin,
            seed: s.seed,
            threshold: s.threshold.flatten(),
            top_n: s.top_n,
            units: s.units.map(|u| u.name().to_string()),
            voxel: s.voxel.flatten(),
        }
    }
}

/// What summary.json says of a batch besides its entries and its progress.
#[derive(Clone, Debug)]
pub struct BatchInfo {
    /// The pair list, as given.
    pub pairs_file: String,
    /// The output folder, as given.
    pub out_dir: String,
    /// Pairs registered at once.
    pub jobs: usize,
    /// Threads of each registration.
    pub threads_per_job: usize,
    /// The model every pair ran with.
    pub model: ModelRecord,
    /// The options every pair ran with.
    pub settings: SettingsRecord,
    /// How the pairs are run, as the runner describes it (`None`: no `executor` key).
    pub executor: Option<Fields>,
}

/// summary.json: the batch, its counts and every pair, in the order of the pair list.
#[derive(Serialize, Debug)]
pub struct Summary<'a, E> {
    /// pcam's version.
    pub version: &'static str,
    /// The pair list, as given.
    pub pairs_file: &'a str,
    /// The output folder, as given.
    pub out_dir: &'a str,
    /// Every pair has been attempted.
    pub complete: bool,
    /// Pairs in the list.
    pub num_pairs: usize,
    /// Pairs registered (now or kept from an earlier run).
    pub num_ok: usize,
    /// Pairs that failed.
    pub num_failed: usize,
    /// Pairs not attempted yet.
    pub num_pending: usize,
    /// Ok pairs kept from an earlier run.
    pub num_skipped: usize,
    /// Ok pairs whose registration was flagged unreliable.
    pub num_unreliable: usize,
    /// Pairs registered at once.
    pub jobs: usize,
    /// Threads of each registration.
    pub threads_per_job: usize,
    /// Seconds since the batch started.
    pub elapsed_s: f64,
    /// The model every pair ran with.
    pub model: &'a ModelRecord,
    /// The options every pair ran with.
    pub settings: &'a SettingsRecord,
    /// How the pairs are run, as the runner describes it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub executor: Option<&'a Fields>,
    /// Every pair, in the order of the pair list.
    pub pairs: &'a [E],
}

/// The counts of a batch's entries, as summary.json gives them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counts {
    /// Pairs in the list.
    pub pairs: usize,
    /// Pairs registered (now or kept from an earlier run).
    pub ok: usize,
    /// Pairs that failed.
    pub failed: usize,
    /// Pairs not attempted yet.
    pub pending: usize,
    /// Ok pairs kept from an earlier run.
    pub skipped: usize,
    /// Ok pairs whose registration was flagged unreliable.
    pub unreliable: usize,
}

impl Counts {
    /// The counts of `entries`.
    pub fn of<E: AsRef<Entry>>(entries: &[E]) -> Self {
        let count =
            |keep: &dyn Fn(&Entry) -> bool| entries.iter().filter(|e| keep(e.as_ref())).count();
        Counts {
            pairs: entries.len(),
            ok: count(&|e| e.status == OK),
            failed: count(&|e| e.status == FAILED),
            pending: count(&|e| e.status == PENDING),
            skipped: count(&|e| e.skipped),
            unreliable: count(&|e| e.status == OK && e.reliable == Some(false)),
        }
    }
}

impl<'a, E: AsRef<Entry>> Summary<'a, E> {
    /// The summary of `entries` (counted here: [`Counts::of`]), `elapsed_s` after the batch
    /// started.
    pub fn new(info: &'a BatchInfo, entries: &'a [E], complete: bool, elapsed_s: f64) -> Self {
        let c = Counts::of(entries);
        Summary {
            version: env!("CARGO_PKG_VERSION"),
            pairs_file: &info.pairs_file,
            out_dir: &info.out_dir,
            complete,
            num_pairs: c.pairs,
            num_ok: c.ok,
            num_failed: c.failed,
            num_pending: c.pending,
            num_skipped: c.skipped,
            num_unreliable: c.unreliable,
            jobs: info.jobs,
            threads_per_job: info.threads_per_job,
            elapsed_s,
            model: &info.model,
            settings: &info.settings,
            executor: info.executor.as_ref(),
            pairs: entries,
        }
    }
}

/// An earlier result a rerun keeps: its total time and its verdict.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct KeptResult {
    /// `timings_s.total`, 0 when absent.
    pub time_s: f64,
    /// Its `reliable` and `reliability_codes`.
    pub verdict: Verdict,
}

/// An earlier result of the pair `source` → `target`, when `record` is one a rerun may keep: it
/// holds a finite 4×4 `target_from_source` and names the same clouds.
pub fn kept_result(record: &Value, source: &str, target: &str) -> Option<KeptResult> {
    let m = record.get("target_from_source")?.as_array()?;
    let finite_row = |r: &Value| {
        r.as_array().is_some_and(|r| {
            r.len() == 4 && r.iter().all(|x| x.as_f64().is_some_and(f64::is_finite))
        })
    };
    if m.len() != 4 || !m.iter().all(finite_row) {
        return None;
    }
    if record.get("source")?.as_str()? != source || record.get("target")?.as_str()? != target {
        return None;
    }
    Some(KeptResult {
        time_s: record
            .get("timings_s")
            .and_then(|t| t.get("total"))
            .and_then(Value::as_f64)
            .unwrap_or(0.0),
        verdict: Verdict::of_record(record),
    })
}

/// [`kept_result`] of the JSON file at `path`; `None` when it cannot be read or parsed.
pub fn existing_result(path: &Path, source: &str, target: &str) -> Option<KeptResult> {
    let text = std::fs::read_to_string(path).ok()?;
    kept_result(&serde_json::from_str(&text).ok()?, source, target)
}

/// Removes the temporary files that an earlier batch killed while writing left in `out_dir`
/// (`.<name>.json.<…>.tmp` of the pairs named, and `.summary.json.<…>.tmp`, as
/// [`crate::io::atomic`] names them): they were never renamed into place, so no result is lost.
/// One batch at a time per folder. Every batch runner calls this before it starts.
pub fn remove_stale_temporaries<'a>(out_dir: &Path, pair_names: impl IntoIterator<Item = &'a str>) {
    let Ok(dir) = std::fs::read_dir(out_dir) else {
        return;
    };
    let prefixes: Vec<String> = pair_names
        .into_iter()
        .map(|name| format!(".{}.", result_file_name(name)))
        .chain([format!(".{SUMMARY_FILE}.")])
        .collect();
    for entry in dir.flatten() {
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if name.ends_with(".tmp")
            && prefixes.iter().any(|p| name.starts_with(p.as_str()))
            && entry.file_type().is_ok_and(|t| t.is_file())
        {
            let _ = std::fs::remove_file(entry.path());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    pub(super) fn info(executor: Option<Fields>) -> BatchInfo {
        BatchInfo {
            pairs_file: "pairs.tsv".into(),
            out_dir: "out".into(),
            jobs: 2,
            threads_per_job: 3,
            model: ModelRecord {
                name: "m".into(),
                sha256: "00".into(),
                origin: "embedded".into(),
            },
            settings: SettingsRecord::new(&PipelineSettings::default()),
            executor,
        }
    }

    fn entries() -> Vec<Entry> {
        let mut v: Vec<Entry> = ["a", "b", "c", "d"]
            .iter()
            .map(|n| Entry::pending(n, &format!("{n}.ply"), "t.ply", None))
            .collect();
        v[0].status = OK.into();
        v[0].skipped = true;
        v[1].status = OK.into();
        v[1].reliable = Some(false);
        v[2].status = FAILED.into();
        v[2].error = Some("boom".into());
        v
    }

    #[test]
    fn summary_counts_and_layout() {
        let info = info(None);
        let e = entries();
        let s = Summary::new(&info, &e, false, 1.5);
        assert_eq!(
            (s.num_pairs, s.num_ok, s.num_failed, s.num_pending),
            (4, 2, 1, 1)
        );
        assert_eq!((s.num_skipped, s.num_unreliable), (1, 1));
        let text = serde_json::to_string(&s).unwrap();
        let keys = [
            "version",
            "pairs_file",
            "out_dir",
            "complete",
            "num_pairs",
            "num_ok",
            "num_failed",
            "num_pending",
            "num_skipped",
            "num_unreliable",
            "jobs",
            "threads_per_job",
            "elapsed_s",
            "model",
            "settings",
            "pairs",
        ];
        let at: Vec<usize> = keys
            .iter()
            .map(|k| text.find(&format!("\"{k}\":")).unwrap())
            .collect();
        assert!(at.windows(2).all(|w| w[0] < w[1]), "{text}");
        assert!(!text.contains("executor"));
        let back: Vec<Entry> =
            serde_json::from_value(serde_json::from_str::<Value>(&text).unwrap()["pairs"].clone())
                .unwrap();
        assert_eq!(back, e);
    }

    #[test]
    fn entry_fields_are_the_keys_of_an_entry() {
        let v = serde_json::to_value(Entry::pending("a", "s", "t", None)).unwrap();
        let text = serde_json::to_string(&Entry::pending("a", "s", "t", None)).unwrap();
        let mut keys: Vec<&String> = v.as_object().unwrap().keys().collect();
        keys.sort_by_key(|k| text.find(&format!("\"{k}\":")).unwrap());
        assert_eq!(keys, ENTRY_FIELDS);
    }

    #[test]
    fn fields_set_in_place_or_after() {
        let mut f = Fields::default();
        f.set("a", json!(1));
        f.set("b", json!(2));
        f.set("a", json!(3));
        assert_eq!(
            f,
            Fields(vec![("a".into(), json!(3)), ("b".into(), json!(2))])
        );
    }

    #[test]
    fn settings_record_is_in_key_order() {
        let s = PipelineSettings {
            preset: Some(Preset::ALL[0]),
            threshold: Some(None),
            voxel: Some(Some(0.05)),
            ..PipelineSettings::default()
        };
        let text = serde_json::to_string(&SettingsRecord::new(&s)).unwrap();
        let v: Value = serde_json::from_str(&text).unwrap();
        let keys: Vec<&String> = v.as_object().unwrap().keys().collect();
        // serde_json's map is sorted: the text's order is the same.
        let mut in_text: Vec<(usize, &String)> = keys
            .iter()
            .map(|k| (text.find(&format!("\"{k}\":")).unwrap(), *k))
            .collect();
        in_text.sort();
        assert_eq!(in_text.into_iter().map(|x| x.1).collect::<Vec<_>>(), keys);
        assert_eq!(v["config"], Preset::ALL[0].name());
        assert_eq!(v["threshold"], Value::Null);
        assert_eq!(v["voxel"], 0.05);
        assert_eq!(v["seed"], 0);
        // The verdict's options: absent when not given, as given otherwise.
        assert!(v.get("sensors_at_origin").is_none() && v.get("reverse_check").is_none());
        let judged = PipelineSettings {
            sensors_at_origin: Some(true),
            reverse_check: Some(false),
            ..PipelineSettings::default()
        };
        let v = serde_json::to_value(SettingsRecord::new(&judged)).unwrap();
        assert_eq!(
            (&v["sensors_at_origin"], &v["reverse_check"]),
            (&json!(true), &json!(false))
        );
    }

    #[test]
    fn extended_entries_keep_their_fields_in_order() {
        let executor = Fields(vec![
            ("kind".into(), json!("ray")),
            ("address".into(), json!("local")),
        ]);
        let info = info(Some(executor));
        let text = r#"[{"name": "a", "source": "a.ply", "target": "t.ply", "status": "ok",
            "skipped": false, "error": null, "time_s": 0.25, "json": "a.json", "gt": null,
            "reliable": true, "node": "n1", "attempts": 1}]"#;
        let e: Vec<ExtendedEntry> = serde_json::from_str(text).unwrap();
        assert_eq!(e[0].entry.time_s, Some(0.25));
        assert_eq!(
            e[0].extra,
            Fields(vec![
                ("node".into(), json!("n1")),
                ("attempts".into(), json!(1))
            ])
        );
        let out = serde_json::to_string(&Summary::new(&info, &e, true, 0.0)).unwrap();
        let pos = |k: &str| out.find(k).unwrap();
        assert!(pos("\"reliable\"") < pos("\"node\"") && pos("\"node\"") < pos("\"attempts\""));
        assert!(
            pos("\"settings\"") < pos("\"executor\"") && pos("\"executor\"") < pos("\"pairs\"")
        );
        assert!(pos("\"kind\"") < pos("\"address\""));
        assert_eq!(Summary::new(&info, &e, true, 0.0).num_ok, 1);
    }

    #[test]
    fn which_earlier_results_are_kept() {
        let eye = json!([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.5]]);
        let good = json!({"target_from_source": eye, "source": "s", "target": "t",
                          "timings_s": {"total": 2.5}});
        let time = |r: Option<KeptResult>| r.map(|k| k.time_s);
        assert_eq!(time(kept_result(&good, "s", "t")), Some(2.5));
        assert_eq!(kept_result(&good, "s", "other"), None);
        let mut no_time = good.clone();
        no_time.as_object_mut().unwrap().remove("timings_s");
        assert_eq!(time(kept_result(&no_time, "s", "t")), Some(0.0));
        let mut short = good.clone();
        short["target_from_source"] = json!([[1, 0, 0, 0]]);
        assert_eq!(kept_result(&short, "s", "t"), None);
        let mut nan = good.clone();
        nan["target_from_source"][1][1] = Value::Null;
        assert_eq!(kept_result(&nan, "s", "t"), None);
        let mut text = good.clone();
        text["target_from_source"][0][0] = json!("1");
        assert_eq!(kept_result(&text, "s", "t"), None);
        let mut unnamed = good.clone();
        unnamed["source"] = Value::Null;
        assert_eq!(kept_result(&unnamed, "s", "t"), None);
        assert_eq!(kept_result(&json!([1, 2]), "s", "t"), None);

        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join(result_file_name("a"));
        assert_eq!(existing_result(&p, "s", "t"), None);
        std::fs::write(&p, good.to_string()).unwrap();
        assert_eq!(time(existing_result(&p, "s", "t")), Some(2.5));
        std::fs::write(&p, "{\"target_from_source\": ").unwrap();
        assert_eq!(existing_result(&p, "s", "t"), None);

        // The verdict comes along: none recorded (an older record), reliable, flagged.
        assert_eq!(
            kept_result(&good, "s", "t").unwrap().verdict,
            Verdict::default()
        );
        let mut trusted = good.clone();
        trusted["reliable"] = json!(true);
        trusted["reliability_codes"] = json!([]);
        assert_eq!(
            kept_result(&trusted, "s", "t").unwrap().verdict,
            Verdict {
                reliable: Some(true),
                codes: Some(Vec::new())
            }
        );
        let mut flagged = good.clone();
        flagged["reliable"] = json!(false);
        flagged["reliability_codes"] = json!(["low_fitness", "ambiguous"]);
        assert_eq!(
            kept_result(&flagged, "s", "t").unwrap().verdict.codes,
            Some(vec!["low_fitness".to_string(), "ambiguous".to_string()])
        );
        // Codes of another shape are not invented; a pose not assessed has none.
        flagged["reliability_codes"] = json!([1]);
        assert_eq!(kept_result(&flagged, "s", "t").unwrap().verdict.codes, None);
        flagged["reliable"] = Value::Null;
        flagged["reliability_codes"] = json!([]);
        assert_eq!(
            kept_result(&flagged, "s", "t").unwrap().verdict,
            Verdict {
                reliable: None,
                codes: Some(Vec::new())
            }
        );
    }

    #[test]
    fn stale_temporaries_of_the_batch_go_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        let files = [
            ".a.json.123-0.tmp",
            ".summary.json.9-1.tmp",
            ".b.json.1-1.tmp",
            "a.json",
            ".a.json.keep",
            ".other.json.1-1.tmp",
        ];
        for f in files {
            std::fs::write(dir.path().join(f), "x").unwrap();
        }
        std::fs::create_dir(dir.path().join(".a.json.dir.tmp")).unwrap();
        remove_stale_temporaries(dir.path(), ["a", "b"]);
        let mut left: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        left.sort();
        assert_eq!(
            left,
            [
                ".a.json.dir.tmp",
                ".a.json.keep",
                ".other.json.1-1.tmp",
                "a.json"
            ]
        );
        remove_stale_temporaries(&dir.path().join("missing"), ["a"]);
    }
}
