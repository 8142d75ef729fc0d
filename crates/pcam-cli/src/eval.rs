//! `pcam eval DIR`: RE / TE per pair and registration recall, as in the paper's tables.
//!
//! * RE = arccos(clip((tr(R_estᵀ R_gt) − 1) / 2, −1 + 1e-16, 1 − 1e-16)) in degrees,
//!   TE = ‖t_gt − t_est‖.
//! * A pair is a success iff RE < --rot and TE < --trans (strict).
//! * recall = successes / pairs, where a pair whose registration failed (no estimate) counts as
//!   a failure.
//! * RE_all / TE_all average over every pair with an estimate, RE / TE over the successes.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use nalgebra::{Matrix3, Matrix4, Vector3};
use pcam_core::batch::Verdict;
use pcam_core::metrics::{rotation_error_deg, translation_error};
use serde::Serialize;

use crate::batch::{Entry, SUMMARY};
use crate::cli::{EvalArgs, GtFormat};
use crate::output::write_text;
use pcam_pairs::{
    Mat4, looks_like_gt_log, looks_like_kitti_poses, parse_gt_log, parse_kitti_calib,
    parse_kitti_pairs, parse_kitti_poses, parse_matrix16, rigid_inverse, to_array, trailing_index,
};

pub const EVAL: &str = "eval.json";

/// Where the ground truth comes from.
enum GtSource {
    /// The `gt` of each pair's JSON.
    Records,
    Table {
        by_name: HashMap<String, Mat4>,
        by_paths: HashMap<(String, String), Mat4>,
        by_stems: HashMap<(String, String), Mat4>,
    },
    /// (i, j) → T with P_i ≈ T P_j: source j, target i.
    GtLog(HashMap<(u64, u64), Mat4>),
    Kitti {
        poses: Vec<Matrix4<f64>>,
        calib: Option<Matrix4<f64>>,
        by_name: HashMap<String, (u64, u64)>,
        /// With a pair list: only its pairs have GT.
        listed: Option<Vec<(u64, u64)>>,
    },
}

