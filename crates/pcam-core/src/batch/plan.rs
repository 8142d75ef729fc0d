//! The plan of a batch, defined once for every runner: one entry per pair, the pairs to run (an
//! earlier valid `<name>.json` is kept unless forced), how a finished pair is recorded, and the
//! summary and counts of the whole. A runner only decides how the pairs are run (threads here,
//! Ray tasks in `pcam.distributed`) and how the summary's text is written.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::error::{PcamError, Result};

use super::{
    BatchInfo, Counts, ENTRY_FIELDS, Entry, ExtendedEntry, FAILED, Fields, OK, Summary, Verdict,
    existing_result, remove_stale_temporaries, result_file_name,
};

/// One pair of a batch, as the plan takes it.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchPair {
    /// The pair's name: its result is `<out_dir>/<name>.json` (see [`is_pair_name`]).
    pub name: String,
    /// The source cloud's path, as recorded.
    pub source: String,
    /// The target cloud's path, as recorded.
    pub target: String,
    /// The pair's ground truth (row-major target_from_source), if any.
    pub gt: Option<[[f64; 4]; 4]>,
}

/// The refusals of a plan, as [`PcamError::InvalidBatch`].
fn refused(reason: String) -> PcamError {
    PcamError::InvalidBatch { reason }
}

fn no_such_pair(index: usize, len: usize) -> PcamError {
    refused(format!("no pair {index} in a batch of {len}"))
}

/// Whether `name` may name a pair: `[A-Za-z0-9._-]`, not empty, not starting with `.` (the
/// batch's temporary files do), and not `summary` or `eval` (the folder's own files). The names
/// of `pcam_pairs` are.
pub fn is_pair_name(name: &str) -> bool {
    !name.is_empty()
        && !name.starts_with('.')
        && !matches!(name, "summary" | "eval")
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'))
}