fn stem_of(p: &str) -> String {
    Path::new(p)
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

impl GtSource {
    fn load(args: &EvalArgs) -> Result<Self> {
        let Some(path) = &args.gt else {
            if args.kitti_pairs.is_some() || args.kitti_calib.is_some() {
                bail!("--kitti-pairs and --kitti-calib need --gt POSES");
            }
            return Ok(GtSource::Records);
        };
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let format = match args.gt_format {
            GtFormat::Auto => {
                if args.kitti_pairs.is_some()
                    || args.kitti_calib.is_some()
                    || looks_like_kitti_poses(&text)
                {
                    GtFormat::Kitti
                } else if looks_like_gt_log(path, &text) {
                    GtFormat::Gtlog
                } else {
                    GtFormat::Tsv
                }
            }
            f => f,
        };
        let ctx = || format!("malformed ground-truth file {}", path.display());
        Ok(match format {
            GtFormat::Gtlog => {
                let entries = parse_gt_log(&text).with_context(ctx)?;
                GtSource::GtLog(entries.into_iter().map(|e| ((e.i, e.j), e.t)).collect())
            }
            GtFormat::Kitti => {
                let poses = parse_kitti_poses(&text).with_context(ctx)?;
                let calib = match &args.kitti_calib {
                    Some(c) => {
                        let t = std::fs::read_to_string(c)
                            .with_context(|| format!("cannot read {}", c.display()))?;
                        Some(parse_kitti_calib(&t).with_context(|| {
                            format!("malformed calibration file {}", c.display())
                        })?)
                    }
                    None => None,
                };
                let (by_name, listed) = match &args.kitti_pairs {
                    Some(p) => {
                        let t = std::fs::read_to_string(p)
                            .with_context(|| format!("cannot read {}", p.display()))?;
                        let list = parse_kitti_pairs(&t)
                            .with_context(|| format!("malformed pair list {}", p.display()))?;
                        let by_name = list
                            .iter()
                            .filter_map(|(n, s, t)| n.clone().map(|n| (n, (*s, *t))))
                            .collect();
                        (
                            by_name,
                            Some(list.iter().map(|(_, s, t)| (*s, *t)).collect()),
                        )
                    }
                    None => (HashMap::new(), None),
                };
                GtSource::Kitti {
                    poses,
                    calib,
                    by_name,
                    listed,
                }
            }
            GtFormat::Tsv | GtFormat::Auto => {
                let base = crate::output::parent_dir(path);
                let base = std::path::absolute(&base).unwrap_or(base);
                parse_gt_table(&text, &base).with_context(ctx)?
            }
        })
    }

    fn describe(&self, args: &EvalArgs) -> String {
        match (self, &args.gt) {
            (GtSource::Records, _) => "records (gt of each pair JSON)".into(),
            (GtSource::Table { .. }, Some(p)) => format!("tsv {}", p.display()),
            (GtSource::GtLog(_), Some(p)) => format!("gt.log {}", p.display()),
            (GtSource::Kitti { .. }, Some(p)) => format!("kitti poses {}", p.display()),
            _ => String::new(),
        }
    }

    /// The GT of one pair, if known.
    fn lookup(
        &self,
        name: &str,
        source: &str,
        target: &str,
        record_gt: Option<Mat4>,
    ) -> Result<Option<Mat4>> {
        Ok(match self {
            GtSource::Records => record_gt,
            GtSource::Table {
                by_name,
                by_paths,
                by_stems,
            } => by_name
                .get(name)
                .or_else(|| by_paths.get(&(source.to_string(), target.to_string())))
                .or_else(|| by_stems.get(&(stem_of(source), stem_of(target))))
                .copied(),
            GtSource::GtLog(map) => match (trailing_index(source), trailing_index(target)) {
                (Some(j), Some(i)) => map.get(&(i, j)).copied(),
                _ => None,
            },
            GtSource::Kitti {
                poses,
                calib,
                by_name,
                listed,
            } => {
                let frames = by_name.get(name).copied().or_else(|| {
                    let f = (trailing_index(source)?, trailing_index(target)?);
                    match listed {
                        Some(l) if !l.contains(&f) => None,
                        _ => Some(f),
                    }
                });
                let Some((s, t)) = frames else {
                    return Ok(None);
                };
                let get = |k: u64| {
                    poses.get(k as usize).with_context(|| {
                        format!(
                            "pair {name}: frame {k} is beyond the {} poses of the poses file",
                            poses.len()
                        )
                    })
                };
                let mut m = rigid_inverse(get(t)?) * get(s)?;
                if let Some(tr) = calib {
                    m = rigid_inverse(tr) * m * tr;
                }
                Some(to_array(&m))
            }
        })
    }
}

/// A GT table: header with `gt` and `name` and/or `source` + `target`.
fn parse_gt_table(text: &str, base: &Path) -> Result<GtSource> {
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim_end_matches('\r')))
        .filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'));
    let Some((_, header)) = lines.next() else {
        bail!("the file is empty")
    };
    let cols: Vec<String> = header
        .split('\t')
        .map(|c| c.trim().to_ascii_lowercase())
        .collect();
    let find = |names: &[&str]| cols.iter().position(|c| names.contains(&c.as_str()));
    let name_col = find(&["name", "pair"]);
    let src_col = find(&["source", "src"]);
    let tgt_col = find(&["target", "tgt"]);
    let Some(gt_col) = find(&["gt", "t_src_to_tgt_rowmajor_16", "target_from_source"]) else {
        bail!("the header has no 'gt' column (tab-separated: name and/or source, target, gt)");
    };
    if name_col.is_none() && (src_col.is_none() || tgt_col.is_none()) {
        bail!("the header needs a 'name' column or 'source' and 'target' columns");
    }
    let (mut by_name, mut by_paths, mut by_stems) =
        (HashMap::new(), HashMap::new(), HashMap::new());
    for (line, l) in lines {
        let cells: Vec<&str> = l.split('\t').map(str::trim).collect();
        let Some(gt_text) = cells.get(gt_col).filter(|c| !c.is_empty()) else {
            continue;
        };
        let gt = parse_matrix16(gt_text).with_context(|| format!("line {line}: bad gt"))?;
        if let Some(n) = name_col
            .and_then(|c| cells.get(c))
            .filter(|c| !c.is_empty())
        {
            by_name.insert(pcam_pairs::sanitize_name(n), gt);
        }
        if let (Some(s), Some(t)) = (
            src_col.and_then(|c| cells.get(c)),
            tgt_col.and_then(|c| cells.get(c)),
        ) {
            let resolve = |p: &str| -> String {
                let p = PathBuf::from(p);
                if p.is_absolute() { p } else { base.join(p) }
                    .display()
                    .to_string()
            };
            by_paths.insert((resolve(s), resolve(t)), gt);
            by_stems.insert((stem_of(s), stem_of(t)), gt);
        }
    }
    Ok(GtSource::Table {
        by_name,
        by_paths,
        by_stems,
    })
}

/// RE (degrees) and TE of an estimate against the GT.
pub fn errors(est: &Mat4, gt: &Mat4) -> (f64, f64) {
    let r = |m: &Mat4| Matrix3::from_fn(|i, j| m[i][j]);
    let t = |m: &Mat4| Vector3::new(m[0][3], m[1][3], m[2][3]);
    (
        rotation_error_deg(&r(est), &r(gt)),
        translation_error(&t(est), &t(gt)),
    )
}

#[derive(Serialize, Debug)]
struct PairEval {
    name: String,
    source: String,
    target: String,
    /// ok (an estimate exists) or failed (the registration failed or never ran).
    status: String,
    success: bool,
    re_deg: Option<f64>,
    te: Option<f64>,
    time_s: Option<f64>,
    /// The record's reliability verdict (`null`: not assessed).
    reliable: Option<bool>,
    /// The record's codes of the verdict's reasons (empty: none, or a record without them).
    reliability_codes: Vec<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    error: Option<String>,
}

/// How often one test of the verdict flagged a wrong pose and a right one.
#[derive(Serialize, Debug, Default, PartialEq)]
struct CodeTally {
    wrong: usize,
    right: usize,
}

#[derive(Serialize, Debug)]
struct EvalReport {
    version: &'static str,
    dir: String,
    gt_source: String,
    rot_threshold_deg: f64,
    trans_threshold: f64,
    /// Success iff RE < rot_threshold_deg and TE < trans_threshold (strict).
    success_rule: &'static str,
    /// Pairs evaluated: every estimate with ground truth, plus every failed registration.
    num_pairs: usize,
    num_success: usize,
    /// Pairs whose registration failed (no estimate): they count as unsuccessful.
    num_failed: usize,
    /// Pairs with an estimate (= num_pairs − num_failed).
    num_estimated: usize,
    /// Estimated pairs of DIR left out for want of ground truth.
    num_without_gt: usize,
    /// num_success / num_pairs.
    recall: f64,
    /// Estimated pairs whose record says `reliable: false`.
    num_unreliable: usize,
    /// Wrong poses the flag let through (unsuccessful, yet `reliable: true`).
    num_wrong_reliable: usize,
    /// Right poses the flag doubted (successful, yet `reliable: false`).
    num_right_unreliable: usize,
    /// Per code of the verdict's reasons, the wrong and the right poses it flagged (a pose
    /// flagged by two tests counts under both).
    flagged_by: std::collections::BTreeMap<String, CodeTally>,
    /// Mean RE / TE over every pair with an estimate.
    re_all: Option<f64>,
    te_all: Option<f64>,
    /// Mean RE / TE over the successes.
    re: Option<f64>,
    te: Option<f64>,
    /// Mean registration time per estimated pair, seconds.
    time_mean_s: Option<f64>,
    pairs: Vec<PairEval>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    without_gt: Vec<String>,
}