/// `text` on one line: with a line break, every run of whitespace becomes one space.
fn one_line(text: &str) -> String {
    if !text.contains(['\n', '\r']) {
        return text.to_string();
    }
    text.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// A batch's pairs, their entries and the pairs still to run. Entries are [`ExtendedEntry`]s:
/// the runner may add fields of its own ([`Plan::set_field`]); with none, each is written as a
/// plain [`Entry`].
#[derive(Clone, Debug)]
pub struct Plan {
    out_dir: PathBuf,
    entries: Vec<ExtendedEntry>,
    todo: Vec<usize>,
    index: HashMap<String, usize>,
}

impl Plan {
    /// The plan of `pairs` into `out_dir`: one pending entry per pair, in their order, and the
    /// pairs to run: all of them with `force`, else those without an earlier result in
    /// `out_dir` that a rerun may keep ([`existing_result`]); a kept one is `ok` and `skipped`
    /// already, with the earlier run's time. Reads `out_dir`, writes nothing.
    pub fn new(
        pairs: impl IntoIterator<Item = BatchPair>,
        out_dir: &Path,
        force: bool,
    ) -> Result<Self> {
        let mut plan = Plan {
            out_dir: out_dir.to_path_buf(),
            entries: Vec::new(),
            todo: Vec::new(),
            index: HashMap::new(),
        };
        for (k, p) in pairs.into_iter().enumerate() {
            if !is_pair_name(&p.name) {
                return Err(refused(format!(
                    "pair {k}: {:?} is not a pair name (letters, digits, '.', '_' and '-', not starting with '.', not 'summary' or 'eval')",
                    p.name
                )));
            }
            if plan.index.insert(p.name.clone(), k).is_some() {
                return Err(refused(format!("two pairs are named {:?}", p.name)));
            }
            let mut e = Entry::pending(&p.name, &p.source, &p.target, p.gt);
            let json = result_file_name(&p.name);
            match (!force)
                .then(|| existing_result(&out_dir.join(&json), &p.source, &p.target))
                .flatten()
            {
                Some(kept) => {
                    e.status = OK.into();
                    e.skipped = true;
                    e.time_s = Some(kept.time_s);
                    e.json = Some(json);
                    e.reliable = kept.verdict.reliable;
                    e.reliability_codes = kept.verdict.codes;
                }
                None => plan.todo.push(k),
            }
            plan.entries.push(ExtendedEntry {
                entry: e,
                extra: Fields::default(),
            });
        }
        Ok(plan)
    }

    /// The output folder, as given.
    pub fn out_dir(&self) -> &Path {
        &self.out_dir
    }

    /// Pairs in the batch.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// The batch has no pair.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Every entry, in the order of the pairs.
    pub fn entries(&self) -> &[ExtendedEntry] {
        &self.entries
    }

    /// The entry of pair `k`.
    pub fn entry(&self, k: usize) -> Option<&Entry> {
        self.entries.get(k).map(|e| &e.entry)
    }

    /// The index of the pair named `name`.
    pub fn index(&self, name: &str) -> Option<usize> {
        self.index.get(name).copied()
    }

    /// The pairs to run (indices, in the order of the pairs).
    pub fn todo(&self) -> &[usize] {
        &self.todo
    }

    /// The counts of the entries, as the summary gives them.
    pub fn counts(&self) -> Counts {
        Counts::of(&self.entries)
    }

    /// The entry of pair `k`, to record its outcome: a pair to run only.
    fn settling(&mut self, k: usize) -> Result<&mut Entry> {
        let len = self.entries.len();
        let e = &mut self
            .entries
            .get_mut(k)
            .ok_or_else(|| no_such_pair(k, len))?
            .entry;
        if e.skipped {
            return Err(refused(format!(
                "pair {} keeps its earlier result: it is not run",
                e.name
            )));
        }
        Ok(e)
    }

    /// Records that pair `k` registered in `time_s` seconds, its result in
    /// `<out_dir>/<name>.json`, with its reliability `verdict`.
    pub fn record_ok(&mut self, k: usize, verdict: Verdict, time_s: f64) -> Result<()> {
        let e = self.settling(k)?;
        e.status = OK.into();
        e.error = None;
        e.time_s = Some(time_s);
        e.json = Some(result_file_name(&e.name));
        e.reliable = verdict.reliable;
        e.reliability_codes = verdict.codes;
        Ok(())
    }

    /// Records that pair `k` failed with `error` (made one line, which comes back) after
    /// `time_s` seconds (`None`: unknown), and removes its `<out_dir>/<name>.json` if there is
    /// one: a leftover of an earlier run is not this result.
    pub fn record_failed(&mut self, k: usize, error: &str, time_s: Option<f64>) -> Result<String> {
        let message = one_line(error);
        let e = self.settling(k)?;
        e.status = FAILED.into();
        e.error = Some(message.clone());
        e.time_s = time_s;
        e.json = None;
        e.reliable = None;
        e.reliability_codes = None;
        let leftover = result_file_name(&e.name);
        let _ = std::fs::remove_file(self.out_dir.join(leftover));
        Ok(message)
    }

    /// Sets the runner's field `key` of pair `k` to `value` (kept in place when it was set
    /// before, else written after the others).
    pub fn set_field(&mut self, k: usize, key: &str, value: Value) -> Result<()> {
        if ENTRY_FIELDS.contains(&key) {
            return Err(refused(format!(
                "{key:?} is a field of every entry, not a runner's own"
            )));
        }
        let len = self.entries.len();
        let e = self
            .entries
            .get_mut(k)
            .ok_or_else(|| no_such_pair(k, len))?;
        e.extra.set(key, value);
        Ok(())
    }

    /// The time recorded in pair `k`'s `<out_dir>/<name>.json`, when that file is one a rerun
    /// would keep ([`existing_result`]): a runner whose workers write elsewhere checks with it
    /// that the result is readable here.
    pub fn valid_result(&self, k: usize) -> Option<f64> {
        let e = &self.entries.get(k)?.entry;
        existing_result(
            &self.out_dir.join(result_file_name(&e.name)),
            &e.source,
            &e.target,
        )
        .map(|kept| kept.time_s)
    }

    /// [`remove_stale_temporaries`] of this batch's pairs in its folder.
    pub fn remove_stale_temporaries(&self) {
        remove_stale_temporaries(
            &self.out_dir,
            self.entries.iter().map(|e| e.entry.name.as_str()),
        );
    }

    /// summary.json of the batch now (`complete`: every pair has been attempted), `elapsed_s`
    /// after it started.
    pub fn summary<'a>(
        &'a self,
        info: &'a BatchInfo,
        complete: bool,
        elapsed_s: f64,
    ) -> Summary<'a, ExtendedEntry> {
        Summary::new(info, &self.entries, complete, elapsed_s)
    }
}

#[cfg(test)]
mod tests {
    use super::super::PENDING;
    use super::*;
    use serde_json::json;

    const EYE: &str = "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]";