/// The pairs of a batch folder: summary.json, else every pair JSON in it.
fn load_entries(dir: &Path) -> Result<Vec<Entry>> {
    let summary = dir.join(SUMMARY);
    if summary.is_file() {
        let text = std::fs::read_to_string(&summary)
            .with_context(|| format!("cannot read {}", summary.display()))?;
        let v: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("malformed {}", summary.display()))?;
        let pairs = v
            .get("pairs")
            .cloned()
            .with_context(|| format!("malformed {}: no 'pairs' list", summary.display()))?;
        return serde_json::from_value(pairs)
            .with_context(|| format!("malformed {}", summary.display()));
    }
    let mut out = Vec::new();
    let mut names: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read the folder {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension().is_some_and(|e| e == "json") && p.file_name().is_some_and(|n| n != EVAL)
        })
        .collect();
    names.sort();
    for p in names {
        let Ok(v) = std::fs::read_to_string(&p)
            .map_err(anyhow::Error::from)
            .and_then(|t| Ok(serde_json::from_str::<serde_json::Value>(&t)?))
        else {
            continue;
        };
        if v.get("target_from_source").is_none() {
            continue;
        }
        let s = |k: &str| {
            v.get(k)
                .and_then(|x| x.as_str())
                .unwrap_or_default()
                .to_string()
        };
        let verdict = Verdict::of_record(&v);
        out.push(Entry {
            name: p
                .file_stem()
                .unwrap_or_default()
                .to_string_lossy()
                .into_owned(),
            source: s("source"),
            target: s("target"),
            status: "ok".into(),
            skipped: false,
            error: None,
            time_s: v
                .get("timings_s")
                .and_then(|t| t.get("total"))
                .and_then(|t| t.as_f64()),
            json: p.file_name().map(|n| n.to_string_lossy().into_owned()),
            gt: matrix_field(&v, "gt").ok().flatten(),
            reliable: verdict.reliable,
            reliability_codes: verdict.codes,
        });
    }
    if out.is_empty() {
        bail!(
            "{} holds neither a {SUMMARY} nor any pair JSON",
            dir.display()
        );
    }
    Ok(out)
}

fn matrix_field(v: &serde_json::Value, key: &str) -> Result<Option<Mat4>> {
    let Some(m) = v.get(key) else { return Ok(None) };
    if m.is_null() {
        return Ok(None);
    }
    let m: Mat4 = serde_json::from_value(m.clone())
        .with_context(|| format!("'{key}' is not a 4x4 matrix"))?;
    if m.iter().flatten().any(|x| !x.is_finite()) {
        bail!("'{key}' has a non-finite entry");
    }
    Ok(Some(m))
}

fn mean(v: &[f64]) -> Option<f64> {
    if v.is_empty() {
        None
    } else {
        Some(v.iter().sum::<f64>() / v.len() as f64)
    }
}

pub fn run(args: EvalArgs) -> Result<()> {
    if !args.dir.is_dir() {
        bail!(
            "{} is not a folder (expected a `pcam batch` output folder)",
            args.dir.display()
        );
    }
    if !(args.rot > 0.0 && args.rot.is_finite() && args.trans > 0.0 && args.trans.is_finite()) {
        bail!("invalid thresholds: --rot and --trans must be positive finite numbers");
    }
    let gt_source = GtSource::load(&args)?;
    let entries = load_entries(&args.dir)?;
    let mut pairs = Vec::new();
    let mut without_gt = Vec::new();
    for e in &entries {
        let read = read_entry(&args.dir, e);
        let (estimate, record_gt, reliable, codes) = match &read {
            Ok(r) => (
                Some(r.estimate),
                r.gt,
                r.verdict.reliable,
                r.verdict.codes.clone().unwrap_or_default(),
            ),
            Err(_) => (None, None, None, Vec::new()),
        };
        let error = read.err().flatten();
        // A failed registration is a failure whatever the ground truth: only estimates need it.
        let gt = gt_source.lookup(&e.name, &e.source, &e.target, record_gt.or(e.gt))?;
        let (re, te, success) = match (&estimate, gt) {
            (Some(est), Some(gt)) => {
                let (re, te) = errors(est, &gt);
                (Some(re), Some(te), re < args.rot && te < args.trans)
            }
            (Some(_), None) => {
                without_gt.push(e.name.clone());
                continue;
            }
            (None, _) => (None, None, false),
        };
        pairs.push(PairEval {
            name: e.name.clone(),
            source: e.source.clone(),
            target: e.target.clone(),
            status: if estimate.is_some() {
                "ok".into()
            } else {
                "failed".into()
            },
            success,
            re_deg: re,
            te,
            time_s: e.time_s,
            reliable,
            reliability_codes: codes,
            error: if estimate.is_some() {
                None
            } else {
                error.or(Some("registration failed".into()))
            },
        });
    }
    if pairs.is_empty() {
        bail!(
            "no pair of {} has ground truth ({} pairs; give --gt FILE, or a gt column to `pcam batch`)",
            args.dir.display(),
            entries.len()
        );
    }
    if !without_gt.is_empty() {
        crate::warn(&format!(
            "{} pairs have no ground truth and are left out: {}",
            without_gt.len(),
            without_gt.join(", ")
        ));
    }
    let report = report(&args, &gt_source, pairs, without_gt);
    let text = crate::pipeline::to_json_text(&report);
    write_text(&args.dir.join(EVAL), &text)?;
    if !crate::quiet() {
        print!("{}", table(&report));
    }
    Ok(())
}

/// What a pair's record holds: its estimate, the ground truth and the verdict with its codes.
struct RecordRead {
    estimate: Mat4,
    gt: Option<Mat4>,
    verdict: Verdict,
}

/// What an entry of the summary says: its record, or (Err) why there is no estimate (`None`:
/// the summary's own error, if any).
type EntryRead = std::result::Result<RecordRead, Option<String>>;

fn read_entry(dir: &Path, e: &Entry) -> EntryRead {
    if e.status == "pending" {
        return Err(Some("not run (the batch was interrupted)".into()));
    }
    if e.status != "ok" {
        return Err(e.error.clone());
    }
    let file = dir.join(e.json.clone().unwrap_or_else(|| format!("{}.json", e.name)));
    std::fs::read_to_string(&file)
        .with_context(|| format!("cannot read {}", file.display()))
        .and_then(|t| {
            serde_json::from_str::<serde_json::Value>(&t)
                .with_context(|| format!("malformed {}", file.display()))
        })
        .and_then(|v| {
            let est = matrix_field(&v, "target_from_source")
                .and_then(|m| m.with_context(|| "no 'target_from_source'"))
                .with_context(|| format!("malformed {}", file.display()))?;
            let gt =
                matrix_field(&v, "gt").with_context(|| format!("malformed {}", file.display()))?;
            Ok(RecordRead {
                estimate: est,
                gt,
                verdict: Verdict::of_record(&v),
            })
        })
        .map_err(|err| Some(crate::error_line(&err)))
}