    fn pair(name: &str) -> BatchPair {
        BatchPair {
            name: name.into(),
            source: format!("/d/{name}.ply"),
            target: "/d/t.ply".into(),
            gt: None,
        }
    }

    /// A result a rerun keeps, for `pair(name)`, taking `total` seconds, flagged ambiguous.
    fn write_result(dir: &Path, name: &str, total: f64) {
        let text = format!(
            r#"{{"target_from_source": {EYE}, "source": "/d/{name}.ply", "target": "/d/t.ply",
                 "timings_s": {{"total": {total}}}, "reliable": false,
                 "reliability_codes": ["ambiguous"]}}"#
        );
        std::fs::write(dir.join(result_file_name(name)), text).unwrap();
    }

    fn plan(dir: &Path, force: bool) -> Plan {
        Plan::new(["a", "b", "c"].map(pair), dir, force).unwrap()
    }

    #[test]
    fn a_fresh_folder_runs_every_pair() {
        let dir = tempfile::tempdir().unwrap();
        let p = plan(dir.path(), false);
        assert_eq!((p.len(), p.todo()), (3, &[0, 1, 2][..]));
        assert!(p.entries().iter().all(|e| e.entry.status == PENDING));
        assert_eq!(
            p.entry(1).unwrap(),
            &Entry::pending("b", "/d/b.ply", "/d/t.ply", None)
        );
        assert_eq!(p.index("c"), Some(2));
        assert_eq!(p.index("z"), None);
        let c = p.counts();
        assert_eq!((c.pairs, c.pending, c.ok, c.failed), (3, 3, 0, 0));
    }

    #[test]
    fn an_earlier_result_is_kept_unless_forced() {
        let dir = tempfile::tempdir().unwrap();
        write_result(dir.path(), "b", 2.5);
        // Another pair's clouds: not kept.
        std::fs::write(
            dir.path().join("c.json"),
            format!(r#"{{"target_from_source": {EYE}, "source": "x", "target": "/d/t.ply"}}"#),
        )
        .unwrap();
        let p = plan(dir.path(), false);
        assert_eq!(p.todo(), &[0, 2]);
        let b = p.entry(1).unwrap();
        assert_eq!((b.status.as_str(), b.skipped), (OK, true));
        assert_eq!((b.time_s, b.json.as_deref()), (Some(2.5), Some("b.json")));
        // The kept pair keeps its verdict, and counts as unreliable.
        assert_eq!(
            (b.reliable, b.reliability_codes.as_deref()),
            (Some(false), Some(&["ambiguous".to_string()][..]))
        );
        let c = p.counts();
        assert_eq!((c.ok, c.skipped, c.pending, c.unreliable), (1, 1, 2, 1));
        assert_eq!(p.valid_result(1), Some(2.5));
        assert_eq!(p.valid_result(2), None);

        let forced = plan(dir.path(), true);
        assert_eq!(forced.todo(), &[0, 1, 2]);
        assert_eq!(forced.counts().skipped, 0);
        assert!(
            dir.path().join("b.json").is_file(),
            "planning writes nothing"
        );
    }

    #[test]
    fn settling_ok_and_failed() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = plan(dir.path(), false);
        let flagged = Verdict {
            reliable: Some(false),
            codes: Some(vec!["loose_fit".into(), "ambiguous".into()]),
        };
        p.record_ok(0, flagged.clone(), 1.25).unwrap();
        let a = p.entry(0).unwrap();
        assert_eq!((a.status.as_str(), a.json.as_deref()), (OK, Some("a.json")));
        assert_eq!(
            (a.time_s, a.reliable, a.skipped),
            (Some(1.25), Some(false), false)
        );
        assert_eq!(a.reliability_codes, flagged.codes);

        // A leftover of an earlier run (not one a rerun keeps: that pair would not run).
        std::fs::write(dir.path().join("b.json"), "{}").unwrap();
        let msg = p
            .record_failed(1, "cannot read\n   /x.ply", Some(0.5))
            .unwrap();
        assert_eq!(msg, "cannot read /x.ply");
        let b = p.entry(1).unwrap();
        assert_eq!(
            (b.status.as_str(), b.error.as_deref()),
            (FAILED, Some(msg.as_str()))
        );
        assert_eq!(
            (
                b.time_s,
                b.json.clone(),
                b.reliable,
                b.reliability_codes.clone()
            ),
            (Some(0.5), None, None, None)
        );
        assert!(
            !dir.path().join("b.json").exists(),
            "the leftover is removed"
        );
        // Failing a pair that has no file, with no time, is fine too; a later ok replaces it.
        p.record_failed(2, "Ray task failed: worker died", None)
            .unwrap();
        assert_eq!(p.entry(2).unwrap().time_s, None);
        p.record_ok(2, Verdict::default(), 3.0).unwrap();
        assert_eq!(p.entry(2).unwrap().error, None);

        let c = p.counts();
        assert_eq!(
            (c.pairs, c.ok, c.failed, c.pending, c.skipped, c.unreliable),
            (3, 2, 1, 0, 0, 1)
        );
    }

    #[test]
    fn a_kept_pair_and_a_missing_one_are_not_settled() {
        let dir = tempfile::tempdir().unwrap();
        write_result(dir.path(), "a", 1.0);
        let mut p = plan(dir.path(), false);
        assert_eq!(
            p.record_failed(0, "x", None).unwrap_err().to_string(),
            "invalid batch: pair a keeps its earlier result: it is not run"
        );
        assert!(dir.path().join("a.json").is_file(), "a kept result stays");
        assert_eq!(
            p.record_ok(3, Verdict::default(), 0.0)
                .unwrap_err()
                .to_string(),
            "invalid batch: no pair 3 in a batch of 3"
        );
        assert_eq!(p.entry(3), None);
        assert_eq!(p.valid_result(3), None);
    }

    #[test]
    fn bad_and_duplicate_names_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        for bad in ["", ".a", "a/b", "../a", "summary", "eval", "a b", "é"] {
            let err = Plan::new([pair("ok"), pair(bad)], dir.path(), false).unwrap_err();
            assert!(
                matches!(&err, PcamError::InvalidBatch { reason } if reason.starts_with(&format!("pair 1: {bad:?} is not a pair name"))),
                "{bad:?}: {err}"
            );
        }
        for good in ["a", "a.b_c-2", "summary_pair", "cloud_bin_1__cloud_bin_0"] {
            assert!(is_pair_name(good), "{good}");
        }
        let err = Plan::new([pair("a"), pair("b"), pair("a")], dir.path(), false).unwrap_err();
        assert_eq!(err.to_string(), "invalid batch: two pairs are named \"a\"");
        assert!(Plan::new([], dir.path(), false).unwrap().is_empty());
    }

    #[test]
    fn runner_fields_follow_the_common_ones() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = plan(dir.path(), false);
        for k in 0..p.len() {
            p.set_field(k, "attempts", json!(0)).unwrap();
            p.set_field(k, "node", Value::Null).unwrap();
        }
        p.set_field(1, "attempts", json!(2)).unwrap();
        assert_eq!(
            p.set_field(0, "status", json!("ok"))
                .unwrap_err()
                .to_string(),
            "invalid batch: \"status\" is a field of every entry, not a runner's own"
        );
        assert!(p.set_field(5, "node", Value::Null).is_err());
        assert_eq!(
            p.entries()[1].extra,
            Fields(vec![
                ("attempts".into(), json!(2)),
                ("node".into(), Value::Null)
            ])
        );
        let text = serde_json::to_string(&p.entries()[1]).unwrap();
        assert!(text.find("\"reliable\"").unwrap() < text.find("\"attempts\"").unwrap());
        assert!(text.find("\"attempts\"").unwrap() < text.find("\"node\"").unwrap());
    }

    #[test]
    fn without_runner_fields_the_summary_is_the_plain_entries() {
        let dir = tempfile::tempdir().unwrap();
        write_result(dir.path(), "a", 1.0);
        let mut p = plan(dir.path(), false);
        p.record_ok(
            1,
            Verdict {
                reliable: Some(true),
                codes: Some(Vec::new()),
            },
            0.5,
        )
        .unwrap();
        let info = super::super::tests::info(None);
        let s = p.summary(&info, false, 2.0);
        assert_eq!(
            (s.num_pairs, s.num_ok, s.num_pending, s.num_skipped),
            (3, 2, 1, 1)
        );
        let plain: Vec<Entry> = p.entries().iter().map(|e| e.entry.clone()).collect();
        assert_eq!(
            serde_json::to_string_pretty(&s).unwrap(),
            serde_json::to_string_pretty(&Summary::new(&info, &plain, false, 2.0)).unwrap()
        );
        p.remove_stale_temporaries();
    }
}