/// The report of the scored pairs.
fn report(
    args: &EvalArgs,
    gt_source: &GtSource,
    pairs: Vec<PairEval>,
    without_gt: Vec<String>,
) -> EvalReport {
    let est: Vec<&PairEval> = pairs.iter().filter(|p| p.status == "ok").collect();
    let succ: Vec<&PairEval> = pairs.iter().filter(|p| p.success).collect();
    let re_all: Vec<f64> = est.iter().filter_map(|p| p.re_deg).collect();
    let te_all: Vec<f64> = est.iter().filter_map(|p| p.te).collect();
    let re_s: Vec<f64> = succ.iter().filter_map(|p| p.re_deg).collect();
    let te_s: Vec<f64> = succ.iter().filter_map(|p| p.te).collect();
    let times: Vec<f64> = est.iter().filter_map(|p| p.time_s).collect();
    EvalReport {
        version: env!("CARGO_PKG_VERSION"),
        dir: args.dir.display().to_string(),
        gt_source: gt_source.describe(args),
        rot_threshold_deg: args.rot,
        trans_threshold: args.trans,
        success_rule: "RE < rot_threshold_deg and TE < trans_threshold",
        num_pairs: pairs.len(),
        num_success: succ.len(),
        num_failed: pairs.len() - est.len(),
        num_estimated: est.len(),
        num_without_gt: without_gt.len(),
        recall: succ.len() as f64 / pairs.len() as f64,
        num_unreliable: est.iter().filter(|p| p.reliable == Some(false)).count(),
        num_wrong_reliable: est
            .iter()
            .filter(|p| !p.success && p.reliable == Some(true))
            .count(),
        num_right_unreliable: succ.iter().filter(|p| p.reliable == Some(false)).count(),
        flagged_by: flagged_by(&est),
        re_all: mean(&re_all),
        te_all: mean(&te_all),
        re: mean(&re_s),
        te: mean(&te_s),
        time_mean_s: mean(&times),
        pairs,
        without_gt,
    }
}

/// The tally of [`EvalReport::flagged_by`] over the estimated pairs.
fn flagged_by(estimated: &[&PairEval]) -> std::collections::BTreeMap<String, CodeTally> {
    let mut tally = std::collections::BTreeMap::<String, CodeTally>::new();
    for p in estimated {
        for code in &p.reliability_codes {
            let t = tally.entry(code.clone()).or_default();
            if p.success {
                t.right += 1;
            } else {
                t.wrong += 1;
            }
        }
    }
    tally
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    v.map(|x| format!("{x:.digits$}"))
        .unwrap_or_else(|| "-".into())
}

fn table(r: &EvalReport) -> String {
    let mut s = String::new();
    let width = r
        .pairs
        .iter()
        .map(|p| p.name.len())
        .max()
        .unwrap_or(4)
        .max(4);
    s.push_str(&format!(
        "{:<width$}  {:>7}  {:>10}  {:>10}  {}\n",
        "pair", "status", "RE (deg)", "TE", "success"
    ));
    for p in &r.pairs {
        s.push_str(&format!(
            "{:<width$}  {:>7}  {:>10}  {:>10}  {}\n",
            p.name,
            p.status,
            fmt_opt(p.re_deg, 3),
            fmt_opt(p.te, 4),
            if p.success { "yes" } else { "no" }
        ));
    }
    s.push('\n');
    s.push_str(&format!(
        "recall (RE < {}°, TE < {}): {:.2} %  ({} / {} pairs, {} failed registrations)\n",
        r.rot_threshold_deg,
        r.trans_threshold,
        100.0 * r.recall,
        r.num_success,
        r.num_pairs,
        r.num_failed
    ));
    s.push_str(&format!(
        "reliability flag: {} flagged unreliable; {} wrong poses passed as reliable, {} right ones flagged\n",
        r.num_unreliable, r.num_wrong_reliable, r.num_right_unreliable
    ));
    if !r.flagged_by.is_empty() {
        let by: Vec<String> = r
            .flagged_by
            .iter()
            .map(|(code, t)| format!("{code} {} wrong / {} right", t.wrong, t.right))
            .collect();
        s.push_str(&format!("flagged by: {}\n", by.join(", ")));
    }
    s.push_str(&format!(
        "all estimated pairs ({}):  RE {} deg  TE {}\n",
        r.num_estimated,
        fmt_opt(r.re_all, 3),
        fmt_opt(r.te_all, 4)
    ));
    s.push_str(&format!(
        "successful pairs ({}):      RE {} deg  TE {}\n",
        r.num_success,
        fmt_opt(r.re, 3),
        fmt_opt(r.te, 4)
    ));
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_verdicts_codes_are_tallied_on_wrong_and_right_poses() {
        let pair = |success: bool, codes: &[&str]| PairEval {
            name: "p".into(),
            source: "s".into(),
            target: "t".into(),
            status: "ok".into(),
            success,
            re_deg: Some(1.0),
            te: Some(0.1),
            time_s: None,
            reliable: Some(codes.is_empty()),
            reliability_codes: codes.iter().map(|c| c.to_string()).collect(),
            error: None,
        };
        let pairs = [
            pair(false, &["ambiguous", "loose_fit"]),
            pair(false, &["loose_fit"]),
            pair(true, &["loose_fit"]),
            pair(true, &[]),
            pair(false, &[]),
        ];
        let refs: Vec<&PairEval> = pairs.iter().collect();
        let tally = flagged_by(&refs);
        assert_eq!(tally.len(), 2);
        assert_eq!(tally["ambiguous"], CodeTally { wrong: 1, right: 0 });
        assert_eq!(tally["loose_fit"], CodeTally { wrong: 2, right: 1 });
    }

    #[test]
    fn errors_match_definitions() {
        let id = [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let (c, s) = (10f64.to_radians().cos(), 10f64.to_radians().sin());
        let rz = [
            [c, -s, 0.0, 0.3],
            [s, c, 0.0, 0.4],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let (re, te) = errors(&rz, &id);
        assert!((re - 10.0).abs() < 1e-9, "{re}");
        assert!((te - 0.5).abs() < 1e-12);
        let (re0, _) = errors(&id, &id);
        assert!(re0 < 1e-5);
    }

    #[test]
    fn gt_table_lookup() {
        // Two rows with different, non-symmetric motions (a transposed or swapped matrix shows),
        // and a row without a gt.
        let rz90_t123: Mat4 = [
            [0.0, -1.0, 0.0, 1.0],
            [1.0, 0.0, 0.0, 2.0],
            [0.0, 0.0, 1.0, 3.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let rx90_t: Mat4 = [
            [1.0, 0.0, 0.0, -4.0],
            [0.0, 0.0, -1.0, 5.0],
            [0.0, 1.0, 0.0, 0.5],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let t = "name\tsource\ttarget\tgt\n\
                 p\ta.ply\tb.ply\t0 -1 0 1 1 0 0 2 0 0 1 3 0 0 0 1\n\
                 r\tsub/c.ply\t/abs/d.ply\t1 0 0 -4 0 0 -1 5 0 1 0 0.5 0 0 0 1\n\
                 nogt\te.ply\tf.ply\t\n";
        let g = parse_gt_table(t, Path::new("/d")).unwrap();
        let look = |name: &str, s: &str, t: &str| g.lookup(name, s, t, None).unwrap();
        // By name (first), whatever the paths.
        assert_eq!(look("p", "", ""), Some(rz90_t123));
        assert_eq!(look("r", "", ""), Some(rx90_t));
        assert_eq!(look("r", "/d/a.ply", "/d/b.ply"), Some(rx90_t));
        // By the paths, relative ones resolved against the table's folder.
        assert_eq!(look("q", "/d/a.ply", "/d/b.ply"), Some(rz90_t123));
        assert_eq!(look("q", "/d/sub/c.ply", "/abs/d.ply"), Some(rx90_t));
        // By the file stems.
        assert_eq!(look("q", "/x/a.ply", "/y/b.ply"), Some(rz90_t123));
        assert_eq!(look("q", "/x/c.pcd", "d.npy"), Some(rx90_t));
        // Misses: an unknown stem, the pair reversed, a pair across rows, a row without a gt.
        assert_eq!(look("q", "/x/c.ply", "/y/b.ply"), None);
        assert_eq!(look("q", "/d/b.ply", "/d/a.ply"), None);
        assert_eq!(look("q", "/d/a.ply", "/abs/d.ply"), None);
        assert_eq!(look("nogt", "/d/e.ply", "/d/f.ply"), None);
        // Records: the gt of the record itself.
        let records = GtSource::Records;
        assert_eq!(
            records.lookup("p", "", "", Some(rx90_t)).unwrap(),
            Some(rx90_t)
        );
        assert_eq!(records.lookup("p", "", "", None).unwrap(), None);
        assert!(parse_gt_table("name\tsource\n", Path::new("/")).is_err());
    }
}
